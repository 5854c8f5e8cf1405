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
"""

from __future__ import annotations

import signal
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
        for t in started:
            t.kill()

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
