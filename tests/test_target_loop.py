"""The target loop in-process (no zenoh): commands drained at cycle boundaries, gains_version at the
right seq, the state machine through the command layer (incl. FAULT latch and reset), the overrun
policy on forced slow cycles, stop leaving the valve at null, refusals changing nothing, the
telemetry ring and batches. Real Cycle, real controllers, real sim backend; normal scheduling."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hsa_rig import protocol as P
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.target.commands import Commands
from hsa_rig.target.control import make_controller
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.loop import Loop, TelemetryRing
from hsa_rig.target.safety import Safety
from hsa_rig.target.telemetry import Publisher, batch_payload

SEQ, GV, STATE, U = FIELD_INDEX["seq"], FIELD_INDEX["gains_version"], FIELD_INDEX["state"], FIELD_INDEX["u"]


def make_loop(rig_name: str = "bench", overrun_window: int = 1000, overrun_max: int = 1000) -> Loop:
    rig = load_rig(rig_name)
    hal = SimBackend(rig, seed=1)
    cycle = Cycle(hal, make_controller("astsmc", rig, "bench", rig.dt), Safety(rig), rig.dt)
    return Loop(cycle, rig.loop.rate_hz, overrun_window, overrun_max, TelemetryRing(1 << 14), priority=0,
                cpu=None, freeze_gc=False)


@pytest.fixture
def loop():
    lp = make_loop()
    lp.start()
    yield lp
    lp.stop()


@pytest.fixture
def cmds(loop):
    ops = {"n": 1}
    c = Commands(loop, load_rig("bench"), "rig1", "sim", "bench", operators=lambda: ops["n"])
    c.ops = ops
    return c


def req(c: Commands, verb: str, **args) -> tuple[bool, dict]:
    ok, payload = c.handle(verb, P.encode({"v": 1, **args}))
    return ok, P.decode(payload)


def rows(loop: Loop, upto: int) -> np.ndarray:
    """Telemetry rows 0..upto-1 out of the ring (waits for them)."""
    t_end = time.monotonic() + 5
    while loop.ring.head < upto and time.monotonic() < t_end:
        time.sleep(0.01)
    block, _, lost = loop.ring.read(0, max_rows=upto)
    assert lost == 0
    return block


def test_gain_change_lands_between_two_cycles(loop, cmds):
    ok, r = req(cmds, "gains", gains={"k1": 80000.0})
    assert ok, r
    k = r["applied_at_seq"]
    assert r["gains_version"] == 1 and r["gains"]["k1"] == 80000.0
    b = rows(loop, k + 5)
    assert b[k - 1, SEQ] == k - 1 and b[k - 1, GV] == 0
    assert b[k, SEQ] == k and b[k, GV] == 1
    assert np.all(b[: k, GV] == 0) and np.all(b[k:, GV] == 1)
    ok, r2 = req(cmds, "gains", gains={"k2": 500.0})
    assert r2["gains_version"] == 2 and r2["applied_at_seq"] > k and r2["gains"]["k1"] == 80000.0


def test_commands_run_at_the_boundary_in_the_loop_thread(loop):
    import threading

    seen = []
    for _ in range(5):
        seen.append(loop.call(lambda c: (c.k, threading.current_thread().name, loop.ring.head)))
    for k, name, head in seen:
        assert name == "hsa-loop"
        assert head == k  # every row before k is written, none after: between two cycles
    ks = [s[0] for s in seen]
    assert ks == sorted(ks)


def test_state_machine_through_commands(loop, cmds):
    c = loop.cycle
    ok, r = req(cmds, "start")
    assert not ok and r["error"] == "bad_state"
    ok, r = req(cmds, "arm")
    assert ok and r["state"] == "ARMED"
    ok, r = req(cmds, "start")
    assert not ok and r["error"] == "bad_state" and "trajectory" in r["message"]
    ok, r = req(cmds, "trajectory", preset="step-10mm")
    assert ok, r
    assert r["feasibility"]["ok"] and r["trajectory"]["name"] == "step-10mm"
    ok, r = req(cmds, "controller", name="pid")
    assert not ok and r["error"] == "bad_state"  # only while IDLE
    ok, r = req(cmds, "start")
    assert ok and r["state"] == "RUNNING"
    ok, r = req(cmds, "trajectory", preset="step-10mm")
    assert not ok and r["error"] == "bad_state"  # not while RUNNING
    time.sleep(0.05)
    st = cmds.status()
    assert st["state"] == "RUNNING" and 0 < st["trajectory"]["progress"] < 1
    ok, r = req(cmds, "stop")
    assert ok and r["state"] == "ARMED"
    ok, r = req(cmds, "estop", reason="test")
    assert ok and r["state"] == "FAULT" and r["fault"] == "estop"
    time.sleep(0.01)
    assert c.mode == Mode.FAULT and loop.cycle.hal.u == 0.0
    for verb in ("arm", "start", "stop", "disarm"):
        ok, r = req(cmds, verb)
        assert not ok and r["error"] == "bad_state", verb  # FAULT latches
    assert c.mode == Mode.FAULT
    ok, r = req(cmds, "reset")
    assert ok and r["state"] == "IDLE" and c.fault is None
    ok, r = req(cmds, "controller", name="pid")
    assert ok and r["controller"] == "pid" and r["gains_version"] == 1  # first change of this loop
    ok, r = req(cmds, "arm")
    assert ok
    ok, r = req(cmds, "disarm")
    assert ok and r["state"] == "IDLE"


def test_trajectory_runs_to_its_end_and_holds(loop, cmds):
    assert req(cmds, "trajectory", points={"t": [0.0, 0.05, 0.1], "x": [0.0, 0.001, 0.0]})[0]
    assert req(cmds, "arm")[0]
    assert req(cmds, "start")[0]
    t_end = time.monotonic() + 3
    while loop.cycle.mode == Mode.RUNNING and time.monotonic() < t_end:
        time.sleep(0.01)
    assert loop.cycle.mode == Mode.ARMED


def test_operator_required_to_arm(loop, cmds):
    cmds.ops["n"] = 0
    ok, r = req(cmds, "arm")
    assert not ok and r["error"] == "bad_state" and "operator" in r["message"]
    assert loop.cycle.mode == Mode.IDLE


def test_refusals_change_nothing(loop, cmds):
    c = loop.cycle
    before = (c.mode, dict(c.controller.gains), c.gains_version, cmds.trajectory)
    bad = [
        ("gains", b"\xc1"), ("gains", None), ("gains", P.encode({"v": 2, "gains": {"k1": 1.0}})),
        ("gains", P.encode({"v": 1, "gains": {"k1": math.nan}})),
        ("gains", P.encode({"v": 1, "gains": {"k1": -5.0}})),  # out of the controller's range
        ("gains", P.encode({"v": 1, "gains": {"nope": 1.0}})),  # not a gain of astsmc
        ("gains", P.encode({"v": 1, "gains": {"k1": 1.0}, "x": 1})),
        ("controller", P.encode({"v": 1, "name": "pid", "gains": {"kp": -1.0}})),
        ("trajectory", P.encode({"v": 1, "preset": "no-such-preset"})),
        ("trajectory", P.encode({"v": 1, "spec": {"type": "sine", "amplitude": "1 parsec"}})),
        ("trajectory", P.encode({"v": 1, "spec": {"type": "points", "file": "/etc/passwd"}})),
        ("trajectory", P.encode({"v": 1, "spec": {"type": "sine", "amplitude": "0.5 m", "frequency": 1}})),
        ("start", P.encode({"v": 1})), ("reset", P.encode({"v": 1})), ("stop", P.encode({"v": 1})),
    ]
    codes = []
    for verb, payload in bad:
        ok, out = cmds.handle(verb, payload)
        assert not ok, verb
        codes.append(P.decode(out)["error"])
    assert codes == ["bad_payload", "bad_payload", "bad_version", "bad_value", "bad_value", "bad_value",
                     "unknown_key", "bad_value", "bad_value", "bad_value", "bad_value", "infeasible",
                     "bad_state", "bad_state", "bad_state"]
    assert (c.mode, dict(c.controller.gains), c.gains_version, cmds.trajectory) == before


def test_infeasible_has_numbers_and_force_accepts():
    lp = make_loop("paper")
    lp.start()
    try:
        c = Commands(lp, load_rig("paper"), "r", "sim", "paper")
        ok, r = req(c, "trajectory", preset="paper-sine")
        assert not ok and r["error"] == "infeasible"
        assert "MPa" in r["message"] and "force" in r["message"]
        ok, r = req(c, "trajectory", preset="paper-sine", force=True)
        assert ok and r["forced"] and not r["feasibility"]["ok"]
    finally:
        lp.stop()


def test_overrun_policy_trips_on_forced_slow_cycles():
    # threshold well above what this VM's own stalls produce in normal scheduling (a 10 ms stall skips
    # ~10 deadlines); 40 forced slow cycles of 2.5 periods produce ~2 misses each
    lp = make_loop(overrun_window=2000, overrun_max=30)
    slow = {"n": 0}

    def hook(c):
        if slow["n"] > 0:
            slow["n"] -= 1
            time.sleep(0.0025)  # 2.5 periods: the next cycle starts > 1 period late

    lp.before_step = hook
    lp.start()
    try:
        slow["n"] = 40  # a storm while IDLE is counted, not a fault: the valve is at null already
        time.sleep(0.5)
        assert lp.cycle.mode == Mode.IDLE and lp.missed + lp.overruns >= 30
        assert lp.call(lambda c: c.arm() or c.mode) == Mode.ARMED
        slow["n"] = 1  # one slow cycle: below the policy
        time.sleep(0.3)
        assert lp.cycle.mode == Mode.ARMED
        assert lp.overruns + lp.missed >= 1
        slow["n"] = 40
        time.sleep(0.5)
        assert lp.cycle.mode == Mode.FAULT and lp.cycle.fault == "overrun"
        assert lp.cycle.hal.u == 0.0
        b, _, _ = lp.ring.read(max(0, lp.ring.head - 5))
        assert np.all(b[:, STATE] == Mode.FAULT) and np.all(b[:, U] == 0.0)
    finally:
        lp.stop()


def test_stop_leaves_valve_at_null_and_idle(loop, cmds):
    assert req(cmds, "trajectory", preset="exp-40mm-5hz")[0]
    assert req(cmds, "arm")[0] and req(cmds, "start")[0]
    time.sleep(0.2)
    assert loop.cycle.hal.u != 0.0
    loop.stop()
    assert loop.finished.is_set()
    assert loop.cycle.mode == Mode.IDLE and loop.cycle.hal.u == 0.0
    with pytest.raises(RuntimeError):
        loop.call(lambda c: None)


def test_sigterm_handler_path_stops_the_loop_with_valve_null(loop, cmds):
    """The daemon's SIGTERM handler sets its stop event; the main thread then calls loop.stop()."""
    import signal
    import threading

    from hsa_rig.target.daemon import Daemon

    stop = threading.Event()
    fake = type("D", (), {"stop_event": stop, "request_stop": Daemon.request_stop})()
    old = signal.signal(signal.SIGTERM, fake.request_stop)
    try:
        assert req(cmds, "trajectory", preset="exp-40mm-5hz")[0]
        assert req(cmds, "arm")[0] and req(cmds, "start")[0]
        signal.raise_signal(signal.SIGTERM)
        assert stop.wait(1.0)
        loop.stop()
        assert loop.cycle.hal.u == 0.0 and loop.cycle.mode == Mode.IDLE
    finally:
        signal.signal(signal.SIGTERM, old)


def test_ring_overflow_is_counted_and_visible():
    ring = TelemetryRing(256)
    for k in range(1000):
        ring.write((k,) + (0.0,) * (len(P.TELEMETRY_FIELDS) - 1))
    block, tail, lost = ring.read(0)
    assert tail == 1000 and lost == 1000 - (256 - 64) and block[0, SEQ] == lost
    assert np.all(np.diff(block[:, SEQ]) == 1)


def test_publisher_batches_are_contiguous_and_decode(loop, cmds):
    got, status, events = [], [], []
    pub = Publisher(loop, "rig1", got.append, status.append, events.append, cmds.status, batch_s=0.02,
                    status_s=0.1)
    pub.start()
    req(cmds, "arm")
    time.sleep(0.5)
    pub.stop()
    batches = [P.decode_telemetry(b) for b in got]
    assert len(batches) >= 10
    for a, b in zip(batches, batches[1:], strict=False):
        assert b.seq0 == a.seq0 + a.n
    assert P.decode_status(status[-1])["state"] == "ARMED"
    kinds = [P.decode_event(e)["kind"] for e in events]
    assert "state" in kinds
    assert [P.decode_event(e)["seq"] for e in events] == list(range(len(events)))
    assert pub.lost == 0


def test_batch_payload_types():
    block = np.zeros((3, len(P.TELEMETRY_FIELDS)))
    block[:, SEQ] = [7, 8, 9]
    b = P.decode_telemetry(batch_payload("r", block))
    assert b.seq0 == 7 and all(isinstance(x, int) for x in b.fields["seq"])
