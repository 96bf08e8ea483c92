"""What a batch output folder holds: a summary of its ledger, and rebuilding a lost ledger."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from workbench.batch.jobs import SIDECAR_SUFFIX, Status
from workbench.batch.ledger import LEDGER_NAME, Ledger, pose_health_of
from workbench.batch.store import default_state_dir, open_store
from workbench.errors import SourceNotFoundError

__all__ = ["BatchStatus", "batch_status", "rebuild_ledger"]


@dataclass
class BatchStatus:
    out: str
    ledger: str
    counts: dict[str, int] = field(default_factory=dict)  # every status, zeros included
    sweeps: int = 0
    problems: list[dict] = field(default_factory=list)  # failed and quarantined rows
    # done rows whose logged poses disagree with the scans (`PoseHealth.suspect`)
    pose_suspect: list[dict] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def _state(out: str, state_dir: str | None) -> Path:
    return Path(state_dir) if state_dir else default_state_dir(out)


def batch_status(out: str, *, state_dir: str | None = None) -> BatchStatus:
    state = _state(out, state_dir)
    if not (state / LEDGER_NAME).exists():
        raise SourceNotFoundError(f"no batch ledger at {state / LEDGER_NAME}: run "
                                  f"`workbench batch SRC... --out {out}` first, or rebuild it "
                                  f"from the sidecars with `workbench batch-status {out} --rebuild`")
    with Ledger(state, lock=False, create=False) as ledger:
        counts = {s.value: 0 for s in Status}
        counts.update(ledger.counts())
        st = BatchStatus(out=out, ledger=str(state / LEDGER_NAME), counts=counts)
        for r in ledger.rows():
            st.sweeps += r["sweeps"] if r["status"] == Status.DONE.value else 0
            health = pose_health_of(r)
            if r["status"] == Status.DONE.value and health.get("suspect"):
                st.pose_suspect.append({"input": r["input_uri"], "pose_health": health})
            if r["status"] in (Status.FAILED.value, Status.QUARANTINED.value):
                st.problems.append({"input": r["input_uri"], "status": r["status"],
                                    "attempts": r["attempts"], "error_class": r["error_class"],
                                    "error": r["error_message"].strip().splitlines()[-1:]})
    return st


def rebuild_ledger(out: str, *, state_dir: str | None = None) -> int:
    """Records a done row for every sidecar whose output exists with the recorded digest
    (failures are not in sidecars: those logs run again). Returns how many were recorded."""
    store = open_store(out)
    listing = store.listing()
    n = 0
    with Ledger(_state(out, state_dir)) as ledger:
        for side in sorted(s for s in listing if s.endswith(SIDECAR_SUFFIX)):
            sidecar = store.read_json(side)
            name = side[:-len(SIDECAR_SUFFIX)]
            if sidecar is None or name not in listing or sidecar.get("output_name") != name:
                continue
            if store.sha256(name) != sidecar.get("output_sha256"):
                continue  # the output was changed after it was recorded: not done
            ledger.adopt_done(sidecar, store.uri(name), listing[name])
            n += 1
    return n
