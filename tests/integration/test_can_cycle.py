"""CanBackend + target.cycle.Cycle in this process, ``hsa-rig-emulator`` as a separate process, on a
real python-can bus in a private network namespace (tests/canenv.py): udp_multicast always, SocketCAN
vcan0 where the kernel has it (skipped here; HSA_REQUIRE_CAN=1 makes a missing udp path a failure).

The cycle runs at 1 kHz in the target's own loop (target/loop.py) in a thread of this process, with the bench
rig's own safety settings: stale_max = 5. Stated fault behaviour checked per injected fault:
``stale_sensor`` trips in the very cycle of the 5th bad reading in a row (stale_max), the bad
readings carry the fault's own reason, the D/A node then reports 0 V in its heartbeat, and after the
injection ends a reset and arm recover.

This VM stalls processes for up to ~10 ms now and then (cyclictest at SCHED_FIFO 90 sees it), which
can trip stale_sensor before a fault is injected. Such a trip is reset and the arm retried (8 tries,
as before the retry budgets, and more within the test's budget canenv.STALL_RETRY_S on evidence of
a stall, :meth:`Runner.stalled`; listed in the assertion message); it is never taken for the
injected fault, because the injected run of bad readings must begin after the signal.

The emulator's plant runs on wall time, so the loop's timing jitter is real physics here (a late
SYNC is a longer plant step than the controller assumes): these tests use the real RT loop, not a
Python spin loop, for that reason.
"""

from __future__ import annotations

import os
import signal
import time

import canenv
import cycles
import numpy as np
import pytest
from hsa_rig.drivers.can import codec as C
from hsa_rig.drivers.can.backend import CanBackend
from hsa_rig.drivers.config import load_rig, load_toml, resolve_preset, rig_from_dict
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.target import rt
from hsa_rig.target.commands import Arm, Disarm, Reset, SetTrajectory, Start, Stop
from hsa_rig.target.control import make_controller
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.safety import Safety
from rtharness import Harness, pin_other_threads, wait_loop

pytestmark = [pytest.mark.integration, pytest.mark.can]

EMU = str(canenv.VENV_BIN / "hsa-rig-emulator")
# Real I/O nodes answer a SYNC in microseconds; the emulator plays them at SCHED_FIFO so that the
# test measures the bus and the backend, not the VM's scheduler.
EMU_PRIORITY = 70
# PID, not ASTSMC: these tests are about the bus, the backend and the faults, not control quality,
# and the bench ASTSMC gains (tuned on the sim's zero-delay loop) chatter with the CAN loop's
# 0.3-0.5 ms command delay and timing jitter on this VM (see test_can_e2e.py for that comparison).
CTRL = "pid"
STATE = FIELD_INDEX["state"]


transport = canenv.transport_fixture("udp_multicast", "socketcan")


def bench_rig(stale_max: int | None = None):
    """The bench rig, with ``stale_max`` if given."""
    raw = load_toml(resolve_preset("rig", "bench"))
    if stale_max is not None:
        raw["loop"]["stale_max"] = stale_max
    return rig_from_dict(raw, f"bench (stale_max {raw['loop']['stale_max']})")


class Runner:
    """The target's own loop (target/loop.py: absolute deadlines, on the shared memory of
    target/shm.py, driven through target/rtlink.py as the daemon does) in a thread of this process at
    SCHED_FIFO 80, pinned where permitted, stepping a Cycle on a CanBackend; the emulator in its
    process. Every read is logged as (cycle k, ok, fault) and the state of every cycle comes from the
    telemetry ring. The overrun policy is relaxed to 900 missed in 1000 cycles: the loop's timing is
    measured in bench/bench_can.py, not asserted here."""

    # The loop shares this process's GIL with the test's threads (the daemon's real-time process has
    # no other thread): the RtLink thread, this thread's polling, the emulator's output reader. A
    # loop whose A/D frame is in waits for whichever holds the GIL, and on this VM the hand-over
    # itself (a futex wake across vCPUs) costs tens of us of the 500 us read deadline. So the others
    # wake rarely (POLL_S, LINK_POLL_S). (The Harness freezes the collector, as the real-time process
    # does: a full collection of the test process's heap held the GIL 16 ms.)
    POLL_S = 0.02
    LINK_POLL_S = 0.05

    def __init__(self, tr: canenv.Transport, emu_args: list[str], stale_max: int | None = None) -> None:
        self.tr = tr
        self.rig = bench_rig(stale_max)
        self.emu = tr.popen([EMU, "--config", tr.write_config(), "--status-period", "1",
                             "--priority", str(EMU_PRIORITY), *emu_args])
        canenv.wait_for_line(self.emu, "emulator ready", 15)
        with tr.inside():
            self.be = CanBackend(self.rig, tr.can_cfg())
        self.reads: list[tuple[int, bool, str | None]] = []
        read = self.be.read
        holder: dict = {}

        def logged_read(t: float):
            r = read(t)
            c = holder.get("cycle")
            if c is not None:  # (the loop's first cycles run while the harness is being built)
                self.reads.append((c.k, r.ok, r.fault))
            return r

        self.be.read = logged_read
        self.h = Harness(rig=self.rig, controller=CTRL, hal=self.be, priority=80, cpu=rt.default_cpu(),
                         overrun_window=1000, overrun_max=900)
        self.cycle = holder["cycle"] = self.h.cycle
        self.link = self.h.link
        # the test's threads wait on the loop's CPU, not beside the emulator (tests/rtharness.py;
        # only when the loop is real-time: a loop at normal priority would share its CPU with them)
        tid = self.link.proc.t.native_id
        self._unpin = pin_other_threads(
            rt.default_cpu() if os.sched_getscheduler(tid) == os.SCHED_FIFO else None, tid)
        self.link.poll_s = self.LINK_POLL_S  # its comms heartbeat stays far inside comms_timeout (0.5 s)
        self.spurious: list[str] = []  # attempts set aside, and why
        self.deadline = time.monotonic() + canenv.STALL_RETRY_S  # one retry budget for the whole test

    def state(self, k: int) -> int:
        return self.h.state(k)

    def wait(self, pred, timeout: float) -> bool:
        """``pred(cycle)`` within ``timeout`` s of the loop's own time (tests/rtharness.py wait_loop)."""
        return wait_loop(lambda: pred(self.cycle), timeout, lambda: self.cycle.k, self.rig.dt, self.POLL_S)

    def mark(self) -> tuple:
        """Where a search for a stall's evidence begins: (cycle, the emulator's status mark)."""
        return self.cycle.k, canenv.emulator_stalls(self.emu.lines)

    def stalled(self, mark: tuple, tracking=None, tripped: bool = False) -> str | None:
        """Evidence that this VM stalled a process since ``mark``, independent of the readings: a
        cycle more than canenv.STALL_US late in the telemetry, or the emulator's own stall marks,
        enough to account for half of the bad readings since ``mark`` (canenv.emulator_marks); None
        if none. For a tracking miss, ``tracking`` holds the telemetry rows under control, and the
        evidence must lie near the largest error in them, or for a trip of the control's detectors
        (``tripped``) near the trip (canenv.tracking_stall)."""
        if tracking is not None:
            e = tracking[:, FIELD_INDEX["e"]]
            return canenv.tracking_stall(tracking[:, FIELD_INDEX["lateness_us"]], np.isfinite(e), np.abs(e),
                                         tripped)
        k0, emu = mark
        k1 = self.cycle.k
        rows = self.link.shm.read_rows(k0, max_rows=max(0, k1 - k0))[0]
        bad = sum(not ok for k, ok, _ in self.reads if k0 <= k <= k1)
        return canenv.stall_found(rows[:, FIELD_INDEX["lateness_us"]], None,
                                  canenv.emulator_marks_since(self.emu, emu), bad)

    def arm(self, hold: float = 0.3) -> None:
        """From any state, arm and hold ARMED for ``hold`` s of loop time. A failed attempt (no valid
        reading, arm refused, a trip in the hold) is taken again: 8 tries in all, as before this
        test had a budget, and more while the test's budget (``deadline``, canenv.STALL_RETRY_S)
        lasts when :meth:`stalled` finds a stall in the attempt."""
        tries = canenv.Retries(8, self.deadline)
        for _attempt in tries:
            m = self.mark()
            if self.cycle.mode == Mode.RUNNING:
                self.link.call(Stop())
                self.wait(lambda c: c.mode != Mode.RUNNING, 3.0)
            if self.cycle.mode == Mode.FAULT:
                self.spurious.append(f"{self.cycle.fault}: {self.cycle.fault_detail}")
                res = self.link.call(Reset())
                if not res.ok:
                    self.spurious.append(f"reset refused: {res.code}: {res.message}")
            elif self.cycle.mode == Mode.ARMED:
                self.link.call(Disarm())  # arm is taken from IDLE only
            if self.wait(lambda c: c._last.ok, 1.0):
                res = self.link.call(Arm())
                if res.ok and not self.wait(lambda c: c.mode == Mode.FAULT, hold):
                    return
                if not res.ok:
                    self.spurious.append(f"arm refused: {res.code}: {res.message}")
            else:
                self.spurious.append("no valid reading within 1 s")
            # (8 tries without evidence, as this test took before it had a budget)
            if not tries.more(tries.within_count() or self.stalled(m) is not None):
                if self.cycle.mode == Mode.FAULT:  # the trip that ended the last hold
                    self.spurious.append(f"{self.cycle.fault}: {self.cycle.fault_detail}")
                raise AssertionError(
                    f"could not hold ARMED in {tries}; set aside: {self.spurious[-8:]}; "
                    f"the emulator's last lines: {[ln.strip() for ln in self.emu.lines[-3:]]}")

    def close(self) -> str:
        self._unpin()
        self.h.close()
        return self.tr.stop(self.emu)


def _sim_errors(rig, traj) -> np.ndarray:
    """The same controller and reference on the sim backend (virtual clock): |e| while RUNNING."""
    from hsa_rig.drivers.sim.backend import SimBackend

    c = Cycle(SimBackend(rig, seed=0), make_controller(CTRL, rig, "bench", rig.dt), Safety(rig), rig.dt)
    c.step()
    cycles.arm(c)
    for _ in range(300):
        c.step()
    cycles.start(c, traj)
    es = []
    while c.mode == Mode.RUNNING:
        es.append(abs(c.step()[FIELD_INDEX["e"]]))
    return np.asarray(es)


def test_closed_loop_over_can(transport):
    """ARMED hold, then a 1 s 20 mm / 2 Hz sine through CAN: the loop tracks like the same loop on the
    sim backend: mean |e| within 15 % (measured 1-6 %). The CAN loop adds a 0.3-0.5 ms command delay,
    the loop's timing jitter and the 1 mV command LSB. The maximum is only checked against the
    amplitude (measured 5.8-13 mm against the sim's 5.6): the plant runs on wall time, and a 10 ms
    stall of this VM at the sine's 0.25 m/s leaves the valve at its last command for 2.5 mm of travel.
    A/D frames arrive in time (over the run's ~1000 cycles: more than 2 x 900 frames, under 5 % of its
    readings bad), the D/A heartbeat follows the commands. stale_max is 20 here, not the
    bench's 5: this test is about tracking, and a ~10 ms VM stall must not end it (the fault tests
    use 5). A run that misses these is taken again only when :meth:`Runner.stalled` finds this VM
    stalling a process in it (once such a stall threw the wall-clock plant to a 52 mm
    tracking_error): up to 3 runs, more within the test's budget (canenv.STALL_RETRY_S); a miss
    without such evidence fails the test at once."""
    from hsa_rig.target.control.trajectory import trajectory_from_dict

    traj = trajectory_from_dict({"type": "sine", "amplitude": "20 mm", "frequency": "2 Hz",
                                 "duration": "1 s"}, "test")
    # the sim's reference first: computed beside the running loop it would share its CPU and GIL
    b = np.mean(_sim_errors(bench_rig(20), traj))
    r = Runner(transport, [], stale_max=20)
    applied: set = set()
    try:
        tries = canenv.Retries(3, r.deadline)
        for attempt in tries:
            r.arm()
            m = r.mark()
            k_a = m[0]
            assert r.link.call(SetTrajectory(trajectory=traj)).ok
            frames0 = r.be.stats.extra["frames"]
            started = r.link.call(Start())  # (refused when a stall tripped stale_sensor since the arm)
            k0 = started.fields.get("seq", r.cycle.k)
            applied.clear()
            r.wait(lambda c: applied.add(r.be.stats.extra["da_applied"]) or c.mode != Mode.RUNNING, 3.0)
            k1 = r.cycle.k
            rows = r.link.shm.read_rows(k_a, max_rows=k1 - k_a)[0]
            run = rows[rows[:, STATE] == int(Mode.RUNNING)]
            e = np.abs(run[:, FIELD_INDEX["e"]])
            e = e[np.isfinite(e)]  # a cycle whose reading was lost has no error value (NaN)
            reads = [ok for k, ok, _ in r.reads if k0 <= k < k1]
            frames = r.be.stats.extra["frames"] - frames0
            # a miss of the readings (their evidence must not be a hole in them), or of tracking
            miss, tracking = None, False
            if not started.ok:
                miss = f"start refused: {started.code}: {started.message}"
            elif r.cycle.mode != Mode.ARMED:
                miss = f"ended {r.cycle.mode.name}: {r.cycle.fault}: {r.cycle.fault_detail}"
                # a trip of the control's detectors is a miss of tracking; any other (stale_sensor,
                # comms_lost, overrun, ...) is judged as a miss of the readings
                tracking = r.cycle.fault in canenv.CONTROL_FAULTS
            elif not len(run) > 900:
                miss = f"{len(run)} cycles RUNNING"
            elif not abs(np.mean(e) - b) <= 0.15 * b:
                miss, tracking = f"mean |e|: CAN {np.mean(e) * 1e3:.2f} mm vs sim {b * 1e3:.2f} mm", True
            elif not np.max(e) < 0.020:  # the amplitude
                miss, tracking = f"max |e| {np.max(e) * 1e3:.2f} mm: tracking lost", True
            elif not (frames > 2 * 900 and len(reads) - sum(reads) < 0.05 * len(reads)):
                miss = f"{frames} frames, {len(reads) - sum(reads)} of {len(reads)} readings bad"
            if miss is None:
                break
            under = np.isin(rows[:, STATE], (int(Mode.ARMED), int(Mode.RUNNING)))
            stall = r.stalled(m, rows[under] if tracking else None, tracking and r.cycle.mode == Mode.FAULT)
            r.spurious.append(f"run {attempt}: {miss}; {stall or 'no stall'}")
            if not tries.more(stall is not None):
                raise AssertionError(f"{miss} (in {tries}: {r.spurious})")
        print(f"closed loop over CAN: {tries}; runs set aside: {r.spurious}")
        assert len(applied) > 5  # the D/A heartbeat follows the commands
    finally:
        out = r.close()
    assert "emulator stopped: D/A at 0 V" in out


FAULTS = {
    # fault: (emulator flags, reason each bad reading must carry)
    "drop": (["--drop-rate", "1.0"], ("missing",)),
    "delay": (["--delay-us", "3000"], ("late", "missing")),
    "freeze": (["--freeze-sensor", "position"], ("out of sequence",)),
    "stop": (["--stop-after", "0"], ("missing",)),
    "garbage": (["--garbage-rate", "1.0"], ("CRC", "data bytes", "outside", "out of sequence", "missing")),
}


def _stall_reason(why: str) -> bool:
    """A VM stall of the emulator: every frame of the cycle missing at the deadline (it did not
    answer at all), or a frame answering an earlier SYNC after its deadline (it answered late; a soak
    round saw one among a ``stop`` injection's readings). Callers count it only where the injected
    fault cannot give that reason (``delay`` gives late frames itself)."""
    parts = [p.strip() for p in why.split(";") if p.strip()]
    return (len(parts) > 1 and all("missing" in p for p in parts)) or any(
        "late (answer to SYNC" in p for p in parts)


def _inject(r: Runner, stale_max: int) -> tuple[int, int, list[int], dict, list]:
    """Hold ARMED with the D/A driven, inject the fault (SIGUSR1), wait for the stale_sensor trip;
    -> (injection cycle, trip cycle, the run of bad readings ending at the trip, reading log, the
    readings around the trip)."""
    tries = canenv.Retries(4, r.deadline)
    for _attempt in tries:  # steady ARMED with the D/A driven (a VM stall may trip it first)
        r.arm()
        m = r.mark()
        seen_applied = set()
        for _ in range(20):
            seen_applied.add(r.be.stats.extra["da_applied"])
            time.sleep(0.01)
        if r.cycle.mode == Mode.ARMED:
            break
        r.spurious.append(f"tripped before the injection: {r.cycle.fault}: {r.cycle.fault_detail}")
        if not tries.more(tries.within_count() or r.stalled(m) is not None):
            break
    assert r.cycle.mode == Mode.ARMED, (r.cycle.fault_detail, r.spurious)
    assert any(v not in (None, 0.0) for v in seen_applied), "the D/A never reported a non-zero command"
    k_sig = r.cycle.k
    r.emu.send_signal(signal.SIGUSR1)
    assert r.wait(lambda c: c.mode == Mode.FAULT, 3.0), "no fault within 3 s of the injection"
    c = r.cycle
    assert c.fault == "stale_sensor", (c.fault, c.fault_detail)
    time.sleep(0.05)  # the tripping cycle's telemetry row is surely in the ring now
    k_trip = next(k for k in range(k_sig, r.cycle.k) if r.state(k) == int(Mode.FAULT))
    # the run of bad readings ending at the trip is exactly stale_max long, and the trip comes
    # within stale_max cycles of the injection (+3 cycles for the signal to reach the emulator's loop)
    log = {k: (ok, why) for k, ok, why in r.reads}
    run = []
    k = k_trip
    while not log[k][0]:
        run.append(k)
        k -= 1
    around = [(k, log[k], r.state(k)) for k in range(k_trip - 7, k_trip + 2) if k in log]
    return k_sig, k_trip, run, log, around


@pytest.mark.parametrize("fault", list(FAULTS))
def test_injected_fault_trips_within_stale_max_and_recovers(transport, fault):
    flags, reasons = FAULTS[fault]
    r = Runner(transport, ["--fault-on-signal", *flags])
    stale_max = int(r.rig.loop.stale_max)
    try:
        # an attempt is taken again only when a VM stall (every frame of a cycle missing, which
        # this fault cannot cause) is among the readings that tripped: then the trip is not the
        # fault's alone. Everything is asserted on the attempt that was not disturbed.
        tries = canenv.Retries(3, r.deadline)
        for _injection in tries:
            k_sig, k_trip, run, log, around = _inject(r, stale_max)
            stalled = [k for k in run if k >= k_sig and not any(x in log[k][1] for x in reasons)
                       and _stall_reason(log[k][1])]
            if not stalled or not tries.more(True):  # (the stall among the readings is the evidence)
                break
            r.spurious.append(f"{fault}: a VM stall among the tripping readings: {log[stalled[0]][1]}")
            r.emu.send_signal(signal.SIGUSR2)
            time.sleep(0.05)
        assert len(run) == stale_max, f"trip after {len(run)} bad readings, not {stale_max}: {around}"
        assert k_trip <= k_sig + stale_max - 1 + 3, (k_sig, k_trip, around)
        for k in run:
            if k >= k_sig:  # (a run may have begun just before, with a VM stall's "missing")
                assert any(s in log[k][1] for s in reasons), f"{fault}: unexpected reason {log[k][1]!r}"
        # valve at null: the D/A reports applying 0 V (heartbeat every 50 ms)
        time.sleep(0.15)
        assert r.be.stats.extra["da_applied"] == 0.0
        # injection ends -> reset -> arm recovers: more than 80 % of the readings in the 0.2 s (loop
        # time) after the arm are good. A window that misses it is measured again after a new arm
        # (3 windows at least) only while Runner.stalled finds a stall in it that the readings do
        # not show themselves (a cycle late by canenv.STALL_US, the emulator's own stall marks),
        # within the test's budget; a fault still injected spoils every window and fails the test.
        r.emu.send_signal(signal.SIGUSR2)
        time.sleep(0.05)
        tries = canenv.Retries(3, r.deadline)
        for window in tries:
            r.arm(hold=0.3)
            assert r.cycle.mode == Mode.ARMED
            m = r.mark()
            r.wait(lambda c: c.mode != Mode.ARMED, 0.2)  # 0.2 s of loop time, unless it trips
            after = [ok for k, ok, _ in r.reads if m[0] < k <= r.cycle.k]
            if len(after) > 100 and sum(after) > 0.8 * len(after):
                break
            stall = r.stalled(m)
            r.spurious.append(f"window {window} after the injection: {sum(after)} of {len(after)} "
                              f"readings ok; {stall or 'no stall'}")
            if not tries.more(stall is not None):
                raise AssertionError(f"{sum(after)} of {len(after)} readings ok ({tries}: {r.spurious})")
    finally:
        out = r.close()
    assert "fault injection ON" in out and "fault injection OFF" in out


def test_interface_gone_is_hal_error(transport):
    """The namespace's interface goes down under the running loop: HALError -> FAULT hal_error with
    the reason; the backend does not raise out of the cycle and the loop keeps running."""
    r = Runner(transport, [])
    dev = "lo" if transport.kind == "udp_multicast" else "vcan0"
    try:
        r.arm(hold=0.1)
        transport.run(["ip", "link", "set", dev, "down"], timeout=10).check_returncode()
        assert r.wait(lambda c: c.mode == Mode.FAULT, 2.0)
        assert r.cycle.fault == "hal_error", (r.cycle.fault, r.cycle.fault_detail)
        assert "failed" in r.cycle.fault_detail and transport.interface in r.cycle.fault_detail
        k = r.cycle.k
        time.sleep(0.05)
        assert r.cycle.k > k + 10 and r.link.proc.poll() is None  # the loop goes on, in FAULT
        assert r.be.stats.extra["null_failed"] >= 1  # null was tried, and could not be sent
    finally:
        transport.run(["ip", "link", "set", dev, "up"], timeout=10).check_returncode()
        if transport.kind == "udp_multicast":  # the route went with the link
            transport.run(["ip", "route", "replace", "224.0.0.0/4", "dev", "lo"], timeout=10)
        r.close()


def test_emulator_applies_d_a_rules(transport):
    """The D/A node alone: clamp to +-u_max, hold, and 0 V with EMCY 0x8250 when commands stop
    (command timeout 20 ms); the next command clears it with EMCY 0x0000."""
    import threading

    import can

    rig = load_rig("bench")
    emu = transport.popen([EMU, "--config", transport.write_config(), "--actuation", "arrival",
                           "--priority", str(EMU_PRIORITY)])
    canenv.wait_for_line(emu, "emulator ready", 15)
    codec = C.RigCodec()
    with transport.inside():
        bus = can.Bus(interface=transport.interface, channel=transport.channel, **transport.options)
    frames: list[tuple[float, int, bytes]] = []
    stop = threading.Event()

    def collect() -> None:
        while not stop.is_set():
            m = bus.recv(0.05)
            if m is not None:
                frames.append((time.monotonic(), m.arbitration_id, bytes(m.data)))

    th = threading.Thread(target=collect, daemon=True)
    th.start()
    ctr = [0]

    def send(u: float) -> None:
        ctr[0] += 1
        bus.send(can.Message(arbitration_id=codec.sync_id, data=codec.encode_sync(ctr[0]),
                             is_extended_id=False))
        bus.send(can.Message(arbitration_id=codec.cmd_id, is_extended_id=False,
                             data=codec.encode_command(u, ctr[0], C.MODE_CLOSED_LOOP, ctr[0])))

    def wait_for(arb_id: int, after: float, timeout: float = 1.0) -> bytes:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, i, d in list(frames):
                if i == arb_id and t > after:
                    return d
            time.sleep(0.01)
        raise AssertionError(f"no frame 0x{arb_id:03X} within {timeout} s")

    hb_id, emcy_id = codec.hb_id["valve"], codec.emcy_id["valve"]
    try:
        t_first = time.monotonic()
        for _ in range(60):  # 120 ms of commands: more than two heartbeat periods
            send(12.0)  # beyond u_max = 10 V
            time.sleep(0.002)
        t_last = time.monotonic()
        e = codec.decode_emcy("valve", wait_for(emcy_id, t_last))  # commands stopped
        assert e["code"] == C.EMCY_RPDO_TIMEOUT and e["detail"] == pytest.approx(rig.valve.u_max)
        before = [codec.decode_heartbeat("valve", d) for t, i, d in frames
                  if i == hb_id and t_first + 0.01 < t < t_last]
        assert before and before[-1]["applied"] == pytest.approx(rig.valve.u_max)
        assert not before[-1]["timeout"]
        hb = codec.decode_heartbeat("valve", wait_for(hb_id, time.monotonic()))
        assert hb["applied"] == 0.0 and hb["timeout"]
        t1 = time.monotonic()
        for _ in range(60):  # commands flowing again for 120 ms: more than two heartbeat periods
            send(-2.5)
            time.sleep(0.002)
        assert codec.decode_emcy("valve", wait_for(emcy_id, t1))["code"] == C.EMCY_NO_ERROR
        hbs = [codec.decode_heartbeat("valve", d) for t, i, d in frames if i == hb_id and t > t1 + 0.01]
        assert hbs and hbs[-1]["applied"] == pytest.approx(-2.5, abs=1e-3) and not hbs[-1]["timeout"]
    finally:
        stop.set()
        th.join(2)
        bus.shutdown()
        out = transport.stop(emu)
    assert "no command for" in out and "commands back after timeout" in out
