"""The CAN tests' retry rule (tests/canenv.py): a driver's failed attempt is taken again beyond its
count only on the emulator's stall marks, and the marks are read from the real emulator's status line."""

from __future__ import annotations

import sys
import time

import canenv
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
