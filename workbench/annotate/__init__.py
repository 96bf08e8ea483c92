"""`workbench annotate`: a log in, the same log plus motion channels out.

The pipeline and its private stages:
- `pipeline`: `annotate_log`, its config and summary (the log opened, the chain of stages built,
  the output written atomically);
- `_pass`: the one pass over the log"s records in three concurrent stages (reading ahead, the
  model, everything after it); `_write_behind`: the stage after the model; `_placement`: which
  cores the threads run on; `_chunk_copy`: input records copied as whole chunks;
- `outputs`: the motion channels" encodings (Foxglove or ROS 2) and their writer;
- `progress`: the progress bar and the summary printed by the CLI.
"""

from typing import TYPE_CHECKING

from workbench import lazy_exports

if TYPE_CHECKING:
    from workbench.annotate.pipeline import (AnnotateConfig, AnnotateSummary, annotate_log,
                                             default_output_path, default_torch_threads)

__all__ = ["AnnotateConfig", "AnnotateSummary", "annotate_log", "default_output_path",
           "default_torch_threads"]
__getattr__ = lazy_exports(__name__, dict.fromkeys(__all__, "pipeline"))
