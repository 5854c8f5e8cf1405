"""Controller step cost in microseconds (median over repeated runs), on realistic inputs.

Inputs are recorded from each controller's own closed loop on the bench rig's nominal plant
(Eqs. 1-3, integrated here) tracking paper-multisine; the timed loop replays them through
``step`` + ``applied`` (what the cycle calls each period). Also: the ESO update alone and one
trajectory evaluation (multisine with fade-in).

    .venv/bin/python bench/bench_controllers.py [--gains bench] [--runs 15] [--steps 2000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from hsa_rig.drivers.config import load_rig
from hsa_rig.target.control import CONTROLLERS, make_controller
from hsa_rig.target.control.base import Measurement
from hsa_rig.target.control.eso import ESO
from hsa_rig.target.control.model import NominalModel
from hsa_rig.target.control.trajectory import fade_in, load_trajectory


def record(name: str, gains: str, steps: int):
    """Closed loop on the nominal plant: the (measurement, reference) pairs the controller saw."""
    rig = load_rig("bench")
    p = rig.plant
    ctrl = make_controller(name, rig, gains)
    traj = load_trajectory("paper-multisine")
    tr = fade_in(traj, traj.fade_in, 0.0)
    dt, sub = rig.dt, 10
    h = dt / sub
    ps, umax = p.supply_pressure, rig.valve.u_max
    y = v = pl = 0.0
    ctrl.reset(Measurement(0.0, 0.0, 0.0, ps))
    seq = []
    for k in range(steps):
        t = k * dt
        m = Measurement(t, y, pl, ps)
        r = tr.eval(t)
        u = max(-umax, min(umax, ctrl.step(m, r)))
        ctrl.applied(u)
        seq.append((m, r))
        for _ in range(sub):
            drop = max(ps - pl if u >= 0 else ps + pl, 0.0)
            q = p.flow_gain * u * math.sqrt(drop)
            acc = (pl * p.piston_area - p.viscous_friction * v) / p.mass
            pl += h * 4 * p.bulk_modulus / p.total_volume * (q - p.piston_area * v - p.leakage * pl)
            v += h * acc
            y += h * v
    return rig, seq


def time_controller(name: str, gains: str, steps: int, runs: int) -> list[float]:
    rig, seq = record(name, gains, steps)
    ctrl = make_controller(name, rig, gains)
    umax = rig.valve.u_max
    out = []
    for _ in range(runs):
        ctrl.reset(seq[0][0])
        step, applied = ctrl.step, ctrl.applied
        t0 = time.perf_counter_ns()
        for m, r in seq:
            u = step(m, r)
            applied(umax if u > umax else -umax if u < -umax else u)
        out.append((time.perf_counter_ns() - t0) / len(seq) / 1e3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", default="bench")
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--steps", type=int, default=2000)
    a = ap.parse_args()
    print(f"controller step + applied, us per step (median of {a.runs} runs x {a.steps} steps, "
          f"gains {a.gains!r}, paper-multisine on the bench nominal plant)")
    for name in CONTROLLERS:
        res = time_controller(name, a.gains, a.steps, a.runs)
        print(f"  {name:8s} median {statistics.median(res):6.2f} us   min {min(res):6.2f}   "
              f"max {max(res):6.2f}")
    rig = load_rig("bench")
    eso = ESO(NominalModel(rig.plant), 3000.0, rig.dt, matched=True)
    eso.reset(0.0)
    res = []
    for _ in range(a.runs):
        t0 = time.perf_counter_ns()
        for k in range(a.steps):
            eso.update(1e-5 * k, 1e4)
        res.append((time.perf_counter_ns() - t0) / a.steps / 1e3)
    print(f"  {'eso':8s} median {statistics.median(res):6.2f} us   (update alone)")
    traj = load_trajectory("paper-multisine")
    tr = fade_in(traj, traj.fade_in, 0.0)
    res = []
    for _ in range(a.runs):
        t0 = time.perf_counter_ns()
        for k in range(a.steps):
            tr.eval((k % 250) * 1e-3)  # inside the 0.25 s fade-in: the dearer path
        res.append((time.perf_counter_ns() - t0) / a.steps / 1e3)
    print(f"  {'traj':8s} median {statistics.median(res):6.2f} us   (paper-multisine + fade-in, eval)")


if __name__ == "__main__":
    main()
