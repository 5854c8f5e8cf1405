#!/usr/bin/env python3
"""Offline closed-loop speed: simulated seconds per wall second (goal >= 20x real time in CPython).

A 10 s closed loop at 1 kHz on the bench rig (plant with spool, friction, disturbances, sensor
noise; the target's cycle code; telemetry rows kept), per controller, repeated; medians.

    .venv/bin/python bench/bench_sim.py [--duration 10] [--repeats 3] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from hsa_rig.drivers.config import load_rig  # noqa: E402
from hsa_rig.host.sim import simulate  # noqa: E402
from hsa_rig.target.control import load_gains  # noqa: E402
from hsa_rig.target.control.trajectory import MultiSine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json")
    a = ap.parse_args()
    rig = load_rig("bench")
    # an endless multi-sine within the bench rig's capacity (the table-2 multi-sine, 2 s, repeated)
    traj = MultiSine([(0.05, 5.0, 0.0), (0.04, 12.5, 0.0), (0.02, 25.0, 0.0)], duration=a.duration)
    out = {}
    print(f"closed loop, bench rig, {a.duration:g} s at {1 / rig.dt:g} Hz, {a.repeats} repeats (median)")
    for c in ("pid", "smc", "astsmc"):
        g = load_gains("bench", c)
        walls = []
        for _ in range(a.repeats):
            r = simulate(rig, c, g, traj, seed=0)
            walls.append(r.wall_s)
        sim_s = len(r.data["t"]) * rig.dt
        med = statistics.median(walls)
        out[c] = {"sim_s": sim_s, "wall_s_median": med, "realtime_factor": sim_s / med,
                  "us_per_cycle": med / len(r.data["t"]) * 1e6, "fault": r.fault}
        print(f"  {c:7s} {sim_s / med:6.1f}x real time  ({out[c]['us_per_cycle']:.1f} us/cycle, "
              f"wall {med:.3f} s, min {min(walls):.3f} s, max {max(walls):.3f} s)")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
