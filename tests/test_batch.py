"""`workbench batch`: local engine, ledger, retries, crashes, timeouts, driver kill/resume,
rebuild, S3. The Ray engine is in test_batch_ray.py."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from dataclasses import replace
from pathlib import Path

import pytest

from readers.mcap_io import McapSource
from tests._batch import by_name, make_logs, quiet, write_checkpoint
from workbench.annotate import AnnotateConfig
from workbench.batch import (BatchConfig, batch_status, rebuild_ledger, run_batch)
from workbench.batch.jobs import job_key
from workbench.batch.sources import sha256_of
from workbench.batch.worker import CRASH_ENV, HANG_ENV, TRANSIENT_ENV

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> str:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt"))


@pytest.fixture(scope="module")
def first_batch(tmp_path_factory, ckpt):
    """One local batch (2 workers) over 3 good logs and a corrupt one; later runs are read-only."""
    root = tmp_path_factory.mktemp("batch")
    make_logs(root / "logs", 3, corrupt=True)
    cfg = BatchConfig(out=str(root / "out"), workers=2, weights=ckpt)
    return root, cfg, quiet(run_batch, [str(root / "logs")], cfg)


def test_corrupt_log_is_quarantined_and_the_rest_done(first_batch):
    """A corrupt log is quarantined without retry; every good one gets an output and a sidecar."""
    root, cfg, report = first_batch
    jobs = by_name(report)
    assert jobs["bad.mcap"]["status"] == "quarantined"
    assert jobs["bad.mcap"]["error_class"] == "NotMcapError"
    assert jobs["bad.mcap"]["attempts"] == 1
    for name in ("drive0.mcap", "drive1.mcap", "drive2.mcap"):
        j = jobs[name]
        assert j["status"] == "done" and j["sweeps"] == 3
        out = Path(j["output"])
        assert out.name == f"{name[:-5]}.{j['key']}.motion.mcap"
        assert sha256_of(str(out)) == j["output_sha256"]
        side = json.loads(Path(str(out) + ".done.json").read_text())
        assert side["output_sha256"] == j["output_sha256"]
        topics = {c.topic for c in McapSource(out).channels.values()}
        assert "/motion/velocity_grid" in topics and "/lidar" in topics
    assert json.loads(Path(report.report_path).read_text())["counts"] == {"done": 3,
                                                                         "quarantined": 1}


def test_rerun_does_no_work(first_batch):
    """Running the same batch again starts no attempt and leaves every output untouched."""
    root, cfg, report = first_batch
    stamps = {p: p.stat().st_mtime_ns for p in Path(cfg.out).glob("*.motion.mcap")}
    again = quiet(run_batch, [str(root / "logs")], cfg)
    assert again.ran == 0
    assert again.actions == {"skip-done": 3, "skip-failed": 1}
    assert {p: p.stat().st_mtime_ns for p in Path(cfg.out).glob("*.motion.mcap")} == stamps


def test_status_table(first_batch):
    """`workbench batch status DIR` prints the counts per status and the quarantined log."""
    from typer.testing import CliRunner

    from workbench.cli import app

    root, cfg, _ = first_batch
    res = CliRunner().invoke(app, ["batch", "status", cfg.out], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "│ done        │    3 │" in res.output
    assert "│ quarantined │    1 │" in res.output
    assert "NotMcapError" in res.output
    assert batch_status(cfg.out).counts["done"] == 3


def test_dry_run_lists_without_writing(tmp_path, ckpt):
    """A dry run lists each log with its key and action and creates no output or ledger."""
    make_logs(tmp_path / "logs", 2)
    out = tmp_path / "out"
    report = quiet(run_batch, [str(tmp_path / "logs" / "**" / "*.mcap")],
                   BatchConfig(out=str(out), weights=ckpt, dry_run=True))
    assert [j["action"] for j in report.jobs] == ["run", "run"]
    assert all(len(j["key"]) == 12 for j in report.jobs)
    assert not list(out.glob("*.mcap")) and not (out / ".batch" / "ledger.sqlite").exists()


def test_transient_errors_retry_with_backoff_then_retry_failed(tmp_path, ckpt, monkeypatch):
    """A transient error is retried up to max_attempts, then failed; --retry-failed redoes it."""
    make_logs(tmp_path / "logs", 2)
    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=ckpt, max_attempts=3,
                      backoff_s=0.05)
    monkeypatch.setenv(TRANSIENT_ENV, "drive0.mcap")
    first = by_name(quiet(run_batch, [str(tmp_path / "logs")], cfg))
    assert first["drive0.mcap"]["status"] == "failed"
    assert first["drive0.mcap"]["attempts"] == 3
    assert first["drive0.mcap"]["error_class"] == "TransientError"
    assert first["drive1.mcap"]["status"] == "done"
    monkeypatch.delenv(TRANSIENT_ENV)
    skipped = quiet(run_batch, [str(tmp_path / "logs")], cfg)
    assert skipped.ran == 0 and by_name(skipped)["drive0.mcap"]["status"] == "failed"
    retried = quiet(run_batch, [str(tmp_path / "logs")], replace(cfg, retry_failed=True))
    assert retried.ran == 1
    assert by_name(retried)["drive0.mcap"]["status"] == "done"


def test_worker_crash_is_retried_then_quarantined(tmp_path, ckpt, monkeypatch):
    """A log that kills its worker process is retried max_crashes times, then quarantined,
    and the logs that shared the pool with it are done."""
    make_logs(tmp_path / "logs", 3)
    monkeypatch.setenv(CRASH_ENV, "drive1.mcap")
    report = quiet(run_batch, [str(tmp_path / "logs")],
                   BatchConfig(out=str(tmp_path / "out"), workers=2, weights=ckpt, max_crashes=2))
    jobs = by_name(report)
    assert jobs["drive1.mcap"]["status"] == "quarantined"
    assert jobs["drive1.mcap"]["error_class"] == "WorkerCrash"
    assert jobs["drive1.mcap"]["crashes"] == 2
    assert jobs["drive0.mcap"]["status"] == jobs["drive2.mcap"]["status"] == "done"
    assert jobs["drive0.mcap"]["crashes"] == jobs["drive2.mcap"]["crashes"] == 0


@pytest.mark.slow
def test_hung_worker_is_killed_then_quarantined_as_timeout(tmp_path, ckpt, monkeypatch):
    """A log whose worker hangs past the job timeout has that worker killed and replaced; it is
    retried up to max_attempts, then quarantined as a timeout, and the one slot does the rest."""
    make_logs(tmp_path / "logs", 2)
    monkeypatch.setenv(HANG_ENV, "drive0.mcap")
    report = quiet(run_batch, [str(tmp_path / "logs")],
                   BatchConfig(out=str(tmp_path / "out"), workers=1, weights=ckpt,
                               job_timeout_s=6.0, max_attempts=2, backoff_s=0.05))
    jobs = by_name(report)
    hung = jobs["drive0.mcap"]
    assert (hung["status"], hung["error_kind"], hung["error_class"]) == (
        "quarantined", "timeout", "JobTimeout")
    assert hung["attempts"] == 2 and hung["crashes"] == 0
    assert jobs["drive1.mcap"]["status"] == "done"
    killed = int(re.search(r"worker process (\d+)", hung["error"]).group(1))
    assert not _alive(killed)


def test_driver_killed_mid_batch_resumes_without_redoing(tmp_path, ckpt):
    """`kill -9` of the driver after its first log: the re-run redoes no finished log, leaves
    no partial output, and finishes the rest."""
    make_logs(tmp_path / "logs", 4, sweeps=6)
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "from workbench.cli import main; main()", "batch",
           str(tmp_path / "logs"), "--out", str(out), "--workers", "1", "--weights", ckpt,
           "--quiet"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not list(out.glob("*.done.json")):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "no log finished in time"
        time.sleep(0.05)
    workers = _descendants(proc.pid)  # the forkserver and the worker(s)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    while any(_alive(p) for p in workers):  # orphans would hold memory or publish late
        assert time.monotonic() < deadline, f"workers outlived their driver: {workers}"
        time.sleep(0.05)
    finished = {p: p.stat().st_mtime_ns for p in out.glob("*.motion.mcap")
                if Path(str(p) + ".done.json").exists()}
    assert 1 <= len(finished) < 4
    report = quiet(run_batch, [str(tmp_path / "logs")],
                   BatchConfig(out=str(out), workers=1, weights=ckpt))
    assert report.counts == {"done": 4}
    assert report.ran == 4 - report.actions.get("skip-done", 0) - report.actions.get("adopt-done", 0)
    assert report.ran <= 4 - len(finished)
    assert {p: p.stat().st_mtime_ns for p in finished} == finished  # not redone
    for j in report.jobs:
        assert sha256_of(j["output"]) == j["output_sha256"]
    assert not list((out / ".batch" / "staging").glob("*")) and not list(out.glob(".*.tmp"))


def _descendants(pid: int) -> list[int]:
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    out, frontier = [], [pid]
    while frontier:
        kids = [c for c, pp in parents.items() if pp in frontier]
        out += kids
        frontier = kids
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_lost_ledger_is_rebuilt_from_sidecars(tmp_path, ckpt):
    """With the ledger deleted, `rebuild_ledger` restores every done log from its sidecar and a
    re-run does no work."""
    make_logs(tmp_path / "logs", 2)
    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=ckpt)
    quiet(run_batch, [str(tmp_path / "logs")], cfg)
    for f in (tmp_path / "out" / ".batch").glob("ledger.sqlite*"):
        f.unlink()
    assert rebuild_ledger(cfg.out) == 2
    assert batch_status(cfg.out).counts["done"] == 2
    again = quiet(run_batch, [str(tmp_path / "logs")], cfg)
    assert again.ran == 0 and again.actions == {"skip-done": 2}


def test_changed_output_is_redone(tmp_path, ckpt):
    """An output whose bytes no longer match its recorded digest is not taken as done."""
    make_logs(tmp_path / "logs", 1)
    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=ckpt)
    first = quiet(run_batch, [str(tmp_path / "logs")], cfg)
    out = Path(first.jobs[0]["output"])
    out.write_bytes(out.read_bytes()[:-100])  # truncated behind the batch's back
    again = quiet(run_batch, [str(tmp_path / "logs")], cfg)
    assert again.ran == 1 and again.counts == {"done": 1}
    assert sha256_of(str(out)) == first.jobs[0]["output_sha256"]


def _stream(refs, root: Path, ckpt: str, ledger) -> "PlanStream":
    from workbench.batch.plan import PlanStream
    from workbench.batch.store import open_store

    return PlanStream(refs, store=open_store(str(root / "out")), ledger=ledger, weights=ckpt,
                      checkpoint_sha256="c" * 64, config=AnnotateConfig())


def test_jobs_are_planned_as_their_inputs_are_hashed(tmp_path, ckpt):
    """Inputs with a cached digest are planned at once while a later, large one is still being
    hashed, and jobs are released in the order of the sources: an input still hashing holds
    back the ones after it, so the dispatch order and the name a duplicate gets are those of a
    whole plan."""
    from workbench.batch.ledger import Ledger
    from workbench.batch.sources import resolve_sources

    logs = make_logs(tmp_path / "logs", 2)
    big = tmp_path / "big" / "big.mcap"  # not a log; its job fails later, its hash takes ~1 s
    big.parent.mkdir()
    with open(big, "wb") as f:
        f.truncate(256 << 20)  # sparse: no disk, all the hashing's CPU
    ledger = Ledger(tmp_path / "state")
    try:
        small = resolve_sources([str(p) for p in logs])
        assert [p.job.input_uri for p in _stream(small, tmp_path, ckpt, ledger)] == \
            [str(p) for p in logs]  # hashed and cached
        last = resolve_sources([str(p) for p in logs] + [str(big)])
        stream = _stream(last, tmp_path, ckpt, ledger)
        assert [p.job.input_uri for p in stream.poll(0)] == [str(p) for p in logs]
        assert stream.remaining == 1
        assert [p.job.input_uri for p in stream] == [str(big)]
        first = resolve_sources([str(big)] + [str(p) for p in logs])
        big_digest = ledger.cached_digest(str(big), first[0].stamp)
        ledger.db.execute("DELETE FROM digests WHERE uri=?", (str(big),))
        stream = _stream(first, tmp_path, ckpt, ledger)
        assert stream.poll(0) == [] and stream.remaining == 3
        planned = list(stream)
        assert [p.job.input_uri for p in planned] == [str(big)] + [str(p) for p in logs]
        assert planned[0].job.input_sha256 == big_digest == sha256_of(str(big))
    finally:
        ledger.close()


def test_an_input_that_cannot_be_hashed_is_reported_and_the_rest_planned(tmp_path, ckpt):
    """A log that vanished between listing and hashing gets no job; the others are planned, and
    the stream says which input and why."""
    from workbench.batch.sources import LogRef, resolve_sources

    logs = make_logs(tmp_path / "logs", 2)
    refs = resolve_sources([str(logs[0])]) + [LogRef(str(tmp_path / "gone.mcap"), "1:1")] + \
        resolve_sources([str(logs[1])])
    stream = _stream(refs, tmp_path, ckpt, None)
    assert [p.job.input_uri for p in stream] == [str(logs[0]), str(logs[1])]
    assert [u.input_uri for u in stream.unreadable] == [str(tmp_path / "gone.mcap")]
    assert "FileNotFoundError" in stream.unreadable[0].error


def test_a_folder_named_like_a_log_is_not_a_log(tmp_path):
    """Expanding a source folder takes the *.mcap files, not folders named *.mcap."""
    from workbench.batch.sources import resolve_sources

    logs = make_logs(tmp_path / "logs", 1)
    (tmp_path / "logs" / "extracted.mcap").mkdir()
    assert [r.uri for r in resolve_sources([str(tmp_path / "logs")])] == [str(logs[0])]


def test_job_key_follows_model_config_and_input():
    """The key changes with the input, checkpoint, config or version, not with the device."""
    base = job_key("a" * 64, "b" * 64, AnnotateConfig(), "0.1.0")
    assert job_key("a" * 64, "b" * 64, AnnotateConfig(device="cuda"), "0.1.0") == base
    assert job_key("c" * 64, "b" * 64, AnnotateConfig(), "0.1.0") != base
    assert job_key("a" * 64, "c" * 64, AnnotateConfig(), "0.1.0") != base
    assert job_key("a" * 64, "b" * 64, AnnotateConfig(untwist=False), "0.1.0") != base
    assert job_key("a" * 64, "b" * 64, AnnotateConfig(), "0.2.0") != base


def test_job_timeout_must_be_positive(tmp_path, ckpt):
    """`--job-timeout 0` is a ConfigError naming the option (the CLI exits 2), before any work."""
    from typer.testing import CliRunner

    from workbench.cli import app
    from workbench.errors import ConfigError

    log = make_logs(tmp_path / "logs", 1)[0]
    res = CliRunner().invoke(app, ["batch", str(log), "--out", str(tmp_path / "out"),
                                   "--weights", ckpt, "--job-timeout", "0"])
    assert isinstance(res.exception, ConfigError)
    assert "--job-timeout must be > 0" in str(res.exception)
    assert not (tmp_path / "out" / ".batch").exists()


def test_second_driver_on_the_same_folder_is_refused(tmp_path, ckpt):
    """Only one driver writes a ledger: a second one gets BatchLockedError."""
    from workbench.batch.ledger import Ledger
    from workbench.errors import BatchLockedError

    with Ledger(tmp_path / "out" / ".batch"):
        with pytest.raises(BatchLockedError, match="another batch driver"):
            run_batch([str(make_logs(tmp_path / "logs", 1)[0])],
                      BatchConfig(out=str(tmp_path / "out"), weights=ckpt))


# -- S3 (moto server on 127.0.0.1) ---------------------------------------------------------------

class _RequestLog(logging.Handler):
    """The moto server's request lines ("GET /bucket/key HTTP/1.1"), from werkzeug's log."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        m = re.search(r"([A-Z]+ /\S*) HTTP/", record.getMessage())  # may be in ANSI colours
        if m:
            self.lines.append(m.group(1))

    def gets(self, path: str) -> int:
        return self.lines.count(f"GET {path}")


@pytest.fixture
def s3_server(monkeypatch):
    pytest.importorskip("s3fs", reason="S3 needs the fleet extra (s3fs)")
    server_mod = pytest.importorskip("moto.server", reason="the S3 test needs moto[server]")
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    for k, v in {"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "test",
                 "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}.items():
        monkeypatch.setenv(k, v)
    import fsspec

    log = _RequestLog()
    werkzeug = logging.getLogger("werkzeug")
    level = werkzeug.level
    werkzeug.setLevel(logging.INFO)
    werkzeug.addHandler(log)
    # moto's backends live in this process, across servers: start from an empty account
    urllib.request.urlopen(urllib.request.Request(f"http://{host}:{port}/moto-api/reset",
                                                  method="POST")).close()
    fsspec.filesystem("s3").clear_instance_cache()
    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    fs.mkdir("s3://fleet")
    fs.requests = log
    yield fs
    werkzeug.removeHandler(log)
    werkzeug.setLevel(level)
    fsspec.filesystem("s3").clear_instance_cache()
    server.stop()


def test_s3_inputs_and_outputs(tmp_path, ckpt, s3_server):
    """Logs under an s3:// prefix are annotated into an s3:// folder; a re-run does no work."""
    fs = s3_server
    for p in make_logs(tmp_path / "logs", 2, corrupt=True):
        fs.put_file(str(p), f"s3://fleet/raw/{p.name}")
    fs.put_file(str(tmp_path / "logs" / "bad.mcap"), "s3://fleet/raw/bad.mcap")
    cfg = BatchConfig(out="s3://fleet/annotated", workers=1, weights=ckpt,
                      state_dir=str(tmp_path / "state"))
    report = quiet(run_batch, ["s3://fleet/raw"], cfg)
    jobs = by_name(report)
    assert jobs["bad.mcap"]["status"] == "quarantined"
    assert jobs["drive0.mcap"]["status"] == jobs["drive1.mcap"]["status"] == "done"
    fs.invalidate_cache()
    local = tmp_path / "back.mcap"
    fs.get_file(jobs["drive0.mcap"]["output"], str(local))
    assert sha256_of(str(local)) == jobs["drive0.mcap"]["output_sha256"]
    assert fs.exists(jobs["drive0.mcap"]["output"] + ".done.json")
    assert quiet(run_batch, ["s3://fleet/raw"], cfg).ran == 0


def test_s3_input_reads(tmp_path, ckpt, s3_server):
    """Counted in the server's request log: a first run GETs each input once (the planner's
    download, hashed and kept in the spool for the worker), a forced re-run once (digest cached
    by ETag: the worker downloads), a re-run of done work never."""
    fs = s3_server
    for p in make_logs(tmp_path / "logs", 2):
        fs.put_file(str(p), f"s3://fleet/raw/{p.name}")
    cfg = BatchConfig(out="s3://fleet/annotated", workers=1, weights=ckpt,
                      state_dir=str(tmp_path / "state"))
    inputs = ["/fleet/raw/drive0.mcap", "/fleet/raw/drive1.mcap"]
    gets = []
    for c in (cfg, replace(cfg, force=True), cfg):
        fs.requests.lines.clear()
        report = quiet(run_batch, ["s3://fleet/raw"], c)
        assert report.counts == {"done": 2}
        gets.append([fs.requests.gets(path) for path in inputs])
    assert gets == [[1, 1], [1, 1], [0, 0]]
    assert not (tmp_path / "state" / "spool").exists()


def test_s3_spool_serves_more_inputs_than_slots(tmp_path, ckpt, s3_server):
    """Five S3 inputs, one worker (two spool slots), one of them the same bytes as another:
    every input is read once, the duplicate's download is let go, all are done and the spool
    is empty at the end."""
    fs = s3_server
    logs = make_logs(tmp_path / "logs", 4)
    for p in logs:
        fs.put_file(str(p), f"s3://fleet/raw/{p.name}")
    fs.put_file(str(logs[1]), "s3://fleet/raw/zz_copy_of_drive1.mcap")
    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=ckpt,
                      state_dir=str(tmp_path / "state"))
    fs.requests.lines.clear()
    report = quiet(run_batch, ["s3://fleet/raw"], cfg)
    assert report.counts == {"done": 4} and report.duplicates == 1
    names = [p.name for p in logs] + ["zz_copy_of_drive1.mcap"]
    assert [fs.requests.gets(f"/fleet/raw/{n}") for n in names] == [1] * 5
    assert not (tmp_path / "state" / "spool").exists()


def test_the_spool_grants_slots_in_source_order(tmp_path, s3_server):
    """One slot: a later ticket waits while an earlier one holds it, and an earlier ticket
    goes first even when the later one asked first (else the plan, which releases jobs in
    source order, could wait for ever); a failed download frees its slot; closing wakes a
    waiting download with SpoolClosed."""
    import threading

    from workbench.batch.spool import Spool, SpoolClosed

    fs = s3_server
    for k in range(3):
        fs.pipe(f"s3://fleet/in/{k}.mcap", bytes([k]) * 1000)
    spool = Spool(tmp_path / "spool", slots=1)
    tickets = [spool.ticket() for _ in range(4)]
    results: dict[int, object] = {}

    def fetch(k, uri):
        try:
            results[k] = spool.fetch(uri, tickets[k])
        except BaseException as e:  # noqa: BLE001 - handed to the test
            results[k] = e

    later = threading.Thread(target=fetch, args=(1, "s3://fleet/in/1.mcap"))
    later.start()  # asks first, but its turn comes after ticket 0
    sha0, path0 = spool.fetch("s3://fleet/in/0.mcap", tickets[0])
    assert sha0 == hashlib.sha256(b"\0" * 1000).hexdigest()
    assert Path(path0).read_bytes() == b"\0" * 1000
    later.join(0.5)
    assert later.is_alive() and 1 not in results  # the one slot is held by ticket 0
    spool.release(path0)
    later.join(10)
    sha1, path1 = results[1]
    assert not Path(path0).exists() and Path(path1).read_bytes() == b"\1" * 1000
    assert spool.peak == 1
    missing = threading.Thread(target=fetch, args=(2, "s3://fleet/in/missing.mcap"))
    missing.start()
    spool.release(path1)
    missing.join(10)
    assert isinstance(results[2], OSError)  # and its slot is free again:
    waiting = threading.Thread(target=fetch, args=(3, "s3://fleet/in/2.mcap"))
    waiting.start()
    waiting.join(10)
    sha3, path3 = results[3]
    blocked = threading.Thread(target=fetch, args=(0, "s3://fleet/in/0.mcap"))
    tickets[0] = spool.ticket()
    blocked.start()  # no slot left: it waits until the spool closes
    blocked.join(0.3)
    assert blocked.is_alive()
    spool.close()
    blocked.join(10)
    assert isinstance(results[0], SpoolClosed)
    assert Path(path3).exists()  # close stops and wakes; remove deletes
    spool.remove()
    assert not (tmp_path / "spool").exists()


def test_a_spool_it_cannot_write_hashes_by_streaming(tmp_path, s3_server):
    """The spool's disk fails (here its folder is a file): the input is hashed by streaming,
    with a warning, and is not taken for unreadable; its slot is free again."""
    from workbench.batch.spool import Spool

    s3_server.pipe("s3://fleet/in/a.mcap", b"a" * 100)
    spool = Spool(tmp_path / "spool", slots=1)
    (tmp_path / "spool").rmdir()
    (tmp_path / "spool").write_text("not a folder")
    with pytest.warns(UserWarning, match="hashed by streaming"):
        got = spool.fetch("s3://fleet/in/a.mcap", spool.ticket())
    assert got == hashlib.sha256(b"a" * 100).hexdigest()
    with pytest.warns(UserWarning):  # the slot was given back: the next ticket is served
        assert spool.fetch("s3://fleet/in/a.mcap", spool.ticket()) == got
    spool.remove()


def test_an_s3_job_in_backoff_gives_its_download_back(tmp_path, ckpt, s3_server, monkeypatch):
    """One worker, a log that fails transiently: while it waits out its backoff it holds no
    spool slot (the other logs go on), and its retries download it themselves."""
    fs = s3_server
    for p in make_logs(tmp_path / "logs", 3):
        fs.put_file(str(p), f"s3://fleet/raw/{p.name}")
    monkeypatch.setenv(TRANSIENT_ENV, "drive0.mcap")
    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=ckpt, max_attempts=3,
                      backoff_s=0.05, state_dir=str(tmp_path / "state"))
    fs.requests.lines.clear()
    jobs = by_name(quiet(run_batch, ["s3://fleet/raw"], cfg))
    assert jobs["drive0.mcap"]["status"] == "failed" and jobs["drive0.mcap"]["attempts"] == 3
    assert jobs["drive1.mcap"]["status"] == jobs["drive2.mcap"]["status"] == "done"
    gets = [fs.requests.gets(f"/fleet/raw/drive{k}.mcap") for k in range(3)]
    assert gets == [3, 1, 1]  # the planner's download, then one per retry
    assert not (tmp_path / "state" / "spool").exists()


def test_an_interrupted_plan_leaves_no_download_waiting(tmp_path, ckpt, s3_server):
    """Ctrl-C while the plan is still being set up (here on the third ledger look-up): the
    exception propagates, no digest thread is left waiting for a slot (the interpreter would
    hang at exit) and the spool is gone."""
    import threading

    from workbench.batch.ledger import Ledger
    from workbench.batch.plan import PlanStream
    from workbench.batch.sources import resolve_sources
    from workbench.batch.spool import Spool
    from workbench.batch.store import open_store

    fs = s3_server
    for p in make_logs(tmp_path / "logs", 5):
        fs.put_file(str(p), f"s3://fleet/raw/{p.name}")

    class Interrupted(Ledger):
        calls = 0

        def cached_digest(self, uri, stamp):
            Interrupted.calls += 1
            if Interrupted.calls == 3:
                raise KeyboardInterrupt
            return super().cached_digest(uri, stamp)

    ledger = Interrupted(tmp_path / "state")
    try:
        with pytest.raises(KeyboardInterrupt):
            PlanStream(resolve_sources(["s3://fleet/raw"]), store=open_store(str(tmp_path / "o")),
                       ledger=ledger, weights=ckpt, checkpoint_sha256="0" * 64,
                       config=AnnotateConfig(), spool=Spool(tmp_path / "state" / "spool", 1))
    finally:
        ledger.close()
    assert not [t.name for t in threading.enumerate() if t.name.startswith("batch-digest")]
    assert not (tmp_path / "state" / "spool").exists()


def test_worker_warnings_are_one_line_naming_the_log(tmp_path, ckpt):
    """A warning inside a batch worker reaches stderr as `warning: LOG: ...`, not a raw
    UserWarning with a source path (the drives have no per-point time: untwist warns)."""
    make_logs(tmp_path / "logs", 1, sweeps=2)
    cmd = [sys.executable, "-c", "from workbench.cli import main; main()", "batch",
           str(tmp_path / "logs"), "--out", str(tmp_path / "out"), "--workers", "1",
           "--weights", ckpt, "--quiet"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "warning: drive0.mcap: " in res.stderr
    assert "UserWarning" not in res.stderr and ".py:" not in res.stderr


def test_a_ledger_of_an_earlier_version_gets_the_pose_health_column(tmp_path):
    """A ledger written before pose health was recorded opens with the column added; its rows
    stay, with no pose health."""
    import sqlite3

    from workbench.batch.ledger import _SCHEMA, LEDGER_NAME, Ledger, pose_health_of

    old = "\n".join(line for line in _SCHEMA.splitlines() if "pose_health" not in line)
    with sqlite3.connect(tmp_path / LEDGER_NAME) as db:
        db.executescript(old)
        db.execute("INSERT INTO jobs (key, input_uri, input_sha256, output_name, status, "
                   "created_at) VALUES ('k', '/a.mcap', 's', 'a.k.motion.mcap', 'done', 0)")
    db.close()
    with Ledger(tmp_path) as ledger:
        (row,) = ledger.rows()
        assert row["input_uri"] == "/a.mcap" and pose_health_of(row) == {}
