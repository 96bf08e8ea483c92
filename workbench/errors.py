"""The project's typed errors: one hierarchy under `WorkbenchError`.

Batch code catches `WorkbenchError` per log, records it and goes on; anything else is a bug.
`DeterministicError`s (a corrupt log, a missing pose source) are never retried;
`TransientError`s (I/O hiccups, throttling) may be.
"""

from __future__ import annotations

__all__ = [
    "WorkbenchError",
    "DeterministicError",
    "TransientError",
    "NotMcapError",
    "CorruptLogError",
    "UnknownSchemaError",
    "DecodeError",
    "SourceNotFoundError",
    "AmbiguousSourceError",
    "PoseError",
    "ExtrapolationError",
    "ConfigError",
    "CheckpointError",
    "OutputExistsError",
    "ViewerError",
    "DatasetLayoutError",
    "MissingDependencyError",
    "InputError",
    "InputChangedError",
    "BatchLockedError",
    "WorkerStartError",
]


class WorkbenchError(Exception):
    """Base of every error this project raises on purpose."""


class DeterministicError(WorkbenchError):
    """Running again on the same input gives the same error: do not retry."""


class TransientError(WorkbenchError):
    """May succeed when retried (I/O, throttling)."""


class OutputWriteError(TransientError):
    """Writing an output failed (disk full, file too large, I/O error); the partial output was
    removed and nothing was written at the output path."""


class NotMcapError(DeterministicError):
    """The file is not an MCAP log at all (bad magic)."""


class CorruptLogError(DeterministicError):
    """The log is damaged beyond what the recovery path can salvage."""


class UnknownSchemaError(DeterministicError):
    """A channel's schema or message encoding is not one we can decode."""


class DecodeError(DeterministicError):
    """A message is malformed: sizes that disagree, absurd dimensions, missing fields."""


class SourceNotFoundError(DeterministicError):
    """The requested LiDAR topic or pose source is not in the log."""


class AmbiguousSourceError(DeterministicError):
    """Several candidates fit and the user did not pick one."""


class PoseError(DeterministicError):
    """A pose is invalid (non-orthonormal rotation, broken TF chain, ...)."""


class ExtrapolationError(PoseError):
    """A pose was asked for outside the time span the pose source covers."""


class ConfigError(DeterministicError):
    """Contradictory or invalid options."""


class CheckpointError(DeterministicError):
    """A checkpoint does not match the model it is loaded into."""


class OutputExistsError(DeterministicError):
    """The output exists and overwriting was not asked for, or it is the input itself."""


class DatasetLayoutError(DeterministicError):
    """A dataset folder to import does not have the expected layout (missing or malformed files)."""


class MissingDependencyError(DeterministicError):
    """An optional dependency needed for this operation is not installed."""


class InputError(DeterministicError, ValueError):
    """A library call got an argument of the wrong shape, dtype or value (the message says which)."""


class InputChangedError(DeterministicError):
    """A batch input's content changed between planning and processing (its job key is stale)."""


class BatchLockedError(WorkbenchError):
    """Another batch driver holds the output directory's ledger."""


class WorkerStartError(WorkbenchError):
    """Batch worker processes die before they can take any log (not a log's fault)."""


class ViewerError(WorkbenchError):
    """The rerun viewer could not be started or did not produce what was asked (a screenshot)."""
