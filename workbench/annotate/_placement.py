"""Where annotate's threads run: the model's thread on torch's CPUs, the stages around it apart.

With torch on fewer threads than the process has CPUs (annotate's default: all cores but one),
the caller's thread (the model's; torch workers it starts inherit its CPUs) is confined to the
first `torch_threads` of the process's CPUs and the pipeline threads (reader, writer, and the
threads they start) to the rest. Left to the scheduler, three busy threads on two cores
(reader, model, writer) migrate, and the model's thread now and then waits behind a pipeline
thread on its own core: pinned, annotate's ratio to the model alone went from ~0.80 to ~0.87
(bench/bench_annotate.py, torch 1 thread, 2 cores).

With torch on every CPU there is no core to give away: the pipeline threads then run at the
lowest priority (nice 19, per thread: Linux's `setpriority` on a thread id), so that they take
what the model leaves (its single-threaded stretches, the waits for its input) instead of
descheduling one of torch's workers in the middle of a parallel operator, which stalls the
other at the barrier: ~6 % more frames/s with torch on 2 threads, 2 cores. The bounded queues
keep that fair: when the pipeline falls behind, the model waits and the cores are its.

Measured on 2 cores only; a 1-CPU process is left alone. Nothing is changed either when
`torch_threads` is None: a batch worker leaves torch's threads to its engine (several workers
share the machine), so it must not pin every worker to the same CPUs. Under load from other
processes pinning still paid (5.29 vs 5.03 frames/s beside a busy-looping process), while torch
on every core collapses either way (~0.6 frames/s: its workers wait for each other at barriers).
"""

from __future__ import annotations

import os
import threading
from typing import Iterable

__all__ = ["PIPELINE_NICE", "ThreadPlacement"]

PIPELINE_NICE = 19


class ThreadPlacement:
    """The plan for one annotate call (see the module docstring). `model`: the caller's CPUs
    for the block (None: left alone); `pipeline`: the pipeline threads' CPUs (None: left
    alone); `pipeline_nice`: their nice value (None: inherited). `cpus`: the CPUs this process
    may use (default `os.sched_getaffinity(0)`). Use as a context manager around the work
    (pins the caller's thread, then restores its CPUs) and pass `pipeline_thread` as the
    stages' `on_start`."""

    def __init__(self, torch_threads: int | None, cpus: Iterable[int] | None = None) -> None:
        self.model: frozenset[int] | None = None
        self.pipeline: frozenset[int] | None = None
        self.pipeline_nice: int | None = None
        self._before: set[int] | None = None
        if torch_threads is None or not hasattr(os, "sched_setaffinity"):
            return
        cpus = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
        if len(cpus) > torch_threads:
            self.model = frozenset(cpus[:torch_threads])
            self.pipeline = frozenset(cpus[torch_threads:])
        elif len(cpus) > 1:
            self.pipeline_nice = PIPELINE_NICE

    @property
    def active(self) -> bool:
        return self.model is not None or self.pipeline_nice is not None

    def pipeline_thread(self) -> None:
        """Called first in each pipeline thread: its CPUs and priority."""
        if self.pipeline is not None:
            os.sched_setaffinity(0, self.pipeline)  # Linux: the calling thread only
        if self.pipeline_nice is not None:
            # Per thread on Linux; raising it needs no privilege; the thread ends with the call.
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.pipeline_nice)

    def __enter__(self) -> "ThreadPlacement":
        if self.model is not None:
            self._before = os.sched_getaffinity(0)
            os.sched_setaffinity(0, self.model)
        return self

    def __exit__(self, *exc) -> None:
        if self._before is not None:
            os.sched_setaffinity(0, self._before)
            self._before = None
