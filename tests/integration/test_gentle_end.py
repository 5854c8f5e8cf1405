"""Gentle ends with real processes: an hsa-target process on the sim backend, driven over zenoh on
loopback by RigClient and by the hsa-host CLI. ``run`` and Ctrl-C go RUNNING -> stop -> landing ->
ARMED at rest -> disarm, the recording covers the landing and ends with its index; ``home`` is the
wire verb ``jog`` and ends IDLE."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import TargetProcess
from hsa_rig.host.record import read_recording
from mcap.reader import make_reader
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration
HOST = [str(Path(sys.executable).parent / "hsa-host")]
ARMED, RUNNING = 1, 2
# "at rest": the bench ASTSMC holding still moves the piston with peaks of 0.026-0.043 m/s (rms 5-7
# mm/s) under the rig's stated disturbances (bench.toml [sim]; 3 s ARMED, seeds 0-3); the runs here
# end at 0.25 and 1.26 m/s
AT_REST = 0.05  # m/s, peak |v_true| over the last 50 ms of the recording


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("target")
    log = tmp / "target.log"
    with TargetProcess(log_path=log, args=["--rig-config", str(tolerant_rig(tmp)), "--gains", "bench"]) as tp:
        yield tp
        rc = tp.stop()
    assert rc == 0, f"hsa-target exit status {rc} after SIGTERM (log {log})"


def _indexed(path: Path) -> bool:
    with open(path, "rb") as f:
        return make_reader(f).get_summary() is not None


def _landing(path: Path, fade: float) -> dict:
    """What the recording shows after its last RUNNING sample."""
    rec = read_recording(path)
    d = rec.data
    st = d["state"]
    last_run = int(np.flatnonzero(st == RUNNING)[-1])
    after = slice(last_run + 1, None)
    assert (st[after] == ARMED).all()  # no IDLE (valve cut) inside the recording after the run
    t_after = d["t"][-1] - d["t"][last_run]
    xd = d["x_d"][after]
    tail = slice(-50, None)
    return {"complete": rec.complete, "t_after": t_after, "landed_still": float(np.ptp(xd[tail])),
            "v_end": float(np.abs(d["v_true"][tail]).max()),
            "v_at_end_of_run": float(abs(d["v_true"][last_run])),
            "fade": fade}


def test_run_records_the_landing_then_disarms_at_rest(target, tmp_path):
    """A 10 Hz, 20 mm sine ends at 1.26 m/s: the run lands over its 0.25 s fade-in time before the
    disarm, and the recording shows it down to rest."""
    out = tmp_path / "run.mcap"
    spec = {"type": "sine", "amplitude": 0.02, "frequency": 10.0, "duration": 1.05, "fade_in": 0.25,
            "phase": 0.0}
    with RigClient(target.endpoint, rig=target.rig, timeout=3.0) as c:
        row = c.run_experiment("astsmc", "bench", spec, out)
        st = c.status()
    assert row["end"] == "state" and st["state"] == "IDLE"
    info = _landing(out, 0.25)
    print("run:", info)
    assert info["complete"] and _indexed(out)
    assert info["v_at_end_of_run"] > 0.3  # the run did end in motion
    assert info["t_after"] >= 0.25  # the whole landing is in the file
    assert info["landed_still"] == 0.0 and info["v_end"] < AT_REST  # ARMED at rest at the end


def test_ctrl_c_during_run_stops_lands_closes_the_file_and_disarms(target, tmp_path):
    """Injected: SIGINT to `hsa-host run` 1 s into an 8 s sine. The CLI stops the rig, records the
    landing, closes the MCAP with its index, disarms and exits 130."""
    traj = tmp_path / "long-sine.toml"
    traj.write_text('type = "sine"\namplitude = "20 mm"\nfrequency = "2 Hz"\nduration = "8 s"\n'
                    'fade_in = "0.25 s"\n')
    out = tmp_path / "ctrlc.mcap"
    cmd = [*HOST, "--connect", target.endpoint, "--rig", target.rig, "--timeout", "3", "run",
           "--controller", "astsmc", "--gains", "bench", "--trajectory", str(traj), "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with RigClient(target.endpoint, rig=target.rig, timeout=3.0) as c:
        end = time.monotonic() + 20.0
        while c.status()["state"] != "RUNNING" and time.monotonic() < end:
            time.sleep(0.05)
        assert c.status()["state"] == "RUNNING"
        time.sleep(1.0)
        t_int = time.monotonic()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=20)
        t_exit = time.monotonic() - t_int
        st = c.status()
    print(f"Ctrl-C: exit {p.returncode} after {t_exit:.2f} s; {err.strip()[-200:]}")
    print("events:", [e.get("text") for e in read_recording(out).events][-4:])
    assert p.returncode == 130
    assert "interrupted: the rig is IDLE" in err and f"{out} ends after the stop's landing" in err, err
    assert st["state"] == "IDLE" and st["fault"] is None
    info = _landing(out, 0.25)
    print("ctrl-c:", info)
    assert info["complete"] and _indexed(out)
    assert info["t_after"] >= 0.25 and info["landed_still"] == 0.0 and info["v_end"] < AT_REST
    # the file is whole, but the run is not: the recording says it was stopped, and analyze says so
    assert read_recording(out).metadata["hsa-run-end"]["reason"] == "stopped"
    a = subprocess.run([*HOST, "analyze", str(out), "--json"], capture_output=True, text=True, timeout=60)
    row = json.loads(a.stdout)
    assert a.returncode == 0 and row["ended"] == "stopped" and row["complete"] is False, a.stdout + a.stderr
    assert row["file_complete"] is True
    a = subprocess.run([*HOST, "analyze", str(out)], capture_output=True, text=True, timeout=60)
    assert "recording ended early (stopped)" in a.stdout, a.stdout


def test_a_run_another_session_stops_is_not_complete(target, tmp_path):
    """host/client.py analyze_file: a run that left RUNNING before its trajectory's end, here by
    another session's stop, is reported with the stop's event and complete: false, although its
    recorder ended as at a natural end (ARMED after the landing)."""
    import threading

    out = tmp_path / "stopped-by-other.mcap"
    spec = {"type": "sine", "amplitude": 0.02, "frequency": 2.0, "duration": 8.0, "fade_in": 0.25}
    rows: list = []
    with RigClient(target.endpoint, rig=target.rig, timeout=3.0) as c, \
            RigClient(target.endpoint, rig=target.rig, timeout=3.0) as other:
        th = threading.Thread(target=lambda: rows.append(c.run_experiment("astsmc", "bench", spec, out)))
        th.start()
        other.wait_state("RUNNING", timeout=20.0)
        time.sleep(0.5)
        other.stop()
        th.join(30)
    assert rows, "the run did not return"
    row = rows[0]
    assert row["end"] == "state" and row["stopped"] == "ARMED (stopped)", row
    assert row["complete"] is False and row["file_complete"] is True


def test_ctrl_c_ends_an_open_ended_record_as_its_normal_end(target, tmp_path):
    """`hsa-host record OUT` has no --duration: Ctrl-C is how it ends, so it prints its summary and
    exits 0, the file ended "ended"; with --duration, Ctrl-C before the end exits 130, "interrupted"."""
    for extra, code, reason in (([], 0, "ended"), (["--duration", "30"], 130, "interrupted")):
        out = tmp_path / f"record-{reason}.mcap"
        p = subprocess.Popen([*HOST, "--connect", target.endpoint, "--rig", target.rig, "record", str(out),
                              *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + 20.0
        while time.monotonic() < end and not (out.exists() and out.stat().st_size > 20_000):
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        so, se = p.communicate(timeout=20)
        assert p.returncode == code, (extra, so, se)
        assert "samples to" in so and "Ctrl-C" in so, (so, se)
        rec = read_recording(out)
        assert rec.complete and rec.samples > 0 and rec.metadata["hsa-run-end"]["reason"] == reason


def test_home_over_the_wire_ends_idle(target):
    """`hsa-host home` from IDLE: the jog verb moves the piston to 0 under closed loop, back to IDLE."""
    base = [*HOST, "--connect", target.endpoint, "--rig", target.rig, "--timeout", "3"]
    r = subprocess.run([*base, "home", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["then"] == "IDLE" and rep["state"] == "IDLE" and rep["target"] == 0.0
    r = subprocess.run([*base, "jog", "--to", "500"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "position limit" in r.stderr


def test_ctrl_c_during_home_stops_the_move(target):
    """SIGINT to `hsa-host jog` in the middle of a move: the CLI disarms (valve to null) and exits 130;
    the move does not go on to its end unwatched."""
    base = [*HOST, "--connect", target.endpoint, "--rig", target.rig, "--timeout", "3"]
    with RigClient(target.endpoint, rig=target.rig, timeout=3.0) as c:
        assert c.status()["state"] == "IDLE"
        p = subprocess.Popen([*base, "jog", "--to", "60", "--speed", "20"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # 60 mm at 20 mm/s: about 3 s
        end = time.monotonic() + 20.0
        while c.status()["state"] != "ARMED" and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=20)
        st = c.status()
        y = st["signals"]["y"]
        assert p.returncode == 130 and "the move was stopped" in err, err
        assert st["state"] == "IDLE", st["state"]
        assert y < 0.045, f"the piston went on to {y * 1e3:.1f} mm"  # stopped well short of 60 mm
        subprocess.run([*base, "home"], capture_output=True, text=True, timeout=60)
