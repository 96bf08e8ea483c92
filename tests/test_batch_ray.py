"""`workbench batch --engine ray`: the same jobs on Ray actors, a hung actor, a node lost mid-run.

Everything stays on 127.0.0.1. Ray replaces a loopback address (the driver's bootstrap address,
`_node_ip_address`) by the machine's outward one through `get_node_ip_address`, except where
it treats the machine as single-node (as on macOS and Windows: RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER
=0), where that function answers 127.0.0.1. Ray reads the variable when it is imported, so it is
set before the import, and the flag is also cleared on the imported module in case another test
module imported Ray first. Every fixture checks that the GCS and every node are on loopback.
"""

from __future__ import annotations

import inspect
import os

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # before Ray is imported: see above

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from tests._batch import by_name, make_logs, quiet, write_checkpoint  # noqa: E402
from workbench.batch import BatchConfig, EngineKind, run_batch  # noqa: E402
from workbench.batch.sources import sha256_of  # noqa: E402
from workbench.batch.worker import CRASH_ENV, GATE_ENV, HANG_ENV  # noqa: E402

pytestmark = pytest.mark.slow


def _import_ray():
    ray = pytest.importorskip("ray", reason="the Ray engine needs ray (the dev or fleet extra)")
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False  # see the module docstring
    return ray


def _assert_loopback(ray) -> None:
    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    assert {n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]} == {"127.0.0.1"}


class _LocalRay:
    """The session's `ray.init(num_cpus=2)`: started on first use, stopped by the Cluster test
    (a driver talks to one Ray at a time) and started again by the next test that needs it."""

    def __init__(self, ray) -> None:
        self.ray = ray

    def connect(self):
        if not self.ray.is_initialized():
            self.ray.init(address="local", num_cpus=2, include_dashboard=False,
                          log_to_driver=False, _node_ip_address="127.0.0.1")
            _assert_loopback(self.ray)
        return self.ray

    def disconnect(self) -> None:
        if self.ray.is_initialized():
            self.ray.shutdown()


@pytest.fixture(scope="session")
def ray_session():
    local = _LocalRay(_import_ray())
    yield local
    local.disconnect()


@pytest.fixture
def ray_local(ray_session):
    return ray_session.connect()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> str:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt"))


def _ray_config(tmp_path: Path, ckpt: str, **kw) -> BatchConfig:
    return BatchConfig(out=str(tmp_path / "out"), engine=EngineKind.RAY, weights=ckpt, **kw)


def test_ray_engine_quarantines_and_finishes(tmp_path, ckpt, ray_local, monkeypatch):
    """The Ray engine runs the same jobs: corrupt log quarantined, a crashing actor's log
    quarantined after Ray's bounded retries, the rest done; a re-run does no work."""
    make_logs(tmp_path / "logs", 3, corrupt=True)
    monkeypatch.setenv(CRASH_ENV, "drive2.mcap")
    cfg = _ray_config(tmp_path, ckpt, workers=2, max_crashes=2)
    jobs = by_name(quiet(run_batch, [str(tmp_path / "logs")], cfg))
    assert jobs["bad.mcap"]["status"] == "quarantined"
    assert jobs["bad.mcap"]["error_class"] == "NotMcapError"
    assert jobs["drive2.mcap"]["status"] == "quarantined"
    assert jobs["drive2.mcap"]["error_class"] == "WorkerCrash"
    assert jobs["drive0.mcap"]["status"] == jobs["drive1.mcap"]["status"] == "done"
    monkeypatch.delenv(CRASH_ENV)
    assert quiet(run_batch, [str(tmp_path / "logs")], cfg).ran == 0


def test_ray_hung_actor_is_killed_then_quarantined_as_timeout(tmp_path, ckpt, ray_local,
                                                              monkeypatch):
    """A log whose actor hangs past the job timeout has that actor killed and replaced; with a
    single actor, the other log is done only because the replacement took the slot over."""
    make_logs(tmp_path / "logs", 2)
    monkeypatch.setenv(HANG_ENV, "drive0.mcap")
    cfg = _ray_config(tmp_path, ckpt, workers=1, job_timeout_s=5.0, max_attempts=2,
                      backoff_s=0.05)
    jobs = by_name(quiet(run_batch, [str(tmp_path / "logs")], cfg))
    hung = jobs["drive0.mcap"]
    assert (hung["status"], hung["error_kind"], hung["error_class"]) == (
        "quarantined", "timeout", "JobTimeout")
    assert hung["attempts"] == 2 and "Ray actor" in hung["error"]
    assert jobs["drive1.mcap"]["status"] == "done"


def test_node_removed_mid_run_loses_and_duplicates_nothing(tmp_path, ckpt, ray_session,
                                                          monkeypatch):
    """A two-node cluster (a head without CPUs, a worker node running both actors) loses the
    worker node while both actors hold a log: Ray restarts the actors on a replacement node
    and retries their tasks, and every log ends done exactly once."""
    from ray.cluster_utils import Cluster

    ray = ray_session.ray
    ray_session.disconnect()
    make_logs(tmp_path / "logs", 3)
    gate = tmp_path / "gate"  # every attempt waits here: the removal hits jobs in flight
    gate.mkdir()
    monkeypatch.setenv(GATE_ENV, str(gate))
    # loopback only, so no token authentication (recent Rays would write ~/.ray/auth_token)
    auth = ({"enable_token_auth": False}
            if "enable_token_auth" in inspect.signature(Cluster).parameters else {})
    cluster = Cluster(initialize_head=True, head_node_args=dict(
        node_ip_address="127.0.0.1", num_cpus=0, include_dashboard=False), **auth)
    removed = []
    try:
        doomed = cluster.add_node(node_ip_address="127.0.0.1", num_cpus=2)
        ray.init(address=cluster.address, log_to_driver=False)
        _assert_loopback(ray)
        assert len(ray.nodes()) == 2

        def progress(_) -> None:
            if not removed and len(list(gate.glob("*.started"))) == 2:  # both actors hold one
                cluster.remove_node(doomed)
                cluster.add_node(node_ip_address="127.0.0.1", num_cpus=2)
                removed.append(sorted(p.name for p in gate.glob("*.started")))
                (gate / "open").touch()

        report = quiet(run_batch, [str(tmp_path / "logs")],
                       _ray_config(tmp_path, ckpt, workers=2), progress=progress)
        _assert_loopback(ray)
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert removed, "the node was never removed while both actors held a log"
    jobs = by_name(report)
    assert report.counts == {"done": 3}
    assert all(j["attempts"] == 1 and j["crashes"] == 0 for j in jobs.values())
    # the two logs that were in flight ran once more each (on the new node), the third once
    started = sorted(p.name.split(".mcap.")[0] for p in gate.glob("*.started"))
    held = sorted(n.split(".mcap.")[0] for n in removed[0])
    assert len(started) == 5 and sorted(set(started)) == ["drive0", "drive1", "drive2"]
    assert all(started.count(n) == 2 for n in held)
    outputs = sorted(Path(tmp_path / "out").glob("*.motion.mcap"))
    assert [p.name for p in outputs] == sorted(Path(j["output"]).name for j in jobs.values())
    for j in jobs.values():
        assert sha256_of(j["output"]) == j["output_sha256"]
        assert Path(j["output"] + ".done.json").exists()
