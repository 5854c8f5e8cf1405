"""``hsa-host monitor`` tells the truth about what it receives (host/monitor.py): against real
hsa-target processes it marks values stale when telemetry stops, names a lost target (its alive
token gone) instead of its last values, and starts its counters again for a new target session; it
prints lines, not a live table, where its output is not a terminal, and refuses to run in the
background of a terminal."""

from __future__ import annotations

import json
import os
import pty
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hsa_rig.host.launch import TargetProcess
from hsa_rig.host.monitor import STALE_S, View, line
from hsa_rig.protocol.messages import TelemetryBatch
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration

HOST = str(Path(sys.executable).parent / "hsa-host")
SAMPLE = re.compile(r"samples/s (\d+)  samples (\d+)  lost (\d+)  session (\d+)")


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def _wait_line(path: Path, pred, timeout: float, after: int = 0) -> tuple[int, str]:
    """The index and text of the first line past ``after`` of ``path`` for which ``pred`` holds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for i, ln in enumerate(_lines(path)[after:], start=after):
            if pred(ln):
                return i, ln
        time.sleep(0.1)
    raise AssertionError(f"no such line within {timeout} s:\n" + "\n".join(_lines(path)[-15:]))


def test_monitor_stale_then_lost_then_new_session(tmp_path):
    rig = str(tolerant_rig(tmp_path))
    first = TargetProcess(["--rig-config", rig], log_path=tmp_path / "t1.log").start()
    err = tmp_path / "monitor.txt"
    with open(err, "w") as f:
        mon = subprocess.Popen([HOST, "--connect", first.endpoint, "--rig", first.rig, "monitor", "--json"],
                               stdout=subprocess.PIPE, stderr=f, text=True)
    second = None
    try:
        # flowing: about 1000 samples/s, session 1 (the line output: stderr is a file here)
        i, ln = _wait_line(err, lambda s: (m := SAMPLE.search(s)) and int(m[1]) >= 500, 20)
        assert "STALE" not in ln and "session 1" in ln
        seen_before = int(SAMPLE.search(ln)[2])
        # the real-time process dies: the target (and its token) lives on, telemetry stops -> stale
        rt = int(re.search(r"rt_pid=(\d+)", first.log())[1])
        os.kill(rt, signal.SIGKILL)
        i, ln = _wait_line(err, lambda s: "STALE: last sample" in s, 10, after=i + 1)
        assert float(re.search(r"last sample ([\d.]+) s ago", ln)[1]) > STALE_S
        # the rate is counted over the last second of wall time: 0 once the last sample is older
        age = re.compile(r"last sample ([\d.]+) s ago")
        i, ln = _wait_line(err, lambda s: (m := age.search(s)) and float(m[1]) >= 1.2, 10, after=i)
        assert "samples/s 0 " in ln and "status: FAULT loop_died" in ln, ln
        assert "TARGET LOST" not in ln
        # the target process dies: its alive token goes -> lost, no values shown
        first.kill()
        i, ln = _wait_line(err, lambda s: "TARGET LOST" in s, 10, after=i + 1)
        assert "alive token gone" in ln and " y " not in ln and "x_d" not in ln, ln
        # a new target on the same endpoint and rig id: a new session, counters from 0
        second = TargetProcess(["--rig-config", rig], rig=first.rig, port=first.port,
                               log_path=tmp_path / "t2.log").start()
        i, ln = _wait_line(err, lambda s: (m := SAMPLE.search(s)) and m[4] == "2" and int(m[1]) >= 500, 30,
                           after=i + 1)
        assert "TARGET LOST" not in ln and "STALE" not in ln
        # counters restarted: fewer samples than the first session had, none lost across the restart
        m = SAMPLE.search(ln)
        assert int(m[3]) == 0 and int(m[2]) < seen_before + 3000
        mon.send_signal(signal.SIGINT)
        out, _ = mon.communicate(timeout=15)
    finally:
        if mon.poll() is None:
            mon.kill()
        first.kill()
        if second is not None:
            second.kill()
    assert mon.returncode == 0, err.read_text()
    res = json.loads(out)
    assert res["sessions"] == 2 and res["target_lost"] is False and res["lost"] == 0
    assert res["last_sample_age_s"] < STALE_S


def _batch(seq0: int, n: int, t0: float, e: float) -> TelemetryBatch:
    from hsa_rig.protocol.fields import TELEMETRY_FIELDS

    fields = {k: [0.0] * n for k in TELEMETRY_FIELDS}
    fields["seq"] = list(range(seq0, seq0 + n))
    fields["t"] = [t0 + 1e-3 * i for i in range(n)]
    fields["e"] = [e] * n
    return TelemetryBatch("r", seq0, n, fields)


def test_view_seq_restart_clears_error_peak_and_counters():
    """A target that restarts with the same token timing (only ``seq`` shows it): the previous
    session's max |e| and counters do not survive the restart."""
    now = [100.0]
    v = View(clock=lambda: now[0])
    v.on_alive(True)
    v.on_tel(_batch(5000, 10, 5.0, 0.004))  # 4 mm of error in the old session
    now[0] += 0.01
    v.on_tel(_batch(5010, 10, 5.01, 0.004))
    s = v.snapshot()
    assert s["e_peak"] == pytest.approx(0.004) and s["samples"] == 20 and s["sessions"] == 1
    now[0] += 0.01
    v.on_tel(_batch(0, 10, 0.0, 0.0001))  # seq starts again: a new session
    s = v.snapshot()
    assert s["sessions"] == 2 and s["samples"] == 10 and s["e_peak"] == pytest.approx(0.0001)
    assert s["lost_samples"] == 0 and any("new target session" in e for e in s["events"])
    # no data for longer than STALE_S: stale, with the age; the rate over the last second falls to 0
    now[0] += STALE_S + 0.2
    s = v.snapshot()
    assert s["stale"] and s["age"] == pytest.approx(STALE_S + 0.2) and s["rate"] == 10
    now[0] += 1.0
    s = v.snapshot()
    assert s["rate"] == 0 and "STALE: last sample 1.7 s ago" in line(s, "rig 'r'")


def test_monitor_refuses_background_of_a_terminal():
    """``hsa-host monitor &`` in an interactive shell (job control: its own process group, not the
    terminal's foreground one) refuses in one line instead of painting over the prompt."""
    import fcntl
    import termios

    master, slave = pty.openpty()

    def ctty() -> None:  # the pty becomes the controlling terminal of the new session
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    script = (f"set -m; {HOST} --connect tcp/127.0.0.1:9 --timeout 1 monitor --duration 1 & "
              "wait $!; echo \"exit=$?\"")
    p = subprocess.Popen(["bash", "-c", script], stdin=slave, stdout=slave, stderr=slave,
                         start_new_session=True, preexec_fn=ctty)
    os.close(slave)
    out = b""
    end = time.monotonic() + 30
    while time.monotonic() < end:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the other side closed
            break
        if not chunk:
            break
        out += chunk
    p.wait(timeout=10)
    os.close(master)
    text = out.decode(errors="replace")
    assert "started in the background" in text and "hsa-host monitor > monitor.log &" in text, text
    assert "exit=2" in text and "Traceback" not in text


def test_live_view_of_a_lost_target_shows_no_old_values():
    """The rich view: while the token is gone it names the loss and shows no signal values, with
    the rate counted to 0; stale data is labelled with its age."""
    from hsa_rig.host.monitor import render
    from rich.console import Console

    now = [10.0]
    v = View(clock=lambda: now[0])
    v.on_alive(True)
    v.on_tel(_batch(0, 10, 0.0, 0.001))
    now[0] += 0.8

    def text() -> str:
        con = Console(record=True, width=120, file=open(os.devnull, "w"))  # noqa: SIM115
        con.print(render(v.snapshot(), "rig 'r'"))
        return con.export_text()

    stale = text()
    assert "STALE: last sample 0.8 s ago" in stale and "x_d" in stale
    v.on_alive(False)
    now[0] += 1.5
    lost = text()
    assert "TARGET LOST: rig 'r': its alive token went 1.5 s ago; last sample 2.3 s ago" in lost
    assert "x_d" not in lost and "max |e|" not in lost and re.search(r"samples/s received\s*│\s*0\b", lost)
    v.on_alive(True)  # a target serves the rig again: a new session, nothing left of the old one
    s = v.snapshot()
    assert s["sessions"] == 2 and s["samples"] == 0 and s["last"] is None and not s["lost"]
