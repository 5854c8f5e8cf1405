"""Per-cycle cost of the real-time loop's measured work (TET) on the sim backend, CPython, no sleeping.

    .venv/bin/python bench/bench_cycle.py [--rig bench] [--controller astsmc] [--cycles 4000]
                                         [--repeats 7] [--paced] [--json]

Two figures per repeat:

* ``loop``: target/loop.py ``Loop.run`` itself (boundary + ``Cycle.step`` + ring and header writes +
  events, the TET the loop measures into shared memory), on a real target/shm.py region, RUNNING
  a 40 mm / 5 Hz sine (configs/trajectories/exp-40mm-5hz.toml, continued for the whole run) as
  bench/bench_loop.py does. Only the sleep is taken out (the next cycle starts at once), so the
  figure is the CPU work of a cycle with warm caches; ``--paced`` keeps the sleep to the 1 kHz
  deadlines (cold caches at every wake, as in the real-time process, but no real-time priority and
  nothing else of bench_loop.py's load). Median, p99 and max of the loop's own TET window (gc
  disabled during the run, as target/rtproc.py does).
* ``step``: a bare ``Cycle.step()`` loop (what host/sim.py runs): median microseconds per cycle
  (each cycle timed on its own).

Prints the median over the repeats and their min/max. Timing on a shared VM is noisy; the median of
several repeats is the figure to quote.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.registry import make_backend
from hsa_rig.host.sim import extended
from hsa_rig.target import loop as loop_mod
from hsa_rig.target.commands import Arm, SetTrajectory, Start
from hsa_rig.target.control import load_gains, make_controller
from hsa_rig.target.control.trajectory import load_trajectory
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.loop import Loop
from hsa_rig.target.safety import Safety
from hsa_rig.target.shm import Shm

HOLD_CYCLES = 300  # ARMED at rest before the sine starts (not measured)


def _running_cycle(rig, controller: str, seed: int, cycles: int) -> Cycle:
    gains = load_gains(rig.name, controller)
    hal = make_backend("sim", rig, {}, seed)
    cyc = Cycle(hal, make_controller(controller, rig, gains, rig.dt), Safety(rig), rig.dt)
    traj = extended(load_trajectory("exp-40mm-5hz"), (HOLD_CYCLES + 2 * cycles + 10) * rig.dt)
    cyc.step()
    for cmd in (SetTrajectory(trajectory=traj, info={"name": "exp-40mm-5hz"}), Arm()):
        if not cyc.apply(cmd).ok:
            raise RuntimeError(f"bench: {cmd.verb} refused")
    for _ in range(HOLD_CYCLES):
        cyc.step()
    if not cyc.apply(Start()).ok:
        raise RuntimeError("bench: start refused")
    return cyc


class _NoSleep:
    """Stands in for target/rt.py's Sleeper: returns at once (or, ``paced``, sleeps as the real one),
    stops the loop after ``n`` cycles."""

    def __init__(self, loop: Loop, n: int, paced: bool = False) -> None:
        self.loop, self.n = loop, n
        self.real = real_sleeper() if paced else None

    def until(self, deadline_ns: int) -> None:
        self.n -= 1
        if self.n < 0:
            self.loop.stop()
        elif self.real is not None:
            self.real.until(deadline_ns)


real_sleeper = loop_mod.rt.Sleeper


def bench_loop(rig, controller: str, cycles: int, repeats: int,
               paced: bool = False) -> list[dict[str, float]]:
    out = []
    for r in range(repeats):
        cyc = _running_cycle(rig, controller, r + 1, cycles)
        shm = Shm.create(f"hsa-bench-cycle-{os.getpid()}-{r}")
        try:
            # an overrun policy that cannot trip (every cycle starts "late": nothing sleeps) and no
            # heartbeat timeout: the whole run stays RUNNING
            lp = Loop(cyc, shm, rig.loop.rate_hz, overrun_window=0, overrun_max=1, comms_timeout=1e6)
            loop_mod.rt.Sleeper = lambda lp=lp: _NoSleep(lp, cycles, paced)
            gc.collect()
            gc.disable()
            try:
                lp.run()
            finally:
                gc.enable()
                loop_mod.rt.Sleeper = real_sleeper
            if cyc.mode == Mode.FAULT:
                raise RuntimeError(f"bench: the loop faulted ({cyc.fault}: {cyc.fault_detail})")
            tet = np.array(shm.tet_us[:min(cycles, len(shm.tet_us))])
            out.append({"p50": float(np.median(tet)), "p99": float(np.percentile(tet, 99)),
                        "max": float(tet.max())})
        finally:
            shm.close()
    return out


def bench_step(rig, controller: str, cycles: int, repeats: int) -> list[float]:
    out = []
    for r in range(repeats):
        cyc = _running_cycle(rig, controller, r + 1, cycles)
        step, now = cyc.step, time.perf_counter_ns
        ts = [0] * (cycles + 1)
        gc.collect()
        gc.disable()
        try:
            ts[0] = now()
            for i in range(1, cycles + 1):
                step()
                ts[i] = now()
            out.append(float(np.median(np.diff(ts))) * 1e-3)
        finally:
            gc.enable()
        if cyc.mode != Mode.RUNNING:
            raise RuntimeError(f"bench: not RUNNING at the end ({cyc.mode.name}, {cyc.fault})")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default="bench", help="rig preset name or TOML path (default: bench)")
    ap.add_argument("--controller", default="astsmc", help="controller (default: astsmc, as bench_loop.py)")
    ap.add_argument("--cycles", type=int, default=4000, help="cycles per repeat (default 4000, <= 4096)")
    ap.add_argument("--repeats", type=int, default=7, help="repeats (default 7)")
    ap.add_argument("--paced", action="store_true",
                    help="the loop sleeps to its 1 kHz deadlines as on the target (no real-time priority, "
                         "gc as there): caches are cold at every wake, as in the real-time process; "
                         "cycles / 1000 s per repeat")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    a = ap.parse_args(argv)
    if not 100 <= a.cycles <= 4096 or a.repeats < 1:
        ap.error("--cycles must be in [100, 4096] (the loop's TET window) and --repeats >= 1")
    rig = load_rig(a.rig)
    loop_runs = bench_loop(rig, a.controller, a.cycles, a.repeats, a.paced)
    step_runs = bench_step(rig, a.controller, a.cycles, a.repeats)
    res = {
        "rig": rig.name,
        "controller": a.controller,
        "python": platform.python_version(),
        "paced": a.paced,
        "loop_tet_p50_us": [x["p50"] for x in loop_runs],
        "loop_tet_p99_us": [x["p99"] for x in loop_runs],
        "loop_tet_max_us": [x["max"] for x in loop_runs],
        "cycle_step_us": step_runs,
    }
    if a.json:
        print(json.dumps({k: (statistics.median(v) if isinstance(v, list) else v) for k, v in res.items()}))
        return 0
    print(f"rig {rig.name}, {a.controller}, RUNNING exp-40mm-5hz, CPython {platform.python_version()}, "
          f"{a.cycles} cycles x {a.repeats} repeats, loop {'paced at 1 kHz' if a.paced else 'not sleeping'}")
    for key, label in (("loop_tet_p50_us", "Loop.run TET p50 (step+ring+header)"),
                       ("loop_tet_p99_us", "Loop.run TET p99"), ("loop_tet_max_us", "Loop.run TET max"),
                       ("cycle_step_us", "Cycle.step() p50 per cycle")):
        v = res[key]
        print(f"  {label:40s} median {statistics.median(v):7.2f} us  (min {min(v):.2f}, max {max(v):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
