"""``hsa-rig-emulator``: the rig's three CAN I/O nodes played by the simulated plant.

A separate process on the bus (frames: configs/rig.dbc, drivers/can/codec.py):

* **Plant clock** (``--plant-clock``). ``wall`` (default): the true plant (drivers/sim/plant.py,
  paper Eqs. 1-3) runs on the emulator's own wall clock from the first SYNC on: at every event
  (SYNC, command, a tick 0.6 periods after each SYNC, idle ticks of at most 5 ms) it is advanced to
  *now* in fixed substeps of ``--substep-us`` (default 200 us, the plant's own integration step),
  ``round(elapsed / h)`` of them, so plant time follows wall time within half a substep (up to the
  next SYNC's sample time once that is prepared) and a late target does not slow the physics. Once
  the period's valve voltage is known (its command has landed), the plant is stepped to the next
  SYNC's earliest plausible arrival (on the first SYNC's period grid, plus the smallest lead seen)
  and the A/D frames are sampled and encoded there, ahead of that SYNC (``Emulator.prepare``): a
  SYNC is then answered by sending them, as a node sampling on its own clock synchronised to the
  SYNC period does. A SYNC more than half a period late is sampled when it comes. Before the first
  SYNC the plant rests, valve null. This is the physics of a rig whose SYNC comes from the target's
  software loop: the loop's timing jitter is real (a SYNC 0.3 ms late reads a sample 0.3 ms old, and
  its command lands 0.3 ms later than the controller assumes), and so is a stall of this process
  (the plant runs on with the held command, as a rig's does when its controller stops). ``sync``:
  each SYNC period advances the plant by exactly one period (rig.dt), as if a hardware timer
  produced the SYNC; a command arriving d after its SYNC (emulator clock) takes effect d into that
  period (``--actuation arrival``, rounded to the substep, at most one period) or at the next SYNC
  (``--actuation sync``); the rest of the period is stepped once that command has landed (at its
  arrival, else at the mid-cycle tick), and the next SYNC's sample taken, so that SYNC is answered
  without stepping the plant first (a command arriving after that lands at the period's end). A
  stall of either process then delays the physics instead of running it with a stale command: a run
  differs from the sim backend's by the real actuation delay, the 1 mV command LSB and readings
  missed on the bus (the sensor noise sequence is the same per seed).
* **A/D nodes** (position 2, pressure 3): on each SYNC they sample the plant through the sensor model
  (drivers/sim/sensors.py: noise, quantisation 1 um / 10 kPa, range) and answer with their TPDOs,
  echoing the SYNC counter, with a rolling counter and CRC. Status ``OverRange`` when the true value
  is beyond the converter range.
* **D/A node** (valve, 1): applies each valid command clamped to +-u_max and quantised to the D/A's
  ``rig.valve.resolution`` (after the frame's 1 mV), and holds it. ``--actuation arrival`` (default,
  an event-driven RPDO) applies it when the frame arrives, ~0.3-0.5 ms after the SYNC here;
  ``--actuation sync`` (CANopen synchronous RPDO) applies the last command received at the next
  SYNC: jitter-free but a whole cycle late; ``--actuation latch`` (with ``--plant-clock sync``) is a
  hardware-timed output stage, as distributed-clock I/O has: the command takes effect at SYNC + the
  rig's ``valve.command_delay`` (the delay the controllers' model assumes), or on arrival if it
  comes later (then counted late), so the software's jitter before the latch does not reach the
  plant. No valid command for ``command_timeout`` (default
  20 ms, [can] section or ``--command-timeout-ms``) ->
  output 0 V, EMCY 0x8250 once; the next valid command clears it (EMCY 0x0000). A frame that fails
  its length or CRC check is ignored (EMCY 0x8210, at most once per 100 ms).
* **Heartbeats** every ``heartbeat_period`` (50 ms) from all three nodes; the D/A's carries the
  voltage it is applying and its timeout flag, so a test (or ``cantools monitor``) sees the valve.
  While SYNCs come, a round goes right after the A/D answer to the first SYNC past its time, so the
  target takes it after its read, not inside the next read's deadline. This is the emulator's
  choice, for this VM's slow frames: real nodes send heartbeats on their own timers, so on a rig one
  can land in a read's window (three frames: ~0.4 ms of a 500 kbit/s bus).

Fault injection (what), active inside an injection window (when: from ``--fault-after S`` seconds
after the first SYNC, default 0, or from SIGUSR1 with ``--fault-on-signal``; SIGUSR2 closes the window,
SIGUSR1 opens it again):

  --drop-rate P             each A/D frame is not sent with probability P (its counter is used up)
  --delay-us N              A/D frames leave N us after the SYNC arrived
  --freeze-sensor NODE      that A/D node repeats its last frame byte for byte (hung node, stale buffer)
  --stop-after S            the A/D nodes stop answering S s after the window opened (heartbeats go on)
  --garbage-rate P          each A/D frame is replaced with probability P by garbage: random bytes,
                            or a well-framed frame with a random value, or a wrong SYNC echo

SIGTERM / SIGINT: the D/A goes to 0 V, a last heartbeat (state Stopped) is sent, the bus is closed,
exit 0. Every 5 s (``--status-period``) an INFO line reports SYNCs, commands, the applied voltage and
the CAN path's timing as the nodes see it: how long after its SYNC arrived each command arrived
(the command delay from the A/D sample to the D/A, on the emulator's clock, the prepared sample
being taken at most a few tens of us before the SYNC's arrival), how late this process took a SYNC
after it arrived (the bus's receive stamp; ``late``: how many it took later than the [can]
deadline, whose answers could not be in time) and how long the nodes then took to answer it,
p50/p99/max over the last 65536; ``--stats-json FILE`` writes them at exit, with the SYNCs answered
from a prepared sample and those taken while polling.

Scheduling (real I/O nodes answer a SYNC in microseconds; at normal priority this process's answers
miss the target's 500 us read deadline often enough to trip ``stale_sensor``): by default SCHED_FIFO
70 (``--priority``; below the target's loop at 80), falling back to normal scheduling with a WARNING
when not permitted, and pinned off the CPU the target's loop takes by default (``--cpu auto``: every
allowed CPU but the last; ``none`` leaves the affinity alone). Its CPUs are kept from idling
around each SYNC's due time (``--keep-awake on``, the default: a SCHED_IDLE busy child per CPU,
:func:`keep_awake`; with ``--cpu none`` every CPU but the target loop's), because a
halted vCPU takes the host tens of microseconds to milliseconds to wake for a SYNC; so kept awake,
the nodes sleep in the bus's receive for the SYNC (``[can] wait`` ``auto``) and leave the CPU to the
target's communication process. ``--wait spin`` (the ``auto`` of ``--keep-awake off`` on
udp_multicast, drivers/can/bus.py ``CanConfig.spins``) polls the bus from 150 us before a SYNC is
due until it comes (400 us at most) instead; a SYNC is due on the grid of the SYNC period kept at
the earliest arrivals seen (``Emulator._next_due``: the target's loop keeps absolute deadlines). Frames are
taken from the socket 32 at most between the loop's periodic duties (heartbeats, command timeout,
tick), and of several SYNCs queued at once (after a stall of
this process) only the newest is answered: answers to the older ones would come after their
deadline and cost the target's next read, and answering all of them kept this process behind for
good (``skipped`` in the status line). A SYNC with a sample prepared for it is answered with its
prepared, packed frames as soon as it is received, before the rest of the batch is read
(``Emulator._fast_answer``), unless it arrived more than 0.4 period before (then newer ones may be
queued: the batch decides) or a fault injection is on.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import logging
import math
import mmap
import os
import random
import signal
import sys
import time

import can
from hsa_rig.drivers.can.bus import (
    WAITS,
    CanConfig,
    describe_error,
    load_can_file,
    open_bus,
    parse_can_config,
    with_overrides,
)
from hsa_rig.drivers.can.codec import (
    EMCY_NO_ERROR,
    EMCY_PDO_REJECTED,
    EMCY_RPDO_TIMEOUT,
    MODE_NULL,
    NMT_OPERATIONAL,
    NMT_STOPPED,
    STATUS_OK,
    STATUS_OVER_RANGE,
    FrameError,
    Nodes,
    RigCodec,
)
from hsa_rig.drivers.can.timings import LatencyWindow
from hsa_rig.drivers.config import ConfigError, RigConfig, load_rig
from hsa_rig.drivers.hal import HALError
from hsa_rig.drivers.keepawake import WINDOW as _WINDOW
from hsa_rig.drivers.keepawake import awake_window, keep_awake, stop_keep_awake
from hsa_rig.drivers.sim.plant import Plant
from hsa_rig.drivers.sim.sensors import SensorModel
from hsa_rig.protocol.exitcodes import EPILOG, version

log = logging.getLogger("hsa.emulator")
_BATCH = 32  # frames the run loop takes from the socket before its periodic duties
GRID_GAP_PERIODS = 50  # no SYNC for this many periods: the SYNC grid is anchored anew (_next_due)
GRID_EARLY = 0.1  # of a period: how far before its slot on the grid a SYNC is still taken as early
GRID_FAR = 0.25  # of a period: a SYNC later than this after its slot is far off the grid
GRID_RELOCK = 8  # SYNCs in a row far off the grid move it to them
SPIN_BEFORE = 150e-6  # s before the next SYNC is due that a spinning emulator starts polling
# s it polls at most for that SYNC (then it sleeps until the next event): to 250 us after its due
# time on the grid, where all but the late SYNCs come; every us of it is CPU that the target's
# communication process on the same CPU does not get (600 us left a test's zenoh session short)
SPIN_WINDOW = 400e-6
# (both at most 0.15 / 0.4 of the rig's period)

DEFAULT_PRIORITY = 70  # SCHED_FIFO of the I/O nodes: below the target's loop (80), above everything else
TIMINGS_TOP = 5e-3  # s: the emulator's timings are binned to 1 us up to here, exact beyond (stalls)
KEEP_AWAKE_DEFAULT = "on"  # --keep-awake: see keep_awake
# the keep-awake window around the next SYNC's due time (at most 0.2 / 0.45 of the period): the
# CPU is kept busy only there, where SYNCs come (arrival - due on this VM: p90 120-310 us)
AWAKE_BEFORE = 200e-6
AWAKE_AFTER = 450e-6
CPU_DEFAULT = "auto"  # --cpu: off the loop's CPU (see loop_cpu)


class Timings(LatencyWindow):
    """The last 65536 values of one interval (s), for percentiles in the status line and the stats
    file, with 1 us bins up to TIMINGS_TOP (drivers/can/timings.py): a status line costs a cumsum,
    not three sorts of the window (those stalled the SYNC answers up to 78 ms at SCHED_FIFO)."""

    __slots__ = ()

    def __init__(self) -> None:
        super().__init__(TIMINGS_TOP)

    def summary(self) -> dict:
        """n (all values seen), p50, p99, max (us) over the kept window; None when empty."""
        d = self.percentiles_us()
        d["n"] = self.n
        return d

    def text(self) -> str:
        d = self.summary()
        if not d["n"]:
            return "-"
        return f"p50 {d['p50']:.0f} p99 {d['p99']:.0f} max {d['max']:.0f} us"


class Faults:
    """What to inject, and the injection window."""

    def __init__(self, drop_rate: float = 0.0, delay_us: float = 0.0, freeze: str | None = None,
                 stop_after: float | None = None, garbage_rate: float = 0.0, fault_after: float = 0.0,
                 on_signal: bool = False) -> None:
        for name, p in (("drop-rate", drop_rate), ("garbage-rate", garbage_rate)):
            if not (math.isfinite(p) and 0.0 <= p <= 1.0):
                raise ValueError(f"--{name} must be a probability in [0, 1], got {p!r}")
        if not (math.isfinite(delay_us) and 0.0 <= delay_us <= 1e6):
            raise ValueError(f"--delay-us must be in [0, 1e6] us, got {delay_us!r}")
        if freeze not in (None, "position", "pressure"):
            raise ValueError(f"--freeze-sensor must be position or pressure, got {freeze!r}")
        if stop_after is not None and not (math.isfinite(stop_after) and stop_after >= 0.0):
            raise ValueError(f"--stop-after must be a time >= 0 s, got {stop_after!r}")
        if not (math.isfinite(fault_after) and fault_after >= 0.0):
            raise ValueError(f"--fault-after must be a time >= 0 s, got {fault_after!r}")
        self.drop_rate = drop_rate
        self.delay = delay_us * 1e-6
        self.freeze = freeze
        self.stop_after = stop_after
        self.garbage_rate = garbage_rate
        self.fault_after = fault_after
        self.on_signal = on_signal

    @property
    def any(self) -> bool:
        return bool(self.drop_rate or self.delay or self.freeze or self.stop_after is not None
                    or self.garbage_rate)

    def describe(self) -> str:
        parts = []
        if self.drop_rate:
            parts.append(f"drop {self.drop_rate:g}")
        if self.delay:
            parts.append(f"delay {self.delay * 1e6:.0f} us")
        if self.freeze:
            parts.append(f"freeze {self.freeze}")
        if self.stop_after is not None:
            parts.append(f"stop answering after {self.stop_after:g} s")
        if self.garbage_rate:
            parts.append(f"garbage {self.garbage_rate:g}")
        return ", ".join(parts) or "none"


class Emulator:
    """The three I/O nodes. :meth:`run` loops until :meth:`stop` (or SIGTERM in :func:`main`)."""

    def __init__(self, rig: RigConfig, cfg: CanConfig, seed: int = 0, faults: Faults | None = None,
                 actuation: str = "arrival", substep: float = 200e-6, bus: can.BusABC | None = None,
                 plant_clock: str = "wall", spins: bool | None = None) -> None:
        if actuation not in ("sync", "arrival", "latch"):
            raise ValueError(f"actuation must be sync, arrival or latch, got {actuation!r}")
        if actuation == "latch" and plant_clock != "sync":
            raise ValueError("actuation latch needs --plant-clock sync (the latch is a time in the SYNC "
                             "period)")
        if plant_clock not in ("wall", "sync"):
            raise ValueError(f"plant clock must be wall or sync, got {plant_clock!r}")
        if not (math.isfinite(substep) and 10e-6 <= substep <= 1e-3):
            raise ValueError(f"substep must be in [10, 1000] us, got {substep * 1e6:g} us")
        self.rig = rig
        self.cfg = cfg
        self.faults = faults or Faults()
        self.actuation = actuation
        self.plant_clock = plant_clock
        # poll the bus around the SYNC's due time ([can] wait; ``spins``: main's choice for auto)
        self.spins = cfg.spins if spins is None else spins
        self.awake: mmap.mmap | None = None  # keep-awake window (main: awake_window), set per SYNC
        self._awake_before = min(AWAKE_BEFORE, 0.2 * rig.dt)
        self._awake_after = min(AWAKE_AFTER, 0.45 * rig.dt)
        self._spin_before = min(SPIN_BEFORE, 0.15 * rig.dt)
        self._spin_window = min(SPIN_WINDOW, 0.4 * rig.dt)
        self.h = substep
        self.steps_per_sync = max(1, round(rig.dt / substep))
        # actuation latch: a hardware-timed output stage applies the command at SYNC + the rig's
        # command delay (valve.command_delay, what the controllers' model assumes), or on arrival
        # if it comes later (counted in cmd_applied); rounded to the substep
        self._latch_k = min(self.steps_per_sync, round(rig.valve.command_delay / substep))
        if plant_clock == "sync" and abs(self.steps_per_sync * substep - rig.dt) > 1e-9:
            raise ValueError(f"with --plant-clock sync the substep must divide the period {rig.dt:g} s")
        self.codec = c = RigCodec(cfg.nodes)
        self.plant = Plant(rig, seed, max_substep=min(substep, 2e-4))  # (see _step)
        self.sensors = SensorModel(rig, seed)
        self.rng = random.Random(seed * 7919 + 17)
        self.u_max = rig.valve.u_max
        self.da_res = rig.valve.resolution
        self.bus = bus if bus is not None else open_bus(cfg, [c.sync_id, c.cmd_id], "rig emulator")
        self._own_bus = bus is None
        self._send_frame = getattr(self.bus, "send_frame", None)
        # prepared answers packed ahead when the bus can (drivers/can/leanudp.py): the SYNC is then
        # answered by two sendto calls before anything else is done (_fast_answer)
        self._pack = getattr(self.bus, "pack", None)
        self._send_packed = getattr(self.bus, "send_packed", None)
        self._running = True
        # plant clock
        self._t0: float | None = None  # perf_counter of the first SYNC
        self._steps = 0
        self._sync_wall = 0.0  # perf_counter of the last SYNC (when it was handled)
        self._sync_arrival = 0.0  # perf_counter of the last SYNC's arrival (the bus's stamp)
        self._far = 0  # SYNCs in a row far later than the grid (on_sync), and the least of them
        self._far_min = 0.0
        # the SYNC grid (_next_due): a perf_counter time on it, kept at the earliest arrivals seen
        self._phase = 0.0
        self._in_backlog = False  # run loop: a newer SYNC is queued behind the frame being handled
        self.n_prepared = 0  # SYNCs answered with the sample prepared ahead of them
        self.n_spun = 0  # batches with a SYNC that the loop received while polling (spinning)
        self._done = 0  # sync clock: substeps of the current period already stepped
        # D/A
        self.applied = 0.0  # V on the valve now
        self._pending_u: float | None = None  # sync actuation: applied at the next SYNC
        self._last_cmd: float | None = None  # perf_counter of the last valid command
        self._timed_out = False
        self._last_reject = -1.0
        # A/D
        self._counter = [0, 0]
        self._last_frame: list[bytes | None] = [None, None]
        self._frozen: list[bytes | None] = [None, None]
        self._queue: list[tuple[float, int, int, bytes]] = []  # (due, seq, id, data), delayed frames
        self._qseq = 0
        # injection window
        self._window_open: float | None = None  # perf_counter when it opened
        self._window_closed = self.faults.on_signal
        # counters
        self.n_sync = 0
        self.n_cmd = 0
        self.n_rejected = 0
        self.n_sent = 0
        self.n_dropped = 0
        self.n_garbage = 0
        self.n_cmd_stale = 0  # commands that arrived after the SYNC following theirs
        self.n_sync_skipped = 0  # SYNCs not answered: a newer one was queued behind (run loop)
        self.n_taken_late = 0  # SYNCs this process took more than the [can] deadline after they arrived
        self._sync_seen = -1
        self.n_stalls = 0  # loop iterations that woke > 3 ms later than asked (scheduling stalls)
        # the CAN path's timing as the nodes see it (emulator clock): a command answering the current
        # SYNC arrived this long after that SYNC was handled (~ the A/D sample); with the sync
        # plant clock and arrival actuation it takes effect at that offset rounded to the substep
        self.cmd_offset = Timings()
        self.cmd_applied = Timings()
        self.answer = Timings()  # SYNC handled -> both A/D frames handed to the bus (this process's share)
        # SYNC arrival (the bus's receive stamp, time.time() clock) -> handled here: how late this
        # process took it (its wake-ups, its backlog); only on buses that stamp on that clock
        self.taken = Timings()
        self._stamped = cfg.arrival_stamps
        self._next_hb = 0.0
        self._next_status = 0.0
        self._tick_at = math.inf  # mid-cycle plant tick
        self._cmd_in_period = False  # this SYNC's command has arrived (and landed)
        self._request: str | None = None
        self._prepared: tuple | None = None  # (sync, t, sample, counters, frames, packed): prepare
        self.rt: dict = {}  # what _rt_setup applied (main)
        self.trace: list[tuple] | None = None  # per SYNC: (sync, wall s, plant t, y, y measured, p_L, u)

    # --- control ---------------------------------------------------------------------------------

    def stop(self, *_args) -> None:
        self._running = False

    def request(self, signum: int, _frame=None) -> None:
        """Signal handler: SIGUSR1 opens the fault window, SIGUSR2 closes it (acted on in the loop)."""
        self._request = "open" if signum == signal.SIGUSR1 else "close"

    def open_window(self) -> None:
        self._window_closed = False
        self._window_open = time.perf_counter()
        self._frozen = [None, None]
        log.info("fault injection ON: %s", self.faults.describe())

    def close_window(self) -> None:
        self._window_closed = True
        self._window_open = None
        self._frozen = [None, None]
        log.info("fault injection OFF")

    def injecting(self, now: float) -> bool:
        if not self.faults.any or self._window_closed or self._t0 is None:
            return False
        if self._window_open is None:
            if now - self._t0 < self.faults.fault_after:
                return False
            self._window_open = now
            log.info("fault injection ON: %s", self.faults.describe())
        return True

    # --- plant -----------------------------------------------------------------------------------

    def advance_to(self, now: float) -> None:
        if self._t0 is None or self.plant_clock == "sync":
            return
        target = round((now - self._t0) / self.h)
        n = target - self._steps
        if n <= 0:
            return
        if n > 5000:  # emulator stalled > 1 s: step 1 s of physics, drop the rest of the gap
            log.warning("plant clock stalled %.2f s; stepping 1 s of it", n * self.h)
            self._steps = target - 5000
            n = 5000
        self._step(self.applied, n)
        self._steps = target

    def _step(self, u: float, n: int) -> None:
        """``n`` substeps of ``h`` with ``u`` held, in one Plant.step call per second of them (its
        limit), as the sim backend steps a period: one call costs the plant's setup once instead of
        once per substep (~half of a 200 us substep's cost). The plant integrates in steps of
        ``min(h, 200 us)``, as it did stepping one substep a call."""
        per = max(1, int(1.0 / self.h))
        while n > 0:
            k = min(n, per)
            self.plant.step(u, k * self.h)
            n -= k

    # --- frames ----------------------------------------------------------------------------------

    def _send(self, arb_id: int, data: bytes, packed: bytes | None = None) -> None:
        """Send one frame (``packed``: its datagram from :meth:`prepare`, sent as it is)."""
        try:
            if packed is not None:
                self._send_packed(packed, 0.01)
            elif self._send_frame is not None:  # (drivers/can/leanudp.py: no can.Message to build)
                self._send_frame(arb_id, data, 0.01)
            else:
                self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False),
                              timeout=0.01)
            self.n_sent += 1
        except (can.CanError, OSError) as exc:
            raise HALError(f"rig emulator: send on {self.cfg.label} failed: {describe_error(exc)}") from None

    def _emit(self, now: float, arb_id: int, data: bytes) -> None:
        delay = self.faults.delay if self.injecting(now) else 0.0
        if delay > 0.0:
            self._qseq += 1
            heapq.heappush(self._queue, (now + delay, self._qseq, arb_id, data))
        else:
            self._send(arb_id, data)

    def _garbage(self, k: int, good: bytes, sync: int) -> bytes:
        c = self.codec
        r = self.rng
        kind = r.randrange(3)
        if kind == 0:  # noise: random length and bytes (fails length or CRC)
            return bytes(r.randrange(256) for _ in range(r.randrange(9)))
        if kind == 1:  # well framed, random value (SYNC echo and counter right)
            b = bytearray(good)
            for i in ((0, 1, 2) if k == 0 else (0, 1, 2, 3)):
                b[i] = r.randrange(256)
            b[7] = 0
            return c._seal(c.pos_id if k == 0 else c.pres_id, bytes(b))
        b = bytearray(good)  # well framed, wrong SYNC echo
        b[3 if k == 0 else 4] = (sync + r.randrange(100, 200)) & 0xFF
        return c._seal(c.pos_id if k == 0 else c.pres_id, bytes(b))

    def _measure(self) -> tuple:
        """The A/D nodes' sample of the plant now: (plant t, y, y measured, p_L, p_L measured, p_s
        measured, position status, pressure status, applied V)."""
        pl = self.plant
        y, p_L, p_s = pl.y, pl.p_L, pl.p_s
        ym, plm, psm = self.sensors.measure(y, p_L, p_s)
        s = self.rig.sensors
        st_y = STATUS_OVER_RANGE if abs(y) > s.position_range else STATUS_OK
        st_p = STATUS_OVER_RANGE if (abs(p_L) > s.pressure_range or p_s > s.pressure_range) else STATUS_OK
        return (pl.t, y, ym, p_L, plm, psm, st_y, st_p, self.applied)

    def _encode(self, m: tuple, sync: int, counters: tuple[int, int]) -> list[tuple[int, bytes]]:
        c = self.codec
        return [(c.pos_id, c.encode_position(m[2], sync, m[6], counters[0])),
                (c.pres_id, c.encode_pressure(m[4], m[5], sync, m[7], counters[1]))]

    def prepare(self) -> None:
        """Sample the plant for the next SYNC ahead of it, once this period's valve voltage is known
        (the command has landed, or actuation sync), and encode the two TPDOs, so that the SYNC is
        answered by sending them: a real node's answer takes microseconds, this process's stepping
        and encoding ~60-200 us on this VM, which came off the read's 500 us deadline.

        Plant clock ``sync``: the rest of the period is stepped (as before, at the tick), so the
        sample is the one the SYNC would take. Plant clock ``wall``: the plant is stepped to the
        expected SYNC time (on the SYNC grid: :meth:`_next_due`) and sampled there, as an A/D node
        sampling on its own clock synchronised to the SYNC period does; :meth:`on_sync` uses the
        sample only for the SYNC counter it was encoded for and a SYNC at most half a period after
        that time (later: the plant is stepped on and sampled at the SYNC, as without this). A
        command landing after the sample takes effect from the sample's time on."""
        if self._prepared is not None or self._t0 is None or self._in_backlog:
            return
        dt = self.rig.dt
        if self.plant_clock == "sync":
            n = self.steps_per_sync - self._done
            self._step(self.applied, n)
            self._steps += max(0, n)
            self._done = self.steps_per_sync
            t_next = self._sync_wall + dt
        else:
            # the next SYNC's earliest plausible arrival (_next_due), so a SYNC on time is not
            # answered with a sample from after it, nor the one after a late SYNC
            t_next = self._next_due()
            self.advance_to(t_next)
        m = self._measure()
        sync = (self._sync_seen + 1) & 0xFF
        ctr = ((self._counter[0] + 1) & 0xF, (self._counter[1] + 1) & 0xF)
        frames = self._encode(m, sync, ctr)
        packed = (tuple(self._pack(a, d) for a, d in frames)
                  if self._pack is not None and self._send_packed is not None else None)
        self._prepared = (sync, t_next, m, ctr, frames, packed)

    def _next_due(self) -> float:
        """The next SYNC's earliest plausible arrival (perf_counter): on the grid of the SYNC period
        (the target's loop keeps absolute deadlines), kept at the earliest arrivals seen
        (:meth:`on_sync`), not the last SYNC's arrival plus a period. A SYNC taken late (this
        process woke late) would otherwise push the next spin window and sample late too, so that
        the next SYNC came before the window, was taken late again, and the answers trailed the
        target's deadline for cycles on end (measured: runs of 5-10 answers 640-750 us after their
        SYNC, each a bad reading)."""
        dt = self.rig.dt
        return self._phase + (math.floor((self._sync_arrival - self._phase) / dt + GRID_EARLY) + 1) * dt

    def on_sync(self, sync: int, now: float, answer: bool = True, arrival: float | None = None,
                sent: bool = False) -> None:
        """SYNC ``sync`` handled at ``now``: sample and answer (``answer=False``: a newer SYNC is
        queued behind it, so only its period is accounted, counted in ``n_sync_skipped``).
        ``arrival``: when it arrived (perf_counter; the bus's stamp), else ``now``. ``sent``: the
        prepared answer already went out (:meth:`_fast_answer`); the rest is accounted here."""
        t_in = time.perf_counter()
        answer = answer or sent
        prep, self._prepared = self._prepared, None
        fast = sent or self._fits(prep, sync, now)
        dt = self.rig.dt
        # (a stamp more than 1 s old, or from the future, is not an arrival: a bus keeping senders'
        # stamps, python-can's virtual with preserve_timestamps)
        arr = arrival if arrival is not None and now - 1.0 <= arrival <= now else now
        if self._t0 is None:
            self._t0 = now
            self._phase, self._far = arr, 0
            self._next_hb = now
            log.info("first SYNC: plant clock started")
        else:
            if self.plant_clock == "sync":  # the rest of the period that this SYNC ends
                n = self.steps_per_sync - self._done
                self._step(self.applied, n)
                self._steps += max(0, n)
                self._done = 0
            if arr - self._sync_arrival > GRID_GAP_PERIODS * dt:  # the target paused or restarted
                self._phase, self._far = arr, 0
            elif answer or arrival is not None:  # (a skipped SYNC's handling time says nothing)
                # the SYNC grid: where the earliest arrivals are. This one's slot on it is the one at
                # most GRID_EARLY of a period before it (the target's loop starts a cycle late, never
                # early: a SYNC up to 0.9 of a period late keeps its slot). An earlier arrival moves
                # the grid to it, a later one by 50 ns (forgotten at 50 us/s); GRID_RELOCK SYNCs in a
                # row more than GRID_FAR of a period late move it to the earliest of them: the grid
                # was off (anchored on a late first cycle: kept as an offset from a first SYNC half a
                # period off the target's grid, it sat at -dt/2 and every other SYNC was due a period
                # away), or the target's cadence moved.
                q = (arr - self._phase) / dt
                r = (q - math.floor(q + GRID_EARLY)) * dt  # in [-GRID_EARLY, 1 - GRID_EARLY) periods
                if r < 0.0:
                    self._phase += r
                    self._far = 0
                elif r > GRID_FAR * dt:  # late, or the grid is off: GRID_RELOCK in a row say which
                    self._far_min = r if self._far == 0 else min(self._far_min, r)
                    self._far += 1
                    if self._far >= GRID_RELOCK:
                        self._phase += self._far_min
                        self._far = 0
                else:
                    self._phase += min(r, 5e-8)
                    self._far = 0
        self._sync_arrival = max(self._sync_arrival, arr)
        if self.awake is not None:  # the keep-awake children: busy around the next SYNC's due time
            due = self._next_due()
            _WINDOW.pack_into(self.awake, 0, due - self._awake_before, due + self._awake_after)
        if not answer:
            self.n_sync_skipped += 1
        elif fast:
            _, _, m, ctr, frames, _ = prep
            self.n_prepared += 1
        else:
            self.advance_to(now)
            if self.actuation == "sync" and self._pending_u is not None:
                self.applied = self._pending_u
                self._pending_u = None
            m = self._measure()
            ctr = ((self._counter[0] + 1) & 0xF, (self._counter[1] + 1) & 0xF)
            frames = self._encode(m, sync, ctr)
        if answer:
            self._counter[0], self._counter[1] = ctr
            if not sent:
                self._answer(frames, sync, now)
                self.answer.add(time.perf_counter() - t_in)
        # the rest is off the answer's critical path
        self._sync_wall = now
        self.advance_to(now)  # (wall clock: a prepared sample's SYNC came late, or was skipped)
        if self.actuation == "sync" and self._pending_u is not None:
            self.applied = self._pending_u
            self._pending_u = None
        self._tick_at = now + 0.6 * self.rig.dt
        self._cmd_in_period = False
        self.n_sync += 1
        self._sync_seen = sync
        if answer:
            if self.trace is not None:
                self.trace.append((sync, now, m[0], m[1], m[2], m[3], m[8]))
            if now >= self._next_hb:
                self._heartbeat_round(now)

    def _fits(self, prep: tuple | None, sync: int, now: float) -> bool:
        """May SYNC ``sync``, taken at ``now``, be answered with the prepared sample ``prep``? It
        was prepared for that SYNC and, on the wall plant clock, for a time at most half a period
        before ``now`` (later: the sample would be too old; the plant is sampled at the SYNC)."""
        return (prep is not None and prep[0] == sync
                and (self.plant_clock == "sync" or now - prep[1] <= 0.5 * self.rig.dt))

    def _fast_answer(self, msg: can.Message, now: float) -> bool:
        """Answer a SYNC just received at ``now`` with its prepared, packed frames before anything
        else (decoding the batch, the grid, the counters: :meth:`on_sync` does those after, with
        ``sent=True``). Only for the SYNC the sample was prepared for, on time for it (as on_sync's
        rule), outside an injection (faults go through :meth:`_answer`). -> whether it answered."""
        prep = self._prepared
        if (prep is None or prep[5] is None or msg.arbitration_id != self.codec.sync_id
                or msg.is_error_frame or msg.is_remote_frame):
            return False
        try:
            sync = self.codec.decode_sync(msg.data)
        except FrameError:
            return False
        if not self._fits(prep, sync, now) or self.injecting(now):
            return False
        # nor a SYNC that came long before it was taken (this process stalled): newer ones may be
        # queued behind it, and the run loop answers only the newest of those (by its arrival stamp
        # where the bus stamps arrivals, else by when it is taken)
        dt = self.rig.dt
        if not (time.time() - msg.timestamp <= 0.4 * dt) if self._stamped else now - prep[1] > 0.5 * dt:
            return False
        for k, ((arb_id, data), packed) in enumerate(zip(prep[4], prep[5], strict=True)):
            self._send(arb_id, data, packed)
            self._last_frame[k] = data
        self.answer.add(time.perf_counter() - now)
        return True

    def _answer(self, frames: list[tuple[int, bytes]], sync: int, now: float) -> None:
        """Send the TPDOs answering SYNC ``sync``, through the injected faults."""
        inj = self.injecting(now)
        f = self.faults
        if inj and f.stop_after is not None and now - self._window_open >= f.stop_after:
            return
        for k, (arb_id, data) in enumerate(frames):
            out = data
            if inj:
                if f.freeze == ("position", "pressure")[k]:
                    if self._frozen[k] is None:
                        self._frozen[k] = self._last_frame[k] or data
                    out = self._frozen[k]
                if f.garbage_rate and self.rng.random() < f.garbage_rate:
                    out = self._garbage(k, data, sync)
                    self.n_garbage += 1
                if f.drop_rate and self.rng.random() < f.drop_rate:
                    self.n_dropped += 1
                    continue
            self._last_frame[k] = data
            self._emit(now, arb_id, out)

    def on_command(self, data: bytes, now: float) -> None:
        try:
            cmd = self.codec.decode_command(data)
        except FrameError as exc:
            self.n_rejected += 1
            if now - self._last_reject > 0.1:
                self._last_reject = now
                log.warning("D/A: command rejected: %s", exc)
                self._send(self.codec.emcy_id["valve"], self.codec.encode_emcy(
                    "valve", EMCY_PDO_REJECTED, 0x11, self.applied))
            return
        self.n_cmd += 1
        if cmd.sync != self._sync_seen:
            self.n_cmd_stale += 1  # computed for an older SYNC: arrived after the next one
        elif self._t0 is not None:
            self.cmd_offset.add(now - self._sync_wall)
        u = 0.0 if cmd.mode == MODE_NULL else max(-self.u_max, min(self.u_max, cmd.u))
        if self.da_res > 0.0:
            u = max(-self.u_max, min(self.u_max, round(u / self.da_res) * self.da_res))
        self._last_cmd = now
        if self._timed_out:
            self._timed_out = False
            log.info("D/A: commands back after timeout")
            self._send(self.codec.emcy_id["valve"], self.codec.encode_emcy("valve", EMCY_NO_ERROR))
        if self.actuation in ("arrival", "latch"):
            if self.plant_clock == "sync":  # the command lands d into the period: step up to there
                k = round((now - self._sync_wall) / self.h)
                if self.actuation == "latch":  # not before the output latch; a later one on arrival
                    k = max(k, self._latch_k)
                k = min(self.steps_per_sync, k)
                if cmd.sync == self._sync_seen:
                    self.cmd_applied.add(max(k, self._done) * self.h)
                    self._cmd_in_period = True
                self._step(self.applied, k - self._done)
                self._steps += max(0, k - self._done)
                self._done = max(self._done, k)
            else:
                self.advance_to(now)
                self._cmd_in_period = self._cmd_in_period or cmd.sync == self._sync_seen
            self.applied = u
        else:
            self._pending_u = u
        if self._cmd_in_period or self.actuation == "sync":
            self.prepare()  # this period's voltage is known: sample for the next SYNC now

    def _tick(self) -> None:
        """The mid-cycle tick: :meth:`prepare` if this period's valve voltage is known by now
        (actuation sync, or this SYNC's command has landed: it normally did, at its arrival)."""
        if self._t0 is not None and (self.actuation == "sync" or self._cmd_in_period):
            self.prepare()

    def _check_timeout(self, now: float) -> None:
        if self._last_cmd is None or self._timed_out:
            return
        if now - self._last_cmd > self.cfg.command_timeout:
            self.advance_to(now)
            self._timed_out = True
            self._pending_u = None
            held = self.applied
            self.applied = 0.0
            log.warning("D/A: no command for %.0f ms: output to 0 V (was %.3f V)",
                        (now - self._last_cmd) * 1e3, held)
            self._send(self.codec.emcy_id["valve"],
                       self.codec.encode_emcy("valve", EMCY_RPDO_TIMEOUT, 0x11, held))

    def _heartbeats(self, now: float, state: int = NMT_OPERATIONAL) -> None:
        c = self.codec
        inj = self.injecting(now)
        for node in ("valve", "position", "pressure"):
            data = c.encode_heartbeat(node, state, applied=self.applied, timeout=self._timed_out,
                                      injecting=inj)
            self._send(c.hb_id[node], data)

    def _hb_due(self) -> float:
        """When the run loop sends the next heartbeat round itself: while SYNCs come,
        :meth:`on_sync` sends it right after the first answer past its time (on the target's side
        it is then queued behind that read's A/D frames and taken at the write; sent between a write
        and the next SYNC, its three frames came first in that read's window, inside the deadline);
        the loop only when no SYNC came for half a heartbeat period."""
        if self._t0 is None:
            return math.inf
        return max(self._next_hb, self._sync_wall + 0.5 * self.cfg.heartbeat_period)

    def _heartbeat_round(self, now: float) -> None:
        self._heartbeats(now)
        self._next_hb += self.cfg.heartbeat_period
        if self._next_hb < now:
            self._next_hb = now + self.cfg.heartbeat_period

    # --- main loop -------------------------------------------------------------------------------

    def run(self) -> None:
        c = self.codec
        now = time.perf_counter
        sync_id, cmd_id = c.sync_id, c.cmd_id
        log.info("emulator ready on %s: nodes valve=%d position=%d pressure=%d, plant clock %s, "
                 "actuation %s, faults: %s%s", self.cfg.label, c.nodes.valve, c.nodes.position,
                 c.nodes.pressure, self.plant_clock, self.actuation, self.faults.describe(),
                 " (waiting for SIGUSR1)" if self.faults.on_signal and self.faults.any else "")
        self._next_status = now() + self.status_period
        while self._running:
            t = now()
            wait = 0.005
            if self._queue:
                wait = min(wait, self._queue[0][0] - t)
            if self._t0 is not None:
                wait = min(wait, self._hb_due() - t, self._tick_at - t)
            # spinning ([can] wait, CanConfig.spins): poll from SPIN_BEFORE before the next SYNC is
            # due (on the SYNC grid: _next_due) for at most SPIN_WINDOW, else sleep
            spin_from = (self._next_due() - self._spin_before
                         if (self.spins and self._t0 is not None) else math.inf)
            try:
                wait = max(wait, 0.0)
                spun = spin_from <= t < spin_from + self._spin_window
                if spun:
                    end = min(t + wait, spin_from + self._spin_window)
                    while True:
                        msg = self.bus.recv(0.0)
                        if msg is not None or now() >= end:
                            break
                else:  # (sleep at most until the spin begins; past its window, as without it)
                    msg = self.bus.recv(min(wait, spin_from - t) if t < spin_from else wait)
            except (can.CanError, OSError) as exc:
                raise HALError(f"rig emulator: receive on {self.cfg.label} failed: "
                               f"{describe_error(exc)}") from None
            t_prev, t = t, now()
            t_rx, first = t, msg  # (taken: the first frame of the batch)
            fast = msg is not None and self._prepared is not None and self._fast_answer(msg, t)
            if t - t_prev > wait + 0.003:
                self.n_stalls += 1
                log.debug("stalled: woke %.1f ms after a %.1f ms wait", (t - t_prev) * 1e3, wait * 1e3)
            # everything already queued (up to _BATCH frames) is handled before the timeout check:
            # after a stall of this process, commands waiting in the socket must not count as
            # missing. Of several SYNCs queued only the newest is answered: the older ones' answers
            # would come after their deadline (the target counts them late, and receiving them costs
            # its next read time), and answering them all keeps this process behind for good. The
            # bound keeps the heartbeats and the command timeout going when frames never stop.
            batch = []
            while msg is not None:
                if not msg.is_error_frame:
                    batch.append(msg)
                if len(batch) >= _BATCH:
                    break
                msg = self._recv_nowait()
            cut = msg is not None  # more is queued: even the newest SYNC here may be stale
            t = now()
            syncs: dict[int, int] = {}  # batch index -> decoded SYNC counter
            for i, m in enumerate(batch):
                if m.arbitration_id == sync_id:
                    try:
                        syncs[i] = c.decode_sync(m.data)
                    except FrameError:
                        self.n_rejected += 1
            newest = max(syncs, default=-1)
            last_sync = -1 if cut else newest
            if fast and newest > 0 and syncs.get(0) == syncs[newest]:
                last_sync = -1  # (the same SYNC again, a duplicated datagram: answered once, above)
            off = None  # perf_counter - time.time(): a frame's receive stamp on this clock
            if newest >= 0:
                self.n_spun += spun
                if self._stamped:
                    off = t - time.time()
                    lag = (t_rx if batch[newest] is first else t) - (batch[newest].timestamp + off)
                    if 0.0 <= lag <= 1.0:  # (see on_sync: a stamp that is no arrival)
                        self.taken.add(lag)
                        if lag > self.cfg.deadline:  # its answer cannot be in by the target's deadline
                            self.n_taken_late += 1
            for i, m in enumerate(batch):
                self._in_backlog = i < newest
                if i in syncs:
                    sent = fast and m is first  # (the frame _fast_answer answered)
                    self.on_sync(syncs[i], t, answer=sent or i == last_sync,
                                 arrival=None if off is None else m.timestamp + off, sent=sent)
                elif m.arbitration_id == cmd_id:
                    self.on_command(bytes(m.data), t)
            self._in_backlog = False
            if batch:
                t = now()
            q = self._queue
            while q and q[0][0] <= t:
                _, _, arb_id, data = heapq.heappop(q)
                self._send(arb_id, data)
            self._check_timeout(t)
            if self._t0 is not None:
                self.advance_to(t)
                if t >= self._tick_at:
                    self._tick_at = math.inf
                    self._tick()
                if t >= self._hb_due():
                    self._heartbeat_round(t)
            if self._request is not None:
                r, self._request = self._request, None
                self.open_window() if r == "open" else self.close_window()
            if t >= self._next_status and self._status_slot(t):
                self._next_status = t + self.status_period
                self.log_status()
        self.shutdown()

    status_period = 5.0

    def _status_slot(self, t: float) -> bool:
        """May the status line (~0.2 ms of formatting and a write) go now? Right after a SYNC's
        answer (the next SYNC is most of a period away), or while no SYNCs come."""
        since = t - self._sync_wall
        return self._t0 is None or since < 0.3 * self.rig.dt or since > 2.0 * self.rig.dt

    def _recv_nowait(self) -> can.Message | None:
        try:
            return self.bus.recv(0.0)
        except (can.CanError, OSError) as exc:
            raise HALError(f"rig emulator: receive on {self.cfg.label} failed: "
                           f"{describe_error(exc)}") from None

    def log_status(self) -> None:
        log.info("status: syncs %d, commands %d (rejected %d, late %d), frames sent %d (dropped %d, "
                 "garbage %d), stalls %d, plant t %.3f s y %.6f m, D/A applied %.3f V%s; command after "
                 "SYNC %s; SYNC taken %s after arrival (late %d), answered in %s, skipped %d, prepared %d, "
                 "taken while polling %d", self.n_sync,
                 self.n_cmd, self.n_rejected, self.n_cmd_stale, self.n_sent, self.n_dropped, self.n_garbage,
                 self.n_stalls, self.plant.t, self.plant.y, self.applied,
                 " (command timeout)" if self._timed_out else "", self.cmd_offset.text(), self.taken.text(),
                 self.n_taken_late, self.answer.text(), self.n_sync_skipped, self.n_prepared, self.n_spun)

    def stats(self) -> dict:
        """Counters and timings (us) for ``--stats-json``."""
        return {"syncs": self.n_sync, "commands": self.n_cmd, "rejected": self.n_rejected,
                "commands_late": self.n_cmd_stale, "frames_sent": self.n_sent, "dropped": self.n_dropped,
                "garbage": self.n_garbage, "stalls": self.n_stalls, "plant_clock": self.plant_clock,
                "actuation": self.actuation, "substep_us": self.h * 1e6,
                "command_after_sync_us": self.cmd_offset.summary(),
                "command_applied_after_sync_us": self.cmd_applied.summary(),
                "sync_taken_us": self.taken.summary(),
                "sync_answer_us": self.answer.summary(), "syncs_skipped": self.n_sync_skipped,
                "syncs_taken_late": self.n_taken_late,
                "syncs_prepared": self.n_prepared, "syncs_while_spinning": self.n_spun,
                "rt": dict(getattr(self, "rt", {}))}

    def write_stats(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.stats(), f, indent=1)

    def write_trace(self, path: str) -> None:
        with open(path, "w") as f:
            f.write("sync,wall_s,plant_t_s,y_m,y_measured_m,p_L_Pa,u_applied_V\n")
            for r in self.trace or ():
                f.write(",".join(f"{v:.9g}" for v in r) + "\n")

    def shutdown(self) -> None:
        self.applied = 0.0
        with contextlib.suppress(HALError):
            if self._t0 is not None:
                self._heartbeats(time.perf_counter(), NMT_STOPPED)
        self.log_status()
        log.info("emulator stopped: D/A at 0 V")
        if self._own_bus:
            with contextlib.suppress(can.CanError, OSError):
                self.bus.shutdown()


def loop_cpu() -> int | None:
    """The CPU hsa-target pins its real-time process to by default (target/rt.py default_cpu: the
    last CPU this process may use), or None on a single-CPU machine."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return None
    return cpus[-1] if len(cpus) > 1 else None


def parse_cpu(text: str) -> set[int] | None:
    """``--cpu``: ``auto`` (every allowed CPU but the loop's: :func:`loop_cpu`; no pinning on one
    CPU), ``none`` (no pinning) or a CPU number."""
    t = text.strip().lower()
    if t == "none":
        return None
    if t == "auto":
        lc = loop_cpu()
        if lc is None:
            return None
        return set(os.sched_getaffinity(0)) - {lc}
    try:
        n = int(t)
    except ValueError:
        raise ValueError(f"--cpu must be auto, none or a CPU number, got {text!r}") from None
    if n < 0 or n >= (os.cpu_count() or 1):
        raise ValueError(f"--cpu {n}: no such CPU (this machine has {os.cpu_count()})")
    return {n}


def _rt_setup(priority: int, cpus: set[int] | None) -> dict:
    """Real-time scheduling for the I/O nodes; each step logged, a refused one as a WARNING that says
    what it costs (never fatal: a desk without the capability still gets an emulator). Returns what
    was applied, for the stats file.

    Always: the garbage collector's existing objects are frozen (gc.freeze), so a full collection no
    longer walks the ~10^5 objects of numpy/cantools/python-can and cannot stall a SYNC answer for
    milliseconds; the steady state allocates nothing cyclic."""
    import gc

    gc.collect()
    gc.freeze()
    done: dict = {"priority": 0, "cpus": None}
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            done["cpus"] = sorted(cpus)
            log.info("rt: pinned to CPU %s", ",".join(map(str, sorted(cpus))))
        except (OSError, ValueError) as exc:
            log.warning("rt: cannot pin to CPU %s: %s", ",".join(map(str, sorted(cpus))), exc)
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            done["priority"] = priority
            log.info("rt: SCHED_FIFO priority %d", priority)
        except (OSError, ValueError) as exc:
            log.warning("rt: SCHED_FIFO %d not permitted (%s): running at normal priority, where the "
                        "A/D answers can miss the target's read deadline and trip stale_sensor; give "
                        "the process CAP_SYS_NICE (or run as root) for a usable CAN path", priority, exc)
    else:
        log.info("rt: normal scheduling (--priority 0)")
    return done


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hsa-rig-emulator",
        description="Play the rig's CAN I/O nodes (valve D/A, position and pressure A/D) with the "
                    "simulated plant, on a python-can bus.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Fault windows: faults act from --fault-after S after the first SYNC (or from SIGUSR1 "
               "with --fault-on-signal); SIGUSR2 ends them, SIGUSR1 starts them again.\n\n" + EPILOG)
    p.add_argument("--version", action="version", version=f"hsa-rig-emulator {version()}")
    p.add_argument("--config", metavar="F", help="TOML file with a [can] table (default: the rig config's)")
    p.add_argument("--rig-config", metavar="NAME", default="bench", help="rig preset or file (default bench)")
    p.add_argument("--can-interface", metavar="I", help="python-can interface (overrides the config)")
    p.add_argument("--can-channel", metavar="C", help="python-can channel (overrides the config)")
    p.add_argument("--seed", type=int, default=0,
                   help="plant disturbance phases and sensor noise (default 0)")
    p.add_argument("--node-ids", type=int, nargs=3, metavar=("VALVE", "POSITION", "PRESSURE"),
                   help="CANopen node ids (default from config, else 1 2 3)")
    p.add_argument("--actuation", choices=("sync", "arrival", "latch"), default="arrival",
                   help="D/A applies a command when it arrives (default), at the next SYNC "
                        "(CANopen synchronous RPDO: one cycle later), or latched at SYNC + the rig's "
                        "valve.command_delay (a hardware-timed output; on arrival if later; needs "
                        "--plant-clock sync)")
    p.add_argument("--plant-clock", choices=("wall", "sync"), default="wall",
                   help="plant time follows the wall clock (default) or advances one period per SYNC "
                        "(implies --actuation sync)")
    p.add_argument("--substep-us", type=float, default=200.0, help="plant substep (default 200 us)")
    p.add_argument("--command-timeout-ms", type=float,
                   help="D/A goes to 0 V after this long without a valid command (default [can] "
                        "command_timeout, 20 ms)")
    g = p.add_argument_group("fault injection")
    g.add_argument("--drop-rate", type=float, default=0.0, metavar="P",
                   help="drop each A/D frame with prob. P")
    g.add_argument("--delay-us", type=float, default=0.0, metavar="N", help="send A/D frames N us after SYNC")
    g.add_argument("--freeze-sensor", choices=("position", "pressure"), help="node repeats its last frame")
    g.add_argument("--stop-after", type=float, metavar="S",
                   help="A/D nodes stop answering S s into the window")
    g.add_argument("--garbage-rate", type=float, default=0.0, metavar="P",
                   help="replace each A/D frame by garbage with prob. P")
    g.add_argument("--fault-after", type=float, default=0.0, metavar="S",
                   help="open the fault window S s after the first SYNC (default 0)")
    g.add_argument("--fault-on-signal", action="store_true", help="open the fault window on SIGUSR1 only")
    p.add_argument("--priority", type=int, default=DEFAULT_PRIORITY,
                   help=f"SCHED_FIFO priority of the emulator (real I/O nodes answer in microseconds; "
                        f"default {DEFAULT_PRIORITY}, below the target's loop at 80; falls back to normal "
                        f"scheduling with a warning when not permitted; 0 = normal scheduling)")
    p.add_argument("--wait", choices=WAITS, metavar="auto|block|spin",
                   help="how the nodes wait for the next SYNC (overrides [can] wait; auto, the "
                        "default: block where its CPUs are kept awake (--keep-awake), else as [can] "
                        "wait's auto: spin on udp_multicast from 150 us before it is due for at most "
                        "400 us, sleep elsewhere)")
    p.add_argument("--keep-awake", choices=("on", "off"), default=KEEP_AWAKE_DEFAULT,
                   help="keep this process's CPUs from idling around each SYNC's due time (200 us "
                        "before to 450 us after) with a SCHED_IDLE busy loop per CPU, so that a "
                        "SYNC's wake-up is not delayed by a halted (virtual) CPU "
                        f"(default {KEEP_AWAKE_DEFAULT})")
    p.add_argument("--cpu", default=CPU_DEFAULT, metavar="auto|none|N",
                   help="CPU affinity: auto = every CPU but the one hsa-target's loop takes by default "
                        f"(the last), none = no pinning, N = that CPU (default {CPU_DEFAULT})")
    p.add_argument("--stats-json", metavar="FILE",
                   help="write the counters and the timings (command arrival after SYNC, SYNC answer "
                        "time) as JSON to FILE at exit")
    p.add_argument("--trace", metavar="FILE",
                   help="write a CSV row per SYNC (time, true and measured position, p_L, applied "
                        "voltage) to FILE at exit")
    p.add_argument("--status-period", type=float, default=5.0, metavar="S", help="INFO status line period")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s hsa-rig-emulator %(levelname)s %(message)s")
    try:
        rig = load_rig(args.rig_config)
        raw = load_can_file(args.config) if args.config else rig.extra.get("can", {})
        raw = with_overrides(raw, args.can_interface, args.can_channel)
        if args.node_ids:
            raw["nodes"] = dict(zip(("valve", "position", "pressure"), args.node_ids, strict=True))
        if args.command_timeout_ms is not None:
            raw["command_timeout"] = args.command_timeout_ms * 1e-3
        if args.wait is not None:
            raw["wait"] = args.wait
        cfg = parse_can_config(raw, f"{args.config or rig.source}: [can]", period=rig.dt)
        faults = Faults(args.drop_rate, args.delay_us, args.freeze_sensor, args.stop_after,
                        args.garbage_rate, args.fault_after, args.fault_on_signal)
        if not (math.isfinite(args.status_period) and args.status_period > 0):
            raise ValueError(f"--status-period must be > 0 s, got {args.status_period!r}")
        if args.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {args.seed}")
        if not 0 <= args.priority <= 99:
            raise ValueError(f"--priority must be 0 (normal scheduling) or a SCHED_FIFO priority 1-99, "
                             f"got {args.priority}")
        cpus = parse_cpu(args.cpu)
    except (ConfigError, ValueError, HALError) as exc:
        print(f"hsa-rig-emulator: {exc}", file=sys.stderr)
        return 2
    # (forked before the bus is opened: the children hold none of its sockets)
    if args.keep_awake == "on":
        # unpinned (--cpu none): every CPU but the target loop's (busy, it would take the loop's
        # host time: keep_awake)
        awake_cpus = cpus or (set(os.sched_getaffinity(0)) - {loop_cpu()})
    else:
        awake_cpus = set()
    window = awake_window()
    kids = keep_awake(awake_cpus, window)
    pids = list(kids.values())
    try:
        try:
            # kept awake, a CPU wakes for the SYNC in microseconds: the nodes sleep for it ([can]
            # wait auto) and leave the CPU to the target's communication process, instead of polling
            spins = False if (pids and cfg.wait == "auto") else None
            emu = Emulator(rig, cfg, args.seed, faults, args.actuation, args.substep_us * 1e-6,
                           plant_clock=args.plant_clock, spins=spins)
            emu.awake = window if pids else None
        except (ConfigError, ValueError, HALError) as exc:
            print(f"hsa-rig-emulator: {exc}", file=sys.stderr)
            return 2
        return _serve(emu, args, cpus, sorted(kids))
    finally:
        stop_keep_awake(pids)


def _serve(emu: Emulator, args: argparse.Namespace, cpus: set[int] | None, awake: list[int]) -> int:
    emu.status_period = args.status_period
    if args.trace:
        emu.trace = []
    emu.rt = _rt_setup(args.priority, cpus)
    emu.rt["keep_awake"] = awake
    emu.rt["wait"] = "spin" if emu.spins else "block"
    signal.signal(signal.SIGTERM, emu.stop)
    signal.signal(signal.SIGINT, emu.stop)
    signal.signal(signal.SIGUSR1, emu.request)
    signal.signal(signal.SIGUSR2, emu.request)
    try:
        emu.run()
    except HALError as exc:
        print(f"hsa-rig-emulator: {exc}", file=sys.stderr)
        return 1
    finally:
        if args.trace:
            emu.write_trace(args.trace)
        if args.stats_json:
            emu.write_stats(args.stats_json)
    return 0


__all__ = ["Emulator", "Faults", "Nodes", "main"]

if __name__ == "__main__":
    sys.exit(main())
