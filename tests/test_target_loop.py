"""The real-time loop on the real shared memory, driven through the communication side's own classes
(tests/rtharness.py), without zenoh: commands applied at cycle boundaries, gains_version at the
right seq, the state machine through the verbs (incl. FAULT latch and reset), the urgent estop
channel, the overrun policy on forced slow cycles, comms_lost, stop leaving the valve at null,
refusals changing nothing, bounded inputs, the ring and batches. Real Cycle, real controllers, real
sim backend; normal scheduling."""

from __future__ import annotations

import math
import os
import pickle
import re
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hsa_rig import protocol as P
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.target import rt
from hsa_rig.target.commands import Arm, Estop, Event, Reset, Result, SetGains, Start, Trip
from hsa_rig.target.cycle import Mode
from hsa_rig.target.loop import Envelope
from hsa_rig.target.shm import Layout, Shm, W
from hsa_rig.target.telemetry import Publisher
from rtharness import Harness

SEQ, GV, STATE, U = FIELD_INDEX["seq"], FIELD_INDEX["gains_version"], FIELD_INDEX["state"], FIELD_INDEX["u"]


@pytest.fixture
def h():
    hh = Harness(overrun_window=1000, overrun_max=1000)
    yield hh
    hh.close()


def test_gain_change_lands_between_two_cycles(h):
    ok, r = h.req("gains", gains={"k1": 80000.0})
    assert ok, r
    k = r["applied_at_seq"]
    assert r["gains_version"] == 1 and r["gains"]["k1"] == 80000.0
    b = h.rows(k + 5)
    assert b[k - 1, SEQ] == k - 1 and b[k - 1, GV] == 0
    assert b[k, SEQ] == k and b[k, GV] == 1
    assert np.all(b[:k, GV] == 0) and np.all(b[k:, GV] == 1)
    ok, r2 = h.req("gains", gains={"k2": 500.0})
    assert r2["gains_version"] == 2 and r2["applied_at_seq"] > k and r2["gains"]["k1"] == 80000.0


def test_commands_are_data_that_cross_the_mailbox_and_return_typed_results(h):
    for cmd in (SetGains(gains={"k1": 70000.0}), Arm(), Estop(reason="x"), Start()):
        assert pickle.loads(pickle.dumps(cmd)) == cmd
    res = h.link.call(SetGains(gains={"k1": 70000.0}))
    assert isinstance(res, Result) and res.ok and res.fields["gains"]["k1"] == 70000.0
    res = h.link.call(Start())
    assert not res.ok and res.code == "bad_state" and "ARMED" in res.message
    res = h.link.call(SetGains(gains={"nope": 1.0}))
    assert not res.ok and res.code == "bad_value"


def test_state_machine_through_commands(h):
    c = h.cycle
    ok, r = h.req("start")
    assert not ok and r["error"] == "bad_state"
    ok, r = h.req("arm")
    assert ok and r["state"] == "ARMED"
    ok, r = h.req("start")
    assert not ok and r["error"] == "bad_state" and "trajectory" in r["message"]
    ok, r = h.req("trajectory", preset="step-10mm")
    assert ok, r
    assert r["feasibility"]["ok"] and r["trajectory"]["name"] == "step-10mm"
    ok, r = h.req("controller", name="pid")
    assert not ok and r["error"] == "bad_state"  # only while IDLE
    ok, r = h.req("start")
    assert ok and r["state"] == "RUNNING"
    ok, r = h.req("trajectory", preset="step-10mm")
    assert not ok and r["error"] == "bad_state"  # not while RUNNING
    assert h.wait(lambda: h.verbs.status()["trajectory"]["progress"] > 0)
    st = h.verbs.status()
    assert st["state"] == "RUNNING" and 0 < st["trajectory"]["progress"] < 1
    ok, r = h.req("stop")
    assert ok and r["state"] == "ARMED"
    ok, r = h.req("estop", reason="test")
    assert ok and r["state"] == "FAULT" and r["fault"] == "estop"
    assert c.mode == Mode.FAULT and h.hal.u == 0.0
    for verb in ("arm", "start", "stop", "disarm"):
        ok, r = h.req(verb)
        assert not ok and r["error"] == "bad_state", verb  # FAULT latches
    assert c.mode == Mode.FAULT
    ok, r = h.req("reset")
    assert ok and r["state"] == "IDLE" and c.fault is None
    ok, r = h.req("controller", name="pid")
    assert ok and r["controller"] == "pid" and r["gains_version"] == 1  # first change of this loop
    ok, r = h.req("arm")
    assert ok
    ok, r = h.req("disarm")
    assert ok and r["state"] == "IDLE"


def test_events_are_typed_with_the_fault_as_a_field(h):
    assert h.req("arm")[0]
    assert h.req("estop", reason="because")[0]
    evs: list = []
    assert h.wait(lambda: evs.extend(h.events.drain()) or any(e.kind == "fault" for e in evs))
    assert all(isinstance(e, Event) for e in evs)
    f = [e for e in evs if e.kind == "fault"][0]
    assert f.fault == "estop" and "because" in f.text and f.fields()["fault"] == "estop"


def test_estop_is_answered_while_the_mailbox_is_busy(h):
    """The urgent channel: estop trips at the next boundary even with the inbox full of work."""
    assert h.req("arm")[0]
    blob = SetGains(gains={"k1": 80000.0})
    n = 0
    while h.link.post(blob) and n < 2000:  # one decoded per cycle: a 2 s backlog
        n += 1
    t0 = time.monotonic()
    r = h.link.estop("under load")
    dt = time.monotonic() - t0
    assert r["fault"] == "estop" and h.cycle.mode == Mode.FAULT and h.hal.u == 0.0
    assert dt < 0.1, f"estop took {dt * 1e3:.1f} ms behind {n} queued commands"


def test_estop_now_trips_before_any_worker_answers(h):
    """target/comms.py Verbs.estop_now, the zenoh callback's part of an estop: a well-formed request
    trips the loop with no handle() call; handle() with its request number then answers without a
    second request. A malformed or too long one trips nothing (handle refuses it as before)."""
    assert h.req("arm")[0]
    words = h.link.shm.words
    for bad in (P.encode({"v": 1, "reason": 3}), b"\xc1", None,
                P.encode({"v": 1, "reason": "x" * 200, "pad": "y" * 4000})):
        assert h.verbs.estop_now(bad) is None
    time.sleep(0.05)
    assert h.cycle.mode == Mode.ARMED and int(words[W.ESTOP_REQ]) == 0
    payload = P.encode({"v": 1, "reason": "from the callback"})
    t1 = time.monotonic_ns()
    req = h.verbs.estop_now(payload)
    assert req == 1 and h.wait(lambda: h.cycle.mode == Mode.FAULT)
    assert "from the callback" in h.cycle.fault_detail and h.hal.u == 0.0
    ok, raw = h.verbs.handle("estop", payload, estop_req=req)
    r = P.decode(raw)
    assert ok and r["state"] == "FAULT" and int(words[W.ESTOP_REQ]) == 1, r
    assert t1 < r["tripped_ns"] == int(words[W.ESTOP_NS]) < time.monotonic_ns()


def test_the_daemons_zenoh_callback_trips_an_estop_before_its_worker_runs(h):
    """target/daemon.py Daemon._on_query: an estop's query is queued for its worker with the request
    number, and the loop is in FAULT while the query still waits in the queue (no worker reads it
    here); a malformed one is queued with none and trips nothing."""
    import argparse
    import queue

    from hsa_rig.protocol import keys
    from hsa_rig.target.daemon import Daemon

    d = Daemon.__new__(Daemon)  # only what _on_query uses
    d.o = argparse.Namespace(rig=h.verbs.rig_id)
    d.verbs = h.verbs
    d.urgent, d.fast, d.slow, d.long = (queue.SimpleQueue() for _ in range(4))

    class Query:
        def __init__(self, payload: bytes, identity: str | None = None) -> None:
            self.key_expr, self.payload = keys.cmd(h.verbs.rig_id, "estop", identity), payload
            self.attachment = None

    assert h.req("arm")[0]
    bad = Query(P.encode({"v": 1, "reason": 3}))
    d._on_query(bad)
    assert d.urgent.get_nowait() == (bad, None)
    time.sleep(0.05)
    assert h.cycle.mode == Mode.ARMED
    good = Query(P.encode({"v": 1, "reason": "callback"}), identity="alice")
    d._on_query(good)
    assert h.wait(lambda: h.cycle.mode == Mode.FAULT)
    assert h.cycle.fault_detail == "callback (sent by alice, unverified)"  # the fast path's own text
    assert d.urgent.get_nowait() == (good, 1) and d.slow.empty() and d.fast.empty()


def test_an_estops_fault_text_names_its_sender_and_fits_the_shared_header():
    """target/comms.py _estop_reason: who sent it (verified or a claim), nobody for an unnamed
    request, cut on a character boundary within REASON_BYTES, a NUL read as a space."""
    from hsa_rig.target.comms import _estop_reason
    from hsa_rig.target.control_owner import UNNAMED
    from hsa_rig.target.shm import REASON_BYTES

    assert _estop_reason("leak", "alice", verified=True) == "leak (sent by alice)"
    assert _estop_reason("leak", "alice") == "leak (sent by alice, unverified)"
    assert _estop_reason(None, UNNAMED) == _estop_reason(None, "?") == _estop_reason(None, None)
    assert _estop_reason("a\0b", None) == "a b"
    for reason in ("é" * 256, "x" * 255 + "é"):  # two-byte characters across the limit
        for who in (None, "alice"):
            text = _estop_reason(reason, who)
            raw = text.encode()
            assert len(raw) <= REASON_BYTES - 1 and "\ufffd" not in text, (who, len(raw))
            assert who is None or text.endswith("(sent by alice, unverified)")


def test_trajectory_runs_to_its_end_and_holds(h):
    assert h.req("trajectory", points={"t": [0.0, 0.05, 0.1], "x": [0.0, 0.001, 0.0]})[0]
    assert h.req("arm")[0]
    assert h.req("start")[0]
    assert h.wait(lambda: h.cycle.mode != Mode.RUNNING)
    assert h.cycle.mode == Mode.ARMED


def test_operator_required_to_arm(h):
    h.control.left(h.OPERATOR)  # the last operator session goes
    ok, r = h.req("arm")
    assert not ok and r["error"] == "bad_state" and "operator" in r["message"]
    assert h.cycle.mode == Mode.IDLE


def test_operator_gone_while_arm_is_on_its_way_still_trips(h):
    """The race: the last session goes after arm was authorized but before the loop applied it, so
    the operator_lost trip (posted at once, as the daemon does) reaches an IDLE rig and is ignored;
    the arm then leaves the rig ARMED with nobody in control, unless arm trips it afterwards."""
    arm = h.verbs._v_arm

    def arm_after_the_session_went(**kw):
        assert h.control.left(h.OPERATOR) is not None  # control released: the daemon posts the trip
        assert h.link.post(Trip(fault="operator_lost", detail="no operator liveliness token remains"))
        return arm(**kw)

    h.verbs._v_arm = arm_after_the_session_went
    ok, r = h.req("arm")
    assert ok, r
    assert h.wait(lambda: h.cycle.mode == Mode.FAULT), h.cycle.mode
    assert h.cycle.fault == "operator_lost" and "while arm" in h.cycle.fault_detail


def test_a_secured_target_takes_the_identity_from_the_key(h):
    """``control.verified`` (a secured target): the name in the request's key is the sender
    (target/comms.py Verbs._identity); a commanding verb whose key names nobody, or whose attachment
    names another, is refused ``bad_value`` and changes nothing; status and estop are answered
    whatever their key form and attachment."""
    h.control.verified = True
    h.control.joined("alice_pc-1")
    events: list[dict] = []
    h.verbs.emit = lambda kind, text, **kw: events.append({"kind": kind, **kw})
    gains = P.encode({"v": 1, "gains": dict(h.cycle.controller.gains)})
    version = h.cycle.gains_version

    def ask(verb: str, payload: bytes, attachment: bytes | None, named: str | None) -> tuple[bool, dict]:
        ok, raw = h.verbs.handle(verb, payload, attachment, named)
        return ok, P.decode(raw)

    ok, r = ask("gains", gains, b"alice", None)
    assert not ok and r["error"] == "bad_value" and "names the sender" in r["message"], r
    ok, r = ask("gains", gains, b"alice", "mallory")
    assert not ok and r["error"] == "bad_value" and "'alice'" in r["message"], r
    assert h.cycle.gains_version == version
    assert [(e["verb"], e["identity"], e["verified"]) for e in events] == [
        ("gains", None, False), ("gains", "mallory", True)]
    assert ask("status", P.encode({"v": 1}), b"al_ice", None)[0]  # a bad attachment is ignored
    assert ask("status", P.encode({"v": 1}), b"bob", "alice")[0]  # so is another's
    ok, r = ask("gains", gains, b"alice", "alice")
    assert ok and r["gains_version"] == version + 1 and events[-1]["identity"] == "alice"
    ok, r = ask("estop", P.encode({"v": 1}), b"al_ice", None)
    assert ok and r["state"] == "FAULT" and (events[-1]["verb"], events[-1]["identity"]) == ("estop", None)


def test_refusals_change_nothing(h):
    c = h.cycle
    before = (c.mode, dict(c.controller.gains), c.gains_version, c.loaded)
    deep: dict = {"v": 1}
    for _ in range(999):
        deep = {"a": deep}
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
        ("start", P.encode({"v": 1})), ("stop", P.encode({"v": 1})),  # (reset in IDLE: a no-op, ok)
        # bounded inputs: each refused with bad_value, never internal
        ("trajectory", msgpack.packb(deep)),
        ("trajectory", P.encode({"v": 1, "spec": {"type": "sine", "amplitude": "1 mm",
                                                  "frequency": 1e308, "duration": "1 s"}})),
        ("trajectory", P.encode({"v": 1, "spec": {"type": "sine", "amplitude": "1 mm", "frequency": 1,
                                                  "duration": "1e5 s"}})),
        ("trajectory", P.encode({"v": 1, "spec": {"type": "multisine", "duration": "2 s", "components": [
            {"amplitude": "0.01 mm", "frequency": 1.0 + i * 1e-3} for i in range(200)]}})),
        ("trajectory", b"\x81\xa1v\x01" + b"\x00" * (9 << 20)),
        ("trajectory", zenoh.ZBytes(b"\x81\xa1v\x01" + b"\x00" * (9 << 20))),  # as the daemon passes it
        ("controller", P.encode({"v": 1, "name": "nosuch"})),
    ]
    codes = []
    for verb, payload in bad:
        ok, out = h.verbs.handle(verb, payload)
        assert not ok, verb
        codes.append((verb, P.decode(out)["error"]))
    assert [c for _, c in codes] == [
        "bad_payload", "bad_payload", "bad_version", "bad_value", "bad_value", "bad_value",
        "unknown_key", "bad_value", "bad_value", "bad_value", "bad_value", "infeasible",
        "bad_state", "bad_state",
        "bad_value", "bad_value", "bad_value", "bad_value", "bad_value", "bad_value", "bad_value"], codes
    assert (c.mode, dict(c.controller.gains), c.gains_version, c.loaded) == before


class _Uncopyable:
    """A payload that may be measured but not copied (zenoh's ZBytes copy holds the GIL ~10 ms per
    16 MB: an oversized one must be refused on its length alone)."""

    def __len__(self) -> int:
        return 16 << 20

    def to_bytes(self) -> bytes:
        raise AssertionError("an oversized payload was copied before its size was checked")


def test_oversized_payload_refused_before_it_is_copied_and_zbytes_accepted(h):
    ok, out = h.verbs.handle("trajectory", _Uncopyable())
    err = P.decode(out)
    assert not ok and err["error"] == "bad_value" and "exceeds the limit" in err["message"], err
    ok, out = h.verbs.handle("gains", zenoh.ZBytes(P.encode({"v": 1, "gains": {"k1": 70000.0}})),
                             zenoh.ZBytes(b"alice"))
    assert ok and P.decode(out)["gains"]["k1"] == 70000.0


def test_results_wake_the_link_at_once_not_at_its_next_poll(h):
    """The loop rings the doorbell after posting a result: with the link's poll stretched to 0.5 s
    every answer still comes within a few cycles (without the doorbell, 20 calls would wait 0.25 s on
    average each)."""
    h.link.poll_s = 0.5
    time.sleep(0.6)  # the link thread is inside a 0.5 s wait now
    worst = 0.0
    for i in range(20):
        t0 = time.monotonic()
        assert h.link.call(SetGains(gains={"k1": 70000.0 + i})).ok
        worst = max(worst, time.monotonic() - t0)
    assert worst < 0.25, f"a result waited {worst:.3f} s for the link's poll"


def test_infeasible_has_numbers_and_force_accepts():
    h = Harness("paper")
    try:
        ok, r = h.req("trajectory", preset="paper-sine")
        assert not ok and r["error"] == "infeasible"
        assert "MPa" in r["message"] and "force" in r["message"]
        ok, r = h.req("trajectory", preset="paper-sine", force=True)
        assert ok and r["forced"] and not r["feasibility"]["ok"]
    finally:
        h.close()


def test_an_infeasible_refusal_says_where_the_check_started():
    """target/comms.py _where_from: a piston beyond the position limit is named as the problem, with
    how to bring it back; one away from 0 is named as the start; one at 0 adds nothing."""
    from hsa_rig.target.comms import _where_from

    beyond = _where_from(-0.1494, 0.14)
    assert "y = -149.4 mm" in beyond and "beyond the position limit of 140 mm" in beyond
    assert "hsa-host home" in beyond
    assert "checked from y = 20.0 mm" in _where_from(0.02, 0.14)
    assert _where_from(0.0002, 0.14) == "" and _where_from(float("nan"), 0.14) == ""
    assert _where_from(None, 0.14) == ""


def test_a_points_trajectory_beyond_the_limit_or_swinging_past_it_is_refused_saying_why(h):
    """A sample beyond the position limit is refused although a 2 ms file ends inside its fade-in
    and would never reach it; a refusal of points names the spline that joins them (0 -> 100 -> 0 mm
    in 0.2 s, then held, swings to about -178 mm between the samples)."""
    ok, r = h.req("trajectory", points={"t": [0.0, 0.002], "x": [0.0, 0.5]})
    assert not ok and r["error"] == "infeasible", r
    first = r["message"].splitlines()[0]
    assert first.endswith("INFEASIBLE: a point lies beyond the position limit: x = 500.0 mm at t = 0.002 s "
                          "> 140 mm") and "feasible\n" not in r["message"], r
    ok, r = h.req("trajectory", points={"t": [0.0, 0.1, 0.2, 1.0], "x": [0.0, 0.1, 0.0, 0.0]})
    assert not ok and r["error"] == "infeasible" and "stroke" in r["message"], r
    assert "a point lies beyond" not in r["message"] and "cubic spline" in r["message"], r
    ok, r = h.req("trajectory", points={"t": [0.0, 0.5, 1.0], "x": [0.0, 0.005, 0.0]})
    assert ok and "spline" not in r["feasibility"]["message"], r


def test_an_endless_sine_is_checked_over_its_fade_in_and_two_periods():
    """The feasibility of a sine is checked over its fade-in and two periods (its peaks repeat),
    not FEAS_HORIZON's 60 s (120 000 samples took 1-3 s of the communication process on this VM):
    the peaks the request reports are those of a 60 s check, to the sampling grid's 1e-4."""
    from hsa_rig.target import comms
    from hsa_rig.target.control.feasibility import check
    from hsa_rig.target.control.trajectory import trajectory_from_dict
    from hsa_rig.target.cycle import effective_fade

    spec = {"type": "sine", "amplitude": "5 mm", "frequency": 0.7, "phase": 0.3, "duration": "inf"}
    h = Harness()
    try:
        ok, r = h.req("trajectory", spec=spec)
        assert ok, r
        feas = r["feasibility"]
        traj = trajectory_from_dict(spec, "spec", None)
        full = check(comms._Horizon(traj, comms.FEAS_HORIZON), h.rig, fade=effective_fade(traj),
                     x0=feas["x0"], rate=2000.0)
    finally:
        h.close()
    assert feas["duration"] <= effective_fade(traj) + 2.0 / 0.7 + 1e-9 and full.duration == comms.FEAS_HORIZON
    for k, v in vars(full).items():
        if k.startswith("peak_"):
            assert math.isclose(feas[k], v, rel_tol=1e-4, abs_tol=1e-9), (k, feas[k], v)


def test_overrun_policy_trips_on_forced_slow_cycles():
    # threshold well above what this VM's own stalls produce in normal scheduling (a 10 ms stall skips
    # ~10 deadlines); 40 forced slow cycles of 2.5 periods produce ~2 misses each
    h = Harness(overrun_window=2000, overrun_max=30)
    slow = {"n": 0}

    def hook(c):
        if slow["n"] > 0:
            slow["n"] -= 1
            time.sleep(0.0025)  # 2.5 periods: the next cycle starts > 1 period late

    h.loop.before_step = hook
    try:
        slow["n"] = 40  # a storm while IDLE is counted, not a fault: the valve is at null already
        assert h.wait(lambda: slow["n"] == 0)
        assert h.cycle.mode == Mode.IDLE and h.loop.missed + h.loop.overruns >= 30
        assert h.link.call(Arm()).ok
        slow["n"] = 1  # one slow cycle: below the policy
        assert h.wait(lambda: slow["n"] == 0)
        time.sleep(0.05)
        assert h.cycle.mode == Mode.ARMED
        slow["n"] = 40
        assert h.wait(lambda: h.cycle.mode == Mode.FAULT)
        assert h.cycle.fault == "overrun" and h.hal.u == 0.0
        # reset and arm again: the storm that tripped it is not held against the new session
        assert h.wait(lambda: slow["n"] == 0)
        assert h.link.call(Reset()).ok
        assert h.link.call(Arm()).ok
        slow["n"] = 1
        assert h.wait(lambda: slow["n"] == 0)
        time.sleep(0.05)
        assert h.cycle.mode == Mode.ARMED, (h.cycle.fault, h.cycle.fault_detail)
        slow["n"] = 40
        assert h.wait(lambda: h.cycle.mode == Mode.FAULT)
        time.sleep(0.02)
        shm = h.link.shm
        b, _, _ = shm.read_rows(max(0, int(shm.words[W.TEL_HEAD]) - 5))
        assert np.all(b[:, STATE] == Mode.FAULT) and np.all(b[:, U] == 0.0)
    finally:
        h.close()


def test_late_cycle_events_count_what_they_stand_for(monkeypatch):
    """target/loop.py LATE_EVENT_CYCLES: a cycle that starts more than a period late is told at
    once; the late cycles after it within ``late_event_cycles`` are counted, and the count (with
    the worst of them) comes in the next such event or, after a quiet gap, in an event of its own.
    Late wakes are injected in the loop's sleep (a stalled vCPU wakes the loop that late), not in
    its step, whose overrun the loop skips deadlines for. The VM's own late cycles (the harness loop
    shares the test's GIL) only add to the counts."""
    h = Harness()
    late = {"n": 0}
    for cls in (rt.Sleeper, rt.WakeableSleeper):
        orig = cls.until

        def until(self, deadline_ns, _orig=orig):
            r = _orig(self, deadline_ns)
            if late["n"] > 0 and r is not False:  # not an early wake by the pipe
                late["n"] -= 1
                time.sleep(0.0025)  # woken 2.5 periods after the deadline
            return True if r is None else r
        monkeypatch.setattr(cls, "until", until)
    h.loop.late_event_cycles = 300
    pat = re.compile(r"(?:cycle \d+ started (\d+) us late)?(?:; )?(?:(\d+) (?:other )?cycles? started more "
                     r"than a period late since cycle -?\d+, the worst (\d+) us)?$")
    try:
        h.events.drain()
        late["n"] = 20
        assert h.wait(lambda: late["n"] == 0)
        k_burst = h.cycle.k
        # past the gate, the burst's count comes: by itself after a quiet gap, or with the next late
        # cycle's event (the VM's own); either event is after the burst
        assert h.wait(lambda: h.loop._late_event_k > k_burst, timeout=5.0)
        time.sleep(0.05)
        texts = [e.text for e in h.events.drain() if "late" in e.text]
        told = counted = 0
        for t in texts:
            m = pat.match(t)
            assert m and (m.group(1) or m.group(2)), texts
            if m.group(1):
                told += 1
                assert int(m.group(1)) > 1000, texts  # more than a period
            if m.group(2):
                counted += int(m.group(2))
                assert int(m.group(3)) > 1000, texts
        # the burst's first told at once and its other 19 counted in a later event (by themselves
        # after the quiet gap, or in the next late cycle's event if the VM made one); or, if a late
        # cycle of the VM's had just been told, all 20 counted
        assert counted >= 19 and told + counted >= 20, texts
        assert h.loop.overruns >= 20 and h.cycle.mode == Mode.IDLE
    finally:
        h.close()


def test_comms_silence_trips_comms_lost_while_armed():
    """The loop watches the comms heartbeat: silence for comms_timeout while ARMED trips comms_lost,
    valve to null; in IDLE it trips nothing. The overrun policy is relaxed (1000 missed in 1000
    cycles), as in the other harness tests that are not about loop timing: a fresh-clone suite run
    saw this VM trip the bench rig's 50 in 1000 while ARMED, before comms_lost."""
    h = Harness(comms_timeout=0.1, overrun_window=1000, overrun_max=1000)
    try:
        h.link._stop.set()  # the link thread stops serving the outbox and beating
        h.link._thread.join(1.0)
        time.sleep(0.3)
        assert h.cycle.mode == Mode.IDLE  # nothing to protect while IDLE
        t0 = time.monotonic()  # the last beat: the loop may trip comms_timeout after it, not before
        h.link.shm.words[W.COMMS_BEAT] += 1
        ok = h.link.shm.inbox.put(pickle.dumps(Envelope(1, Arm())))
        assert ok and h.wait(lambda: h.cycle.mode != Mode.IDLE)
        assert h.wait(lambda: h.cycle.mode == Mode.FAULT, timeout=2.0)
        dt = time.monotonic() - t0
        assert h.cycle.fault == "comms_lost" and h.hal.u == 0.0
        assert 0.1 <= dt < 1.0, dt  # 100 cycles take at least 0.1 s of wall time
    finally:
        h.close()


def test_stop_leaves_valve_at_null_and_idle(h):
    assert h.req("trajectory", preset="exp-40mm-5hz")[0]
    assert h.req("arm")[0] and h.req("start")[0]
    assert h.wait(lambda: h.hal.u != 0.0)
    assert h.link.close() == 0
    assert h.cycle.mode == Mode.IDLE and h.hal.u == 0.0
    shm = h.link.shm
    last = shm.read_rows(int(shm.words[W.TEL_HEAD]) - 1)[0]
    assert last[0, STATE] == Mode.IDLE and last[0, U] == 0.0
    with pytest.raises(Exception, match="answer|taking"):
        h.link.call(Arm(), timeout=0.2)


def test_ring_overflow_is_counted_and_visible(tmp_path):
    shm = Shm.create(f"hsa-test-ring-{id(tmp_path)}", Layout(ring_rows=256, inbox=4096, outbox=4096))
    try:
        for k in range(1000):
            shm.ring[k % 256, 0] = k
            shm.words[W.TEL_HEAD] = k + 1
        block, tail, lost = shm.read_rows(0)
        assert tail == 1000 and lost == 1000 - (256 - 64) and block[0, SEQ] == lost
        assert np.all(np.diff(block[:, SEQ]) == 1)
    finally:
        shm.close()


def test_byte_rings_keep_order_across_the_wrap(tmp_path):
    shm = Shm.create(f"hsa-test-bytes-{id(tmp_path)}", Layout(ring_rows=128, inbox=1000, outbox=1000))
    try:
        box = shm.inbox
        got, sent = [], []
        rng = np.random.default_rng(3)
        for _ in range(500):
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8))
            if box.put(data):
                sent.append(data)
            if rng.random() < 0.5 or not box.put(b""):
                while (r := box.get()) is not None:
                    got.append(r)
            else:
                sent.append(b"")
        while (r := box.get()) is not None:
            got.append(r)
        assert got == sent and len(sent) > 300
        with pytest.raises(ValueError):
            box.put(b"x" * 2000)
    finally:
        shm.close()


def test_publisher_batches_are_contiguous_and_decode(h):
    got, status, events = [], [], []
    pub = Publisher(h.link.shm, h.events, "rig1", got.append, status.append, events.append, h.verbs.status,
                    batch_s=0.02, status_s=0.1)
    pub.start()
    h.req("arm")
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


def test_encoded_block_types():
    block = np.zeros((3, len(P.TELEMETRY_FIELDS)))
    block[:, SEQ] = [7, 8, 9]
    b = P.decode_telemetry(P.encode_telemetry("r", block))
    assert b.seq0 == 7 and all(isinstance(x, int) for x in b.fields["seq"])


def test_stale_regions_of_killed_targets_are_removed_and_live_ones_kept():
    import subprocess
    import sys

    from hsa_rig.target.shm import remove_stale

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its pid exists no more (reuse within this test is vanishingly unlikely)
    rig = f"stale{os.getpid()}"
    layout = Layout(ring_rows=128, inbox=1000, outbox=1000)
    regions = {n: Shm.create(n, layout) for n in
               (f"hsa-{rig}-{dead.pid}", f"hsa-{rig}-{os.getpid()}", f"hsa-{rig}-b-{dead.pid}")}
    paths = {n: r.path for n, r in regions.items()}
    for r in regions.values():
        r.owner = False  # as after a SIGKILL: nobody unlinks
        r.close()
    foreign = paths[f"hsa-{rig}-{os.getpid()}"].with_name(f"hsa-{rig}-{dead.pid + 1_000_000}")
    foreign.write_bytes(b"not ours")  # no magic word: not an hsa-rig region, left alone
    try:
        assert remove_stale(rig) == [paths[f"hsa-{rig}-{dead.pid}"]]
        assert not paths[f"hsa-{rig}-{dead.pid}"].exists()
        assert paths[f"hsa-{rig}-{os.getpid()}"].exists()  # a live pid keeps its region
        assert paths[f"hsa-{rig}-b-{dead.pid}"].exists()  # another rig's (rig id "<rig>-b")
        assert foreign.exists()
    finally:
        for p in [*paths.values(), foreign]:
            p.unlink(missing_ok=True)


def test_a_command_and_an_estop_wake_the_loop_between_two_cycles():
    """The communication side rings the wake pipe after it puts a command in the inbox or raises an
    estop: on a 10 Hz loop (100 ms periods) both are taken within a few milliseconds, not at the
    next cycle (20 calls at the next cycle would wait 50 ms on average each); the command still
    lands between two cycles, and the estop nulls the valve at once. Each call is sent 5 ms after a
    cycle began: by design a command that comes while a step runs, or within ``EARLY_GUARD_NS``
    (0.4 ms) of a deadline, is taken at the slack instead (target/loop.py), and unaligned calls fell
    there now and then (19 of 20 early)."""
    from hsa_rig.drivers.config import load_toml, resolve_preset, rig_from_dict

    raw = load_toml(resolve_preset("rig", "bench"))
    raw["loop"]["rate_hz"] = 10
    hh = Harness(rig=rig_from_dict(raw, "bench@10Hz"), gains="bench", overrun_window=1000, overrun_max=1000)
    try:
        # a stall of 0.3 s was "no cycle for 0.3 s" (3 periods here): loop_died (a suite run beside a
        # CPU-bound process); the link waits 10 periods at least
        assert hh.link.loop_timeout == pytest.approx(1.0)
        time.sleep(0.25)
        worst = 0.0
        for i in range(20):
            k0 = hh.link.seq()
            assert hh.wait(lambda k0=k0: hh.link.seq() != k0, 1.0)
            time.sleep(0.005)
            t0 = time.monotonic()
            res = hh.link.call(SetGains(gains={"k1": 70000.0 + i}))
            worst = max(worst, time.monotonic() - t0)
            assert res.ok
        assert worst < 0.05, f"a command waited {worst:.3f} s for the next cycle"
        assert hh.loop.early >= 20
        v = res.fields["gains_version"]
        k = res.fields["applied_at_seq"]
        b = hh.rows(k + 1, timeout=2.0)
        # between two cycles, as at a boundary (it came 5 ms after row k-1 began: row k-1 has the
        # version before it)
        assert b[k - 1, GV] < v and b[k, GV] == v and b[k, SEQ] == k
        assert hh.link.call(Arm()).ok
        t0 = time.monotonic()
        r = hh.link.estop("test")
        assert r["state"] == "FAULT" and time.monotonic() - t0 < 0.05
        assert hh.cycle.mode == Mode.FAULT and hh.hal.u == 0.0  # nulled at the trip, not the next cycle
    finally:
        hh.close()


def test_loop_keeps_its_period_when_the_wake_pipe_is_gone(h):
    """EOF on the wake pipe (its write end closed): the loop stops watching it and keeps running on
    plain deadlines; commands are still taken, at the slack."""
    fd, h.link._wake = h.link._wake, None
    os.close(fd)
    assert h.wait(lambda: h.loop.wake is None, 1.0)
    k = h.link.seq()
    assert h.wait(lambda: h.link.seq() > k + 100, 2.0)  # still cycling
    assert h.link.call(SetGains(gains={"k1": 71000.0})).ok


@pytest.mark.parametrize("rate_hz", [1000, 2500])
def test_the_loop_moves_the_keep_awake_window_to_each_next_deadline(monkeypatch, rate_hz):
    """With a keep-awake window (target/rtproc.py gives the loop one: drivers/keepawake.py), the loop
    sets it at the end of every period to [next deadline - before, + after], before =
    min(AWAKE_BEFORE_NS, period / 5) and after = min(AWAKE_AFTER_NS, 0.3 period): at 1 kHz 200 and
    300 us, at 2.5 kHz (0.4 ms periods) 80 and 120 us, so the window never spans a whole period. The
    windows seen lie on the period grid, each at most a period ahead of when it was read, and they
    move."""
    from hsa_rig.drivers.config import load_toml, resolve_preset, rig_from_dict
    from hsa_rig.drivers.keepawake import WINDOW, awake_window
    from hsa_rig.target import rtproc
    from hsa_rig.target.loop import AWAKE_AFTER_NS, AWAKE_BEFORE_NS

    window = awake_window()
    real = rtproc.build

    def build(st, hal, shm):
        cycle, loop = real(st, hal, shm)
        loop.awake = window
        return cycle, loop

    monkeypatch.setattr(rtproc, "build", build)  # (RtLink.start_in_thread imports it at the call)
    raw = load_toml(resolve_preset("rig", "bench"))
    raw["loop"]["rate_hz"] = rate_hz
    raw["valve"]["command_delay"] = f"{min(0.4, 500 / rate_hz):g} ms"  # bench's 0.4 ms, under a period
    h = Harness(rig=rig_from_dict(raw, f"bench@{rate_hz}Hz"), overrun_window=1000, overrun_max=1000)
    try:
        assert h.wait(lambda: WINDOW.unpack_from(window, 0)[1] > 0.0)  # the first period has ended
        seen = []
        for _ in range(40):
            a, b = WINDOW.unpack_from(window, 0)
            seen.append((time.monotonic(), a, b))
            time.sleep(0.0037)
    finally:
        h.close()
    period_ns = round(1e9 / rate_hz)
    before_ns, after_ns = min(AWAKE_BEFORE_NS, period_ns // 5), min(AWAKE_AFTER_NS, period_ns * 3 // 10)
    assert (before_ns, after_ns) == ((200_000, 300_000) if rate_hz == 1000 else (80_000, 120_000))
    before, after = before_ns * 1e-9, after_ns * 1e-9
    period = period_ns * 1e-9
    deadlines = []
    for now, a, b in seen:
        assert b - a == pytest.approx(before + after, abs=1e-9)
        d = a + before
        assert d <= now + period + 1e-4, (d - now)  # never more than the next deadline ahead
        deadlines.append(d)
    steps = np.diff(deadlines) / period
    assert np.all(np.abs(steps - np.round(steps)) < 1e-3), steps  # on the grid of the period
    assert len(set(deadlines)) > 30  # it moves


def test_the_loop_watch_counts_only_the_time_its_observer_was_awake():
    """LoopWatch (target/rtlink.py): passes every 5 ms over a counter that stands still reach the
    timeout after 0.3 s; one pass that comes 1 s late (the observer stalled with the loop) counts
    the cap only, and a counter that moves clears the count; an observer whose passes are slow all
    along counts them in full after its first."""
    from hsa_rig.target.rtlink import LoopWatch

    w = LoopWatch(beat=7, now=100.0, timeout=0.3, cap=0.05)
    dead = [w.observe(7, 100.0 + 0.005 * i) for i in range(1, 61)]  # 0.30 s of passes
    assert not any(dead) and w.silent == pytest.approx(0.3)
    assert w.observe(7, 100.305)  # past 0.3 s of watched silence: dead
    w = LoopWatch(beat=7, now=100.0, timeout=0.3, cap=0.05)
    assert not w.observe(7, 101.0) and w.silent == pytest.approx(0.05)  # a 1 s stall of its own
    assert not w.observe(8, 101.005) and w.silent == 0.0  # the loop ran
    assert not w.observe(8, 100.0)  # a clock read out of order counts nothing
    assert w.silent == 0.0
    # an observer slow all along (passes 150 ms apart, its GIL contended): the cap follows its usual
    # interval, and a loop that stopped is found after 0.45 s, not after 0.3 / 0.05 passes (0.9 s)
    w = LoopWatch(beat=7, now=100.0, timeout=0.3, cap=0.05)
    t, found = 100.0, None
    for _ in range(20):
        t += 0.15
        if w.observe(7, t):
            found = t - 100.0
            break
    assert found == pytest.approx(0.45)
    # ... and a stall of its own still counts little once its passes are quick again
    w = LoopWatch(beat=7, now=100.0, timeout=0.3, cap=0.05)
    for i in range(1, 9):
        w.observe(i, 100.0 + 0.005 * i)  # the loop runs: 8 quick passes
    assert not w.observe(8, 100.04 + 0.8) and w.silent == pytest.approx(0.05)
