"""Keep a CPU out of idle around an expected wake-up: a SCHED_IDLE busy child per CPU (the
user-space form of ``idle=poll``, or of KVM's halt-polling with a window).

Shared by the rig emulator's I/O nodes (drivers/can/emulator.py, around each SYNC's due time) and
the target's real-time process (target/rtproc.py, around each cycle's deadline). Why: on a VM an idle
vCPU halts, and its host takes tens of microseconds to milliseconds to run it again for the
interrupt that ends a sleep.
"""

from __future__ import annotations

import contextlib
import logging
import mmap
import os
import signal
import struct
import time

log = logging.getLogger("hsa.keepawake")

PR_SET_PDEATHSIG = 1  # linux/prctl.h
PR_SET_TIMERSLACK = 29


WINDOW = struct.Struct("dd")


def awake_window() -> mmap.mmap:
    """The window (two doubles, CLOCK_MONOTONIC s: from, until; ``time.monotonic``, which on Linux
    is also ``time.perf_counter``, the emulator's clock) in which :func:`keep_awake`'s children
    keep their CPUs busy; shared with them (anonymous shared memory, inherited across fork). Its
    owner moves it: the emulator around each next SYNC's due time (drivers/can/emulator.py
    ``Emulator.on_sync``), the real-time loop before each next deadline (target/loop.py)."""
    return mmap.mmap(-1, WINDOW.size)


def _awake_loop(window: mmap.mmap | None) -> None:
    """A keep-awake child's loop: busy inside the window, asleep before it (or, no window yet or
    past it, in 1 ms naps); without a window, always busy."""
    if window is None:
        while True:
            pass
    unpack, clock, nap = WINDOW.unpack_from, time.monotonic, time.sleep
    while True:
        a, b = unpack(window, 0)
        t = clock()
        if t < a:
            nap(min(a - t, 0.005))
        elif t >= b:
            nap(0.001)


def keep_awake(cpus: set[int], window: mmap.mmap | None = None) -> dict[int, int]:
    """Keep ``cpus`` from idling: one child process per CPU, pinned to it at SCHED_IDLE, busy in a
    loop (the user-space form of ``idle=poll``), killed with this process (PR_SET_PDEATHSIG); with a
    ``window`` (:func:`awake_window`) only inside it, as KVM's halt-polling does around an expected
    interrupt: on this VM two busy vCPUs take each other's host time (a busy loop on CPU 1 saw 9-12
    gaps > 0.5 ms in 8 s with CPU 0 busy too, none with CPU 0 idle).

    Why: on a VM an idle vCPU halts, and the host then takes tens of us to milliseconds to run it
    again when an interrupt comes (the SYNC's wake-up IPI): cyclictest on this project's VM gave avg
    47-62 us / max 0.7-3.4 ms on an idle CPU, 12-29 us / 0.14-0.46 ms beside such a loop; the
    emulator's answers trailed the target's deadline for whole seconds in such spells. At SCHED_IDLE
    the loop yields to every other task at once (it only replaces the idle loop), so it costs others
    little: a small share beside a CPU-bound task, and the CPU's power. -> {cpu: child pid} of
    those started (a CPU whose fork or affinity fails is logged and left out; a child whose
    PR_SET_PDEATHSIG fails ends at once)."""
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl  # (looked up here: the child only calls it)
    sigs = {signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2}
    started: dict[int, int] = {}
    parent = os.getpid()
    for cpu in sorted(cpus):
        # signals blocked over the fork: one delivered to the child before it resets its handlers
        # would run the parent's handler (or raise KeyboardInterrupt) in the child's copy of main
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
        try:
            pid = os.fork()
        except OSError as exc:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
            log.warning("rt: keep-awake on CPU %d not started: %s", cpu, exc)
            continue
        if pid == 0:  # the child: never returns, never touches what it inherited
            try:
                for sig in sigs:
                    signal.signal(sig, signal.SIG_DFL)
                signal.pthread_sigmask(signal.SIG_SETMASK, old)
                if prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL)) == 0 and os.getppid() == parent:
                    # 1 ns timer slack (default 50 us): its nap ends at the window's start, not later
                    prctl(PR_SET_TIMERSLACK, 1)
                    _awake_loop(window)
            finally:
                os._exit(0)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        try:  # (set by the parent, so that a failure is reported)
            os.sched_setaffinity(pid, {cpu})
            os.sched_setscheduler(pid, os.SCHED_IDLE, os.sched_param(0))
        except (OSError, ValueError, AttributeError) as exc:
            log.warning("rt: keep-awake on CPU %d not started: %s", cpu, exc)
            stop_keep_awake([pid])
            continue
        started[cpu] = pid
    if started:
        log.info("rt: CPU %s kept awake (a SCHED_IDLE busy loop%s; --keep-awake off saves the CPU)",
                 ",".join(map(str, started)), " inside its window" if window is not None else "")
    return started


def stop_keep_awake(pids: list[int]) -> None:
    """Kill and reap :func:`keep_awake`'s children."""
    for pid in pids:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(OSError):
            os.waitpid(pid, 0)


__all__ = ["WINDOW", "awake_window", "keep_awake", "stop_keep_awake"]
