"""The real-time process: the Cycle, the HAL and the shared memory, nothing else.

Started by ``hsa-target`` (target/daemon.py) as ``python -m hsa_rig.target.rtproc SHM_PATH``. It
attaches the shared memory (target/shm.py), takes its :class:`Startup` record from the inbox, builds
the backend (the HAL lives here: a CAN socket or the simulated plant cannot cross processes), takes
its real-time steps (mlockall, SCHED_FIFO, CPU pinning, timer slack, gc freeze; each reported "ok"
or why not) and runs :class:`hsa_rig.target.loop.Loop` until told to stop.

Beyond those (``Startup.keep_awake``, hsa-target ``--keep-awake on``; off by default, and only for a
loop pinned at SCHED_FIFO): one child process, forked before the backend opens anything, pinned to
the loop's CPU at SCHED_IDLE, busy from ``AWAKE_BEFORE_NS`` before each deadline until the loop runs
(drivers/keepawake.py; the loop moves the window every period, target/loop.py). A VM halts an idle
vCPU and wakes it late for the timer; the child keeps it from halting just then, and yields to
everything else at once. It dies with this process (PR_SET_PDEATHSIG: it is forked by this process's
main thread, which lives as long as the process).

What ends it, always with the valve at null (the loop's last cycle disarms and writes 0 V):

- the header's SHUTDOWN word (the communication process's orderly stop);
- SIGTERM, SIGINT or SIGHUP;
- the death of the communication process: the read end of a pipe whose write end only that
  process holds sees EOF once every one of its threads has exited, however it died (checked every
  cycle with one non-blocking read); a rig under control latches ``comms_lost`` first. (The kernel's
  ``PR_SET_PDEATHSIG`` is not used: it fires when the *thread* that started this process exits,
  once per exiting thread, while the rest of that process may still run.) A communication process
  that lives but stops serving the mailbox is caught by the loop's heartbeat check
  (``comms_timeout``).

It holds the write end of a second pipe, the doorbell: after posting a command result it writes one
byte (non-blocking, in the slack) so that the communication process's link thread hands the answer
over at once instead of at its next pass (target/rtlink.py POLL_S). The read end of a third, the wake pipe, is
rung by the communication process after it puts a command in the inbox or raises an estop: the loop
sleeps on it as well as on its deadline (target/loop.py).

When it ends with a fault latched and nobody left to read the shared memory, it writes the black box
(target/blackbox.py) itself, after the valve is at null and the HAL closed.
"""

from __future__ import annotations

import gc
import os
import pickle
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from hsa_rig.drivers.keepawake import awake_window, keep_awake, stop_keep_awake
from hsa_rig.target import rt
from hsa_rig.target.shm import Shm, W

_AWAKE_NOT_RT = "skipped (the loop is not pinned at SCHED_FIFO)"


@dataclass
class Startup:
    """Everything the real-time process needs, built and validated by the communication process."""

    rig: Any  # hsa_rig.drivers.config.RigConfig
    rig_id: str
    backend: str
    backend_options: dict[str, Any]
    seed: int
    controller: Any  # a built Controller
    priority: int
    cpu: int | None
    comms_timeout: float
    blackbox_dir: str
    blackbox_s: float
    ppid: int  # the communication process (informational; its death is seen through the lifeline pipe)
    freeze_gc: bool = True
    extra: dict[str, Any] = field(default_factory=dict)
    # keep the loop's CPU from idling before each deadline (drivers/keepawake.py; hsa-target
    # --keep-awake, default off): only for a pinned loop at SCHED_FIFO (tests' loops: off)
    keep_awake: bool = False


def _wait_startup(shm: Shm, timeout: float = 30.0) -> Startup:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        raw = shm.inbox.get()
        if raw is not None:
            obj = pickle.loads(raw)
            if not isinstance(obj, Startup):
                raise TypeError(f"first inbox record is a {type(obj).__name__}, not Startup")
            return obj
        time.sleep(0.001)
    raise TimeoutError("no Startup record in the inbox")


def _post(shm: Shm, rec: tuple) -> None:
    shm.outbox.put(pickle.dumps(rec, protocol=pickle.HIGHEST_PROTOCOL))


def build(st: Startup, hal: Any, shm: Shm) -> tuple[Any, Any]:
    """The Cycle and the Loop of a Startup record on ``hal`` and ``shm``."""
    from hsa_rig.target.cycle import Cycle
    from hsa_rig.target.loop import Loop
    from hsa_rig.target.safety import Safety

    rig = st.rig
    cycle = Cycle(hal, st.controller, Safety(rig), rig.dt)
    lp = rig.loop
    x = st.extra  # overrides for tests and benchmarks: overrun_window, overrun_max
    return cycle, Loop(cycle, shm, lp.rate_hz, int(x.get("overrun_window", lp.overrun_window)),
                       int(x.get("overrun_max", lp.overrun_max)), comms_timeout=st.comms_timeout)


def run(shm_path: str, lifeline: int | None = None, doorbell: int | None = None,
        wake: int | None = None) -> int:
    from hsa_rig.target import blackbox

    shm = Shm.attach(shm_path)
    stop = {"sig": 0}
    signal.signal(signal.SIGTERM, lambda s, f: stop.update(sig=s))
    signal.signal(signal.SIGINT, lambda s, f: stop.update(sig=s))
    signal.signal(signal.SIGHUP, lambda s, f: stop.update(sig=s))
    steps: dict[str, str] = {}
    window, awake = None, []
    try:
        st = _wait_startup(shm)
        if st.keep_awake and st.priority > 0 and st.cpu is not None:
            # forked now, before the backend opens a bus (the child holds none of its sockets) and
            # before mlockall (after it, copy-on-write faults would land in the loop's cycles);
            # stopped below if the loop then does not get SCHED_FIFO and its CPU
            window = awake_window()
            awake = list(keep_awake({st.cpu}, window).values())
            # (a child that could not start is logged to stderr by keep_awake)
            steps["keep_awake"] = "ok" if awake else "not started"
        else:
            steps["keep_awake"] = "skipped (off)" if not st.keep_awake else _AWAKE_NOT_RT
        from hsa_rig.target.backends import make_backend

        hal = make_backend(st.backend, st.rig, st.backend_options, st.seed)
    except Exception as exc:
        stop_keep_awake(awake)
        _post(shm, ("startup_failed", f"{exc}"))
        shm.words[W.READY] = -1
        shm.words[W.EXIT_CODE] = 2
        return 2
    cycle, loop = build(st, hal, shm)
    loop.awake = window if awake else None
    if lifeline is not None:
        os.set_blocking(lifeline, False)
        loop.lifeline = lifeline
    if doorbell is not None:
        os.set_blocking(doorbell, False)
        loop.doorbell = doorbell
    if wake is not None:
        os.set_blocking(wake, False)
        loop.wake = wake

    def on_signal(sig: int, _frame: Any) -> None:
        stop["sig"] = sig
        loop.stop()

    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, on_signal)
    if stop["sig"]:
        loop.stop()
    shm.words[W.RT_PID] = os.getpid()
    steps["mlockall"] = rt.mlockall()
    steps["sched_fifo"] = rt.sched_fifo(st.priority) if st.priority > 0 else "skipped (priority 0)"
    steps["cpu_affinity"] = rt.pin_cpu(st.cpu)
    steps["timer_slack"] = rt.timer_slack(1)
    steps["gc_freeze"] = rt.freeze_gc() if st.freeze_gc else "skipped"
    if awake and (steps["sched_fifo"] != "ok" or steps["cpu_affinity"] != "ok"):
        stop_keep_awake(awake)  # (forked early, before it was known that the loop is real-time)
        awake, loop.awake = [], None
        steps["keep_awake"] = _AWAKE_NOT_RT
    _post(shm, ("rt", steps))
    comms_gone = False
    try:
        loop.run()
    finally:
        stop_keep_awake(awake)
        comms_gone = loop.comms_died
        try:
            hal.close()
        except Exception as exc:  # the valve is at null already; say why close failed
            _post(shm, ("event", _event(cycle.t, f"HAL close failed: {exc}")))
    if comms_gone:  # the owner cannot unlink it any more
        shm.unlink()
    where = ""
    if comms_gone and st.blackbox_dir:
        gc.enable()
        try:  # nobody is left to tell but stderr; the valve is at null already
            rows = shm.last_rows(round(st.blackbox_s * st.rig.loop.rate_hz))
            path = blackbox.write(st.blackbox_dir, st.rig_id, rows, cycle.fault or "comms_lost",
                                  cycle.fault_detail or "the communication process died")
            where = f"; black box {path}"
        except OSError as exc:
            where = f"; black box not written: {exc}"
    if comms_gone:  # the communication process cannot report it any more
        print(f"hsa-target real-time process: the communication process died; valve at null, "
              f"fault {cycle.fault}{where}", file=sys.stderr, flush=True)
    shm.words[W.EXIT_CODE] = 0
    return 0


def _event(t: float, text: str):
    from hsa_rig.target.commands import Event

    return Event(t, "info", text)


def main() -> int:
    if len(sys.argv) not in (2, 3, 4, 5):
        print("usage: python -m hsa_rig.target.rtproc SHM_PATH [LIFELINE_FD [DOORBELL_FD [WAKE_FD]]] "
              "(started by hsa-target)", file=sys.stderr)
        return 2
    fds = [int(a) for a in sys.argv[2:]]
    return run(sys.argv[1], *fds)


if __name__ == "__main__":  # run as the module proper, so that pickled Startup records match its class
    from hsa_rig.target import rtproc

    sys.exit(rtproc.main())
