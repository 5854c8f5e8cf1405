"""Cost of the simulated rig per 1 kHz cycle, CPython: Plant.step, SensorModel.measure, and one
SimBackend cycle (read + write + advance + truth, what target/cycle.py calls per period).

    .venv/bin/python bench/bench_plant.py [--rig bench] [--steps 20000] [--repeats 7] [--json]

Prints the median (and min/max) microseconds per call over the repeats. Timing on a shared VM is
noisy; the median of several repeats is the figure to quote.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time

from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.sim.plant import Plant
from hsa_rig.drivers.sim.sensors import SensorModel


def _commands(n: int, dt: float) -> list[float]:
    # a two-tone command that moves the piston through friction reversals (a realistic load)
    w1, w2 = 2 * math.pi * 5, 2 * math.pi * 17
    return [0.8 * math.sin(w1 * k * dt) + 0.5 * math.sin(w2 * k * dt) for k in range(n)]


def bench_plant(rig, n: int, repeats: int) -> list[float]:
    dt = rig.dt
    us = _commands(n, dt)
    out = []
    for _ in range(repeats):
        pl = Plant(rig)
        step = pl.step
        t0 = time.perf_counter()
        for u in us:
            step(u, dt)
        out.append((time.perf_counter() - t0) / n * 1e6)
    return out


def bench_sensors(rig, n: int, repeats: int) -> list[float]:
    out = []
    for r in range(repeats):
        sm = SensorModel(rig, seed=r)
        meas = sm.measure
        t0 = time.perf_counter()
        for k in range(n):
            meas(1e-3 * (k & 63), 1e6, 28e6)
        out.append((time.perf_counter() - t0) / n * 1e6)
    return out


def bench_backend(rig, n: int, repeats: int) -> list[float]:
    dt = rig.dt
    us = _commands(n, dt)
    out = []
    for r in range(repeats):
        b = SimBackend(rig, seed=r)
        read, write, advance, truth = b.read, b.write, b.advance, b.truth
        t0 = time.perf_counter()
        t = 0.0
        for u in us:
            read(t)
            write(u, t)
            truth()
            advance(dt)
            t += dt
        out.append((time.perf_counter() - t0) / n * 1e6)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default="bench", help="rig preset name or TOML path (default: bench)")
    ap.add_argument("--steps", type=int, default=20000, help="calls per repeat (default 20000)")
    ap.add_argument("--repeats", type=int, default=7, help="repeats (default 7)")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    a = ap.parse_args(argv)
    if a.steps < 100 or a.repeats < 1:
        ap.error("--steps must be >= 100 and --repeats >= 1")
    rig = load_rig(a.rig)
    pl = Plant(rig)
    pl.step(0.0, rig.dt)
    n_sub = pl._constants(rig.dt)[0]
    res = {
        "rig": rig.name,
        "dt_s": rig.dt,
        "substeps_per_step": n_sub,
        "python": platform.python_version(),
        "plant_step_us": bench_plant(rig, a.steps, a.repeats),
        "sensor_measure_us": bench_sensors(rig, a.steps, a.repeats),
        "backend_cycle_us": bench_backend(rig, a.steps, a.repeats),
    }
    if a.json:
        out = {k: (statistics.median(v) if isinstance(v, list) else v) for k, v in res.items()}
        print(json.dumps(out))
        return 0
    print(f"rig {rig.name}, dt = {rig.dt * 1e3:g} ms, {n_sub} substeps of {pl.max_substep * 1e3:g} ms max, "
          f"spool {rig.valve.spool_bandwidth_hz:g} Hz, CPython {platform.python_version()}, "
          f"{a.steps} calls x {a.repeats} repeats")
    for key, label in (("plant_step_us", "Plant.step(u, dt)"), ("sensor_measure_us", "SensorModel.measure"),
                       ("backend_cycle_us", "SimBackend read+write+truth+advance")):
        v = res[key]
        print(f"  {label:40s} median {statistics.median(v):6.2f} us  (min {min(v):.2f}, max {max(v):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
