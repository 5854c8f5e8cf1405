"""The communication process's side of the real-time process: start it, command it, watch it.

:class:`RtLink` creates the shared memory (target/shm.py), starts ``python -m
hsa_rig.target.rtproc`` on it with a :class:`hsa_rig.target.rtproc.Startup` record, and runs one
thread (``hsa-rtlink``) that serves the outbox: command results to the waiting callers, events
and status snapshots to their consumers. It wakes at once when the real-time process rings the
doorbell (one byte on a pipe, written after it posted a command result or a state change), else
every ``POLL_S`` (5 ms: events and the periodic snapshot; fewer wake-ups take the communication
process's GIL less often from the workers answering requests). Each pass also bumps the comms heartbeat
that the loop watches, so a communication process that dies, is stopped or stops serving the mailbox
is noticed by the real-time process within ``comms_timeout``.

The same thread watches the other way: a real-time process that exits, or whose cycle counter stops
for ``loop_timeout`` (0.3 s, and at least 10 periods) of the time this thread was awake to see it
(:class:`LoopWatch`: a stall of this process, or of the whole VM, is not counted against the loop),
is fault ``loop_died`` (reported through :attr:`died` and an event); a stalled one is then killed,
so that it cannot resume with a stale state (on CAN the D/A's own command timeout has nulled the
valve meanwhile; that timeout is the last line).
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import os
import pickle
import queue
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from hsa_rig.target.commands import Command, Event, Result
from hsa_rig.target.loop import Envelope
from hsa_rig.target.rtproc import Startup
from hsa_rig.target.shm import Shm, W, remove_stale

log = logging.getLogger("hsa.target.rtlink")

LOOP_TIMEOUT = 0.3  # s without a cycle before the real-time process counts as dead (and at least
LOOP_TIMEOUT_PERIODS = 10  # this many of its periods: at 10 Hz 0.3 s was only 3 cycles)
POLL_S = 0.005  # s between two passes of the link thread when the doorbell does not ring
PASS_CAP_S = 0.05  # s: the most one pass of the link thread counts as the loop's silence (and at
# least two polls, or twice its usual interval): a pass that comes late (this process or the VM
# stalled) counts its own stall no further, since the loop could not be seen meanwhile (LoopWatch)
# s: CPython's GIL hand-over interval while a loop runs in a thread of this process (start_in_thread).
# The real-time process has no other thread; a loop thread shares the GIL with the test's, and at
# CPython's default of 5 ms another thread's Python run may hold the loop for 5 ms: five reads,
# a CAN rig's stale_max (tests/integration/test_can_cycle.py). At 100 us the loop, waiting, has the
# holder drop the GIL after 100 us.
THREAD_GIL_SWITCH_S = 1e-4
_switch = {"users": 0, "saved": 0.0}  # in-thread loops running, and the interval to restore after the last
_switch_lock = threading.Lock()


class LoopWatch:
    """How long the real-time process's cycle counter has stood still, as its observer saw it.

    Only the observer's awake time counts: each pass adds the time since the previous pass, but at
    most ``cap``: ``PASS_CAP_S`` (and at least two polls: the caller's floor), or twice the median of
    the last ``HISTORY`` pass intervals when that is longer. A pass that came late because the
    observer itself was stalled (its process stopped, its GIL held, the VM's vCPU away) cannot tell
    whether the loop ran meanwhile, and on wake-up the observer may well run before a loop that was
    stalled with it: counted in full, such a stall of ``timeout`` was a live loop declared dead. An
    observer whose passes are slow all along (GIL contention) counts them in full again after a few
    passes, so a loop that really stopped is still found within ``timeout`` plus about two passes.
    """

    HISTORY = 8

    def __init__(self, beat: int, now: float, timeout: float, cap: float = PASS_CAP_S) -> None:
        self.timeout, self.cap = float(timeout), float(cap)
        self.beat, self.last, self.silent = beat, now, 0.0
        self._steps: collections.deque[float] = collections.deque(maxlen=self.HISTORY)

    def observe(self, beat: int, now: float) -> bool:
        """One pass at ``now`` (time.monotonic) that read ``beat``; True once the counted silence
        exceeds ``timeout``."""
        step, self.last = max(now - self.last, 0.0), now
        steps = sorted(self._steps)
        usual = steps[len(steps) // 2] if steps else 0.0
        cap = max(self.cap, 2.0 * usual)
        self._steps.append(step)
        if beat != self.beat:
            self.beat, self.silent = beat, 0.0
        else:
            self.silent += min(step, cap)
        return self.silent > self.timeout


def _thread_loop_begins() -> None:
    with _switch_lock:
        if _switch["users"] == 0:
            _switch["saved"] = sys.getswitchinterval()
            sys.setswitchinterval(min(_switch["saved"], THREAD_GIL_SWITCH_S))
        _switch["users"] += 1


def _thread_loop_ends() -> None:
    with _switch_lock:
        _switch["users"] -= 1
        if _switch["users"] == 0:
            sys.setswitchinterval(_switch["saved"])


class LinkError(RuntimeError):
    """The real-time process did not take or answer a command (stopped, dead, or too slow)."""


class RtLink:
    def __init__(self, startup: Startup, rig_id: str, loop_timeout: float = LOOP_TIMEOUT,
                 on_event: Callable[[Event], None] | None = None) -> None:
        self.startup = startup
        self.loop_timeout = max(float(loop_timeout), LOOP_TIMEOUT_PERIODS * startup.rig.dt)
        for path in remove_stale(rig_id):
            log.info("removed %s, left by a target that was killed", path)
        self.shm = Shm.create(f"hsa-{rig_id}-{os.getpid()}")
        self.on_event = on_event or (lambda e: None)
        self.snapshot: dict[str, Any] = {}
        self.rt_steps: dict[str, str] = {}
        self.died: str | None = None  # why the real-time process is considered dead
        self._ids = itertools.count(1)
        self._waiting: dict[int, list] = {}
        self._wlock = threading.Lock()
        self._estop_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.proc: subprocess.Popen | None = None
        self._startup_error: str | None = None
        self._lifeline: int | None = None  # write end of the pipe the real-time process watches
        self._bell: int | None = None  # read end of the doorbell pipe the real-time process rings
        self._bell_poll: tuple[int, Any] | None = None
        self._wake: int | None = None  # write end of the pipe that wakes the loop for a command
        self.poll_s = POLL_S  # the link thread serves the outbox and beats at least this often
        self.cycle: Any = None  # start_in_thread only (tests)
        self.loop: Any = None
        self._switch_held = False  # start_in_thread: this link's loop counts in _switch

    # --- lifecycle -------------------------------------------------------------------------------

    def start(self, timeout: float = 20.0) -> None:
        """Start the real-time process and wait until its loop runs; RuntimeError saying why not."""
        self.shm.inbox.put_obj(self.startup)
        # the real-time process holds the read end of a pipe whose write end only this process has:
        # when this process is gone (all its threads, however it died) the read end sees EOF
        r, self._lifeline = os.pipe()
        self._bell, bell_w = os.pipe()
        wake_r, self._wake = os.pipe()
        os.set_blocking(self._wake, False)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "hsa_rig.target.rtproc", str(self.shm.path), str(r), str(bell_w),
                 str(wake_r)], stdin=subprocess.DEVNULL, pass_fds=(r, bell_w, wake_r))
        finally:
            os.close(r)
            os.close(bell_w)
            os.close(wake_r)
        self._wait_ready(timeout)
        self._thread_start()

    def _thread_start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="hsa-rtlink", daemon=True)
        self._thread.start()

    def start_in_thread(self, hal: Any, timeout: float = 5.0) -> Any:
        """Tests: the same Loop on the same shared memory, in a thread of this process on ``hal``
        (no signals; SCHED_FIFO and pinning only if the Startup asks for a priority). Returns the
        Loop (its ``before_step`` hook is for tests)."""
        from hsa_rig.target.rtproc import build

        self.cycle, self.loop = build(self.startup, hal, self.shm)
        self._bell, bell_w = os.pipe()
        os.set_blocking(bell_w, False)
        self.loop.doorbell = bell_w
        self.loop.wake, self._wake = os.pipe()
        os.set_blocking(self.loop.wake, False)
        os.set_blocking(self._wake, False)
        _thread_loop_begins()
        self._switch_held = True
        try:
            self.proc = _Thread(self.loop, hal, self.startup.priority, self.startup.cpu)
        except BaseException:
            self._switch_held = False
            _thread_loop_ends()
            raise
        self._wait_ready(timeout)
        self._thread_start()
        return self.loop

    def _wait_ready(self, timeout: float) -> None:
        words = self.shm.words
        end = time.monotonic() + timeout
        while int(words[W.READY]) == 0:
            self._serve()
            if self.proc.poll() is not None or time.monotonic() > end:
                break
            time.sleep(0.002)
        self._serve()
        if int(words[W.READY]) != 1:
            gone = self.proc.poll() is not None
            why = self._startup_error or (f"exited with {self.proc.returncode}" if gone
                                          else f"did not start within {timeout:g} s")
            self.close()
            raise RuntimeError(f"the real-time process failed to start: {why}")

    def close(self, timeout: float = 5.0) -> int | None:
        """Orderly stop: SHUTDOWN word, wait for the process (it disarms, nulls the valve, exits);
        SIGKILL after ``timeout``. Returns its exit code."""
        words = self.shm.words
        if words is not None:
            words[W.SHUTDOWN] = 1
        code = None
        try:
            if self.proc is not None:
                try:
                    code = self.proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    code = self.proc.wait(5)
            self._stop.set()
            if self._thread is not None and self._thread is not threading.current_thread():
                self._thread.join(2.0)
            if words is not None:
                self._serve()  # the last events and snapshot
        finally:
            if self._switch_held:  # start_in_thread's loop has stopped (or will not be waited for)
                self._switch_held = False
                _thread_loop_ends()
        return code

    def release(self) -> None:
        if self._lifeline is not None:
            os.close(self._lifeline)
            self._lifeline = None
        if self._bell is not None:
            os.close(self._bell)
            self._bell = None
        if self._wake is not None:
            fd, self._wake = self._wake, None  # None first: a late _ring then writes nowhere
            os.close(fd)
        if self.loop is not None:  # start_in_thread: the loop's ends of the pipes are ours too
            for name in ("doorbell", "wake"):
                fd = getattr(self.loop, name)
                if fd is not None:
                    setattr(self.loop, name, None)
                    os.close(fd)
        self.shm.close()

    # --- the outbox ------------------------------------------------------------------------------

    def _serve(self) -> int:
        n = 0
        box = self.shm.outbox
        while True:
            raw = box.get()
            if raw is None:
                break
            n += 1
            try:
                rec = pickle.loads(raw)
            except Exception:
                log.exception("outbox record not decodable")
                continue
            kind = rec[0]
            if kind == "result":
                with self._wlock:
                    w = self._waiting.get(rec[1])
                if w is not None:
                    w[1] = rec[2]
                    w[0].set()
            elif kind == "event":
                self.on_event(rec[1])
            elif kind == "snapshot":
                self.snapshot = rec[1]
            elif kind == "rt":
                self.rt_steps = dict(rec[1])
            elif kind == "startup_failed":
                self._startup_error = rec[1]
        return n

    def _run(self) -> None:
        words = self.shm.words
        watch = LoopWatch(int(words[W.RT_BEAT]), time.monotonic(), self.loop_timeout)
        while not self._stop.is_set():
            self._serve()
            words[W.COMMS_BEAT] += 1
            watch.cap = max(PASS_CAP_S, 2 * self.poll_s)  # poll_s may be changed while running
            silent = watch.observe(int(words[W.RT_BEAT]), time.monotonic())
            if self.died is None and not words[W.SHUTDOWN]:
                if self.proc.poll() is not None:
                    self._declare_dead(f"the real-time process exited with {self.proc.returncode}")
                elif silent:
                    self._declare_dead(f"the real-time process ran no cycle for {watch.silent:.2f} s "
                                       "of this link's watch (stopped or hung); killed")
                    self.proc.send_signal(signal.SIGKILL)
            self._wait_bell()

    def _wait_bell(self) -> None:
        """Sleep ``poll_s``, or less if the doorbell rings. EOF (every write end closed: the
        real-time process is gone) stops the doorbell; the exit is reported by the checks above."""
        bell = self._bell
        if bell is None:
            time.sleep(self.poll_s)
            return
        if self._bell_poll is None or self._bell_poll[0] != bell:
            pl = select.poll()  # not select(): no limit on the fd's number
            pl.register(bell, select.POLLIN)
            self._bell_poll = (bell, pl)
        if self._bell_poll[1].poll(self.poll_s * 1e3):
            try:
                rung = os.read(bell, 4096)
            except OSError:
                rung = b""
            if not rung:
                self._bell = None
                os.close(bell)

    def _declare_dead(self, why: str) -> None:
        self.died = why
        log.error("loop_died: %s", why)
        self.on_event(Event(float(self.snapshot.get("t", 0.0)), "fault", f"loop_died: {why}", "loop_died"))
        with self._wlock:
            for w in self._waiting.values():
                w[0].set()

    # --- commands --------------------------------------------------------------------------------

    def call(self, cmd: Command, timeout: float = 2.0) -> Result:
        """Apply ``cmd`` at a cycle boundary of the real-time process; its Result. LinkError if it
        is dead, the inbox stays full, or no answer came within ``timeout`` (the command may still be
        applied later: the caller says so)."""
        if self.died is not None:
            raise LinkError(f"loop_died: {self.died}")
        cid = next(self._ids)
        data = pickle.dumps(Envelope(cid, cmd), protocol=pickle.HIGHEST_PROTOCOL)
        w = [threading.Event(), None]
        with self._wlock:
            self._waiting[cid] = w
        try:
            end = time.monotonic() + timeout
            while not self.shm.inbox.put(data):
                if time.monotonic() > end or self.died is not None:
                    raise LinkError("the real-time process is not taking commands (inbox full)")
                time.sleep(0.001)
            self._ring()
            if not w[0].wait(max(0.0, end - time.monotonic())):
                raise LinkError(f"the control loop did not answer within {timeout:g} s")
            if w[1] is None:
                raise LinkError(f"loop_died: {self.died}")
            return w[1]
        finally:
            with self._wlock:
                self._waiting.pop(cid, None)

    def post(self, cmd: Command) -> bool:
        """Queue ``cmd`` without waiting for its result (from a zenoh callback); False if the inbox
        is full or the process dead."""
        if self.died is not None:
            return False
        if not self.shm.inbox.put(pickle.dumps(Envelope(0, cmd), protocol=pickle.HIGHEST_PROTOCOL)):
            return False
        self._ring()
        return True

    def _ring(self) -> None:
        """Wake the loop between two cycles (target/loop.py ``_woken``). A full pipe has been rung
        already; a broken one means the real-time process is gone, which the link thread reports."""
        fd = self._wake
        if fd is not None:
            with contextlib.suppress(OSError):  # BlockingIOError (full), BrokenPipeError (gone)
                os.write(fd, b"\x01")

    def estop_request(self, reason: str) -> int:
        """Ask the loop to trip now, without waiting (from a zenoh callback: a few microseconds, no
        lock held long): the reason, then the request word, then the wake pipe. Returns the request
        number that :meth:`estop` waits for."""
        if self.died is not None:
            raise LinkError(f"loop_died: {self.died}")
        words = self.shm.words
        with self._estop_lock:
            # the loop reads the reason without a lock: rewritten only when no request is pending, so
            # an estop arriving before the loop took the last one keeps that one's reason (the trip
            # keeps its first fault anyway)
            if int(words[W.ESTOP_REQ]) == int(words[W.ESTOP_ACK]):
                self.shm.set_reason(reason)
            req = int(words[W.ESTOP_REQ]) + 1
            words[W.ESTOP_REQ] = req
        self._ring()
        return req

    def estop(self, reason: str, timeout: float = 0.5, req: int | None = None) -> dict[str, Any]:
        """The urgent channel: never queued behind another command. Returns state, fault, seq and
        ``tripped_ns``, the CLOCK_MONOTONIC time at which the loop took the request (it tripped then,
        the valve at null from then on, unless the rig was in FAULT already).
        ``req``: an estop already requested by :meth:`estop_request` (not asked again)."""
        if req is None:
            req = self.estop_request(reason)
        words = self.shm.words
        end = time.monotonic() + timeout
        # acknowledged in the header at the trip; the snapshot saying so follows in that cycle
        while int(words[W.ESTOP_ACK]) < req or self.snapshot.get("state") != "FAULT":
            if time.monotonic() > end or self.died is not None:
                raise LinkError(f"the control loop did not take the estop within {timeout:g} s")
            time.sleep(0.0002)
        return {"state": "FAULT", "fault": "estop", "seq": int(words[W.ESTOP_SEQ]),
                "tripped_ns": int(words[W.ESTOP_NS])}

    # --- what the status reads -------------------------------------------------------------------

    def mode(self) -> int:
        return int(self.shm.words[W.MODE])

    def seq(self) -> int:
        return int(self.shm.words[W.SEQ])


class _Thread:
    """A loop in a thread, with the part of Popen's interface that RtLink uses."""

    def __init__(self, loop: Any, hal: Any, priority: int = 0, cpu: int | None = None) -> None:
        self.loop, self.hal, self.priority, self.cpu = loop, hal, priority, cpu
        self.returncode: int | None = None
        self.error: BaseException | None = None
        self.t = threading.Thread(target=self._run, name="hsa-loop", daemon=True)
        self.t.start()

    def _run(self) -> None:
        from hsa_rig.target import rt

        if self.priority > 0:
            rt.sched_fifo(self.priority)
            rt.pin_cpu(self.cpu)
        try:
            self.loop.run()
            self.returncode = 0
        except BaseException as exc:  # the test sees it as a dead loop
            self.error = exc
            self.returncode = 1
            log.exception("loop thread failed")
        finally:
            self.hal.close()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int | None:
        self.t.join(timeout)
        if self.t.is_alive():
            raise subprocess.TimeoutExpired("loop thread", timeout or 0.0)
        return self.returncode

    def kill(self) -> None:
        self.loop.stop()

    def send_signal(self, sig: int) -> None:
        self.loop.stop()


class EventQueue:
    """Events in the order they happened, from the link's thread and the comms threads alike."""

    def __init__(self) -> None:
        self.q: queue.SimpleQueue[Event] = queue.SimpleQueue()

    def put(self, e: Event) -> None:
        self.q.put(e)

    def drain(self) -> list[Event]:
        out = []
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                return out
