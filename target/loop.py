"""The target's real-time loop: steps :class:`target.cycle.Cycle` on absolute deadlines.

DESIGN.md principle 2, "the loop owns time":

- Each period starts at an absolute CLOCK_MONOTONIC deadline (``clock_nanosleep(TIMER_ABSTIME)``,
  :class:`target.rt.Sleeper`), so computation time never accumulates into drift.
- Lateness (start minus deadline) and task execution time (TET: command drain + cycle + telemetry
  write) are measured every cycle, kept in preallocated windows for the status percentiles and put in
  the telemetry row (``lateness_us`` of this cycle, ``tet_us`` of the previous one).
- Commands reach the loop only through :meth:`Loop.call` / :meth:`Loop.post`: a closure queued and
  run by the loop thread at the next cycle boundary, before the cycle's read. A gain change is thus
  atomic: sample ``applied_at_seq`` is the first computed with the new gains.
- Each telemetry row goes into a preallocated ring (:class:`TelemetryRing`); another thread batches
  and publishes it. The loop never touches the network.
- Overrun policy (rig ``[loop]``): a cycle that starts more than one period late, and every deadline
  skipped to realign, is a missed deadline; ``overrun_max`` of them within ``overrun_window`` cycles
  trip fault ``overrun`` while ARMED or RUNNING (in IDLE they are counted only). When the loop falls
  more than one whole period behind it skips the lost deadlines (counted as ``missed``) instead of
  running a burst of catch-up cycles.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from hsa_rig.target import rt
from hsa_rig.target.cycle import Cycle, Mode

log = logging.getLogger("hsa.target.loop")

STATS_WINDOW = 4096  # cycles in the lateness/TET percentile window (~4 s at 1 kHz)


class TelemetryRing:
    """Preallocated ring of telemetry rows (float64, TELEMETRY_FIELDS order, plus one last column: the
    CLOCK_MONOTONIC time in s at which the sample's cycle started), one writer (the loop), one reader
    (the publisher). ``head`` counts rows ever written; the reader keeps its own tail."""

    def __init__(self, capacity: int = 1 << 14) -> None:
        self.capacity = int(capacity)
        self.buf = np.zeros((self.capacity, len(TELEMETRY_FIELDS) + 1), dtype=np.float64)
        self.head = 0

    def write(self, row: tuple, t_mono: float = math.nan) -> None:
        self.buf[self.head % self.capacity] = (*row, t_mono)
        self.head += 1  # published after the row is complete (a single int store under the GIL)

    def read(self, tail: int, max_rows: int | None = None) -> tuple[np.ndarray, int, int]:
        """Rows ``tail .. head-1`` (at most ``max_rows``) as a copy -> (block, new_tail, lost).

        ``lost`` rows were overwritten before the reader got to them (the seq gap shows it too).
        """
        head = self.head
        lost = 0
        if head - tail > self.capacity - 64:  # keep a margin: the writer may be inside buf[head]
            new_tail = head - (self.capacity - 64)
            lost, tail = new_tail - tail, new_tail
        if max_rows is not None:
            head = min(head, tail + max_rows)
        if head <= tail:
            return self.buf[:0].copy(), tail, lost
        idx = np.arange(tail, head) % self.capacity
        return self.buf[idx], head, lost  # fancy indexing copies


class _Cmd:
    __slots__ = ("fn", "done", "result", "error")

    def __init__(self, fn: Callable[[Cycle], Any]) -> None:
        self.fn = fn
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None


class LoopStopped(RuntimeError):
    """The loop is not running; the command was not applied."""


class Loop:
    """Runs ``cycle`` at ``rate_hz`` in its own thread (:meth:`start`) or the caller's (:meth:`run`)."""

    def __init__(self, cycle: Cycle, rate_hz: float, overrun_window: int = 1000, overrun_max: int = 50,
                 ring: TelemetryRing | None = None, priority: int = 0, cpu: int | None = None,
                 freeze_gc: bool = True) -> None:
        self.cycle = cycle
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / self.rate_hz)
        self.overrun_window = int(overrun_window)
        self.overrun_max = int(overrun_max)
        self.ring = ring if ring is not None else TelemetryRing()
        self.priority = int(priority)
        self.cpu = cpu
        self.freeze_gc = freeze_gc
        self.commands: queue.SimpleQueue[_Cmd] = queue.SimpleQueue()
        self.events: queue.SimpleQueue[tuple[float, str, str]] = queue.SimpleQueue()
        # statistics (written by the loop thread only)
        self.lateness_us = np.zeros(STATS_WINDOW)
        self.tet_us = np.zeros(STATS_WINDOW)
        self.cycles = 0
        self.overruns = 0  # cycles started more than one period late
        self.missed = 0  # deadlines skipped to realign
        self.max_lateness_us = 0.0
        self.max_tet_us = 0.0
        self._miss_at = np.full(max(1, self.overrun_max), -(1 << 62), dtype=np.int64)  # cycle of each miss
        self._miss_i = 0
        self._late_event_k = -(1 << 62)
        self.rt: dict[str, str] = {}
        self.running = threading.Event()
        self.finished = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.before_step: Callable[[Cycle], None] | None = None  # test hook (forced slow cycles)

    # --- commands ------------------------------------------------------------------------------

    def call(self, fn: Callable[[Cycle], Any], timeout: float = 2.0) -> Any:
        """Run ``fn(cycle)`` in the loop thread at the next cycle boundary; return its result or
        re-raise its exception here. Raises LoopStopped if the loop is not running, TimeoutError if
        it did not answer (the command may still be applied later: the caller says so)."""
        if not self.running.is_set() or self._stop:
            raise LoopStopped("the control loop is not running")
        c = _Cmd(fn)
        self.commands.put(c)
        if not c.done.wait(timeout):
            raise TimeoutError(f"the control loop did not take the command within {timeout:g} s")
        if c.error is not None:
            raise c.error
        return c.result

    def post(self, fn: Callable[[Cycle], Any]) -> None:
        """Queue ``fn(cycle)`` for the next boundary without waiting (e.g. a trip from a callback)."""
        self.commands.put(_Cmd(fn))

    def _drain(self) -> None:
        cq = self.commands
        while True:
            try:
                c = cq.get_nowait()
            except queue.Empty:
                return
            try:
                c.result = c.fn(self.cycle)
            except BaseException as exc:  # handed back to the caller; the loop keeps its period
                c.error = exc
            c.done.set()

    # --- the loop ------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="hsa-loop", daemon=True)
        self._thread.start()
        if not self.running.wait(5.0):
            raise RuntimeError("the control loop did not start")
        t_end = time.monotonic() + 1.0
        while self.cycles < 1 and time.monotonic() < t_end:  # one reading exists before any command
            time.sleep(0.001)

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the loop to end; it disarms (valve to null) in its last cycle. Waits for it."""
        self._stop = True
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _miss(self, k: int, n: int = 1) -> None:
        """Record ``n`` missed deadlines at cycle ``k``; trip ``overrun`` per the policy.

        The policy window holds misses of a rig under control only: in IDLE the valve is at null
        already, and a latched fault (or a history that trips the first cycle after arm) would only
        make the operator reset after a VM stall. The ``missed``/``overruns`` counters count all.
        """
        if self.cycle.mode not in (Mode.ARMED, Mode.RUNNING):
            return
        for _ in range(n):
            i = self._miss_i
            oldest = int(self._miss_at[i])  # the miss overrun_max misses ago
            self._miss_at[i] = k
            self._miss_i = (i + 1) % len(self._miss_at)
            if k - oldest < self.overrun_window:
                self.cycle.trip("overrun", f"{self.overrun_max} missed deadlines within "
                                           f"{self.overrun_window} cycles")

    def setup_rt(self) -> dict[str, str]:
        """RT steps for the calling (loop) thread, each logged as done or why not."""
        steps = {
            "sched_fifo": rt.sched_fifo(self.priority),
            "cpu_affinity": rt.pin_cpu(self.cpu),
            "timer_slack": rt.timer_slack(1),
        }
        if self.freeze_gc:
            steps["gc_freeze"] = rt.freeze_gc()
        return steps

    def run(self) -> None:
        try:
            self.rt.update(self.setup_rt())
            self._run()
        except BaseException as exc:
            self.error = exc
            log.exception("control loop failed")
            try:
                self.cycle.hal.null()
            except Exception:
                log.exception("valve null failed")
        finally:
            if self.freeze_gc:
                rt.thaw_gc()
            self.running.clear()
            self.finished.set()

    def _run(self) -> None:
        cycle, ring = self.cycle, self.ring
        period = self.period_ns
        sleeper = rt.Sleeper()
        now = rt.now_ns
        lat_w, tet_w = self.lateness_us, self.tet_us
        W = STATS_WINDOW
        events = cycle.events
        tet_prev = 0.0
        deadline = now()
        self.running.set()
        while not self._stop:
            sleeper.until(deadline)
            start = now()
            late = (start - deadline) * 1e-3  # us
            self._drain()
            if self.before_step is not None:
                self.before_step(cycle)
            row = cycle.step(late, tet_prev)
            ring.write(row, start * 1e-9)
            if events:
                for e in events:
                    self.events.put(e)
                events.clear()
            end = now()
            tet = (end - start) * 1e-3
            i = self.cycles % W
            lat_w[i] = late
            tet_w[i] = tet
            self.cycles += 1
            if late > self.max_lateness_us:
                self.max_lateness_us = late
            if tet > self.max_tet_us:
                self.max_tet_us = tet
            tet_prev = tet
            k = cycle.k
            if late * 1e3 > period:
                self.overruns += 1
                self._miss(k)
                if k - self._late_event_k >= 1000:  # at most one such event per 1000 cycles
                    self._late_event_k = k
                    self.events.put((cycle.t, "info", f"cycle {k - 1} started {late:.0f} us late"))
            deadline += period
            behind = end - deadline
            if behind >= period:  # more than a whole period behind: skip the lost deadlines
                m = behind // period
                deadline += m * period
                self.missed += m
                self._miss(k, int(min(m, len(self._miss_at))))
        # last act: valve to null, state IDLE (a FAULT stays latched), and one final IDLE/FAULT cycle
        # so that the D/A is written with 0 V and the telemetry's last row shows it
        if cycle.mode in (Mode.ARMED, Mode.RUNNING):
            cycle.disarm()
        cycle.hal.null()
        self._drain_refuse()
        ring.write(cycle.step(0.0, tet_prev), now() * 1e-9)
        cycle.hal.null()
        for e in events:
            self.events.put(e)
        events.clear()
        self._drain_refuse()

    def _drain_refuse(self) -> None:
        while True:
            try:
                c = self.commands.get_nowait()
            except queue.Empty:
                return
            c.error = LoopStopped("the control loop stopped before the command was applied")
            c.done.set()

    # --- statistics (any thread) ---------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Loop statistics for the status map: percentiles over the last STATS_WINDOW cycles."""
        n = min(self.cycles, STATS_WINDOW)
        lat = self.lateness_us[:n].copy()
        tet = self.tet_us[:n].copy()
        return {
            "rate_hz": self.rate_hz,
            "cycles": self.cycles,
            "lateness_us": _pcts(lat, self.max_lateness_us),
            "tet_us": _pcts(tet, self.max_tet_us),
            "overruns": self.overruns,
            "missed": self.missed,
        }


def _pcts(x: np.ndarray, overall_max: float) -> dict[str, float]:
    """p50/p99/p999 of the window; ``max`` since start."""
    if len(x) == 0:
        return {"p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
    p = np.percentile(x, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(overall_max)}
