"""One exit-code table for hsa-host (host/cli.py EXIT_CODES), in every --help, and each code driven
by a real process: offline commands, and commands to a real hsa-target over loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import pytest
from hsa_rig.host.launch import free_port
from hsa_rig.protocol.exitcodes import EPILOG, EXIT_CODES

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]
COMMANDS = ("status", "config", "gains", "controller", "trajectory", "arm", "start", "stop", "disarm",
            "estop", "reset", "monitor", "record", "run", "analyze", "demo", "sim", "tune", "check")


def hsa(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*HOST, *args], capture_output=True, text=True, timeout=timeout)




def on(target, *args: str) -> subprocess.CompletedProcess:
    return hsa("--connect", target.endpoint, "--rig", target.rig, "--timeout", "3", *args)


def error_line(r: subprocess.CompletedProcess, code: int) -> str:
    """The process exited ``code`` with exactly one error line, no traceback, the command named once."""
    assert r.returncode == code, f"exit {r.returncode}, wanted {code}\nstdout: {r.stdout}\nstderr: {r.stderr}"
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("hsa-host: ") and "Traceback" not in r.stderr, \
        r.stderr
    words = r.stderr.split(": ")
    assert all(a != b for a, b in zip(words, words[1:], strict=False)), f"doubled prefix: {r.stderr}"
    return r.stderr


def test_table_in_every_help_and_version():
    assert sorted(EXIT_CODES) == [0, 1, 2, 3, 4, 130]  # 130: tests/integration/test_gentle_end.py
    r = hsa("--help")
    assert r.returncode == 0 and EPILOG in r.stdout
    for cmd in COMMANDS:
        r = hsa(cmd, "--help")
        assert r.returncode == 0 and EPILOG in r.stdout, cmd
    r = hsa("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"hsa-host {version('hsa-rig')}"


def test_offline_codes(tmp_path):
    assert hsa("check", "--rig", "bench", "--trajectory", "paper-sine").returncode == 0
    r = hsa("check", "--rig", "paper", "--trajectory", "paper-sine")  # 234 MPa needed, 18.9 MPa allowed
    assert r.returncode == 2 and "INFEASIBLE" in r.stdout
    error_line(hsa("check", "--trajectory", "nosuch"), 2)
    assert "no preset named 'nosuch'" in error_line(hsa("sim", "--controller", "pid", "--trajectory",
                                                        "paper-sine", "--gains", "nosuch"), 2)
    # a reference the bench cannot follow, forced: the simulated rig faults, exit 1
    f = tmp_path / "too-far.toml"
    f.write_text('type = "sine"\namplitude = "200 mm"\nfrequency = "1 Hz"\nduration = "2 s"\n'
                 'fade_in = "0.25 s"\n')
    r = hsa("sim", "--controller", "pid", "--trajectory", str(f), "--force", "--json")
    assert r.returncode == 1, r.stderr
    assert json.loads(r.stdout)["fault"]


def test_unreachable_is_3():
    error_line(hsa("--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1", "status"), 3)


def test_a_malformed_endpoint_is_bad_input_naming_the_form():
    """protocol/session.py check_endpoint: refused before zenoh sees it (its own refusal was a Rust
    debug dump; a port beyond 65535 passed it and only failed to connect; 0 is any free port)."""
    assert "not a zenoh endpoint" in error_line(hsa("--connect", "garbage", "status"), 2)
    assert "port 0-65535" in error_line(hsa("--connect", "tcp/127.0.0.1:99999", "status"), 2)
    assert "port 0-65535" in error_line(hsa("--connect", "tcp/127.0.0.1", "status"), 2)


def test_json_also_before_the_command():
    for args in (("--json", "check", "--rig", "bench", "--trajectory", "step-10mm"),
                 ("check", "--rig", "bench", "--trajectory", "step-10mm", "--json")):
        r = hsa(*args)
        assert r.returncode == 0 and json.loads(r.stdout)["ok"] is True, (args, r.stdout, r.stderr)


def test_online_codes(target, tmp_path):
    assert on(target, "status").returncode == 0
    assert "bad_state" in error_line(on(target, "start"), 4)  # IDLE: refused by the target's state
    # bad input exits 2, whichever side finds it
    assert "bad_value" in error_line(on(target, "trajectory", "set", "no-such-trajectory"), 2)
    r = error_line(on(target, "gains", "set", "nosuch"), 2)
    assert "no preset named 'nosuch'" in r and r.count("gains:") == 1
    assert "give its value, k1=VALUE" in error_line(on(target, "gains", "set", "k1"), 2)
    nan = tmp_path / "nan.csv"
    nan.write_text("t,x\n0,0\n0.5,nan\n1,0\n")
    error_line(on(target, "trajectory", "set", str(nan)), 2)
    blank = tmp_path / "blank.csv"
    blank.write_text("t,x\n0,0\n0.5,\n1,0\n")
    error_line(on(target, "trajectory", "set", str(blank)), 2)
    f = tmp_path / "too-fast.toml"
    f.write_text('type = "sine"\namplitude = "130 mm"\nfrequency = "20 Hz"\nduration = "1 s"\n'
                 'fade_in = "0.25 s"\n')
    r = on(target, "trajectory", "set", str(f))  # one error line, then the target's table of numbers
    assert r.returncode == 2 and r.stderr.startswith("hsa-host: trajectory refused: infeasible: ")
    assert "Traceback" not in r.stderr and "MPa" in r.stderr
    error_line(on(target, "record", str(tmp_path / "x.mcap"), "--duration", "nan"), 2)
    # 1: the rig faulted; analyze of a recording that shows it (a real recording, estop while recording)
    out = tmp_path / "estop.mcap"
    rec = subprocess.Popen([*HOST, "--connect", target.endpoint, "--rig", target.rig, "record", str(out),
                            "--until", "FAULT"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not out.exists() and time.monotonic() < deadline:  # the file is made before subscribing
            time.sleep(0.05)
        time.sleep(0.5)
        assert on(target, "estop").returncode == 0
        rec.communicate(timeout=20)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0
    assert "estop" in error_line(on(target, "analyze", str(out)), 1)
    assert on(target, "reset").returncode == 0
