"""What ``hsa-host`` prints for a person (issue 12 point 3), against a real hsa-target process:
``status`` with the newest sample, fault and HAL counters; ``config`` and ``trajectory set`` as text
with units (JSON only with ``--json``); ``reset`` in IDLE a no-op success; a closed stdout pipe
(``| head -1``) ends quietly; ``tune`` progress with an ETA; help without reST markup; one prefix per
error line."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]


def host(target, *args: str, check: int | None = 0, timeout: float = 60.0) -> subprocess.CompletedProcess:
    r = subprocess.run([*HOST, "--connect", target.endpoint, "--rig", target.rig, *args], capture_output=True,
                       text=True, timeout=timeout)
    if check is not None:
        assert r.returncode == check, f"{args}: exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


def _not_json(text: str) -> None:
    with pytest.raises(json.JSONDecodeError):
        json.loads(text)


def test_status_human_shows_signals_fault_and_hal_counters(target):
    out = host(target, "status").stdout
    assert out.startswith(f"rig {target.rig}: IDLE  fault none\n"), out
    sample = next(ln for ln in out.splitlines() if ln.startswith("newest sample: "))
    for name, unit in (("y", "mm"), ("x_d", "mm"), ("e", "mm"), ("u", "V"), ("p_L", "MPa"), ("p_s", "MPa")):
        assert re.search(rf"\b{name} (-?\d+\.\d+|-) {unit}\b", sample), (name, sample)
    p_s = float(re.search(r"p_s (\d+\.\d+) MPa", sample)[1])
    assert 26.0 < p_s < 30.0  # the bench rig's 28 MPa supply, with its sensor noise
    hal = next(ln for ln in out.splitlines() if ln.startswith("hal: "))
    assert re.search(r"reads \d+, writes \d+, bad_reads \d+", hal), hal
    st = json.loads(host(target, "status", "--json").stdout)  # the JSON: the same map, signals added
    assert {"state", "fault", "hal", "loop", "gains"} <= set(st)
    assert set(st["signals"]) == {"x_d", "y", "e", "u", "p_L", "p_s"}
    assert st["signals"]["p_s"] == pytest.approx(28e6, rel=0.07) and st["state"] == "IDLE"
    # a fault shows with its code and detail
    host(target, "estop")
    out = host(target, "status").stdout
    assert out.splitlines()[0].startswith(f"rig {target.rig}: FAULT estop: ")
    host(target, "reset")


def test_config_and_trajectory_set_print_text_with_units(target):
    out = host(target, "config").stdout
    _not_json(out)
    assert "backend sim" in out and "supply pressure 28.00 MPa" in out and "limits: position 140.0 mm" in out
    assert json.loads(host(target, "config", "--json").stdout)["backend"] == "sim"
    out = host(target, "trajectory", "set", "exp-40mm-5hz").stdout
    _not_json(out)
    lines = out.splitlines()
    assert re.fullmatch(r"trajectory exp-40mm-5hz loaded: 2 s, fade-in 0\.25 s from y = -?\d+\.\d+ mm",
                        lines[0])
    assert lines[1] == "exp-40mm-5hz on rig bench: feasible"
    # the table `check` prints (the same function), in mm, m/s, kN, MPa, L/min; no SI dict
    check = subprocess.run([*HOST, "check", "--trajectory", "exp-40mm-5hz"], capture_output=True, text=True,
                           timeout=60).stdout.splitlines()
    assert [ln.split()[0] for ln in lines[1:]] == [ln.split()[0] for ln in check]
    assert "stroke       40.00 mm" in out and "MPa" in out and "L/min" in out
    assert "{" not in out and "peak_" not in out and "=" not in out.replace("y = ", "")
    r = json.loads(host(target, "trajectory", "set", "exp-40mm-5hz", "--json").stdout)
    assert r["trajectory"]["name"] == "exp-40mm-5hz" and r["feasibility"]["ok"] is True


def test_reset_in_idle_is_a_no_op_success(target):
    assert json.loads(host(target, "status", "--json").stdout)["state"] == "IDLE"
    r = host(target, "reset")
    assert r.stdout.strip() == "reset: state IDLE (nothing to reset: already IDLE)" and r.stderr == ""
    r = json.loads(host(target, "reset", "--json").stdout)
    assert r["state"] == "IDLE" and r["message"] == "nothing to reset: already IDLE"


@pytest.mark.parametrize("args", [("status",), ("config", "--json"), ("gains", "get")])
def test_closed_stdout_pipe_ends_quietly(target, args):
    """``hsa-host status | head -1``: the reader closes the pipe; no "Broken pipe" line, no
    traceback, the command's own exit status (before: ``hsa-host: status: [Errno 32] Broken pipe``,
    exit 2)."""
    p = subprocess.Popen([*HOST, "--connect", target.endpoint, "--rig", target.rig, *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()  # before the command has written anything: its every write fails with EPIPE
    err = p.stderr.read()
    assert p.wait(timeout=60) == 0 and err == "", err


def test_shell_pipe_to_head(target):
    r = subprocess.run(f"{HOST[0]} --connect {target.endpoint} --rig {target.rig} status | head -1; "
                       "echo \"status=${PIPESTATUS[0]}\"", shell=True, executable="/bin/bash",
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.splitlines()[0].startswith(f"rig {target.rig}: ") and "status=0" in r.stdout
    assert r.stderr == ""
    # the command runs to its end and keeps its exit status: an infeasible check is still 2
    r = subprocess.run(f"{HOST[0]} check --rig paper --trajectory paper-sine | head -1; "
                       "echo \"status=${PIPESTATUS[0]}\"", shell=True, executable="/bin/bash",
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.startswith("paper-sine on rig paper: INFEASIBLE") and "status=2" in r.stdout
    assert r.stderr == ""


def test_tune_progress_has_an_eta_and_help_no_rest():
    r = subprocess.run([*HOST, "tune", "--controller", "pid", "--trajectory", "train-sine", "--budget", "3",
                        "--seeds", "1", "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    steps = [s for s in r.stderr.replace("\r", "\n").splitlines() if s.strip()]
    step = re.compile(r"\[\d/3\] [\d.]+ s elapsed, ETA [\d.]+ s  best cost ")
    assert steps and all(step.match(s) for s in steps), steps
    assert json.loads(r.stdout)["budget"] == 3
    for cmd in ("tune", "check", "sim"):
        h = subprocess.run([*HOST, cmd, "--help"], capture_output=True, text=True, timeout=30).stdout
        assert "``" not in h and ":func:" not in h and ":class:" not in h, cmd
        desc = h.split("\n\n")[1]  # usage, then the description
        assert not desc.startswith("options:") and len(desc) > 40, (cmd, desc)


def test_error_lines_name_the_command_once(target):
    for args, word in ((("gains", "set", "nosuch"), "gains"), (("trajectory", "set", "nosuch"), "trajectory"),
                       (("run", "--controller", "pid", "--trajectory", "nosuch"), "trajectory")):
        r = host(target, *args, check=None)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        named = re.findall(rf"\b{word}( refused)?:", r.stderr)
        assert r.stderr.startswith(f"hsa-host: {word}") and len(named) == 1, r.stderr
