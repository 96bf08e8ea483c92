"""`workbench batch`: annotate many logs, resumably, locally or on a Ray cluster.

`run_batch(srcs, BatchConfig(out=...))` plans a job per log (key: input sha256, checkpoint
sha256, config, tool version), skips the ones already done, runs the rest on an engine
(`local` process pool or `ray` actors) through the one per-log function `worker.run_job`,
and records every outcome in a SQLite ledger. See `driver` for the retry policy, `store` for
atomic publication and `plan` for what a re-run skips.
"""

from workbench.batch.driver import BatchConfig, BatchProgress, BatchReport, EngineKind, run_batch
from workbench.batch.jobs import Status
from workbench.batch.status import BatchStatus, batch_status, rebuild_ledger

__all__ = ["BatchConfig", "BatchProgress", "BatchReport", "BatchStatus", "EngineKind", "Status",
           "batch_status", "rebuild_ledger", "run_batch"]
