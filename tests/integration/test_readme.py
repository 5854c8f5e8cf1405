"""The README's ``console`` blocks run as written, so the README cannot rot (issue 12 point 6).

Each ```` ```console ```` block of README.md is a session: every ``$ `` line is run by bash, in
order, in an empty directory, with this installation's programs first on PATH; a line ending in
``&`` runs in the background until the block ends (then SIGINT, and it must exit 0), and the next
line waits until it is up (``hsa-target``: its ready line; another program: its first output line);
a ``# exit N`` comment is the exit status the command must give (0 otherwise); the lines after a
command that do not start with ``$ `` are its stdout, verbatim. The programs talk to a free
loopback port and a unique rig id instead of the README's defaults (``hsa-target`` gets
``--listen``/``--rig``/``--blackbox-dir``, ``hsa-host`` ``--connect``/``--rig``), so that the test
never meets another target on this machine. As the ``target`` fixture's, the test's target runs on
tests/rigfiles.py's tolerant bench rig (a README command's own ``--rig-config`` comes later and wins):
these are tests of the commands, and the bench rig's overrun policy trips on this shared VM's stalls
(loop timing is measured in bench/).

Also: the paper-rig figures the README's departures table quotes are what ``check`` computes.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.launch import READY, free_port
from hsa_rig.target import blackbox
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
BIN = Path(sys.executable).parent
_PROGRAM = re.compile(r"(?<![\w/.-])(hsa-host|hsa-target)(?![\w-])")
_EXIT = re.compile(r"#\s*exit (\d+)")


@dataclass
class Step:
    line: int  # 1-based line of README.md
    command: str  # without the comment
    exit: int = 0
    background: bool = False
    output: list[str] = field(default_factory=list)


def console_blocks(text: str) -> list[list[Step]]:
    """The ``console`` blocks of ``text``, each a list of :class:`Step`."""
    blocks: list[list[Step]] = []
    cur: list[Step] | None = None
    for no, raw in enumerate(text.splitlines(), start=1):
        if cur is None:
            if raw.strip() == "```console":
                cur = []
            continue
        if raw.strip() == "```":
            blocks.append(cur)
            cur = None
        elif raw.startswith("$ "):
            cmd, _, comment = raw[2:].partition("  #")
            m = _EXIT.search("#" + comment)
            cmd = cmd.strip()
            bg = cmd.endswith("&") and not cmd.endswith("&&")
            cur.append(Step(no, cmd.rstrip("&").strip() if bg else cmd, int(m[1]) if m else 0, bg))
        else:
            assert cur, f"README.md:{no}: output before any command in a console block"
            cur[-1].output.append(raw.rstrip())
    assert cur is None, "README.md: a console block is not closed"
    return blocks


def _localize(cmd: str, endpoint: str, rig: str, blackbox: Path, rig_config: Path) -> str:
    def sub(m: re.Match) -> str:
        if m[1] == "hsa-target":
            return (f"hsa-target --listen {endpoint} --rig {rig} --blackbox-dir {shlex.quote(str(blackbox))} "
                    f"--rig-config {shlex.quote(str(rig_config))}")
        return f"hsa-host --connect {endpoint} --rig {rig}"

    return _PROGRAM.sub(sub, cmd)


def _wait_up(step: Step, log: Path, cwd: Path, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    redirect = re.search(r">\s*(\S+)\s*$", step.command)
    watch = cwd / redirect[1] if redirect else log
    ready = (lambda t: READY in t) if step.command.startswith("hsa-target") else (lambda t: bool(t.strip()))
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if watch.exists() and ready(watch.read_text(errors="replace")):
            return
        assert proc.poll() is None, f"README.md:{step.line}: `{step.command}` exited {proc.returncode}:\n" \
                                    f"{log.read_text(errors='replace')[-2000:]}"
        time.sleep(0.05)
    raise AssertionError(f"README.md:{step.line}: `{step.command}` not up within {timeout:g} s")


def run_block(steps: list[Step], cwd: Path) -> None:
    endpoint, rig = f"tcp/127.0.0.1:{free_port()}", f"readme{uuid.uuid4().hex[:8]}"
    rig_config = tolerant_rig(cwd.parent)
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    background: list[tuple[Step, subprocess.Popen, Path]] = []
    try:
        for i, step in enumerate(steps):
            cmd = _localize(step.command, endpoint, rig, cwd / "blackbox", rig_config)
            where = f"README.md:{step.line}: `{step.command}`"
            if step.background:
                log = cwd / f"background-{i}.log"
                with open(log, "w") as f:  # exec: the signal at the end reaches the program itself
                    p = subprocess.Popen(["bash", "-c", f"exec {cmd}"], cwd=cwd, env=env, stdout=f,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
                background.append((step, p, log))
                _wait_up(step, log, cwd, p)
                continue
            r = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True,
                               timeout=120, stdin=subprocess.DEVNULL)
            assert r.returncode == step.exit, f"{where}: exit {r.returncode}, README says {step.exit}\n" \
                                              f"stdout: {r.stdout}\nstderr: {r.stderr}"
            assert "Traceback" not in r.stderr, f"{where}:\n{r.stderr}"
            if step.output:
                assert [ln.rstrip() for ln in r.stdout.splitlines()] == step.output, \
                    f"{where}: its output is not the README's:\n{r.stdout}"
    finally:
        for _, p, _ in reversed(background):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = []
        for step, p, log in reversed(background):
            try:
                codes.append((step, p.wait(timeout=20), log))
            except subprocess.TimeoutExpired:
                p.kill()
                codes.append((step, p.wait(), log))
    for step, rc, log in codes:
        assert rc == 0, f"README.md:{step.line}: `{step.command}` exit {rc} at the end of its block:\n" \
                        f"{log.read_text(errors='replace')[-2000:]}"


def test_readme_has_console_blocks_worth_running():
    blocks = console_blocks(README.read_text())
    commands = [s.command for b in blocks for s in b]
    assert len(blocks) >= 2 and len(commands) >= 10
    assert any(c.startswith("hsa-target") for c in commands) and any("hsa-host run" in c for c in commands)


OVERRUN = re.compile(r"(FAULT|faulted:) overrun: ")
def machine_stalled(cwd: Path) -> str | None:
    """Evidence in a block's ``overrun`` black box (target/blackbox.py) that the machine, not the
    target's work, made the loop miss its deadlines: in the last 1000 cycles before the trip (the
    overrun window), ARMED or RUNNING, the cycles that started late after a cycle whose own work
    took under half a period (a row's tet_us is the cycle before it) account for at least half of
    the tolerant rig's 900 missed deadlines (a cycle L late misses floor(L / period) of them)."""
    for path in sorted((cwd / "blackbox").glob("blackbox-*-overrun*.csv")):
        box = blackbox.read(path)
        state, late, tet = box["state"], box["lateness_us"], box["tet_us"]
        fault = np.flatnonzero(state == 3)
        end = int(fault[0]) if len(fault) else len(state)
        i = np.arange(max(1, end - 1000), end)
        i = i[np.isin(state[i], (1, 2)) & (tet[i] < 500.0)]
        missed = int(np.sum(np.floor(late[i] / 1000.0)))
        if missed >= 450:
            return f"{path.name}: {missed} deadlines missed after cycles whose work took < 0.5 ms"
    return None


def test_readme_console_blocks_run_as_written(tmp_path):
    """Every block runs as written. A block whose rig tripped ``overrun`` is run again (3 runs in
    all) when its black box shows the machine holding the loop (:func:`machine_stalled`; seen
    beside two CPU-bound processes, beyond even the tolerant rig's 900 missed deadlines in 1000
    cycles): the test is about the commands. Any other failure, an overrun without that evidence, or
    a third overrun, fails it. The 90 s bound counts the runs that passed."""
    spent = 0.0
    for k, steps in enumerate(console_blocks(README.read_text())):
        for attempt in range(3):
            cwd = tmp_path / f"block{k}-{attempt}"
            cwd.mkdir()
            t0 = time.monotonic()
            try:
                run_block(steps, cwd)
                break
            except AssertionError as exc:
                stall = machine_stalled(cwd) if OVERRUN.search(str(exc)) else None
                if attempt == 2 or stall is None:
                    raise
                print(f"block {k}, run {attempt}: overrun, {stall}; run again: {str(exc)[:300]}")
        spent += time.monotonic() - t0
        if any("monitor > monitor.log" in s.command for s in steps):  # the README's promise for it
            text = (cwd / "monitor.log").read_text()
            assert "\x1b[" not in text and re.search(r"samples/s \d+", text), text[-2000:]
        if any("--out run.mcap" in s.command for s in steps):
            assert (cwd / "run.mcap").stat().st_size > 10_000
            assert len(list((cwd / "out/run").glob("*.png"))) >= 1
    assert spent < 90  # bounded: a README session is short


def test_readme_paper_rig_figures_are_what_check_computes():
    """The departures table's 'needs ... with 300 kg' figures, against ``check --json``."""
    text = README.read_text()
    m = re.search(r"needs \(peaks with the fade-in\) ([\d.]+) m/s², ([\d.]+) kN and ([\d.]+) MPa of load "
                  r"pressure \(([\d.]+) MPa for the motion alone\) with 300 kg, against ([\d.]+) MPa "
                  r"allowed", text)
    assert m, "the departures table's paper-rig sentence is not where this test looks"
    r = subprocess.run([str(BIN / "hsa-host"), "check", "--rig", "paper", "--trajectory", "paper-sine",
                        "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr  # infeasible
    c = json.loads(r.stdout)
    assert m[1] == f"{c['peak_acceleration']:.1f}"
    assert m[2] == f"{c['peak_force'] * 1e-3:.2f}"
    assert m[3] == f"{c['peak_load_pressure'] * 1e-6:.2f}"
    assert m[4] == f"{c['peak_motion_pressure'] * 1e-6:.2f}"
    assert m[5] == f"{c['pressure_limit'] * 1e-6:.2f}"
