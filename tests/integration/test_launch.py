"""The one target launcher (host/launch.py), used by the demo and every test: ready means served,
a target that cannot start says why, one that never gets ready is killed with its output shown,
stop escalates from SIGTERM to SIGKILL, a port taken meanwhile is replaced."""

from __future__ import annotations

import signal
import socket
import sys
import time
from pathlib import Path

import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import READY, TargetProcess, TargetStartError, start_target

pytestmark = pytest.mark.integration


def test_ready_target_answers_and_stops_with_status_0(tmp_path):
    with start_target(["--priority", "0"], log_path=tmp_path / "t.log") as tp:
        assert READY in tp.log() and tp.endpoint == f"tcp/127.0.0.1:{tp.port}"
        with RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator=False) as c:
            assert c.status()["state"] == "IDLE"
        assert tp.stop() == 0
    assert "valve at null" in (tmp_path / "t.log").read_text()


def test_what_it_writes_lands_beside_its_log(tmp_path):
    """The black box of a fault goes to <log dir>/blackbox (the launcher's --blackbox-dir), not into
    the user's ~/.local/state or the directory the caller (pytest, in the repository) runs in."""
    here = {p.name for p in Path("blackbox").glob("*")} if Path("blackbox").is_dir() else set()
    with start_target(["--priority", "0"], log_path=tmp_path / "t.log") as tp, \
            RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator=False) as c:
        c.estop("launcher test")
        c.wait_state("FAULT", fault_ok=True)
        deadline = time.monotonic() + 5
        while not list(tmp_path.glob("blackbox/*estop*.csv")) and time.monotonic() < deadline:
            time.sleep(0.05)
    assert list(tmp_path.glob("blackbox/*estop*.csv"))
    assert not list((Path.home() / ".local" / "state" / "hsa-rig" / "blackbox").glob(f"*{tp.rig}*"))
    now = {p.name for p in Path("blackbox").glob("*")} if Path("blackbox").is_dir() else set()
    assert now == here


def test_a_target_that_cannot_start_says_why(tmp_path):
    t0 = time.monotonic()
    with pytest.raises(TargetStartError) as ei:
        start_target(["--rig-config", "no-such-rig"], log_path=tmp_path / "t.log")
    msg = str(ei.value)
    assert "exited with status 2" in msg and "no-such-rig" in msg and str(tmp_path / "t.log") in msg
    assert time.monotonic() - t0 < 15


def _stand_in(code: str, tmp_path) -> TargetProcess:
    """A real process in place of the daemon (the prefix runs python; the daemon's argv follows it
    as ignored arguments)."""
    return TargetProcess(prefix=[sys.executable, "-c", code], log_path=tmp_path / "stand-in.log")


def test_never_ready_is_killed_and_its_output_shown(tmp_path):
    tp = _stand_in("import time; print('loading the rig...', flush=True); time.sleep(60)", tmp_path)
    t0 = time.monotonic()
    with pytest.raises(TargetStartError) as ei:
        tp.start(timeout=1.0)
    assert 1.0 <= time.monotonic() - t0 < 5.0
    assert "not ready within 1 s, killed" in str(ei.value) and "loading the rig..." in str(ei.value)
    assert tp.proc.poll() == -signal.SIGKILL


def test_stop_escalates_to_sigkill(tmp_path):
    tp = _stand_in("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                   f"print({READY!r}, flush=True); time.sleep(60)", tmp_path)
    tp.start(timeout=10.0)
    t0 = time.monotonic()
    assert tp.stop(timeout=0.5) == -signal.SIGKILL
    assert 0.5 <= time.monotonic() - t0 < 5.0


def test_a_port_taken_meanwhile_is_replaced(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        taken = squatter.getsockname()[1]
        tp = TargetProcess(["--priority", "0"], log_path=tmp_path / "t.log")
        tp.port = taken  # as if someone bound it between free_port() and the daemon's bind
        with tp.start() as up:
            assert up.port != taken
            with RigClient(up.endpoint, rig=up.rig, timeout=3.0, operator=False) as c:
                assert c.status()["state"] == "IDLE"
        with pytest.raises(TargetStartError, match="cannot listen"):  # a port asked for is not replaced
            start_target(["--priority", "0"], port=taken, log_path=tmp_path / "t2.log")
