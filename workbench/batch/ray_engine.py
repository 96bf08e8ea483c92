"""The Ray engine: the same `run_job` in a pool of Ray Core actors (the `fleet` extra).

Each actor loads the model once, from checkpoint bytes the driver puts in the object store
(so cluster nodes need not see the driver's file system for the weights; inputs and outputs
must still be reachable from every node: s3://, or a shared file system). An actor asks for
one GPU when the cluster has GPUs (and then runs on cuda), else `cpus_per_actor` CPUs, and
runs torch on that many threads.

Fault tolerance is Ray's own, bounded: an actor that dies (its node removed, a crash, an OOM
kill) is restarted up to `max_restarts` times and its task retried up to `max_task_retries`
times. When Ray gives up, the job comes back as a crash counting `max_task_retries + 1`
attempts, and the actor is replaced so the pool keeps its size.

A job past `job_timeout_s` (counted from its submission to an idle actor) is ended by killing
its actor (`ray.cancel(force=True)` is refused for actor tasks) without restart; a new actor
replaces it and takes work once it has loaded the model, so its start is not charged to the
next job's timeout.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

from workbench.batch.jobs import Job, JobOutcome
from workbench.batch.local import crash_outcome, timeout_outcome
from workbench.errors import MissingDependencyError, WorkerStartError

__all__ = ["RayEngine", "import_ray"]


def import_ray():
    try:
        import ray
    except ImportError:
        raise MissingDependencyError("--engine ray needs Ray: pip install 'motion-workbench[fleet]'"
                                     ) from None
    return ray


class _Annotator:
    """Actor body: one model, many logs."""

    def __init__(self, weights_name: str, weights_bytes: bytes, device: str, threads: int,
                 faults: dict[str, str]) -> None:
        from workbench.batch.worker import init_worker

        d = Path(tempfile.mkdtemp(prefix="workbench-ray-"))
        path = d / weights_name  # same name and bytes: the same sha256 in the output metadata
        path.write_bytes(weights_bytes)
        init_worker(str(path), device, threads, faults, die_with_parent=False)

    def run(self, job: Job) -> JobOutcome:
        from workbench.batch.worker import run_job

        return run_job(job)

    def pid(self) -> int:
        return os.getpid()


class RayEngine:
    name = "ray"

    def __init__(self, workers: int | None, *, weights: str, device: str = "cpu",
                 faults: dict[str, str] | None = None, address: str | None = None,
                 cpus_per_actor: int = 1, max_restarts: int = 2,
                 max_task_retries: int = 1, job_timeout_s: float | None = None) -> None:
        ray = import_ray()
        self._ray = ray
        self.job_timeout_s = job_timeout_s
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:  # "local": a new instance (or RAY_ADDRESS), never a stray one
            ray.init(address=address or "local", include_dashboard=False, log_to_driver=False)
        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        self.workers = workers or (gpus if gpus else max(1, int(resources.get("CPU", 1)) // cpus_per_actor))
        self._max_task_retries = max_task_retries
        # SPREAD: one actor per node first, so one lost node costs as few actors as it can
        opts = dict(max_restarts=max_restarts, max_task_retries=max_task_retries,
                    num_cpus=cpus_per_actor, num_gpus=1 if gpus else 0,
                    scheduling_strategy="SPREAD")
        self._actor_cls = ray.remote(_Annotator).options(**opts)
        self._args = (Path(weights).name, ray.put(Path(weights).read_bytes()),
                      "cuda" if gpus else device, cpus_per_actor, faults or {})
        self._idle = [self._new_actor() for _ in range(self.workers)]
        self._inflight: dict = {}  # ObjectRef -> (job, actor, deadline)
        self._starting: dict = {}  # ObjectRef of a replacement's pid() -> actor
        try:  # every actor has loaded the model: a pool that cannot start is no log's fault
            ray.get([a.pid.remote() for a in self._idle])
        except ray.exceptions.RayError as e:
            self.close()
            raise WorkerStartError(f"Ray actors die while starting (loading the model): "
                                   f"{type(e).__name__}: {str(e)[:500]}") from None

    def _new_actor(self):
        return self._actor_cls.remote(*self._args)

    def free_slots(self) -> int:
        return len(self._idle)

    def in_flight(self) -> int:
        return len(self._inflight)

    def _replace(self) -> None:
        actor = self._new_actor()
        self._starting[actor.pid.remote()] = actor

    def submit(self, job: Job) -> None:
        actor = self._idle.pop()
        deadline = time.monotonic() + self.job_timeout_s if self.job_timeout_s else math.inf
        self._inflight[actor.run.remote(job)] = (job, actor, deadline)

    def poll(self, timeout: float) -> list[tuple[Job, JobOutcome]]:
        ray = self._ray
        refs = list(self._inflight) + list(self._starting)
        if not refs:
            return []
        deadline = min((d for _, _, d in self._inflight.values()), default=math.inf)
        ready, _ = ray.wait(refs, num_returns=len(refs),
                            timeout=max(0.0, min(timeout, deadline - time.monotonic())))
        results = []
        for ref in ready:
            if ref in self._starting:
                actor = self._starting.pop(ref)
                try:
                    ray.get(ref)
                except ray.exceptions.RayError as e:
                    raise WorkerStartError(f"a replacement Ray actor died while starting "
                                           f"(loading the model): {type(e).__name__}: "
                                           f"{str(e)[:500]}") from None
                self._idle.append(actor)
                continue
            job, actor, _ = self._inflight.pop(ref)
            try:
                results.append((job, ray.get(ref)))
                self._idle.append(actor)
            except ray.exceptions.RayTaskError:
                raise  # run_job returns every error as an outcome: this is a bug of ours
            except (ray.exceptions.RayActorError, ray.exceptions.OutOfMemoryError,
                    ray.exceptions.NodeDiedError) as e:
                results.append((job, crash_outcome(
                    job, f"the Ray actor died after {self._max_task_retries} retries: "
                         f"{type(e).__name__}: {str(e)[:500]}",
                    crashes=self._max_task_retries + 1)))
                ray.kill(actor, no_restart=True)
                self._replace()
        now = time.monotonic()
        for ref, (job, actor, deadline) in list(self._inflight.items()):
            if now >= deadline:
                del self._inflight[ref]
                ray.kill(actor, no_restart=True)  # ends its task with it
                results.append((job, timeout_outcome(
                    job, self.job_timeout_s, f"its Ray actor {actor._actor_id.hex()[:12]}")))
                self._replace()
        return results

    def close(self) -> None:
        actors = (self._idle + [a for _, a, _ in self._inflight.values()]
                  + list(self._starting.values()))
        for actor in actors:
            self._ray.kill(actor, no_restart=True)
        self._idle, self._inflight, self._starting = [], {}, {}
        if self._owns_ray:
            self._ray.shutdown()
