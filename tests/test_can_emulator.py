"""The rig emulator's own loop and answers (drivers/can/emulator.py), in this process on python-can's
``virtual`` bus: a backlog of SYNCs, a stream of frames that never stops, heartbeats behind the A/D
answers, and the sample prepared ahead of a SYNC, which must be the sample taken at it.

The emulator's run loop runs in a thread here; the 1 kHz timing over udp_multicast is the job of
tests/integration/test_can_*.py and bench/bench_can.py."""

from __future__ import annotations

import contextlib
import threading
import time
import uuid

import can
import pytest
from hsa_rig.drivers.can.bus import parse_can_config
from hsa_rig.drivers.can.codec import MODE_CLOSED_LOOP, RigCodec
from hsa_rig.drivers.can.emulator import Emulator
from hsa_rig.drivers.config import ConfigError, load_rig

RIG = load_rig("bench")


def direct_emulator(**kw) -> tuple[RigCodec, can.BusABC, Emulator]:
    """(codec, the test's bus, emulator) on a fresh virtual channel, for a test that drives the
    emulator's on_sync / on_command itself (no run loop); ``kw``: Emulator's."""
    ch = f"emu-{uuid.uuid4().hex[:8]}"
    cfg = parse_can_config({"interface": "virtual", "channel": ch}, period=RIG.dt)
    return RigCodec(), can.Bus(interface="virtual", channel=ch), Emulator(
        RIG, cfg, bus=can.Bus(interface="virtual", channel=ch), **kw)


@contextlib.contextmanager
def running_emulator(**kw):
    """(emulator, the test's bus, channel): the emulator's run loop in a thread on a fresh virtual channel,
    with frames already sent by ``kw.pop("before")(bus)`` queued before it starts."""
    before = kw.pop("before", None)
    ch = f"emu-{uuid.uuid4().hex[:8]}"
    cfg = parse_can_config({"interface": "virtual", "channel": ch}, period=RIG.dt)
    bus = can.Bus(interface="virtual", channel=ch)
    emu = Emulator(RIG, cfg, bus=can.Bus(interface="virtual", channel=ch), **kw)
    if before is not None:
        before(bus)
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    try:
        yield emu, bus, ch
    finally:
        emu.stop()
        th.join(5)
        bus.shutdown()
        emu.bus.shutdown()


def _frames(bus: can.BusABC, seconds: float) -> list[can.Message]:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        m = bus.recv(0.01)
        if m is not None:
            out.append(m)
    return out


def test_a_backlog_of_syncs_is_answered_once_for_the_newest() -> None:
    """Three SYNCs queued before the emulator looks (it stalled): one answer, to the newest; an
    answer to the older two would come after their deadline and cost the target's next read."""
    c = RigCodec()

    def before(bus):
        for s in (1, 2, 3):
            bus.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(s), is_extended_id=False))

    with running_emulator(before=before) as (emu, bus, ch):
        got = _frames(bus, 0.3)
    answers = [c.decode_position(m.data).sync for m in got if m.arbitration_id == c.pos_id]
    assert answers == [3]
    assert [c.decode_pressure(m.data).sync for m in got if m.arbitration_id == c.pres_id] == [3]
    assert emu.n_sync == 3 and emu.n_sync_skipped == 2


def test_heartbeats_keep_their_period_when_frames_never_stop() -> None:
    """A stream of frames faster than the emulator takes them (here: valve commands sent in a tight
    loop) must not stop its heartbeats (the target faults when the D/A's is missing for 4 periods):
    the run loop takes at most a bounded batch of frames between its periodic duties."""
    c = RigCodec()
    stop = threading.Event()

    def flood(bus):
        k = 0
        while not stop.is_set():
            k += 1
            bus.send(can.Message(arbitration_id=c.cmd_id, is_extended_id=False,
                                 data=c.encode_command(0.0, 1, MODE_CLOSED_LOOP, k & 0xF)))

    def before(bus):
        bus.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(1), is_extended_id=False))

    with running_emulator(before=before) as (emu, bus, ch):
        listen = can.Bus(interface="virtual", channel=ch)
        sender = can.Bus(interface="virtual", channel=ch)
        th = threading.Thread(target=flood, args=(sender,), daemon=True)
        th.start()
        try:
            time.sleep(0.05)
            got = _frames(listen, 0.6)
            n_cmd = emu.n_cmd
        finally:
            stop.set()
            th.join(5)
            sender.shutdown()
            listen.shutdown()
    valve_hb = [m for m in got if m.arbitration_id == c.hb_id["valve"]]
    assert n_cmd > 1000  # the stream did reach the emulator
    assert len(valve_hb) >= 8, f"{len(valve_hb)} D/A heartbeats in 0.6 s (period 50 ms)"


def test_heartbeats_follow_an_a_d_answer_while_syncs_come() -> None:
    """With SYNCs coming, a heartbeat round goes right after an A/D answer, before the target's
    command, so on the target's side it is queued behind that read's frames (and taken at the write)
    instead of ahead of the next read's, where its three frames cost the deadline. The test plays the
    target: SYNC, the two answers, its command, the rest of the 1 ms period."""
    c = RigCodec()
    with running_emulator() as (emu, bus, ch):
        got: list = []
        for s in range(1, 401):
            t0 = time.monotonic()
            got.append(("SYNC", t0))
            bus.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(s & 0xFF),
                                 is_extended_id=False))
            seen: set = set()
            while not {c.pos_id, c.pres_id} <= seen and time.monotonic() < t0 + 0.1:
                m = bus.recv(0.01)
                if m is not None:
                    got.append(m.arbitration_id)
                    seen.add(m.arbitration_id)
            time.sleep(1e-4)  # (the target's control law)
            while (m := bus.recv(0.0)) is not None:
                got.append(m.arbitration_id)
            bus.send(can.Message(arbitration_id=c.cmd_id, is_extended_id=False,
                                 data=c.encode_command(0.0, s & 0xFF, MODE_CLOSED_LOOP, s & 0xF)))
            got.append("command")
            time.sleep(max(0.0, t0 + 1e-3 - time.monotonic()))  # (sleeping: the emulator runs)
            while (m := bus.recv(0.0)) is not None:
                got.append(m.arbitration_id)
    # a round due while this thread stalled >= 25 ms (half a heartbeat period without a SYNC) is the
    # loop's own: only rounds whose SYNC came within 10 ms of the one before count
    syncs = [(i, g[1]) for i, g in enumerate(got) if isinstance(g, tuple)]
    checked = 0
    for i, a in enumerate(got):
        if a != c.hb_id["valve"]:
            continue
        before = [t for j, t in syncs if j < i][-2:]
        if len(before) == 2 and before[1] - before[0] < 0.01:
            checked += 1
            assert got[i - 2:i] == [c.pos_id, c.pres_id], got[i - 4:i + 4]
    assert checked >= 5, got[:50]


@pytest.mark.parametrize("plant_clock", ["wall", "sync"])
def test_the_sample_prepared_ahead_is_the_sample_at_the_sync(plant_clock: str) -> None:
    """The A/D sample prepared when the period's command has landed (Emulator.prepare) equals the
    one taken at the SYNC, for SYNCs on time: 300 cycles on the same clock times, one emulator
    preparing, one not (its prepare disabled); every A/D frame byte for byte the same."""
    c = RigCodec()
    out, prepared = [], []
    for prepare in (True, False):
        ch = f"emu-{uuid.uuid4().hex[:8]}"
        cfg = parse_can_config({"interface": "virtual", "channel": ch}, period=RIG.dt)
        bus = can.Bus(interface="virtual", channel=ch)
        emu = Emulator(RIG, cfg, bus=can.Bus(interface="virtual", channel=ch), plant_clock=plant_clock,
                       actuation="arrival")
        if not prepare:
            emu.prepare = lambda: None
        frames = []
        try:
            for k in range(300):
                t = 100.0 + k * RIG.dt
                emu.on_sync((k + 1) & 0xFF, t)
                u = 2.0 if (k // 50) % 2 else -1.5  # a square wave: the plant moves
                emu.on_command(c.encode_command(u, (k + 1) & 0xFF, MODE_CLOSED_LOOP, k & 0xF), t + 4e-4)
                while (m := bus.recv(0.0)) is not None:
                    if m.arbitration_id in (c.pos_id, c.pres_id):
                        frames.append(bytes(m.data))
        finally:
            bus.shutdown()
            emu.bus.shutdown()
        out.append(frames)
        prepared.append(emu.n_prepared)
    assert prepared == [299, 0]  # every SYNC but the first answered with the prepared sample
    assert len(out[0]) == 600
    assert out[0] == out[1]
    assert len(set(out[0])) > 100  # the plant did move


def test_a_prepared_sample_is_never_from_after_its_sync() -> None:
    """Wall plant clock: the sample prepared for a SYNC is taken no later than that SYNC arrives,
    also for the SYNC after a late one (the target's loop keeps absolute deadlines, so that one comes
    on time; preparing at the late SYNC's arrival + a period answered it with a sample 0.3 ms ahead
    of it). SYNCs on a 1 ms grid with a 20 us jitter, every 50th 0.3 ms late; the trace's plant time
    of each answered sample against the SYNC's arrival, on the emulator's clock."""
    import random

    c, bus, emu = direct_emulator(plant_clock="wall")
    emu.trace = []
    rnd = random.Random(3)
    try:
        t0 = 100.0
        for k in range(400):
            t = t0 + k * RIG.dt + rnd.uniform(0.0, 20e-6) + (3e-4 if k % 50 == 49 else 0.0)
            emu.on_sync((k + 1) & 0xFF, t)
            emu.on_command(c.encode_command(0.5, (k + 1) & 0xFF, MODE_CLOSED_LOOP, k & 0xF), t + 3e-4)
            while bus.recv(0.0) is not None:
                pass
    finally:
        bus.shutdown()
        emu.bus.shutdown()
    assert emu.n_prepared > 350
    ahead = [(row[2] - (row[1] - t0)) for row in emu.trace]  # plant time - wall time since the first SYNC
    assert max(ahead) <= 0.5 * emu.h + 1e-9, max(ahead)


@pytest.mark.parametrize("plant_clock", ["wall", "sync"])
def test_the_sync_grid_follows_the_target_not_its_first_sync(plant_clock: str) -> None:
    """The target's first SYNC came half a period off the grid its loop then keeps (a late first
    cycle; here 0.49 ms), and the rest on that grid with a 20 us jitter either side. The grid the
    emulator expects SYNCs on (its spin window, its prepared sample) moves to the earliest arrivals:
    every later SYNC is due within the jitter, and answered from the prepared sample. (Kept as an
    offset from the first SYNC, the grid's lead sat at -dt/2 and every other SYNC was due a period
    away: measured over udp_multicast, 64 of 2920 SYNCs answered from the prepared sample.)"""
    c, bus, emu = direct_emulator(plant_clock=plant_clock)
    dt, t0 = RIG.dt, 100.0
    off = []
    try:
        emu.on_sync(1, t0)
        for k in range(1, 400):
            t = t0 + 0.49 * dt + k * dt + (20e-6 if k % 2 else -20e-6)
            if k > 12:  # (the grid relocks after GRID_RELOCK = 8 SYNCs far off it)
                off.append(t - emu._next_due())
            emu.on_sync((k + 1) & 0xFF, t)
            emu.on_command(c.encode_command(0.5, (k + 1) & 0xFF, MODE_CLOSED_LOOP, k & 0xF), t + 3e-4)
            while bus.recv(0.0) is not None:
                pass
    finally:
        bus.shutdown()
        emu.bus.shutdown()
    assert max(abs(x) for x in off) <= 40e-6 + 1e-9, (min(off), max(off))
    assert emu.n_prepared >= 390, emu.n_prepared  # every SYNC after the grid relocked


def test_the_sync_grid_keeps_to_arrivals_not_to_handling() -> None:
    """Arrival stamps on the grid: a SYNC handled 0.55 of a period late (this process woke late), a
    60 ms stall of this process (60 SYNCs queued, the older ones skipped) and a SYNC that arrived 0.8
    of a period late (the target's cycle was late) all leave the grid where the arrivals are: the
    next SYNC is due on its slot, to within the jitter. After a 60 ms pause of the target, whose
    first SYNC then came 0.3 of a period late (the grid is anchored anew on it), the grid is back on
    the target's within GRID_RELOCK SYNCs."""
    c, bus, emu = direct_emulator(plant_clock="wall")
    dt, t0 = RIG.dt, 100.0
    off = []
    try:
        k = 0
        while k < 500:
            arr = t0 + k * dt + (10e-6 if k % 3 else 0.0)
            handled = arr + 30e-6
            if k == 100:
                handled = arr + 0.55 * dt
            if k == 300:
                arr = handled = t0 + k * dt + 0.8 * dt
            if 350 <= k < 410:  # the target pauses
                k += 1
                continue
            if k == 410:
                arr = handled = t0 + k * dt + 0.3 * dt
            if k == 200:  # a 60 ms stall: SYNCs 200..259 handled at once, only the newest answered
                end = t0 + 260 * dt + 20e-6
                for j in range(200, 260):
                    emu.on_sync((j + 1) & 0xFF, end, answer=j == 259, arrival=t0 + j * dt)
                k = 260
                continue
            if k > 30 and not 410 <= k < 420:
                off.append((k, arr - emu._next_due()))
            emu.on_sync((k + 1) & 0xFF, handled, arrival=arr)
            emu.on_command(c.encode_command(0.5, (k + 1) & 0xFF, MODE_CLOSED_LOOP, k & 0xF), handled + 3e-4)
            while bus.recv(0.0) is not None:
                pass
            k += 1
    finally:
        bus.shutdown()
        emu.bus.shutdown()
    worst = max(off, key=lambda x: abs(x[1] if x[0] != 300 else 0.0))
    assert abs(worst[1]) <= 12e-6, worst  # every SYNC but the late one due on its slot
    late = dict(off)[300]
    assert abs(late - 0.8 * dt) <= 12e-6, late  # the late one: on its slot, 0.8 of a period after


def test_a_spinning_emulator_sleeps_once_the_syncs_stop() -> None:
    """``wait = "spin"`` polls the bus around a SYNC's due time only: once the SYNCs stop (the
    target stopped), the run loop sleeps again; a loop that kept polling took a CPU at SCHED_FIFO
    70 from every other process on it. Measured as this process's CPU time over 0.5 s with the
    test's thread asleep: polling is a whole CPU (~0.5 s), sleeping a few ms (heartbeats, ticks)."""
    c = RigCodec()
    ch = f"emu-{uuid.uuid4().hex[:8]}"
    cfg = parse_can_config({"interface": "virtual", "channel": ch, "wait": "spin"}, period=RIG.dt)
    bus = can.Bus(interface="virtual", channel=ch)
    emu = Emulator(RIG, cfg, bus=can.Bus(interface="virtual", channel=ch))
    assert emu.spins
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    try:
        bus.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(1), is_extended_id=False))
        time.sleep(0.1)
        assert emu.n_sync == 1
        cpu0 = time.process_time()
        time.sleep(0.5)
        cpu = time.process_time() - cpu0
    finally:
        emu.stop()
        th.join(5)
        bus.shutdown()
        emu.bus.shutdown()
    assert cpu < 0.1, f"{cpu:.3f} s of CPU in 0.5 s without SYNCs"


def test_wait_is_validated() -> None:
    base = {"interface": "udp_multicast", "channel": "239.74.163.2"}
    assert parse_can_config(base).spins
    assert not parse_can_config({**base, "wait": "block"}).spins
    assert not parse_can_config({"interface": "socketcan", "channel": "vcan0"}).spins
    assert parse_can_config({"interface": "socketcan", "channel": "vcan0", "wait": "spin"}).spins
    with pytest.raises(ConfigError, match=r"\[can\]\.wait: expected one of auto, block, spin"):
        parse_can_config({**base, "wait": "busy"})


def test_timings_percentiles_cost_no_sort_and_match_one() -> None:
    """The emulator's status timings (a LatencyWindow, drivers/can/timings.py): p50 / p99 within the
    1 us bin of the sorted order statistic, exact beyond TIMINGS_TOP, n counting every value seen;
    sorting the window for every status line stalled the SYNC answers for up to 78 ms."""
    import numpy as np
    from hsa_rig.drivers.can.emulator import TIMINGS_TOP, Timings
    from hsa_rig.drivers.can.timings import LatencyWindow

    t = Timings()
    assert t.summary() == {"n": 0, "p50": None, "p99": None, "max": None} and t.text() == "-"
    rng = np.random.default_rng(5)
    v = rng.lognormal(np.log(120e-6), 0.5, t.size + 500)
    v[::1000] = TIMINGS_TOP * 3  # stalls: beyond the bins
    for x in v.tolist():
        t.add(x)
    d = t.summary()
    win = np.sort(v[-t.size:]) * 1e6
    assert d["n"] == len(v) and d["max"] == win[-1]
    for k, i in (("p50", t.size // 2), ("p99", int(t.size * 0.99))):
        assert win[i] <= d[k] <= win[i] + 1.0, (k, d[k], win[i])
    with pytest.raises(ValueError, match="power of two"):
        LatencyWindow(1e-3, 1000)


def test_the_status_line_waits_for_the_slack_after_a_sync() -> None:
    """The status line (~0.2 ms here) goes right after a SYNC's answer or while no SYNCs come,
    never in the part of the period where the next SYNC may arrive."""
    c, bus, emu = direct_emulator()
    try:
        dt = RIG.dt
        assert emu._status_slot(5.0)  # no SYNC yet
        emu.on_sync(1, 10.0)
        assert emu._status_slot(10.0 + 0.1 * dt)
        assert not emu._status_slot(10.0 + 0.6 * dt) and not emu._status_slot(10.0 + 1.5 * dt)
        assert emu._status_slot(10.0 + 3 * dt)  # the SYNCs stopped
    finally:
        bus.shutdown()
        emu.bus.shutdown()


def test_keep_awake_children_idle_on_their_cpu_and_die_with_the_emulator(tmp_path) -> None:
    """keep_awake: one SCHED_IDLE busy child per CPU, pinned to it; stop_keep_awake reaps them, and a
    SIGKILLed parent takes them along (PR_SET_PDEATHSIG)."""
    import os
    import signal
    import subprocess
    import sys

    from hsa_rig.drivers.can.emulator import keep_awake, stop_keep_awake

    cpu = max(os.sched_getaffinity(0))
    kids = keep_awake({cpu})
    pids = list(kids.values())
    try:
        assert list(kids) == [cpu] and len(pids) == 1
        assert os.sched_getscheduler(pids[0]) == os.SCHED_IDLE
        assert os.sched_getaffinity(pids[0]) == {cpu}
    finally:
        stop_keep_awake(pids)
    with pytest.raises(ProcessLookupError):
        os.kill(pids[0], 0)
    out = tmp_path / "pids"
    p = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom hsa_rig.drivers.can.emulator import keep_awake\n"
        f"p = keep_awake({{{cpu}}})\nopen({str(out)!r}, 'w').write(str(p[{cpu}]))\ntime.sleep(60)\n")])
    try:
        end = time.monotonic() + 20
        while not (out.exists() and out.read_text()) and time.monotonic() < end:
            time.sleep(0.05)
        child = int(out.read_text())
    finally:
        os.kill(p.pid, signal.SIGKILL)  # (also when the child never came: no busy parent left over)
        p.wait(10)
    end = time.monotonic() + 5
    while time.monotonic() < end:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        # (a zombie until init reaps it: gone from the scheduler once its state is Z)
        try:
            with open(f"/proc/{child}/stat") as f:
                if f.read().split(") ")[1].startswith("Z"):
                    break
        except FileNotFoundError:
            break
        time.sleep(0.02)
    else:
        stop_keep_awake([child])
        raise AssertionError("the keep-awake child outlived its SIGKILLed parent")


def test_a_keep_awake_child_is_busy_only_inside_its_window() -> None:
    """With a window (awake_window), the child never sleeps while the window covers now and naps
    while it lies in the past: counted by its voluntary context switches (/proc, each sleep is one;
    a busy loop makes none)."""
    import os
    import struct

    from hsa_rig.drivers.can.emulator import awake_window, keep_awake, stop_keep_awake

    def sleeps(pid: int) -> int:
        with open(f"/proc/{pid}/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith("voluntary_ctxt_switches"))

    win = awake_window()
    pids = list(keep_awake({max(os.sched_getaffinity(0))}, win).values())
    try:
        # at normal priority for this test: at SCHED_IDLE beside a busy process it would hardly run
        # (that it is SCHED_IDLE is the test above's); leaving SCHED_IDLE needs CAP_SYS_NICE (root)
        try:
            os.sched_setscheduler(pids[0], os.SCHED_OTHER, os.sched_param(0))
        except PermissionError:
            pytest.skip("leaving SCHED_IDLE needs CAP_SYS_NICE")
        now = time.perf_counter()
        struct.pack_into("dd", win, 0, now - 1.0, now + 60.0)  # the window covers now: busy
        time.sleep(0.1)
        n0 = sleeps(pids[0])
        time.sleep(0.3)
        busy = sleeps(pids[0]) - n0
        struct.pack_into("dd", win, 0, now - 2.0, now - 1.0)  # in the past: 1 ms naps
        time.sleep(0.1)
        n0 = sleeps(pids[0])
        time.sleep(0.5)
        idle = sleeps(pids[0]) - n0
    finally:
        stop_keep_awake(pids)
    assert busy == 0 and idle > 0, (busy, idle)
