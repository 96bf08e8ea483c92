"""The viewer's child process, which never outlives the workbench process that started it.

`rerun` may itself start child processes (its web server), so the child leads a process group of its
own and is always stopped as a group: SIGTERM, then SIGKILL after `grace_s`. Three ways out are
covered:
- normal return or an exception: the `with` block stops the group;
- SIGTERM or SIGINT to the workbench process: a handler (main thread only) raises, the block
  stops the group, and the process exits 143 or 130 (128 + signal number, as shells report);
- the workbench process is killed outright (SIGKILL): on Linux the child gets SIGTERM from the
  kernel (`PR_SET_PDEATHSIG`), and the rerun binary stops its own threads and servers.
A terminal's Ctrl-C reaches only the foreground group, so the child (in its own group) sees it
through the handler, like any other signal.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys
import threading
from typing import IO, Sequence

__all__ = ["ViewerProcess", "rerun_binary"]

_PR_SET_PDEATHSIG = 1
_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class _Stopped(BaseException):
    """Raised by the signal handler; a BaseException so that no `except Exception` eats it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _die_with_parent(parent_pid: int) -> None:
    """In the child, before exec: SIGTERM when the parent dies (Linux; elsewhere a no-op)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


class ViewerProcess:
    """`with ViewerProcess(cmd) as p:` runs `cmd` in its own process group until the block ends.

    `p.wait()` blocks until the child exits and returns its status. Leaving the block (for any
    reason) stops the whole group. A SIGTERM or SIGINT received inside the block stops it too,
    and then exits the workbench process with status 128 + the signal's number.
    """

    def __init__(self, cmd: Sequence[str], *, env: dict[str, str] | None = None,
                 stdout: IO | int | None = None, stderr: IO | int | None = None,
                 grace_s: float = 5.0) -> None:
        self.cmd = list(cmd)
        self.env = env
        self.stdout, self.stderr = stdout, stderr
        self.grace_s = grace_s
        self.proc: subprocess.Popen | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "ViewerProcess":
        if threading.current_thread() is threading.main_thread():
            for sig in _STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._on_signal)
        parent = os.getpid()
        try:
            self.proc = subprocess.Popen(self.cmd, env=self.env, stdout=self.stdout,
                                         stderr=self.stderr, start_new_session=True,
                                         preexec_fn=lambda: _die_with_parent(parent))
        except BaseException:
            self._restore()
            raise
        return self

    def _on_signal(self, signum: int, frame) -> None:
        raise _Stopped(signum)

    def poll(self) -> int | None:
        assert self.proc is not None
        return self.proc.poll()

    def wait(self) -> int:
        assert self.proc is not None
        return self.proc.wait()

    def stop(self) -> None:
        """SIGTERM to the child's group, SIGKILL after `grace_s`; reaps the child."""
        proc = self.proc
        if proc is None:
            return
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, sig)  # the group outlives its leader: signal it regardless
            try:
                proc.wait(timeout=self.grace_s)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)  # children the leader left behind

    def _restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def __exit__(self, exc_type, exc, tb) -> None:
        # A second signal while stopping must not cut the clean-up short.
        with _blocked(_STOP_SIGNALS):
            try:
                self.stop()
            finally:
                self._restore()
        if isinstance(exc, _Stopped):
            raise SystemExit(128 + exc.signum) from None


@contextlib.contextmanager
def _blocked(signals):
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def rerun_binary() -> list[str]:
    """The rerun viewer binary that ships with rerun-sdk, run directly.

    `python -m rerun_cli` is a Python shim that starts this binary as its own child; a SIGTERM
    to the shim would orphan the viewer, so the shim is used only when the binary is missing.
    """
    if "RERUN_CLI_PATH" in os.environ:
        return [os.environ["RERUN_CLI_PATH"]]
    import rerun_cli

    exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    if sys.platform.startswith("win"):
        exe += ".exe"
    return [exe] if os.path.exists(exe) else [sys.executable, "-m", "rerun_cli"]
