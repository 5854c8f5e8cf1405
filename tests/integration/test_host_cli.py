"""The hsa-host CLI as a separate process driving a real hsa-target process over zenoh on loopback:
commands, refusals with exit codes, a full experiment (run) with indices, record + analyze."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import TargetProcess, free_port
from hsa_rig.host.record import read_recording
from mcap.reader import make_reader
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]
ROOT = Path(__file__).resolve().parents[2]
ROW_KEYS = {"rig", "reference", "controller", "max_abs_error", "mean_abs_error", "std_error", "std_abs_error",
            "paper"}
PLOTS = ("run", "tracking", "error", "control", "pressure", "eso")  # host/analysis.py plot_run




@pytest.fixture(scope="module")
def target(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("target")
    log = tmp / "target.log"
    with TargetProcess(["--rig-config", str(tolerant_rig(tmp)), "--gains", "bench"], log_path=log) as tp:
        yield tp
        rc = tp.stop()
    assert rc == 0, f"hsa-target exit status {rc} after SIGTERM (log {log})"


def host(target, *args, timeout: float = 60.0, check: int | None = 0) -> subprocess.CompletedProcess:
    cmd = [*HOST, "--connect", target.endpoint, "--rig", target.rig, "--timeout", "3", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if check is not None:
        assert r.returncode == check, f"{args}: exit {r.returncode}\nstdout: {r.stdout}\nstderr: {r.stderr}"
    return r


# every command and one option its help must show (the offline ones too: their fallback when
# host.offline fails to import has no options, so it fails here)
HELP_SHOWS = {"pki": "init", "rigs": "--json",
              "status": "--json", "config": "--json", "gains": "--controller", "controller": "--gains",
              "trajectory": "--force", "arm": "--lone", "start": "--lone", "stop": "--json",
              "disarm": "--json", "estop": "--reason", "reset": "--json", "monitor": "--duration",
              "record": "--until", "run": "--settle", "analyze": "--skip", "demo": "--out",
              "sim": "--seed", "tune": "--budget", "check": "--trajectory", "foxglove": "--port"}


def test_help_of_every_command(capsys):
    """``--help`` of every command, in-process through the parser ``hsa-host`` runs (argparse raises
    on a bad help string only when it formats it); the console script itself once."""
    from hsa_rig.host.cli import build_parser

    shows = {**HELP_SHOWS, "home": "--speed", "jog": "--to"}  # the jog verb's commands (target/cycle.py Jog)

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(shows)  # a new command gets a line in HELP_SHOWS
    for cmd, option in shows.items():
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args([cmd, "--help"])
        out = capsys.readouterr().out
        assert exc.value.code == 0 and out.startswith(f"usage: hsa-host {cmd} "), cmd
        assert option in out, f"{cmd} --help does not show {option}:\n{out}"
    r = subprocess.run([*HOST, "--help"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "exit status" in r.stdout
    assert all(cmd in r.stdout for cmd in HELP_SHOWS)


def test_unreachable_target_exit_3_one_line():
    port = free_port()
    t0 = time.monotonic()
    r = subprocess.run([*HOST, "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1", "status"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 3
    assert r.stderr.count("\n") == 1 and f"127.0.0.1:{port}" in r.stderr and "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 10


def test_wrong_rig_id_no_reply_exit_3(target):
    r = subprocess.run([*HOST, "--connect", target.endpoint, "--rig", "not-this-rig", "--timeout", "0.5",
                        "status"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 3 and "no reply" in r.stderr and "not-this-rig" in r.stderr


def test_zenoh_config_passthrough(target, tmp_path):
    """--zenoh-config KEY=VALUE (protocol/session.py) reaches the session: a valid setting works, a
    client-mode session through it too, and a bad one is exit 2 naming it, before anything is sent."""
    st = json.loads(host(target, "--zenoh-config", "transport/link/tx/lease=2000", "--zenoh-config",
                         "mode='client'", "status", "--json").stdout)
    assert st["rig"] == target.rig
    r = host(target, "--zenoh-config", "transport/link/tx/lease=soon", "status", check=2)
    assert r.stderr.count("\n") == 1 and "transport/link/tx/lease=soon" in r.stderr
    # the endpoint override wins over --connect (applied last): a port nobody listens on
    r = host(target, "--zenoh-config", f"connect/endpoints=['tcp/127.0.0.1:{free_port()}']", "status",
             check=3)
    assert "cannot connect" in r.stderr


def test_commands_and_refusals(target, tmp_path):
    st = json.loads(host(target, "status", "--json").stdout)
    assert st["state"] == "IDLE" and st["rig"] == target.rig
    cf = json.loads(host(target, "config", "--json").stdout)
    assert cf["backend"] == "sim"
    r = host(target, "start", check=4)  # IDLE: refused with the target's code and message
    assert "bad_state" in r.stderr and r.stderr.count("\n") == 1
    r = host(target, "trajectory", "set", "no-such-trajectory", check=2)  # bad input, found by the target
    assert "refused" in r.stderr and "bad_value" in r.stderr
    r = host(target, "gains", "set", "k1=abc", check=2)
    assert "not a number" in r.stderr
    r = host(target, "gains", "set", "k1=-5", check=2)
    assert "bad_value" in r.stderr and "k1" in r.stderr
    g0 = json.loads(host(target, "gains", "get", "--json").stdout)
    r = json.loads(host(target, "gains", "set", f"k1={g0['gains']['k1'] * 1.01!r}", "--json").stdout)
    assert r["gains_version"] == g0["gains_version"] + 1 and "applied_at_seq" in r
    host(target, "controller", "set", "pid", "--json")
    assert json.loads(host(target, "gains", "get", "--json").stdout)["controller"] == "pid"
    host(target, "controller", "set", "astsmc")
    # long enough that it is still RUNNING when the next hsa-host process gets there (each one takes
    # 0.4-1 s to start on a loaded machine): the test must not depend on the machine's load
    csv = tmp_path / "pts.csv"
    t = np.linspace(0, 60.0, 601)
    csv.write_text("t,x\n" + "\n".join(f"{a},{0.005 * np.sin(2 * np.pi * a / 10) ** 2}" for a in t))
    r = json.loads(host(target, "trajectory", "set", str(csv), "--json").stdout)
    assert r["trajectory"]["duration"] == pytest.approx(60.0, abs=0.05)
    # a one-shot status or config holds no operator token: it does not count itself (nor would it
    # keep a loop alive); nobody else is connected here
    assert json.loads(host(target, "status", "--json").stdout)["operators"] == 0
    assert "operators present: none" in host(target, "status").stdout
    # Each commanding hsa-host command is its own zenoh session with its own operator token; the rig
    # stays ARMED/RUNNING only while some operator session is held open (here: this test's, as an
    # operator's `hsa-host monitor` in another terminal would).
    with RigClient(target.endpoint, rig=target.rig) as held:
        end = time.monotonic() + 10  # the target has seen this session's token before we rely on it
        while held.status()["operators"] < 1 and time.monotonic() < end:
            time.sleep(0.02)
        host(target, "arm")
        host(target, "start")
        assert json.loads(host(target, "status", "--json").stdout)["state"] == "RUNNING"
        host(target, "stop")
        assert json.loads(host(target, "status", "--json").stdout)["state"] == "ARMED"
        host(target, "disarm")
    host(target, "estop", "--reason", "oil on the floor")
    st = json.loads(host(target, "status", "--json").stdout)
    assert st["state"] == "FAULT" and st["fault"] == "estop"
    assert st["fault_detail"].startswith("oil on the floor (sent by "), st["fault_detail"]  # its identity
    host(target, "arm", check=4)
    host(target, "reset")
    assert json.loads(host(target, "status", "--json").stdout)["state"] == "IDLE"
    # without a held operator session, the arm command's own session ends with the command: the CLI
    # refuses to send it, saying why; sent anyway (--lone) the target trips operator_lost (dead-man)
    r = host(target, "arm", check=4)
    assert "no other operator session" in r.stderr and "hsa-host monitor" in r.stderr
    assert json.loads(host(target, "status", "--json").stdout)["state"] == "IDLE"
    host(target, "arm", "--lone")
    time.sleep(0.2)
    st = json.loads(host(target, "status", "--json").stdout)
    assert st["state"] == "FAULT" and st["fault"] == "operator_lost"
    host(target, "reset")


def test_run_full_experiment_then_analyze(target, tmp_path):
    out = tmp_path / "run.mcap"
    plots = tmp_path / "plots"
    r = host(target, "run", "--controller", "astsmc", "--trajectory", "exp-40mm-5hz", "--out", str(out),
             "--plot", str(plots), "--json", timeout=90)
    row = json.loads(r.stdout)
    assert set(row) >= ROW_KEYS and row["paper"] is None
    assert row["controller"] == "astsmc" and row["reference"] == "exp-40mm-5hz" and row["rig"] == "bench"
    assert row["end"] == "state" and row["lost"] == 0
    # sane: a 40 mm, 5 Hz sine tracked to well under 10 % of its amplitude, a consistent set of indices
    assert 0 < row["mean_abs_error"] <= row["max_abs_error"] < 4e-3
    assert 0 < row["std_abs_error"] < row["max_abs_error"] and 0 < row["std_error"] < row["max_abs_error"]
    assert row["evaluated"] == pytest.approx(1750, abs=5)  # 2 s RUNNING minus the 0.25 s fade-in
    # the same experiment offline (same cycle code, virtual clock), held ARMED as long as the rig run
    # was before its start: ASTSMC's alpha falls during the hold, and the rig's 0.2 s (run --settle)
    # against the offline default 0.5 s (host/sim.py HOLD_S) put the rig's Me below every offline
    # seed's (0.153 mm against 0.218-0.278 over seeds 0-19; held 0.2 s: 0.170-0.211 over 0-9)
    from hsa_rig.drivers.config import load_rig
    from hsa_rig.host.sim import load_gains, load_trajectory, simulate

    rec = read_recording(out)
    t, state = np.asarray(rec.data["t"]), np.asarray(rec.data["state"])
    assert (state == 1).any() and (state == 2).any(), "the recording has no hold before the run"
    held = float(t[np.argmax(state == 2)] - t[np.argmax(state == 1)])
    assert 0.1 <= held <= 5.0, held
    rig, gains, traj = load_rig("bench"), load_gains("bench", "astsmc"), load_trajectory("exp-40mm-5hz")
    # the rig run is one draw of the disturbance phase: within 30 % of the offline runs' span over seeds
    offs = [simulate(rig, "astsmc", gains, traj, seed=s, settle=held).row() for s in range(5)]
    for k in ("max_abs_error", "mean_abs_error"):
        lo, hi = min(o[k] for o in offs), max(o[k] for o in offs)
        assert 0.7 * lo <= row[k] <= 1.3 * hi, (k, row[k], lo, hi)
    assert {Path(p).name for p in row["plots"]} == {f"bench-exp-40mm-5hz-astsmc-{n}.png" for n in PLOTS}
    assert all(Path(p).stat().st_size > 1000 for p in row["plots"])
    st = json.loads(host(target, "status", "--json").stdout)
    assert st["state"] == "IDLE"  # disarmed at the end: valve at null
    # the recording: contiguous seq, RUNNING from start to the trajectory's end, schema present
    assert rec.complete and rec.gaps == []
    assert np.all(np.diff(rec.data["seq"]) == 1)
    assert (rec.data["state"] == 2).sum() == pytest.approx(2000, abs=2)
    with open(out, "rb") as f:
        summ = make_reader(f).get_summary()
    assert all(s.encoding == "jsonschema" for s in summ.schemas.values())
    # analyze gives the same indices from the file
    a = json.loads(host(target, "analyze", str(out), "--json").stdout)
    for k in ("max_abs_error", "mean_abs_error", "std_error", "std_abs_error"):
        assert a[k] == pytest.approx(row[k], rel=1e-12)
    assert set(a) >= ROW_KEYS
    human = host(target, "analyze", str(out)).stdout
    assert "astsmc" in human and "[mm]" in human


def test_points_file_columns_x_t_read_alike_by_every_command(target, tmp_path):
    """One points reader (target/control/trajectory.py read_points_csv) behind trajectory set, sim and
    check: a file with the columns as x,t (mm) is the same trajectory as its t,x twin (m). Before,
    sim and check took the first column as t whatever the header said."""
    t = np.linspace(0.0, 1.0, 101)
    x = 0.005 * np.sin(np.pi * t) ** 2
    tx, xt = tmp_path / "tx.csv", tmp_path / "xt.csv"
    tx.write_text("t,x\n" + "".join(f"{a:.17g},{b:.17g}\n" for a, b in zip(t, x, strict=True)))
    xt.write_text("x_mm,t\n" + "".join(f"{b * 1e3:.17g},{a:.17g}\n" for a, b in zip(t, x, strict=True)))
    replies = [json.loads(host(target, "trajectory", "set", str(f), "--json").stdout) for f in (tx, xt)]
    for r in replies:  # the target checks from where the piston is (x0, drifting in IDLE): both files
        # reach 5 mm, and the fade-in from x0 adds |x0| as the peak if it is the larger
        assert r["trajectory"]["duration"] == pytest.approx(1.0)
        x0 = r["feasibility"]["x0"]
        assert r["trajectory"]["peaks"]["position"] == pytest.approx(max(0.005, abs(x0)), rel=1e-3), x0
    checks = []
    for f in (tx, xt):
        r = subprocess.run([*HOST, "check", "--trajectory", str(f), "--json"], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stderr
        checks.append(json.loads(r.stdout))
    assert checks[0]["duration"] == pytest.approx(1.0) and checks[0]["ok"]
    assert checks[0]["peak_position"] == pytest.approx(0.005, rel=1e-3)
    assert checks[1].keys() == checks[0].keys()
    for k, v in checks[0].items():
        if k not in ("trajectory", "message"):  # named after the file
            assert checks[1][k] == (pytest.approx(v, rel=1e-9) if isinstance(v, float) else v), k
    rows = []
    for f in (tx, xt):
        r = subprocess.run([*HOST, "sim", "--controller", "pid", "--trajectory", str(f), "--json"],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        rows.append(json.loads(r.stdout))
    assert rows[0]["samples"] > 1000 and 0 < rows[0]["max_abs_error"] < 0.005
    for k in ("max_abs_error", "mean_abs_error", "std_error", "samples"):
        assert rows[1][k] == pytest.approx(rows[0][k], rel=1e-9), k
    r = host(target, "trajectory", "set", str(_write(tmp_path / "nan.csv", "x,t\n0,0\nnan,1\n")), check=2)
    assert r.stderr.count("\n") == 1 and "nan.csv: line 3: x = 'nan' is not finite" in r.stderr


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_infeasible_trajectory_refused_with_numbers_then_forced(target, tmp_path):
    f = tmp_path / "too-fast.toml"
    f.write_text('type = "sine"\namplitude = "130 mm"\nfrequency = "20 Hz"\nduration = "1 s"\n'
                 'fade_in = "0.25 s"\n')
    r = host(target, "trajectory", "set", str(f), check=2)
    assert "infeasible" in r.stderr and any(ch.isdigit() for ch in r.stderr)
    assert "Traceback" not in r.stderr
    r = json.loads(host(target, "trajectory", "set", str(f), "--force", "--json").stdout)
    assert r["trajectory"]["duration"] == pytest.approx(1.0)
    host(target, "trajectory", "set", "exp-40mm-5hz")  # leave a feasible one loaded


def test_record_until_state(target, tmp_path):
    out = tmp_path / "until.mcap"
    with RigClient(target.endpoint, rig=target.rig) as c:
        c.set_trajectory("exp-40mm-5hz")
        rec = subprocess.Popen([*HOST, "--connect", target.endpoint, "--rig", target.rig, "record", str(out),
                                "--until", "RUNNING", "--json"], stdout=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 10
            while not out.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
            c.arm()
            c.start()
            stdout, _ = rec.communicate(timeout=20)
        finally:
            if rec.poll() is None:
                rec.kill()
        c.stop()
        c.disarm()
    assert rec.returncode == 0
    res = json.loads(stdout)
    assert res["end"] == "state" and res["lost"] == 0
    r = read_recording(out)
    st = r.data["state"]
    assert st[0] == 0 and 1 in set(st.tolist()) and st[-1] == 2  # IDLE, ARMED, ends in the RUNNING batch


def test_record_duration(target, tmp_path):
    out = tmp_path / "r.mcap"
    r = host(target, "record", str(out), "--duration", "0.5", "--json")
    res = json.loads(r.stdout)
    assert res["end"] == "duration" and res["lost"] == 0 and res["samples"] >= 500
    rec = read_recording(out)
    assert rec.samples == res["samples"] and np.all(np.diff(rec.data["seq"]) == 1)


def test_monitor_runs_for_its_duration(target):
    r = host(target, "monitor", "--duration", "1", "--json", timeout=30)
    res = json.loads(r.stdout)  # with --json the live view goes to stderr
    assert res["samples"] >= 500 and res["lost"] == 0 and res["state"] == "IDLE"
    assert "x_d" in r.stderr and "lateness" in r.stderr


def test_demo_end_to_end(tmp_path):
    """The README's demo as written. It runs the bench rig with overrun_max 900 (host/demo.py
    demo_rig): with the rig's own 50 a ~50 ms stall of this VM ended a demo now and then with
    ``overrun``, as it should on a rig (that policy: tests/test_target_loop.py)."""
    out = tmp_path / "demo"
    r = subprocess.run([*HOST, "demo", "--out", str(out), "--json"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["target_exit"] == 0 and res["end"] == "state" and res["lost"] == 0
    assert res["controller"] == "astsmc" and res["reference"] == "exp-40mm-5hz"
    assert 0 < res["max_abs_error"] < 4e-3
    assert (out / "demo.mcap").stat().st_size > 10_000
    assert {p.name for p in out.glob("*.png")} == {f"bench-exp-40mm-5hz-astsmc-{n}.png" for n in PLOTS}
    assert "exit status 0" in r.stderr and "[mm]" in r.stderr  # the human log goes to stderr with --json
    assert "overrun_max = 900" in (out / "demo-rig.toml").read_text() and "overrun_max 900" in r.stderr
