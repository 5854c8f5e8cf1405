"""Crashes on either side, with real processes: the target SIGKILLed mid-recording, the recorder
SIGKILLed mid-recording, the host SIGKILLed while the rig is RUNNING (the target must trip
operator_lost with the valve at null within the stated time)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import TargetProcess
from hsa_rig.host.record import read_recording
from rigfiles import tolerant_rig  # tests/rigfiles.py
from running_host import start_running_host  # tests/running_host.py

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]
LONG_SINE = {"type": "sine", "amplitude": 0.01, "frequency": 1.0, "duration": 8.0, "fade_in": 0.25}
# The target's stated bound for a host that dies (TCP link closed): target/daemon.py says
# "milliseconds"; we hold it to 0.5 s on this noisy 2-core VM. A hung host takes its 1 s lease more.
OPERATOR_LOST_BOUND_S = 0.5




def target_process(tmp: Path) -> TargetProcess:
    return TargetProcess(["--rig-config", str(tolerant_rig(tmp))], log_path=tmp / "target.log")


def wait_samples(path: Path, n: int, timeout: float = 10.0) -> None:
    """Wait until the recording on disk has at least ``n`` samples (flushed chunks)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if read_recording(path).samples >= n:
                return
        except (ValueError, FileNotFoundError):
            pass
        time.sleep(0.1)
    raise AssertionError(f"{path}: fewer than {n} samples after {timeout} s")


def test_target_killed_mid_recording(tmp_path):
    out = tmp_path / "cut-by-target.mcap"
    tp = target_process(tmp_path).start()
    try:
        rec = subprocess.Popen([*HOST, "--connect", tp.endpoint, "--rig", tp.rig, "record", str(out),
                                "--duration", "60", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        wait_samples(out, 500)
        t_kill = time.monotonic()
        tp.kill()
        stdout, stderr = rec.communicate(timeout=20)
        t_end = time.monotonic() - t_kill
    finally:
        tp.kill()
    assert rec.returncode == 1, stderr
    msg = stderr.strip()
    assert msg.count("\n") == 0 and "went away" in msg and tp.endpoint in msg, msg
    assert "Traceback" not in stderr
    assert t_end < 1.5  # the peer link drops with the process: the target's token goes at once
    res = json.loads(stdout)
    assert res["end"] == "target_lost" and res["lost"] == 0
    r = read_recording(out)
    assert r.complete  # the host closed the file properly after the target died
    assert r.samples == res["samples"] and np.all(np.diff(r.data["seq"]) == 1)
    a = subprocess.run([*HOST, "analyze", str(out), "--json"], capture_output=True, text=True, timeout=30)
    # an IDLE recording has no RUNNING samples: analyze says so in one line, exit 2
    assert a.returncode == 2 and "RUNNING" in a.stderr
    # ... and with --plot it says the same, after plotting the whole recording (a hold is worth a look)
    plots = tmp_path / "plots"
    a = subprocess.run([*HOST, "analyze", str(out), "--plot", str(plots)], capture_output=True, text=True,
                       timeout=60)
    msg = a.stderr.strip()
    assert a.returncode == 2 and msg.count("\n") == 0 and "no RUNNING samples" in msg, msg
    assert "its states: IDLE" in msg and "plotted the whole recording" in msg, msg
    pngs = sorted(plots.glob("*.png"))
    assert pngs and all(str(p) in msg and p.stat().st_size > 10_000 for p in pngs), (pngs, msg)


def test_recorder_killed_mid_run_file_still_analysable(tmp_path):
    out = tmp_path / "cut-by-host.mcap"
    with target_process(tmp_path) as tp, \
            RigClient(tp.endpoint, rig=tp.rig, timeout=3.0) as c:
        c.set_trajectory(spec=LONG_SINE)
        c.arm()
        c.start()
        rec = subprocess.Popen([*HOST, "--connect", tp.endpoint, "--rig", tp.rig, "record", str(out),
                                "--duration", "60"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_samples(out, 1500)
        finally:
            rec.send_signal(signal.SIGKILL)
            rec.wait(10)
        assert c.status()["state"] == "RUNNING"  # our session still holds an operator token
        c.disarm()
        assert tp.stop() == 0
    r = read_recording(out)
    assert not r.complete and r.samples >= 1500
    assert np.all(np.diff(r.data["seq"]) == 1)
    a = subprocess.run([*HOST, "analyze", str(out), "--json", "--skip", "0"], capture_output=True, text=True,
                       timeout=30)
    assert a.returncode == 0, a.stderr
    row = json.loads(a.stdout)
    assert row["complete"] is False and row["evaluated"] > 1000
    assert 0 < row["max_abs_error"] < 5e-3


def test_host_gone_while_running_target_stops_safely(tmp_path):
    with target_process(tmp_path) as tp:
        # the observer holds NO operator token: it must not keep the rig alive
        with RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator=False) as obs:
            rows: list = []
            lock = threading.Lock()

            def on_tel(b) -> None:
                with lock:
                    rows.append(b)

            sub = obs.subscribe_telemetry(on_tel)
            host = start_running_host(tp.endpoint, tp.rig, LONG_SINE["duration"])
            try:
                time.sleep(0.5)
                st = obs.status()
                assert st["state"] == "RUNNING" and st["operators"] == 1
                wall0 = st["wall"] - st["t"]
                t_kill = time.time()
                host.send_signal(signal.SIGKILL)
                host.wait(10)
                st = obs.wait_state("FAULT", timeout=5.0, fault_ok=True)
                time.sleep(0.3)
            finally:
                if host.poll() is None:
                    host.kill()
                    host.wait(5)
            sub.close()
            assert st["fault"] == "operator_lost" and st["operators"] == 0
            with lock:
                bs = list(rows)
            d = {f: np.concatenate([np.asarray(b.fields[f]) for b in bs]) for f in ("seq", "t", "state", "u")}
            assert np.all(np.diff(d["seq"]) == 1)
            fault = np.nonzero(d["state"] == 3)[0]
            assert fault.size > 100
            i = fault[0]
            assert d["state"][i - 1] == 2  # straight from RUNNING
            assert np.all(d["state"][i:] == 3) and np.all(d["u"][i:] == 0.0)  # latched, valve at null
            assert np.any(d["u"][:i] != 0.0)
            delay = wall0 + d["t"][i] - t_kill
            print(f"operator_lost {delay * 1e3:.1f} ms after SIGKILL of the host")
            assert -0.05 < delay < OPERATOR_LOST_BOUND_S
        assert tp.stop() == 0
