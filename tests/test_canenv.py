"""The CAN tests' retry rules (tests/canenv.py): a driver's failed attempt is taken again beyond its
count only on the emulator's stall marks, the marks are read from the real emulator's status line,
and a miss of tracking takes only evidence near its largest error."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import canenv
import numpy as np
import pytest

B = canenv.VENV_BIN

# a driver whose every attempt fails (canenv.DRIVER_ASK's protocol)
FAILING = r"""
import json, sys
""" + canenv.DRIVER_ASK + r"""
n = 0
while True:
    attempt_begins()
    n += 1
    if not again(f"attempt {n} failed"):
        break
print(json.dumps({"attempts": n}))
"""

# a stand-in for the emulator's status lines (the format of drivers/can/emulator.py's, read by
# canenv.emulator_stalls): ``n0`` SYNCs taken late at first, ``step`` more every 0.1 s
STATUS = r"""
import sys, time
step, n = int(sys.argv[1]), int(sys.argv[2])
print("emulator ready", flush=True)
while True:
    n += step
    print(f"INFO SYNC 1; SYNC taken 10 us after arrival (late {n}), answered in 5 us, skipped 0, x",
          flush=True)
    time.sleep(0.1)
"""


transport = canenv.transport_fixture("udp_multicast")


def test_the_emulators_status_line_gives_its_stall_marks(transport, tmp_path):
    emu = transport.popen([str(B / "hsa-rig-emulator"), "--config", transport.write_config(),
                           "--status-period", "0.2"])
    try:
        canenv.wait_for_line(emu, "emulator ready", 15)
        canenv.wait_for_line(emu, "after arrival", 10)
        mark = canenv.emulator_stalls(emu.lines)
        assert mark is not None and mark[1] >= 0, emu.lines[-3:]
    finally:
        transport.stop(emu)


@pytest.mark.parametrize("case", ["no marks", "old marks only", "marks", "counted after the deadline"])
def test_a_drivers_attempts_go_beyond_their_count_only_on_stall_marks(transport, case):
    """The count (4 attempts), then stop: without marks; with many marks from before the attempts
    but none new in them (the evidence is counted from each attempt's start); and with the budget's
    deadline already past (the counted tries do not depend on it). With 10 new marks per 0.1 s
    (each failed attempt has them): more attempts, until the deadline."""
    step, n0, budget = {"no marks": (0, 0, 5.0), "old marks only": (0, 100, 5.0), "marks": (10, 0, 5.0),
                        "counted after the deadline": (0, 0, -1.0)}[case]
    emu = transport.popen([sys.executable, "-c", STATUS, str(step), str(n0)])
    try:
        canenv.wait_for_line(emu, "after arrival", 10)
        t0 = time.monotonic()
        tries = canenv.Retries(4, t0 + budget)
        out, failed = canenv.drive(transport, [sys.executable, "-c", FAILING], emu, tries, bad=5)
    finally:
        transport.stop(emu)
    assert out["attempts"] == len(failed)
    assert [why for _, why in failed[:3]] == ["counted try"] * 3
    if case != "marks":
        assert out["attempts"] == 4 and failed[-1][1] == "no stall", failed
    else:
        assert out["attempts"] > 4 and failed[-1][1] == "emulator stall marks", failed
        assert time.monotonic() - t0 < budget + 5.0  # ended at the deadline (+ one attempt's evidence)


def _attempt(n: int = 2000):
    """An undisturbed attempt's lateness (us), validity and |e| (m): the largest error at cycle 1500."""
    late = np.full(n, 40.0)
    valid = np.ones(n, dtype=bool)
    err = np.full(n, 1e-4)
    err[1500] = 5e-3
    return late, valid, err


@pytest.mark.parametrize("where, evidence", [
    ("none", None),
    ("late cycle before the worst error", "worst lateness 2500 us"),
    ("late cycle long before it", None), ("late cycle after it", None),
    ("hole before it", "3 readings missing in a row"), ("hole long before it", None),
    ("scattered losses before it", None),
    ("jitter over the attempt", "p99 800 us"),
    ("late cycle before an early worst error", "worst lateness 2500 us"),
    ("no error value at all, a hole", "longest run of missing readings 2000"),
    ("late cycle before the trip, not before the worst error", None),
])
def test_a_tracking_miss_takes_only_evidence_near_its_largest_error(where, evidence):
    """canenv.tracking_stall: a stall counts for a miss of tracking only in the TRACK_CYCLES cycles
    up to the largest error (or as the loop's lateness p99 over the whole attempt); the same stall
    long before or after it is no evidence, scattered losses are none, and the emulator's marks are
    not asked at all. Each case names the rule that must fire."""
    late, valid, err = _attempt()
    if where == "late cycle before the worst error":
        late[1450] = 2500.0
    elif where == "late cycle long before it":
        late[1200] = 2500.0
    elif where == "late cycle after it":
        late[1510] = 2500.0
    elif where == "hole before it":
        valid[1400:1403] = False
    elif where == "hole long before it":
        valid[1000:1010] = False
    elif where == "scattered losses before it":
        valid[1310:1500:10] = False  # 19 losses in the window, never two in a row
    elif where == "jitter over the attempt":
        late[::50] = 800.0  # 2 % of the cycles 0.8 ms late: p99 above JITTER_US, none above STALL_US
    elif where == "late cycle before an early worst error":
        err[1500], err[50] = 1e-4, 5e-3  # the window is clipped at the attempt's start
        late[10] = 2500.0
    elif where == "no error value at all, a hole":
        valid[:] = False
    elif where == "late cycle before the trip, not before the worst error":
        late[-5] = 2500.0
    err[~valid] = np.nan
    why = canenv.tracking_stall(late, valid, err)
    assert (why is None) == (evidence is None) and (evidence is None or evidence in why), why
    # stall_found hands a tracking miss to tracking_stall: many marks change nothing
    assert canenv.stall_found(late, valid, 10_000, 0, err) == why
    if evidence is None:  # the readings' rule (no err) would have taken the marks
        assert canenv.stall_found(late, None, 10_000, 0) is not None


def test_a_tripped_tracking_miss_also_takes_evidence_near_the_trip():
    """A trip of the control's detectors (tracking_error, hold_oscillation, valve_saturation) is
    judged near the largest error and near the trip, the attempt's last cycle."""
    late, valid, err = _attempt()
    late[-5] = 2500.0
    assert canenv.tracking_stall(late, valid, err) is None
    why = canenv.tracking_stall(late, valid, err, tripped=True)
    assert why is not None and "up to the trip" in why, why
    assert canenv.stall_found(late, valid, 0, 0, err, tripped=True) == why
    with pytest.raises(ValueError, match="needs err"):
        canenv.stall_found(late, valid, 0, 0)


def test_tracking_stall_refuses_arrays_of_different_lengths():
    late, valid, err = _attempt()
    with pytest.raises(ValueError, match="differ in length"):
        canenv.tracking_stall(late, valid[:-1], err)


def test_the_soak_counts_the_attempts_taken_again_from_a_real_report(tmp_path):
    """bench/can_soak.py ``summarize``: the CAN-RETRY lines Retries.more prints for each attempt it
    allows are found in a real pytest run's JUnit report, per test, a passing test's included."""
    t = tmp_path / "test_soaked.py"
    t.write_text(textwrap.dedent("""
        import canenv

        def test_taken_again_twice():
            tries = canenv.Retries(3)
            for n in tries:
                if n == 2:
                    break
                assert tries.more(True)

        def test_at_the_first_attempt():
            for _ in canenv.Retries(3):
                break

        def test_refused_without_evidence():
            tries = canenv.Retries(3)
            for _ in tries:
                assert not tries.more(False)
                break
    """))
    path = Path(__file__).parent.parent / "bench" / "can_soak.py"
    spec = importlib.util.spec_from_file_location("can_soak", path)
    soak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(soak)
    assert soak.RETRY_MARK == canenv.RETRY_MARK
    xml = tmp_path / "report.xml"
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        f"--rootdir={tmp_path}", f"--junitxml={xml}", *soak.JUNIT_OPTS, str(t)],
                       cwd=tmp_path, capture_output=True,
                       text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(canenv.__file__).parent),
                                                                       os.environ.get("PYTHONPATH", "")])))
    assert p.returncode == 0, p.stdout + p.stderr
    counts, bad, retried = soak.summarize(xml)
    assert counts["tests"] == 3 and not bad, (counts, bad)
    assert {cid.rsplit("::", 1)[-1]: n for cid, n in retried.items()} == {"test_taken_again_twice": 2}
