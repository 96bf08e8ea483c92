"""Progress bars and end-of-run summaries for the CLI (rich)."""

from __future__ import annotations

import contextlib
from typing import Iterator

from rich.console import Console
from rich.markup import escape
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.table import Table

__all__ = ["annotate_progress", "print_annotate_summary"]


@contextlib.contextmanager
def annotate_progress(*, enabled: bool = True) -> Iterator:
    """Yields a `progress(done, total)` callback (None when disabled)."""
    if not enabled:
        yield None
        return
    columns = (TextColumn("annotating"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[fps]:.1f} sweeps/s"), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task("annotate", total=None, fps=0.0)
        elapsed = bar.tasks[0]

        def update(done: int, total: int | None) -> None:
            t = elapsed.elapsed or 0.0
            bar.update(task, completed=done, total=total, fps=done / t if t > 0 else 0.0)

        yield update


def print_annotate_summary(summary) -> None:
    console = Console()
    table = Table(title=f"annotated {summary.input}", show_header=False)
    table.add_row("output", summary.output)
    if summary.rrd:
        table.add_row("recording", summary.rrd)
    table.add_row("sweeps", f"{summary.sweeps} ({summary.fps:.1f} sweeps/s, "
                            f"{summary.seconds:.1f} s)")
    table.add_row("moving objects", f"{summary.moving_objects} over all frames, "
                                    f"{summary.tracks} tracks")
    table.add_row("method", f"{summary.method}, network {summary.network}" if summary.network
                  else summary.method)
    if summary.pose_health_text:
        suspect = summary.pose_health.get("suspect")
        text = escape(summary.pose_health_text)
        table.add_row("ego motion", f"[yellow]{text}[/yellow]" if suspect else text)
    table.add_row("copied", f"{summary.copied_messages} messages, {summary.copied_attachments} "
                            f"attachments, {summary.copied_metadata} metadata")
    if summary.resets:
        table.add_row("state resets", ", ".join(f"{k}: {v}" for k, v in summary.resets.items()))
    if summary.skipped:
        table.add_row("skipped sweeps", ", ".join(f"{k}: {v}" for k, v in summary.skipped.items()))
        for ex in summary.skipped_examples:
            table.add_row("", ex)
    if summary.health_ok:
        table.add_row("input health", "ok")
    else:  # what was lost, one finding a row; the output holds everything that could be read
        for k, line in enumerate(summary.health.split("; ")):
            table.add_row("input damaged" if k == 0 else "", f"[red]{escape(line)}[/red]")
        table.add_row("", "annotated as far as the log could be read")
    console.print(table)
