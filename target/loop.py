"""The real-time loop: steps :class:`hsa_rig.target.cycle.Cycle` on absolute deadlines, talking to
the communication process only through shared memory (target/shm.py).

It runs alone in the real-time process (target/rtproc.py): one thread, no zenoh, no msgpack, no
logging I/O. Per period:

1. sleep to the absolute CLOCK_MONOTONIC deadline (``clock_nanosleep(TIMER_ABSTIME)``,
   :class:`hsa_rig.target.rt.Sleeper`; with a wake pipe, a timerfd at the same deadline and
   ``poll`` on both, :class:`hsa_rig.target.rt.WakeableSleeper`): computation time never
   accumulates into drift. Woken early by the communication process, the loop takes an estop at
   once and a command if at least 0.4 ms (at most half a period) is left, then sleeps on to the same deadline;
2. the boundary: an ``estop`` request in the header (urgent channel, never queued behind anything)
   trips first;
3. ``Cycle.step``: read, control, safety, write; the row goes into the telemetry ring;
4. the header is updated (mode, seq, heartbeat, timing), events go to the outbox;
5. slack: at most one inbox record is decoded and applied by ``Cycle.apply`` (the next step runs
   with it: between two cycles, as at the next boundary, but its result leaves a period earlier), a
   status snapshot every ``snapshot_every`` cycles, and the communication process's heartbeat is
   checked.

Lateness (start minus deadline) and TET (boundary + step + ring write + events) are measured every cycle, put
in the shared windows (their percentiles are computed by the communication process) and in the row.

Supervision. While ARMED or RUNNING: no heartbeat from the communication process for
``comms_timeout`` trips fault ``comms_lost`` (valve to null); ``overrun_max`` missed deadlines within
``overrun_window`` cycles trip ``overrun`` (a cycle starting more than one period late, and every
deadline skipped to realign, is a miss; in IDLE they are counted only). A loop more than a whole
period behind skips the lost deadlines instead of running a burst of catch-up cycles.
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
from hsa_rig.drivers.keepawake import WINDOW
from hsa_rig.target import rt
from hsa_rig.target.commands import ESTOP_REASON, Command, Disarm, Result
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.shm import STATS_WINDOW, Shm, W

EARLY_GUARD_NS = 400_000  # a command woken for is applied at once only this long before a deadline
EARLY_MAX_BYTES = 16 << 10  # ... and only if its record is at most this large (else at the slack)
# At most one "cycle K started late" event per this many cycles (10 s at 1 kHz): on a VM that
# stalls a few times a second, one a second filled the log. Each event counts the late cycles it
# stands for; the status's overrun counter has them all.
LATE_EVENT_CYCLES = 10_000
# The keep-awake window (drivers/keepawake.py, target/rtproc.py): the loop's CPU is kept busy from
# this long before each deadline until the loop runs (at the latest this long after it). On this VM
# a halted vCPU took the timer's wake-up to p99 196-242 us, max 1.6-1.8 ms (hsa-target latency-test,
# 8 s); beside a SCHED_IDLE busy loop p99 47-134 us, max 0.24-0.43 ms.
AWAKE_BEFORE_NS = 200_000
AWAKE_AFTER_NS = 300_000


class Envelope:
    """What crosses the inbox: a command with the id its answer carries back."""

    __slots__ = ("id", "cmd")

    def __init__(self, id: int, cmd: Command) -> None:
        self.id, self.cmd = id, cmd

    def __reduce__(self):
        return (Envelope, (self.id, self.cmd))


# outbox record kinds: ("result", id, Result) | ("event", Event) | ("snapshot", dict)


class Loop:
    """Runs ``cycle`` at ``rate_hz`` against ``shm`` until the header's SHUTDOWN word is set or
    :meth:`stop` is called. ``hal_stats``: what the status snapshot reports of the backend."""

    def __init__(self, cycle: Cycle, shm: Shm, rate_hz: float, overrun_window: int = 1000,
                 overrun_max: int = 50, comms_timeout: float = 0.5, snapshot_every: int = 100,
                 status_extra: Callable[[], dict] | None = None, lifeline: int | None = None) -> None:
        self.cycle = cycle
        self.shm = shm
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / self.rate_hz)
        self.overrun_window = int(overrun_window)
        self.overrun_max = int(overrun_max)
        self.comms_timeout_cycles = max(1, round(comms_timeout * self.rate_hz))
        self.snapshot_every = int(snapshot_every)
        self.status_extra = status_extra
        self.cycles = 0
        self.overruns = 0
        self.missed = 0
        self._miss_at = np.full(max(1, self.overrun_max), -(1 << 62), dtype=np.int64)
        self._miss_i = 0
        self._late_event_k = -(1 << 62)
        self.late_event_cycles = LATE_EVENT_CYCLES
        self._late_untold = 0  # late cycles since the last such event, not told yet
        self._late_worst = 0.0  # the latest start among them (us)
        self._pending: list[Envelope] = []
        self._estop_seen = int(shm.words[W.ESTOP_REQ])
        self._comms_beat = int(shm.words[W.COMMS_BEAT])
        self._comms_beat_k = 0
        self._stop = False
        self._tet_prev = 0.0  # the last cycle's TET (us), for the final row
        self.before_step: Callable[[Cycle], None] | None = None  # test hook (forced slow cycles)
        self.outbox_full = 0  # records dropped because the outbox was full (comms not reading)
        self.comms_died = False  # the communication process is gone (its lifeline pipe hit EOF)
        self.lifeline = lifeline  # read end of a pipe only the communication process can write
        self.doorbell: int | None = None  # non-blocking write end: rung after posting command results
        self.wake: int | None = None  # read end of the pipe the communication process rings for a command
        self.early = 0  # commands and estops taken between two cycles on a wake (not at the next slack)
        self.early_guard_ns = min(EARLY_GUARD_NS, self.period_ns // 2)
        self._waker: rt.WakeableSleeper | None = None
        self.awake: Any = None  # the keep-awake window (an mmap, target/rtproc.py), moved every period

    def stop(self) -> None:
        """Ask the loop to end (e.g. from a signal handler); it disarms in its last cycle."""
        self._stop = True

    # --- outbox ----------------------------------------------------------------------------------

    def _post(self, rec: tuple) -> None:
        if not self.shm.outbox.put(pickle.dumps(rec, protocol=pickle.HIGHEST_PROTOCOL)):
            self.outbox_full += 1

    def snapshot(self) -> dict[str, Any]:
        """What the status needs that is not in the header: posted every ``snapshot_every`` cycles."""
        c = self.cycle
        traj = None
        if c.loaded_info is not None:
            traj = {k: v for k, v in c.loaded_info.items() if k != "peaks"}
            traj["progress"] = c.progress()
        snap = {"k": c.k, "t": c.t, "state": c.mode.name, "fault": c.fault, "fault_detail": c.fault_detail,
                **c.gains_fields(), "trajectory": traj, "hal": c.hal.stats.as_dict(),
                "outbox_full": self.outbox_full}
        if self.status_extra is not None:
            snap.update(self.status_extra())
        return snap

    # --- supervision -----------------------------------------------------------------------------

    def _miss(self, k: int, n: int = 1) -> None:
        """Record ``n`` missed deadlines at cycle ``k``; trip ``overrun`` per the policy (only a rig
        under control counts: in IDLE the valve is at null already)."""
        if self.cycle.mode not in (Mode.ARMED, Mode.RUNNING):
            return
        for _ in range(n):
            i = self._miss_i
            oldest = int(self._miss_at[i])
            self._miss_at[i] = k
            self._miss_i = (i + 1) % len(self._miss_at)
            if k - oldest < self.overrun_window:
                self.cycle.trip("overrun", f"{self.overrun_max} missed deadlines within "
                                           f"{self.overrun_window} cycles")

    def _boundary(self) -> None:
        words, cycle = self.shm.words, self.cycle
        req = int(words[W.ESTOP_REQ])
        if req != self._estop_seen:
            self._estop_seen = req
            cycle.trip("estop", self.shm.reason() or ESTOP_REASON)
            words[W.ESTOP_NS] = rt.now_ns()  # "estop to FAULT" ends here (the valve at null, if not already)
            words[W.ESTOP_SEQ] = cycle.k
            words[W.ESTOP_ACK] = req

    def _apply_pending(self) -> None:
        """Apply the commands taken from the inbox, between the step just done and the next one
        (``cycle.k`` and ``cycle.t`` are already the next cycle's: it runs with them, as if they were
        applied at its start), then post events, a snapshot and the results. Done in the slack,
        right after the decode, not at the next wake: the answer leaves a period earlier."""
        cycle = self.cycle
        if self._pending:
            was = cycle.mode
            results = []
            for env in self._pending:
                try:
                    res = cycle.apply(env.cmd)
                except Exception as exc:  # a bug in a handler: refuse, keep the period
                    res = Result.refused("internal", f"{type(exc).__name__}: {exc}")
                if env.id:
                    results.append(("result", env.id, res))
            self._pending.clear()
            if was == Mode.IDLE and cycle.mode == Mode.ARMED:
                # a new closed-loop session: misses from before (the ones that tripped the last
                # overrun, say) are not held against it, or one late cycle would trip it again
                self._miss_at.fill(-(1 << 62))
            # what the commands did, before their answers: a caller that reads the status or the
            # events after its answer sees the change
            for e in cycle.events:
                self._post(("event", e))
            cycle.events.clear()
            self._post(("snapshot", self.snapshot()))
            for r in results:
                self._post(r)
            if self.doorbell is not None:  # results, or a state change of a command sent without one
                self._ring()

    def _publish_change(self) -> None:
        """The cycle's events, then a snapshot (a state change: a trip, say), and the doorbell so
        that the status follows at once."""
        cycle = self.cycle
        for e in cycle.events:
            self._post(("event", e))
        cycle.events.clear()
        self._post(("snapshot", self.snapshot()))
        if self.doorbell is not None:
            self._ring()

    def _ring(self) -> None:
        """Wake the communication process's link thread now (one write(2) in the slack, about a
        microsecond) instead of at its next pass (target/rtlink.py POLL_S). A full pipe has been
        rung already; a closed one means the communication process is gone (the lifeline says so)."""
        try:
            os.write(self.doorbell, b"\x01")
        except BlockingIOError:
            pass
        except OSError:
            self.doorbell = None

    def _check_lifeline(self) -> None:
        """EOF on the lifeline: every thread of the communication process has exited (one
        non-blocking read(2), about a microsecond). Latch comms_lost if under control, then stop."""
        try:
            if os.read(self.lifeline, 1) != b"":
                return  # nobody writes it; a byte would be a bug, not a death
        except BlockingIOError:
            return
        self.comms_died = True
        self.lifeline = None
        if self.cycle.mode in (Mode.ARMED, Mode.RUNNING):
            self.cycle.trip("comms_lost", "the communication process died")
        self._stop = True

    def _take_one(self) -> None:
        """Decode and apply the inbox's oldest record (at most one per call: one bounded decode)."""
        raw = self.shm.inbox.get()
        try:
            env = pickle.loads(raw)
            if not isinstance(env, Envelope):
                raise TypeError(f"inbox record is a {type(env).__name__}, not an Envelope")
            self._pending.append(env)
        except Exception as exc:  # never from the network: only the comms process writes here
            self._post(("event", _bad_record(self.cycle.t, exc)))
        self._apply_pending()

    def _woken(self, deadline: int) -> None:
        """The communication process rang between two cycles: an estop trips now (valve to null at
        once, not at the next boundary; the doorbell tells the link at once too), and a command is
        applied now if at least ``early_guard_ns`` (``EARLY_GUARD_NS``, at most half a period) is
        left before the deadline, else at the next slack as without the wake pipe. Both land
        between the step just done and the next one, exactly as at a boundary."""
        try:
            rung = os.read(self.wake, 4096)
        except BlockingIOError:
            rung = b"\x01"
        except OSError:  # the pipe failed: as at EOF, plain deadlines from now on
            rung = b""
        if not rung:  # EOF: the communication process is gone; the lifeline says so in the slack
            self._drop_wake()
            return
        shm = self.shm
        if int(shm.words[W.ESTOP_REQ]) != self._estop_seen:
            self._boundary()
            self.early += 1
            self._publish_change()
        # a large record (a points trajectory: milliseconds to unpickle) waits for the slack
        if 0 <= shm.inbox.next_len() <= EARLY_MAX_BYTES and deadline - rt.now_ns() >= self.early_guard_ns:
            self.early += 1
            self._take_one()

    def _drop_wake(self) -> None:
        if self._waker is not None:
            self._waker.forget()
        with contextlib.suppress(OSError):
            os.close(self.wake)
        self.wake = None

    def _slack(self, k: int) -> None:
        shm = self.shm
        if self.lifeline is not None:
            self._check_lifeline()
        if shm.inbox.pending():
            self._take_one()
        beat = int(shm.words[W.COMMS_BEAT])
        if beat != self._comms_beat:
            self._comms_beat, self._comms_beat_k = beat, k
        elif k - self._comms_beat_k > self.comms_timeout_cycles and \
                self.cycle.mode in (Mode.ARMED, Mode.RUNNING):
            self.cycle.trip("comms_lost", f"no heartbeat from the communication process for "
                                          f"{self.comms_timeout_cycles / self.rate_hz:g} s")
            self._comms_beat_k = k
        if self.snapshot_every and k % self.snapshot_every == 0:
            self._post(("snapshot", self.snapshot()))

    # --- the loop ------------------------------------------------------------------------------

    def run(self) -> None:
        cycle, shm = self.cycle, self.shm
        # The per-cycle shared-memory writes go through memoryviews with plain int indices and the
        # row through one struct.pack_into: a numpy scalar store indexed by an IntEnum costs ~0.3 us,
        # a numpy row from a tuple ~1.4 us (pack_into: 0.4 us). The same bytes land in the region.
        with (memoryview(shm.words) as words, memoryview(shm.ring).cast("B") as ring,
              memoryview(shm.lateness_us) as lat_w, memoryview(shm.tet_us) as tet_w):
            try:
                self._run(cycle, words, ring, lat_w, tet_w)
            finally:
                if self._waker is not None:
                    self._waker.close()
                    self._waker = None
        self._finish(self._tet_prev)

    def _run(self, cycle: Cycle, words: memoryview, ring: memoryview, lat_w: memoryview,
             tet_w: memoryview) -> None:
        ncols = self.shm.layout.ncols
        cap = self.shm.layout.ring_rows
        pack_row = struct.Struct(f"{ncols}d").pack_into  # the row, then t_mono
        row_bytes = ncols * 8
        READY, SHUTDOWN, ESTOP_REQ = int(W.READY), int(W.SHUTDOWN), int(W.ESTOP_REQ)
        TEL_HEAD, MODE, SEQ, RT_BEAT = int(W.TEL_HEAD), int(W.MODE), int(W.SEQ), int(W.RT_BEAT)
        OVERRUNS, MAX_LATE_NS, MAX_TET_NS, MISSED = int(W.OVERRUNS), int(W.MAX_LATE_NS), int(W.MAX_TET_NS), \
            int(W.MISSED)
        Wn = STATS_WINDOW
        period = self.period_ns
        sleeper = rt.Sleeper()
        waker = None
        if self.wake is not None:
            try:
                waker = rt.WakeableSleeper(self.wake)
            except OSError as exc:  # no timerfd: plain deadlines, commands at the next slack
                self._post(("event", _info(cycle.t, f"wake pipe not used: {exc}")))
                self.wake = None
        self._waker = waker
        now = rt.now_ns
        events = cycle.events
        step = cycle.step
        tet_prev = 0.0
        max_late = max_tet = 0
        self._comms_beat_k = 0
        head = words[TEL_HEAD]  # only this loop writes it
        deadline = now()
        awake = self.awake
        put_awake = WINDOW.pack_into  # (from, until), CLOCK_MONOTONIC s
        # at most half the period together (the emulator clamps its own to 0.2 and 0.45 of its
        # period): a faster loop's CPU would otherwise be kept busy all the time
        before_s = min(AWAKE_BEFORE_NS, self.period_ns // 5) * 1e-9
        after_s = min(AWAKE_AFTER_NS, self.period_ns * 3 // 10) * 1e-9
        self._post(("snapshot", self.snapshot()))
        words[READY] = 1
        while not self._stop and not words[SHUTDOWN]:
            if waker is not None and self.wake is not None:
                while not waker.until(deadline) and self.wake is not None:
                    self._woken(deadline)
                if self.wake is None:  # the wake pipe hit EOF: plain deadlines from now on
                    sleeper.until(deadline)
            else:
                sleeper.until(deadline)
            start = now()
            late_ns = start - deadline
            late = late_ns * 1e-3  # us
            if words[ESTOP_REQ] != self._estop_seen:  # the urgent channel (inline: read every cycle)
                self._boundary()
            if self.before_step is not None:
                self.before_step(cycle)
            row = step(late, tet_prev)
            pack_row(ring, (head % cap) * row_bytes, *row, start * 1e-9)
            head += 1
            words[TEL_HEAD] = head
            k = cycle.k
            words[MODE] = int(cycle.mode)
            words[SEQ] = k - 1
            if events:
                self._publish_change()
            end = now()
            tet_ns = end - start
            tet = tet_ns * 1e-3
            i = self.cycles % Wn
            lat_w[i] = late
            tet_w[i] = tet
            self.cycles += 1
            words[RT_BEAT] = self.cycles
            if late_ns > max_late:
                max_late = late_ns
                words[MAX_LATE_NS] = late_ns
            if tet_ns > max_tet:
                max_tet = tet_ns
                words[MAX_TET_NS] = tet_ns
            tet_prev = tet
            if late_ns > period:
                self.overruns += 1
                words[OVERRUNS] = self.overruns
                self._miss(k)
                if k - self._late_event_k >= self.late_event_cycles:
                    self._post(("event", _info(cycle.t, self._late_text(k, late))))
                else:
                    self._late_untold += 1
                    self._late_worst = max(self._late_worst, late)
            elif self._late_untold and k - self._late_event_k >= self.late_event_cycles:
                self._post(("event", _info(cycle.t, self._late_text(k, None))))  # a burst, then quiet
            self._slack(k)
            deadline += period
            behind = now() - deadline
            if behind >= period:  # more than a whole period behind: skip the lost deadlines
                m = behind // period
                deadline += m * period
                self.missed += m
                words[MISSED] = self.missed
                self._miss(k, int(min(m, len(self._miss_at))))
            if awake is not None:  # the CPU kept busy from AWAKE_BEFORE_NS before the next deadline
                d = deadline * 1e-9
                put_awake(awake, 0, d - before_s, d + after_s)
        self._tet_prev = tet_prev

    def _late_text(self, k: int, late: float | None) -> str:
        """The late-cycle event of cycle ``k - 1`` (``late``: its lateness, us; None: it was on
        time, and the event only counts the late cycles not told yet)."""
        n, worst, since = self._late_untold, self._late_worst, self._late_event_k - 1
        self._late_untold, self._late_worst, self._late_event_k = 0, 0.0, k
        many = f"{n} {'other ' if late is not None else ''}cycle{'s' if n != 1 else ''}"
        count = f"{many} started more than a period late since cycle {since}, the worst {worst:.0f} us"
        if late is None:
            return count
        return f"cycle {k - 1} started {late:.0f} us late" + (f"; {count}" if n else "")

    def _finish(self, tet_prev: float) -> None:
        """Last act: valve to null, state IDLE (a FAULT stays latched), one final cycle so that the
        D/A is written with 0 V and the telemetry's last row shows it; queued commands refused."""
        cycle, shm = self.cycle, self.shm
        if self.comms_died and cycle.mode in (Mode.ARMED, Mode.RUNNING):
            cycle.trip("comms_lost", "the communication process died")  # latched, for the black box
        if cycle.mode in (Mode.ARMED, Mode.RUNNING):
            cycle.apply(Disarm())
        cycle.hal.null()
        self._refuse_pending()
        row = cycle.step(0.0, tet_prev)
        head = int(shm.words[W.TEL_HEAD])
        cap = shm.layout.ring_rows
        shm.ring[head % cap, :-1] = row
        shm.ring[head % cap, -1] = rt.now_ns() * 1e-9
        shm.words[W.TEL_HEAD] = head + 1
        shm.words[W.MODE] = int(cycle.mode)
        shm.words[W.SEQ] = cycle.k - 1
        cycle.hal.null()
        for e in cycle.events:
            self._post(("event", e))
        cycle.events.clear()
        if self._late_untold:  # the count of the last burst, not told before the end
            self._post(("event", _info(cycle.t, self._late_text(cycle.k, None))))
        self._refuse_pending()
        self._post(("snapshot", self.snapshot()))

    def _refuse_pending(self) -> None:
        while self.shm.inbox.pending():
            raw = self.shm.inbox.get()
            try:
                self._pending.append(pickle.loads(raw))
            except Exception:
                continue
        for env in self._pending:
            self._post(("result", env.id, Result.refused(
                "bad_state", "the control loop stopped before the command was applied")))
        self._pending.clear()


def _info(t: float, text: str):
    from hsa_rig.target.commands import Event

    return Event(t, "info", text)


def _bad_record(t: float, exc: Exception):
    return _info(t, f"inbox: a record could not be decoded ({type(exc).__name__}: {exc})")


def pcts(x: np.ndarray, overall_max: float) -> dict[str, float]:
    """p50/p99/p999 of a window; ``max`` since start (NaN for an empty window)."""
    if len(x) == 0:
        return {"p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
    p = np.percentile(x, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(overall_max)}
