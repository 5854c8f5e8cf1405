"""Real-time helpers for the target loop: an absolute-deadline sleeper and the RT setup steps.

Every setup step returns ``"ok"`` or the reason it was not done (not permitted, not available), so
the daemon can log and report each one (status ``rt``); none of them is fatal: a rig PC without RT
rights still runs, with worse timing, and says so.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import select
import sys
import time
from pathlib import Path
from typing import Any

CLOCK_MONOTONIC = 1  # linux/time.h; time.monotonic_ns() reads the same clock
TIMER_ABSTIME = 1
MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK = 29


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    _clock_nanosleep = _libc.clock_nanosleep
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int
except (OSError, AttributeError):  # not Linux / no libc: fall back to time.sleep
    _libc = None
    _clock_nanosleep = None

now_ns = time.monotonic_ns

TFD_NONBLOCK, TFD_CLOEXEC = 0o4000, 0o2000000
TFD_TIMER_ABSTIME = 1


class _ITimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


try:
    _timerfd_create = _libc.timerfd_create
    _timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
    _timerfd_create.restype = ctypes.c_int
    _timerfd_settime = _libc.timerfd_settime
    _timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_ITimerspec), ctypes.c_void_p]
    _timerfd_settime.restype = ctypes.c_int
except AttributeError:  # no libc (see above) or no timerfd
    _timerfd_create = _timerfd_settime = None


class Sleeper:
    """Sleep until an absolute CLOCK_MONOTONIC deadline (ns): ``clock_nanosleep(TIMER_ABSTIME)``.

    An absolute deadline does not drift: the time spent computing a cycle is not added to the period.
    ctypes releases the GIL during the call, so other threads run while the loop sleeps.
    """

    def __init__(self) -> None:
        self._ts = _Timespec()
        self._ref = ctypes.byref(self._ts)
        self.kind = "clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)" if _clock_nanosleep else "time.sleep"

    def until(self, deadline_ns: int) -> None:
        if _clock_nanosleep is None:
            d = deadline_ns - now_ns()
            if d > 0:
                time.sleep(d * 1e-9)
            return
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None) == 4:  # EINTR: again
            pass


class WakeableSleeper:
    """Sleep until an absolute CLOCK_MONOTONIC deadline, or until ``fd`` becomes readable, whichever
    comes first: a timerfd armed at the deadline (``TFD_TIMER_ABSTIME``: the same hrtimer as
    ``clock_nanosleep``, so the wake at the deadline is as precise) and ``poll(2)`` on both.
    :meth:`until` returns True at the deadline, False when ``fd`` woke it first (call it again with
    the same deadline to go on sleeping). OSError if the kernel has no timerfd."""

    def __init__(self, fd: int) -> None:
        if _timerfd_create is None:
            raise OSError("timerfd_create is not available")
        tfd = _timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if tfd < 0:
            raise OSError(ctypes.get_errno(), f"timerfd_create: {os.strerror(ctypes.get_errno())}")
        self.tfd, self.fd = tfd, fd
        self._its = _ITimerspec()
        self._ref = ctypes.byref(self._its)
        self._poll = select.poll()  # registered once: no fd sets built per cycle
        self._poll.register(tfd, select.POLLIN)
        self._poll.register(fd, select.POLLIN)
        self._armed = -1
        self.kind = "timerfd(CLOCK_MONOTONIC, TFD_TIMER_ABSTIME) + poll on the wake pipe"

    def until(self, deadline_ns: int) -> bool:
        if deadline_ns != self._armed:
            v = self._its.it_value
            v.tv_sec, v.tv_nsec = divmod(deadline_ns, 1_000_000_000)
            # arming also clears an earlier expiry (the kernel zeroes the tick count), so the timer
            # is never read: one syscall less between the wake and the cycle
            if _timerfd_settime(self.tfd, TFD_TIMER_ABSTIME, self._ref, None) != 0:
                e = ctypes.get_errno()
                raise OSError(e, f"timerfd_settime: {os.strerror(e)}")
            self._armed = deadline_ns
        # a backstop at least 1 ms past the deadline: a timer that never fired cannot hang the loop
        ready = self._poll.poll(max(0, (deadline_ns - now_ns()) // 1_000_000 + 2))
        if not ready:  # the backstop expired: the deadline has passed
            self._armed = -1
            return True
        for fd, _ev in ready:  # EINTR is retried by Python (PEP 475)
            if fd == self.tfd:
                self._armed = -1
                return True
        return False

    def forget(self) -> None:
        """Stop watching ``fd`` (it hit EOF or failed): from now on only the deadline wakes."""
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._poll.unregister(self.fd)

    def close(self) -> None:
        os.close(self.tfd)


# --- setup steps (each -> "ok" or a reason) ------------------------------------------------------


def set_switch_interval(seconds: float) -> str:
    """Shorten CPython's GIL hand-over interval (default 5 ms): a thread holding the GIL when the
    loop wakes is asked to drop it after this long, which bounds GIL-induced lateness."""
    sys.setswitchinterval(seconds)
    return "ok"


def mlockall() -> str:
    """Lock current and future pages in RAM (no page faults in the loop)."""
    if _libc is None:
        return "no libc"
    if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return f"not permitted ({os.strerror(ctypes.get_errno())})"
    return "ok"


def sched_fifo(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for the CALLING thread (Linux applies pid 0 to the thread)."""
    if priority <= 0:
        return "skipped (priority 0: normal scheduling)"
    if not hasattr(os, "sched_setscheduler"):
        return "not available"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return f"not permitted ({exc.strerror})"
    return "ok"


def pin_cpu(cpu: int | None) -> str:
    """Pin the calling thread to one CPU (None: leave it)."""
    if cpu is None:
        return "skipped"
    try:
        os.sched_setaffinity(0, {cpu})
    except (OSError, ValueError) as exc:
        return f"not permitted ({exc})"
    return "ok"


def keep_off_cpu(cpu: int | None) -> str:
    """Move the calling thread (and the threads it starts later) off ``cpu``, leaving it to the loop."""
    if cpu is None:
        return "skipped"
    try:
        allowed = os.sched_getaffinity(0) - {cpu}
        if not allowed:
            return "skipped (only one CPU)"
        os.sched_setaffinity(0, allowed)
    except (OSError, ValueError) as exc:
        return f"not permitted ({exc})"
    return "ok"


def set_nice(nice: int) -> str:
    """Nice ``nice`` for every thread of the calling process (on Linux niceness is per thread; the
    threads started later inherit their creator's). Still the normal class (SCHED_OTHER): a thread at
    SCHED_FIFO, the loop, preempts it whatever its nice. 0: left as it is.

    Nice weighs a thread against the others of its scheduling group: with autogroup on
    (/proc/sys/kernel/sched_autogroup_enabled) that is its session, so a CPU hog in another session
    shares the CPU with this session as a whole; a cpu cgroup's weight (systemd ``CPUWeight=``) is
    what sets a service's share against the others."""
    if nice == 0:
        return "skipped (0)"
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    try:
        for tid in tids:
            with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, tid, nice)
    except OSError as exc:
        return f"not permitted ({exc.strerror})"
    return "ok"


def timer_slack(ns: int = 1) -> str:
    """Timer slack of the calling thread (default 50 us on Linux for non-RT threads)."""
    if _libc is None:
        return "no libc"
    if _libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
        return f"failed ({os.strerror(ctypes.get_errno())})"
    return "ok"


def freeze_gc() -> str:
    """Collect once, move every object to the permanent generation and stop the cyclic collector, so
    no collection pause lands in a cycle. Reference counting still frees acyclic garbage; the daemon
    runs a young-generation collection off the loop (status thread) for what remains."""
    gc.collect()
    gc.freeze()
    gc.disable()
    return "ok"


def freeze_startup_gc() -> str:
    """For the communication process, once it is set up: collect once and move every object alive
    to the permanent generation, the collector still on (that process makes cyclic garbage). A full
    collection holds the GIL, so every thread of the process (the estop fast path, the telemetry
    publisher) waits it out, and it walks every tracked object not frozen: 12.4-23.8 ms over the
    ~40 k objects of a set-up communication process (measured beside a CPU-bound process). Under
    200 ``status`` and 20 ``gains set`` a second there is a young collection every ~4 s, so a full
    one every few minutes. Frozen, a full collection walks only what was made since
    (:class:`GcPauses` counts and times them for the status map)."""
    gc.collect()
    gc.freeze()
    return "ok"


class GcPauses:
    """The cyclic collector's pauses in this process (``gc.callbacks``): count, longest, and the
    longest full (generation 2) one, ms, for the status map's ``comms`` entry."""

    def __init__(self) -> None:
        self.collections = 0
        self.max_s = 0.0
        self.full = 0
        self.full_max_s = 0.0
        self.frozen = 0
        self._t0: float | None = None

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        if self._t0 is None:  # installed mid-collection: no start to measure from
            return
        d = time.perf_counter() - self._t0
        self._t0 = None
        self.collections += 1
        self.max_s = max(self.max_s, d)
        if info.get("generation") == 2:
            self.full += 1
            self.full_max_s = max(self.full_max_s, d)

    def install(self) -> GcPauses:
        """Count from now; the objects frozen now are counted once (``gc.get_freeze_count`` walks
        them all, too slow for every status)."""
        self.frozen = gc.get_freeze_count()
        if self not in gc.callbacks:
            gc.callbacks.append(self)
        return self

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)

    def summary(self) -> dict[str, Any]:
        return {"gc_collections": self.collections, "gc_max_ms": round(self.max_s * 1e3, 3),
                "gc_full": self.full, "gc_full_max_ms": round(self.full_max_s * 1e3, 3),
                "gc_frozen": self.frozen}


def thaw_gc() -> None:
    gc.enable()
    gc.unfreeze()


def rt_threads_on(cpu: int | None, priority: int, exclude: set[int]) -> list[dict[str, Any]]:
    """User-space SCHED_FIFO/RR threads at ``priority`` or above that may run on ``cpu`` (any CPU if
    None), other than those of the processes ``exclude``: they share a loop's CPU at its priority
    (another target's loop, a test tool). Kernel threads are left out. Each: pid, tid, priority,
    cpus (its affinity, sorted), comm, cmd (the command line, 120 characters at most)."""
    out = []
    for task in Path("/proc").glob("[0-9]*/task/[0-9]*"):
        try:
            pid, tid = int(task.parent.parent.name), int(task.name)
            if pid in exclude or not (task.parent.parent / "cmdline").read_bytes():
                continue
            stat = (task / "stat").read_text()
            f = stat[stat.rindex(")") + 2:].split()
            prio, policy = int(f[37]), int(f[38])  # fields 40 (rt_priority) and 41 (policy)
            if policy not in (1, 2) or prio < priority:
                continue
            cpus = os.sched_getaffinity(tid)
            if cpu is not None and cpu not in cpus:
                continue
            out.append({"pid": pid, "tid": tid, "priority": prio, "cpus": sorted(cpus),
                        "comm": stat[stat.index("(") + 1:stat.rindex(")")],
                        "cmd": (task.parent.parent / "cmdline").read_bytes().replace(b"\0", b" ")
                        .decode(errors="replace")[:120].strip()})
        except (OSError, ValueError, IndexError):  # a task that ended meanwhile
            continue
    return out


def loop_cpu_alone(cpu: int | None, priority: int) -> str:
    """"ok", or which other processes have a real-time task at SCHED_FIFO/RR ``priority`` or above
    pinned to CPUs that include ``cpu`` (say, a second target on one PC: both pin their loops to
    the last CPU by default, and the cycles of one then delay the other's). A task that may run on
    every CPU this process may use (a system daemon at a high priority that sleeps) is no loop on
    this one and is left out. "skipped: ..." without a pinned real-time loop."""
    if cpu is None or priority <= 0:
        return "skipped: the loop is not pinned at SCHED_FIFO"
    try:  # the CPUs this process may use (the loop's was taken off it: target/daemon.py)
        every = os.sched_getaffinity(0) | {cpu}
    except OSError:
        every = {cpu}
    others: dict[int, dict[str, Any]] = {}
    for t in rt_threads_on(cpu, priority, {os.getpid()}):
        if not set(t["cpus"]) >= every:  # pinned; one free to run anywhere is no loop on this CPU
            others.setdefault(t["pid"], t)
    if not others:
        return "ok"
    named = [f"pid {pid} at {t['priority']} ({t['cmd'] or t['comm']})" for pid, t in sorted(others.items())]
    more = f"; and {len(named) - 8} more" if len(named) > 8 else ""
    return (f"CPU {cpu} is shared at SCHED_FIFO/RR {priority} or above with {len(named)} other "
            f"process(es): {'; '.join(named[:8])}{more}: give each real-time loop a CPU of its own (--cpu)")


def default_cpu() -> int | None:
    """The last CPU this process may use, or None on a single-CPU machine."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return None
    return cpus[-1] if len(cpus) > 1 else None
