"""CanBackend on python-can's in-process ``virtual`` bus, against I/O nodes scripted by the test:
every classification of a frame (good, missing, late, out of sequence, out of range, malformed), the
D/A command (clamp, 1 mV, non-finite -> 0 V, null), the HAL errors (EMCY, bus-off, lost heartbeat,
closed bus) and the stale-reading fault through the real Cycle and Safety.

The rig runs at 20 Hz here so the deadline (40 ms) leaves the scripted node thread plenty of time
under the GIL; the 1 kHz timing is the job of tests/integration/test_can_*.py and bench/bench_can.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
import uuid

import can
import cycles
import numpy as np
import pytest
from canvirtual import VirtualCanRig  # tests/canvirtual.py
from hsa_rig.drivers.can import codec as C
from hsa_rig.drivers.can.backend import CanBackend
from hsa_rig.drivers.can.codec import RigCodec
from hsa_rig.drivers.config import ConfigError, load_rig, load_toml, resolve_preset, rig_from_dict
from hsa_rig.drivers.hal import HAL, HALError, VirtualClock
from hsa_rig.target.control import make_controller
from hsa_rig.target.control.trajectory import load_trajectory
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.safety import Safety

DEADLINE = 0.04


def slow_rig():
    raw = load_toml(resolve_preset("rig", "bench"))
    raw["loop"]["rate_hz"] = 20
    return rig_from_dict(raw, "bench@20Hz")


class Node:
    """A scripted I/O node on a virtual channel: ``script(sync) -> [(id, data, delay_s)]``."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.codec = RigCodec()
        self.script = self.good
        self.commands: list[C.Command] = []
        self.sent = 0  # frames sent (the delayed ones when their timer fired)
        self.ctr = 0
        self.stop = False
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def good(self, sync: int, y: float = 0.01, pl: float = 1e6, ps: float = 28e6) -> list:
        self.ctr += 1
        c = self.codec
        return [(c.pos_id, c.encode_position(y, sync, 0, self.ctr), 0.0),
                (c.pres_id, c.encode_pressure(pl, ps, sync, 0, self.ctr), 0.0)]

    def send(self, arb_id: int, data: bytes, **kw) -> None:
        self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False, **kw))
        self.sent += 1

    def _run(self) -> None:
        while not self.stop:
            m = self.bus.recv(0.01)
            if m is None:
                continue
            if m.arbitration_id == C.SYNC_ID:
                for arb_id, data, delay in self.script(m.data[0]):
                    if delay:
                        threading.Timer(delay, self.send, (arb_id, data)).start()
                    else:
                        self.send(arb_id, data)
            elif m.arbitration_id == self.codec.cmd_id:
                self.commands.append(self.codec.decode_command(m.data))

    def close(self) -> None:
        self.stop = True
        self.t.join(2)
        self.bus.shutdown()


@contextlib.contextmanager
def open_rig_node(wait: str = "block", **options):
    """(rig, scripted node, backend) on a fresh virtual channel; ``wait``: the backend's ``[can]
    wait``; ``options``: python-can's."""
    ch = f"hsa-{uuid.uuid4().hex[:8]}"
    rig = slow_rig()
    node = Node(ch)
    be = CanBackend(rig, {"interface": "virtual", "channel": ch, "deadline": DEADLINE, "wait": wait,
                          "options": options})
    try:
        yield rig, node, be
    finally:
        be.close()
        node.close()


@pytest.fixture(params=["block", "spin"])
def rig_node(request):
    """Both ways a read waits for its frames ([can] wait): sleeping in the bus's receive, polling it."""
    with open_rig_node(request.param) as rn:
        assert rn[2].stats.extra["wait"] == request.param
        yield rn


def test_is_a_hal_and_reads_good_frames(rig_node) -> None:
    rig, node, be = rig_node
    assert isinstance(be, HAL)
    r = be.read(0.0)
    assert r.ok and r.fault is None
    assert (r.position, r.p_load, r.p_supply) == pytest.approx((0.01, 1e6, 28e6))
    x = be.stats.as_dict()
    assert x["frames"] == 2 and x["missing"] == 0 and x["latency_us"]["n"] == 1
    assert 0 < x["latency_us"]["p50"] < DEADLINE * 1e6


def test_missing_then_late(rig_node) -> None:
    rig, node, be = rig_node
    be.read(0.0)  # one good reading: values to hold
    # (the answers come 100 ms after the deadline: a read that took them after a stall of this
    # process would find them in the socket, stamped late, and call them late, not missing)
    node.script = lambda s: [(i, d, DEADLINE + 0.1) for i, d, _ in node.good(s, y=0.02)]
    n = node.sent
    t0 = time.perf_counter()
    r = be.read(0.05)
    assert time.perf_counter() - t0 >= DEADLINE * 0.9  # waited for the deadline
    assert not r.ok and "missing" in r.fault and r.position == pytest.approx(0.01)  # last good held
    assert be.stats.extra["missing"] == 2 and be.stats.bad_reads == 1
    end = time.monotonic() + 2.0  # the late answers are out (their timers fire 100 ms after the
    while node.sent < n + 2 and time.monotonic() < end:  # deadline; later on a loaded machine)
        time.sleep(0.005)
    assert node.sent >= n + 2
    node.script = node.good
    r = be.read(0.1)  # the late answers of the previous SYNC arrive first, then this one's
    assert r.ok
    assert be.stats.extra["late"] == 2 and be.stats.extra["out_of_sequence"] == 0


def test_frozen_node_is_out_of_sequence(rig_node) -> None:
    rig, node, be = rig_node
    frames = node.good(1)
    node.script = lambda s: [(i, d, 0.0) for i, d, _ in frames]  # the same bytes every time
    be.read(0.0)  # SYNC 1: accepted
    r = be.read(0.05)
    assert not r.ok and "out of sequence" in r.fault
    assert be.stats.extra["out_of_sequence"] == 2


def test_repeated_rolling_counter_is_refused(rig_node) -> None:
    rig, node, be = rig_node
    c = node.codec
    node.script = lambda s: [(c.pos_id, c.encode_position(0.0, s, 0, 7), 0.0),
                             (c.pres_id, c.encode_pressure(0.0, 2e7, s, 0, 7), 0.0)]
    assert be.read(0.0).ok
    r = be.read(0.05)  # right SYNC echo, same counter: a node that does not update its buffer
    assert not r.ok and "rolling counter" in r.fault


@pytest.mark.parametrize("kind", ["value", "status"])
def test_out_of_range(rig_node, kind: str) -> None:
    rig, node, be = rig_node
    c = node.codec
    if kind == "value":  # 250 mm is representable in the frame but beyond the rig's 200 mm sensor
        node.script = lambda s: node.good(s, y=0.25)
    else:
        node.script = lambda s: [(c.pos_id, c.encode_position(0.0, s, C.STATUS_OVER_RANGE, s), 0.0),
                                 node.good(s)[1]]
    r = be.read(0.0)
    assert not r.ok and be.stats.extra["out_of_range"] == 1
    assert ("outside the converter range" if kind == "value" else "A/D status 1") in r.fault


def test_malformed(rig_node) -> None:
    rig, node, be = rig_node

    def script(s):
        (i, d, _), pres = node.good(s)
        return [(i, d[:7] + bytes(((d[7] + 1) & 0xFF,)), 0.0), pres]

    node.script = script
    r = be.read(0.0)
    assert not r.ok and "CRC" in r.fault and be.stats.extra["malformed"] == 1


def test_write_quantises_clamps_and_nulls(rig_node) -> None:
    rig, node, be = rig_node
    be.read(0.0)
    assert be.write(1.23456, 0.0) == pytest.approx(1.235)
    assert be.write(25.0, 0.0) == rig.valve.u_max
    assert be.write(math.nan, 0.0) == 0.0
    be.null()
    time.sleep(0.1)
    cmds = node.commands
    assert [round(c.u, 3) for c in cmds] == [1.235, 10.0, 0.0, 0.0]
    assert [c.mode for c in cmds] == [C.MODE_CLOSED_LOOP, C.MODE_CLOSED_LOOP, C.MODE_CLOSED_LOOP, C.MODE_NULL]
    assert all(c.sync == 1 for c in cmds)  # the SYNC of the cycle that computed them
    assert len({c.counter for c in cmds}) == 4
    assert be.stats.clamped_writes == 1 and be.stats.nonfinite_writes == 1


@pytest.mark.parametrize("echoes", [True, False])
def test_a_command_s_own_echo_is_taken_at_the_write(echoes: bool) -> None:
    """On a bus that hands our own frames back (udp_multicast always; here the virtual bus with
    receive_own_messages), the write takes the echo of its command, and handles what came before it
    (a heartbeat here), so the next read does not spend its deadline on them. Without echoes the
    write leaves the bus alone."""
    with open_rig_node(receive_own_messages=echoes) as (_rig, node, be):
        assert be._echoes is echoes
        assert be.read(0.0).ok
        time.sleep(0.02)  # the node's answers are in; drain the read's own SYNC echo, if any
        while be.bus.recv(0.0) is not None:
            pass
        c = node.codec
        node.send(c.hb_id["valve"], c.encode_heartbeat("valve", C.NMT_OPERATIONAL, applied=1.5))
        time.sleep(0.02)
        rx = be.stats.extra["rx"]
        be.write(1.0, 0.0)
        left = []
        while (m := be.bus.recv(0.0)) is not None:
            left.append(m.arbitration_id)
        if echoes:
            assert left == [] and be.stats.extra["rx"] == rx + 2  # the heartbeat, then the echo
            assert be.stats.extra["da_applied"] == pytest.approx(1.5)
        else:
            assert left == [c.hb_id["valve"]] and be.stats.extra["rx"] == rx


def test_an_answer_after_the_deadline_taken_at_the_write_is_late() -> None:
    """An answer to this read's SYNC that misses the deadline but comes before the write is
    received with the command's echo: it is late (and was missing), never a good frame."""
    with open_rig_node(receive_own_messages=True) as (_rig, node, be):
        assert be.read(0.0).ok
        be.write(0.0, 0.0)
        frames = be.stats.extra["frames"]
        node.script = lambda s: [(i, d, DEADLINE + 0.01) for i, d, _ in node.good(s)]
        r = be.read(0.05)
        assert not r.ok and be.stats.extra["missing"] == 2
        time.sleep(0.03)  # both answers are in now, after the deadline
        be.write(0.0, 0.05)
        x = be.stats.extra
        assert x["late"] == 2 and x["frames"] == frames and x["out_of_sequence"] == 0, x


class _StallingBus:
    """A bus whose next receive stands for a stall of the reading process: it sleeps ``stall`` s,
    past the read's deadline, and returns nothing; then the bus behaves as before."""

    def __init__(self, bus) -> None:
        self.bus, self.stall = bus, 0.0

    def recv(self, timeout=None):
        if self.stall:
            time.sleep(self.stall)
            self.stall = 0.0
            return None
        return self.bus.recv(timeout)

    def __getattr__(self, name):
        return getattr(self.bus, name)


@pytest.mark.parametrize("answer_after", [0.0, DEADLINE + 0.01])
def test_a_frame_stamped_in_time_but_taken_after_the_deadline(rig_node, answer_after: float) -> None:
    """The reading process stalls through the whole window (its receive returns only after the
    deadline). Answers already in the socket then are judged by their arrival stamp: in time ->
    a good reading, counted ``drained``; stamped after the deadline -> late, not ok."""
    rig, node, be = rig_node
    assert be.read(0.0).ok
    frames = be.stats.extra["frames"]
    be.bus = stalling = _StallingBus(be.bus)
    node.script = lambda s: [(i, d, answer_after) for i, d, _ in node.good(s, y=0.02)]
    stalling.stall = DEADLINE + 0.1  # the answers (due at 0 or 10 ms after the deadline) are in by then
    r = be.read(0.05)
    x = be.stats.extra
    if answer_after == 0.0:
        assert r.ok and r.position == pytest.approx(0.02) and x["drained"] == 1, (r, x)
        assert be.stats.as_dict()["latency_us"]["max"] > DEADLINE * 1e6  # when it was taken
    else:
        assert not r.ok and x["drained"] == 0 and "late" in r.fault, (r, x)
        assert x["late"] == 2 and x["frames"] == frames


def test_no_drain_on_a_virtual_clock() -> None:
    """On a test's VirtualClock the deadline is the clock's own: no arrival stamps are consulted
    (tests/test_can_backend.py's virtual-time runs must not depend on the machine's timing)."""
    with open_rig_node() as (_rig, node, be):
        clock = VirtualClock()
        be.configure(clock)
        be.bus = stalling = _StallingBus(be.bus)
        stalling.stall = 0.01
        r = be.read(0.0)  # the stalled receive returned nothing: the read ends without a drain
        assert not r.ok and "missing" in r.fault and be.stats.extra["drained"] == 0, r


def test_hal_errors(rig_node) -> None:
    rig, node, be = rig_node
    c = node.codec
    node.send(c.hb_id["valve"], c.encode_heartbeat("valve", applied=0.5))
    be.read(0.0)
    assert be.stats.extra["da_applied"] == pytest.approx(0.5)
    node.send(c.emcy_id["valve"], c.encode_emcy("valve", C.EMCY_RPDO_TIMEOUT))
    node.script = lambda s: []
    with pytest.raises(HALError, match="D/A node EMCY 0x8250"):
        be.read(0.05)
    # heartbeat of the D/A gone for 4 periods (4 x 50 ms)
    time.sleep(0.25)
    with pytest.raises(HALError, match="heartbeat lost"):
        be.read(0.1)


class _SteppingClock:
    """A clock that moves 50 ms at every look: from SYNC to the first look the deadline has passed."""

    def __init__(self) -> None:
        self.t, self.calls = 50.0, 0

    def now(self) -> float:
        self.calls += 1
        self.t += 0.05
        return self.t


def test_deadline_and_heartbeat_are_on_the_configured_clock(rig_node) -> None:
    """The frame deadline and the D/A heartbeat timeout are measured on the clock given to
    configure, not on the machine's: on a clock that is 50 ms on at its first look after SYNC, the
    answers of a node that replies at once are missing at the 40 ms deadline (and late at the
    next SYNC); a heartbeat 4 periods old on that clock is lost without any real time passing."""
    rig, node, be = rig_node
    clock = _SteppingClock()
    be.configure(clock)
    r = be.read(0.0)
    assert not r.ok and "missing at the 40000 us deadline" in r.fault
    assert clock.calls == 2 and be.stats.extra["missing"] == 2
    time.sleep(0.05)  # the answers are on the bus now
    vc = VirtualClock(100.0)
    be.configure(vc)
    node.script = node.good
    c = node.codec
    node.send(c.hb_id["valve"], c.encode_heartbeat("valve", applied=0.0))
    assert be.read(0.05).ok and be.stats.extra["heartbeats"]["valve"] == C.NMT_OPERATIONAL
    vc.advance(4 * 0.05 - 1e-3)  # just inside 4 heartbeat periods on the backend's clock
    assert be.read(0.1).ok
    vc.advance(2e-3)
    with pytest.raises(HALError, match="heartbeat lost for 201 ms"):
        be.read(0.15)


def test_activate_refused_by_a_stopped_da_node(rig_node) -> None:
    """activate (on arm) refuses while the D/A heartbeat reports it not operational, nulling the
    valve; once it is, commands go out in mode ClosedLoop from the first write on, 0 V included;
    deactivate -> Null, and 0 V stays Null."""
    rig, node, be = rig_node
    c = node.codec
    node.send(c.hb_id["valve"], c.encode_heartbeat("valve", C.NMT_STOPPED))
    be.read(0.0)
    with pytest.raises(HALError, match="D/A node is not operational"):
        be.activate()
    node.send(c.hb_id["valve"], c.encode_heartbeat("valve", C.NMT_OPERATIONAL))
    be.read(0.05)
    be.activate()
    be.write(0.0, 0.05)
    be.deactivate()
    be.write(0.0, 0.05)
    time.sleep(0.1)
    assert [(cm.u, cm.mode) for cm in node.commands] == [
        (0.0, C.MODE_NULL),  # the refused activate nulled the valve
        (0.0, C.MODE_CLOSED_LOOP), (0.0, C.MODE_NULL), (0.0, C.MODE_NULL)]


def test_bus_off_error_frame(rig_node) -> None:
    rig, node, be = rig_node
    node.script = lambda s: []
    node.bus.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)))
    with pytest.raises(HALError, match="bus-off"):
        be.read(0.0)


def test_closed_bus_is_a_hal_error(rig_node) -> None:
    rig, node, be = rig_node
    be.bus.shutdown()  # what an interface that vanished looks like to python-can
    with pytest.raises(HALError, match="sending SYNC failed"):
        be.read(0.0)


def test_cannot_open_bus_names_it() -> None:
    with pytest.raises(HALError, match="cannot open CAN bus nosuchinterface:x"):
        CanBackend(slow_rig(), {"interface": "nosuchinterface", "channel": "x"})
    with pytest.raises(ConfigError, match="deadline"):
        CanBackend(slow_rig(), {"interface": "virtual", "channel": "x", "deadline": "60 ms"})


def test_stale_readings_trip_the_cycle_at_stale_max(rig_node) -> None:
    """Through the real Cycle: rig.loop.stale_max (5) bad readings in a row -> FAULT stale_sensor in
    that very cycle, valve command 0 V mode Null on the bus; reset recovers once the node answers."""
    rig, node, be = rig_node
    cyc = Cycle(be, make_controller("astsmc", rig, "bench", rig.dt), Safety(rig), rig.dt)
    cyc.step()
    cycles.arm(cyc)
    for _ in range(3):
        cyc.step()
    assert cyc.mode == Mode.ARMED
    node.script = lambda s: []
    n = 0
    while cyc.mode != Mode.FAULT:
        cyc.step()
        n += 1
        assert n <= 10
    assert n == int(rig.loop.stale_max) == 5 and cyc.fault == "stale_sensor"
    time.sleep(0.1)
    assert node.commands[-1].u == 0.0 and node.commands[-1].mode == C.MODE_NULL
    node.script = node.good
    cyc.step()  # a valid reading again: reset refuses while the cause persists (target/cycle.py)
    cycles.reset(cyc)
    cyc.step()
    cycles.arm(cyc)
    cyc.step()
    assert cyc.mode == Mode.ARMED


def _run_experiment(hal, rig, step_hook=None) -> np.ndarray:
    """ASTSMC on exp-40mm-5hz through the real Cycle; returns the tracking error after the fade-in."""
    traj = load_trajectory("exp-40mm-5hz")
    c = Cycle(hal, make_controller("astsmc", rig, "bench", rig.dt), Safety(rig), rig.dt)
    step = step_hook or (lambda: c.step())

    def one():
        step(c)

    for _ in range(50):
        one()
    cycles.arm(c)
    for _ in range(200):
        one()
    cycles.start(c, traj)
    es = []
    while c.mode == Mode.RUNNING:
        one()
        es.append(c._ref.x - c._last.position)
    assert c.fault is None, c.fault_detail
    return np.asarray(es[500:])


def test_can_path_in_virtual_time_matches_sim() -> None:
    """The whole CAN path (SYNC, codec, 1 um / 10 kPa / 1 mV frames, counters and CRC, the backend's
    checks, the emulator's plant, sensor model and D/A) on a clock the test owns (tests/canvirtual.py:
    a VirtualClock given to the backend with ``configure``, the emulator handling each frame at that
    clock's time): no transport delay, no jitter, no missed frame, and no dependence on machine load.
    The indices then equal the sim backend's (same rig, gains, trajectory, seed) within 10 %; the
    remaining difference is the 1 mV command LSB (the sim's D/A has 0.3 mV). What real time adds on
    top (transport delay, loop jitter, missed frames) is measured by tests/integration/test_can_e2e.py
    and bench/bench_can.py."""
    from hsa_rig.drivers.sim.backend import SimBackend

    # no transport delay on this clock: compare with the sim backend without its command_delay
    bench = load_rig("bench")
    rig = dataclasses.replace(bench, valve=dataclasses.replace(bench.valve, command_delay=0.0))
    sim = _run_experiment(SimBackend(rig, seed=0), rig, lambda c: c.step())
    vr = VirtualCanRig(rig, seed=0, clock=VirtualClock(1000.0))
    be = vr.backend

    def step(c):
        c.step()
        vr.clock.set(1000.0 + c.t)

    try:
        can_e = _run_experiment(be, rig, step)
    finally:
        vr.close()
    for name, f in (("Me", lambda e: np.max(np.abs(e))), ("mu_e", lambda e: np.mean(np.abs(e))),
                    ("sigma_e", np.std)):
        a, b = f(can_e), f(sim)
        assert abs(a - b) <= 0.10 * b, f"{name}: CAN {a * 1e3:.4f} mm vs sim {b * 1e3:.4f} mm"
    x = be.stats.extra
    assert be.stats.bad_reads == 0 and x["missing"] == 0 and x["frames"] == 2 * be.stats.reads > 2 * 2000


def test_latency_percentiles_from_the_histogram_match_a_sort() -> None:
    """CanStats keeps a 1 us histogram of the last LATENCY_RING latencies (O(1) per reading); its
    p50/p99/max are the upper edge of the bin (within 1 us above the sorted order statistic), exact
    beyond the deadline (overflow bin), and old values leave the window."""
    from hsa_rig.drivers.can.backend import LATENCY_RING, CanStats

    st = CanStats(500e-6)
    assert st.as_dict()["latency_us"] == {"n": 0, "p50": None, "p99": None, "max": None}
    rng = np.random.default_rng(3)
    first = rng.uniform(600e-6, 900e-6, LATENCY_RING)  # all beyond the deadline: overflow bin only
    for x in first.tolist():
        st.record(x)
    d = st.as_dict()["latency_us"]
    s = np.sort(first) * 1e6
    assert d == {"n": LATENCY_RING, "p50": s[LATENCY_RING // 2], "p99": s[int(LATENCY_RING * 0.99)],
                 "max": s[-1]}
    second = rng.lognormal(np.log(150e-6), 0.4, LATENCY_RING + 123)  # overwrites all of ``first``
    second[::500] = 0.75e-3  # 0.2 % beyond the deadline
    for x in second.tolist():
        st.record(x)
    win = np.sort(second[-LATENCY_RING:]) * 1e6
    d = st.as_dict()["latency_us"]
    assert d["n"] == LATENCY_RING and d["max"] == win[-1]
    assert int(np.frombuffer(st.window.counts, dtype=np.int64).sum()) == LATENCY_RING
    for k, i in (("p50", LATENCY_RING // 2), ("p99", int(LATENCY_RING * 0.99))):
        assert win[i] <= d[k] <= win[i] + 1.0, (k, d[k], win[i])
    assert sorted(st.latencies()) == sorted(second[-LATENCY_RING:].tolist())
    third = rng.uniform(100e-6, 400e-6, LATENCY_RING)  # nothing beyond the deadline any more
    for x in third.tolist():
        st.record(x)
    win = np.sort(third) * 1e6
    d = st.as_dict()["latency_us"]
    assert st.window.overflow == 0 and d["n"] == LATENCY_RING
    for k, i in (("p50", LATENCY_RING // 2), ("p99", int(LATENCY_RING * 0.99)), ("max", LATENCY_RING - 1)):
        assert win[i] <= d[k] <= win[i] + 1.0, (k, d[k], win[i])
