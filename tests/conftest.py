"""Shared test helpers (small on purpose).

- :func:`free_port` (from host/launch.py): a TCP port on 127.0.0.1 that was free a moment ago.
- :func:`zenoh_session`: a raw zenoh session that connects to a loopback endpoint, built by the one
  configuration builder every program uses (protocol/session.py: scouting and gossip off).
- fixture ``start_target`` (``start_target_module`` for one per test module): a factory;
  ``start_target(*args)`` launches the real ``hsa-target`` with host/launch.py (the launcher the
  demo uses: a free loopback port, a unique rig id, wait for the ready line) and returns its
  :class:`~hsa_rig.host.launch.TargetProcess` (``.endpoint``, ``.rig``, ``.proc``, ``.log_path``,
  ``.log()``, ``.stop() -> exit code``). Every process it started is killed at teardown.
- fixture ``zenoh_connect``: a factory of raw sessions (:func:`zenoh_session`), closed at teardown.
- :func:`reap_orphans`, at every session start: processes left running by an earlier test run that
  was killed (no teardown ran) are ended; tests/test_conftest_reaper.py.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
import uuid
from pathlib import Path

import pytest
from hsa_rig.host.launch import TargetProcess, free_port  # noqa: F401 - free_port: tests import it here
from hsa_rig.protocol.session import session_config

# A suite started as a background job of a script (`cmd &` without job control) runs with SIGINT
# ignored, and every process it starts inherits that: Python then installs no KeyboardInterrupt
# handler, so the tests that press Ctrl-C on a host (SIGINT) would see it ignored. A handled
# signal is reset to the default at exec, so handling it here gives every child the default.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

REPO = Path(__file__).resolve().parent.parent

# Every process a test starts inherits this, naming the pytest process that ran it. A run that is
# killed (SIGKILL, a CI timeout) runs no teardown, and its targets and emulators would run on at
# SCHED_FIFO and distort every later timing and CAN test on the machine (seen: two for 40 min).
SESSION_ENV = "HSA_TEST_SESSION"
os.environ[SESSION_ENV] = str(os.getpid())


def reap_orphans(proc: Path = Path("/proc"), grace: float = 2.0) -> list[int]:
    """End (SIGTERM, then SIGKILL after ``grace`` s) the processes whose SESSION_ENV names a
    pytest process that is gone; those of a session still running are left alone. Returns the
    pids it signalled."""
    def alive(pid: int) -> bool:  # a zombie has ended: only its parent's wait is missing
        try:
            return (proc / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except (OSError, IndexError):
            return False

    prefix, found = SESSION_ENV.encode() + b"=", []
    for d in proc.glob("[0-9]*"):
        try:
            env = (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        tag = next((e[len(prefix):] for e in env if e.startswith(prefix)), b"")
        # this session's own processes, and those of any session still running, name a live pid
        if not tag.isdigit() or (proc / tag.decode()).exists():
            continue
        with contextlib.suppress(OSError):
            os.kill(int(d.name), signal.SIGTERM)
            found.append(int(d.name))
    end = time.monotonic() + grace
    for pid in found:
        while alive(pid) and time.monotonic() < end:
            time.sleep(0.05)
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return found


def pytest_sessionstart(session) -> None:
    left = reap_orphans()
    if left:
        print(f"conftest: ended {len(left)} processes an earlier, killed test run left running: {left}")


def zenoh_session(endpoint: str):
    """A peer session connected to ``endpoint`` (loopback), multicast scouting and gossip off."""
    import zenoh

    return zenoh.open(session_config(connect=endpoint))


def _starter(directory: Path):
    started: list[TargetProcess] = []

    def start(*args: str, ready: bool = True) -> TargetProcess:
        log = directory / f"target-{len(started)}-{uuid.uuid4().hex[:6]}.log"
        t = TargetProcess(list(args), log_path=log)
        started.append(t)
        return t.start() if ready else t.launch()

    def cleanup() -> None:
        from hsa_rig.target.shm import remove_stale

        for t in started:
            t.kill()
            # a test that killed the real-time process first leaves no one to unlink the region
            # (a rig restarted under the same id would: target/shm.py remove_stale); 24 MB each
            remove_stale(t.rig)

    return start, cleanup


@pytest.fixture
def start_target(tmp_path):
    start, cleanup = _starter(tmp_path)
    yield start
    cleanup()


@pytest.fixture(scope="module")
def start_target_module(tmp_path_factory):
    """As ``start_target``, for a target shared by the tests of one module."""
    start, cleanup = _starter(tmp_path_factory.mktemp("target"))
    yield start
    cleanup()


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    """One hsa-target per test module on the tolerant bench rig (tests/rigfiles.py), via the launcher
    (a module that needs another target defines its own ``target``)."""
    from rigfiles import tolerant_rig

    tmp = tmp_path_factory.mktemp("target")
    with TargetProcess(log_path=tmp / "target.log", args=["--rig-config", str(tolerant_rig(tmp))]) as tp:
        yield tp
        tp.stop()


@pytest.fixture
def zenoh_connect():
    """Factory: ``zenoh_connect(endpoint)`` -> session (see :func:`zenoh_session`), closed at teardown."""
    sessions = []

    def connect(endpoint: str):
        s = zenoh_session(endpoint)
        sessions.append(s)
        return s

    yield connect
    for s in sessions:
        if not s.is_closed():
            s.close()
