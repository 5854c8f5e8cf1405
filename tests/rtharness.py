"""A real-time loop in a thread of the test process, on the real shared memory (target/shm.py),
driven through the communication process's own classes (target/rtlink.py RtLink, target/comms.py
Verbs): what the daemon runs, without zenoh and without a second process."""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np
from hsa_rig import protocol as P
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.target import rt
from hsa_rig.target.comms import Verbs
from hsa_rig.target.control import make_controller
from hsa_rig.target.control_owner import ControlOwner
from hsa_rig.target.rtlink import EventQueue, RtLink
from hsa_rig.target.rtproc import Startup
from hsa_rig.target.shm import W


def pin_other_threads(cpu: int | None, keep: int):
    """Move every thread of this process but ``keep`` (a native thread id) to ``cpu``; returns a
    function that moves them back. A loop thread shares this process's GIL with the test's threads;
    one of them preempted while it holds the GIL stalls the loop until it runs again, and on
    another CPU the emulator's SCHED_FIFO polling can keep it from running for its whole window
    (600 us). On the loop's own CPU only the loop can preempt it, and the loop, waiting for the
    GIL, gives the CPU straight back. (The daemon's real-time process has no other thread.)"""
    if cpu is None:
        return lambda: None
    saved = {}
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        if tid == keep:
            continue
        with contextlib.suppress(OSError):  # (a thread that ended meanwhile)
            saved[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {cpu})

    def restore() -> None:
        for tid, cpus in saved.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, cpus)

    return restore


WALL_CAP_S = 120.0  # a wait raises after this long on the wall clock: the loop stopped, or nearly


def wait_loop(pred, timeout: float, cycles, dt: float, poll: float = 0.005) -> bool:
    """Poll ``pred()`` every ``poll`` s until it holds -> True. False only when ``timeout`` s have
    passed on the wall clock *and* the loop has run ``timeout / dt`` cycles since the call
    (``cycles()``: its cycle count). A loaded machine slows the loop (it skips the deadlines it
    missed, and a reference advances per cycle run), so a timeout in wall seconds alone would end a
    wait that the loop's own clock has not reached: the tests state their timeouts in loop time.
    AssertionError after max(WALL_CAP_S, 20 x timeout) on the wall clock: a wait that expects False
    (a hold without a trip) must not pass on a stopped loop."""
    k0 = cycles()
    t0 = time.monotonic()
    need = timeout / dt
    cap = t0 + max(WALL_CAP_S, 20.0 * timeout)
    while not pred():
        now = time.monotonic()
        if now - t0 > timeout and cycles() - k0 >= need:
            return pred()
        if now > cap:
            raise AssertionError(f"the loop ran {cycles() - k0} of the {need:.0f} cycles of a {timeout} s "
                                 f"wait in {now - t0:.0f} s")
        time.sleep(poll)
    return True


class Harness:
    OPERATOR = "harness-1"  # host id of the harness's operator session (no identity in front)

    def __init__(self, rig_name: str = "bench", controller: str = "astsmc", hal=None, seed: int = 1,
                 comms_timeout: float = 0.5, rig=None, priority: int = 0, cpu: int | None = None,
                 gains: str = "bench", **extra) -> None:
        """``rig``: a RigConfig (else the preset ``rig_name``); ``priority``/``cpu``: SCHED_FIFO and
        pinning of the loop thread (0: normal scheduling)."""
        self.rig = rig = rig if rig is not None else load_rig(rig_name)
        gains = rig_name if rig is None and gains == "bench" else gains
        # one operator session without a name, the identity of the harness's requests (no attachment)
        self.control = ControlOwner(rig="rig1")
        self.control.joined(self.OPERATOR)
        self.events = EventQueue()
        st = Startup(rig=rig, rig_id="rig1", backend="sim", backend_options={}, seed=seed,
                     controller=make_controller(controller, rig, gains, rig.dt), priority=priority, cpu=cpu,
                     comms_timeout=comms_timeout, blackbox_dir="", blackbox_s=5.0, ppid=os.getpid(),
                     freeze_gc=False, extra=extra)
        self.link = RtLink(st, f"test{os.getpid()}x{id(self) % 100000}", on_event=self.events.put)
        self.hal = hal if hal is not None else SimBackend(rig, seed=seed)
        # as the real-time process does (target/rtproc.py): no collection pause of this process's
        # large heap lands in a cycle; close() thaws. Collected before the loop starts: the full
        # collection holds the GIL throughout (16 ms idle; late in the suite beside two CPU-bound
        # processes the loop thread, started first, ran no cycle for 0.39-0.5 s behind it)
        rt.freeze_gc()
        try:
            self.loop = self.link.start_in_thread(self.hal)
        except BaseException:
            rt.thaw_gc()
            raise
        self.cycle = self.link.cycle
        try:
            self.verbs = Verbs(self.link, rig, "rig1", "sim", gains, control=self.control)
        except BaseException:
            self.close()  # (the loop runs: stop it, thaw)
            raise

    def req(self, verb: str, **args) -> tuple[bool, dict]:
        ok, payload = self.verbs.handle(verb, P.encode({"v": 1, **args}))
        return ok, P.decode(payload)

    def rows(self, upto: int, timeout: float = 5.0) -> np.ndarray:
        """Telemetry rows 0..upto-1 out of the shared ring (waits for them)."""
        shm = self.link.shm
        t_end = time.monotonic() + timeout
        while int(shm.words[W.TEL_HEAD]) < upto and time.monotonic() < t_end:
            time.sleep(0.01)
        block, _, lost = shm.read_rows(0, max_rows=upto)
        assert lost == 0
        return block

    def wait(self, pred, timeout: float = 3.0) -> bool:
        """Poll ``pred`` until it holds; False once ``timeout`` s of the loop's own time have passed:
        see :func:`wait_loop`."""
        return wait_loop(pred, timeout, lambda: self.cycle.k, self.rig.dt)

    def state(self, k: int) -> int:
        """The state column of telemetry row ``k`` (still in the shared ring)."""
        shm = self.link.shm
        return int(shm.ring[k % shm.layout.ring_rows, FIELD_INDEX["state"]])

    def close(self) -> None:
        try:
            self.link.close()
            self.link.release()
        finally:
            rt.thaw_gc()
