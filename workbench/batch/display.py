"""Rich rendering of a batch: the live progress line, the final report and the status table."""

from __future__ import annotations

import contextlib
from collections import Counter
from typing import Iterable, Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

__all__ = ["batch_progress", "print_report", "print_status"]

_STYLE = {"done": "green", "failed": "red", "quarantined": "yellow", "pending": "cyan",
          "running": "blue"}


def _short_names(uris: Iterable[str]) -> dict[str, str]:
    """Each input's file name, with as many of its parent folders as tell it apart from every
    other input's (`a/x/log.mcap`, `b/x/log.mcap` -> `a/x/log.mcap`, `b/x/log.mcap`; `c/y.mcap` ->
    `y.mcap`). The tables show these; the JSON report keeps the full paths."""
    split = {u: u.rstrip("/").split("/") for u in set(uris)}
    names: dict[str, str] = {}
    k = 1
    while len(names) < len(split):
        counts = Counter(tuple(parts[-k:]) for parts in split.values())
        for u, parts in split.items():
            if u not in names and (counts[tuple(parts[-k:])] == 1 or k >= len(parts)):
                names[u] = "/".join(parts[-k:])
        k += 1
    return names


def _input_column(table: Table) -> None:
    table.add_column("input", overflow="fold")  # never cut: a cut name tells no log apart


def _eta(s: float | None) -> str:
    if s is None:
        return "--:--"
    m, s = divmod(int(s), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}"


@contextlib.contextmanager
def batch_progress(*, enabled: bool = True) -> Iterator:
    """Yields a `progress(BatchProgress)` callback (None when disabled)."""
    if not enabled:
        yield None
        return
    columns = (TextColumn("batch"), BarColumn(), MofNCompleteColumn(),
               TextColumn("done {task.fields[done]} · failed {task.fields[failed]} · "
                          "pending {task.fields[pending]} · {task.fields[sps]:.1f} sweeps/s · "
                          "ETA {task.fields[eta]}"), TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True)) as bar:
        task = bar.add_task("batch", total=None, done=0, failed=0, pending=0, sps=0.0, eta="--")

        def update(p) -> None:
            bar.update(task, completed=p.done + p.failed, total=p.total, done=p.done,
                       failed=p.failed, pending=p.pending, sps=p.sweeps_per_s, eta=_eta(p.eta_s))

        yield update


def print_report(report) -> None:
    console = Console()
    if report.dry_run:
        table = Table(title=f"dry run: {report.total} logs -> {report.out}")
        names = _short_names(j["input"] for j in report.jobs)
        _input_column(table)
        table.add_column("key")
        table.add_column("output", overflow="fold")
        for col in ("action", "ledger status"):
            table.add_column(col)
        for j in report.jobs:
            table.add_row(names[j["input"]], j["key"], j["output"], j["action"], j["status"])
        console.print(table)
        _print_unreadable(console, report)
        return
    table = Table(title=f"batch -> {report.out}")
    names = _short_names(j["input"] for j in report.jobs)
    _input_column(table)
    for col in ("status", "attempts", "sweeps", "poses", "error"):
        table.add_column(col)
    for j in report.jobs:
        err = f"{j['error_class']}: {j['error'].strip().splitlines()[-1] if j['error'] else ''}" \
            if j["error_class"] else ""
        table.add_row(names[j["input"]], f"[{_STYLE.get(j['status'], '')}]{j['status']}[/]",
                      str(j["attempts"]), str(j["sweeps"]), pose_cell(j.get("pose_health")),
                      err[:120])
    console.print(table)
    suspect = sum(bool((j.get("pose_health") or {}).get("suspect")) for j in report.jobs)
    if suspect:
        console.print(f"[yellow]{suspect} logs have poses that disagree with their scans[/] "
                      f"(poses: the median of logged against registered motion)")
    counts = ", ".join(f"{k}: {v}" for k, v in sorted(report.counts.items()))
    skipped = report.actions.get("skip-done", 0) + report.actions.get("adopt-done", 0)
    console.print(f"{report.total} logs ({counts}); {skipped} already done; {report.ran} "
                  f"attempts run on {report.workers} {report.engine} workers (started in "
                  f"{report.engine_start_s:.1f} s); {report.sweeps} sweeps in "
                  f"{report.seconds:.1f} s ({report.sweeps_per_s:.1f} sweeps/s)")
    _print_unreadable(console, report)
    if report.report_path:
        console.print(f"report: {report.report_path}")


def pose_cell(health: dict | None) -> str:
    """A log's pose health in a table cell: the median disagreement of its logged and
    registered ego motion (yellow above the warning), or how its ego motion was had."""
    if not health:
        return ""
    m = health.get("median_disagreement_mps")
    if m is None:
        text = {"lidar": "lidar odometry", "logged": "logged"}.get(health.get("mode"), "")
    else:
        text = f"{m:.2f} m/s"
        if health.get("suspect"):
            text = f"[yellow]{text}: disagree[/]"
    fallbacks = sum((health.get("fallbacks") or {}).values())
    return text + (f", {fallbacks} fallbacks" if fallbacks else "")


def _print_unreadable(console: Console, report) -> None:
    if report.duplicates:
        console.print(f"{report.duplicates} inputs had the bytes of an earlier one: one output "
                      f"serves both")
    if report.unreadable:
        table = Table(title="unreadable inputs (no job: could not be read to hash them)")
        names = _short_names(u["input"] for u in report.unreadable)
        _input_column(table)
        table.add_column("error")
        for u in report.unreadable:
            table.add_row(names[u["input"]], u["error"][:120])
        console.print(table)


def print_status(status) -> None:
    console = Console()
    table = Table(title=f"batch status: {status.out}")
    table.add_column("status")
    table.add_column("logs", justify="right")
    for k, v in status.counts.items():
        table.add_row(f"[{_STYLE.get(k, '')}]{k}[/]", str(v))
    table.add_row("total", str(status.total))
    console.print(table)
    console.print(f"{status.sweeps} sweeps annotated; ledger {status.ledger}")
    if status.problems:
        probs = Table(title="failed and quarantined")
        names = _short_names(p["input"] for p in status.problems)
        _input_column(probs)
        for col in ("status", "attempts", "error"):
            probs.add_column(col)
        for p in status.problems:
            probs.add_row(names[p["input"]], p["status"], str(p["attempts"]),
                          f"{p['error_class']}: {' '.join(p['error'])}"[:120])
        console.print(probs)
    if status.pose_suspect:
        poses = Table(title="done, with poses that disagree with their scans (logged against "
                            "registered ego motion, median)")
        names = _short_names(p["input"] for p in status.pose_suspect)
        _input_column(poses)
        poses.add_column("poses")
        for p in status.pose_suspect:
            poses.add_row(names[p["input"]], pose_cell(p["pose_health"]))
        console.print(poses)
