#!/usr/bin/env python3
"""Robustness to plant perturbations: Me per controller, median [min-max] over seeds (issue 11 point 5).

Each controller runs with its gains and nominal model for the bench rig (configs/rig/bench.toml) as
they are, against a simulated plant that departs from that rig in one parameter (host/sim.py
``simulate(..., plant_rig=...)``: only the backend's plant is changed, on top of the rig's stated
mismatch, disturbances, noise, spool and delay):

    nominal          the rig as stated
    beta +30 %       bulk modulus x 1.3 (sim.bulk_modulus_factor)
    beta -30 %       bulk modulus x 0.7
    p_s -20 %        supply pressure x 0.8 (plant.supply_pressure of the plant only: the controllers
                     measure p_s, but their gains were tuned at 28 MPa)
    mass x2          moving mass x 2 (sim.mass_factor)
    spool 1/2        valve bandwidth x 0.5 (valve.spool_bandwidth_hz: 125 Hz; the spool-aware ESO
                     keeps the nominal 250 Hz)

References paper-sine and paper-multisine (their nominal 2 s); a run that faults (the error or
velocity interlock, an oscillation at rest) counts as Me = inf, and the seeds where it happened are
named. One worker process besides this one (the machine is shared).

    .venv/bin/python bench/bench_robustness.py [--gains bench] [--seeds 1-10] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

from hsa_rig.drivers.config import ConfigError, RigConfig, load_rig
from hsa_rig.host.cliutil import CliError
from hsa_rig.host.offline import parse_seeds
from hsa_rig.host.sim import simulate
from hsa_rig.target.control import load_gains
from hsa_rig.target.control.trajectory import load_trajectory

CONTROLLERS = ("pid", "pid_ff", "smc", "astsmc")
REFERENCES = ("paper-sine", "paper-multisine")
PERTURBATIONS = ("nominal", "beta +30 %", "beta -30 %", "p_s -20 %", "mass x2", "spool 1/2")


def perturbed(rig: RigConfig, name: str) -> RigConfig:
    """The plant rig of perturbation ``name`` (module docstring)."""
    s, p, v = rig.sim, rig.plant, rig.valve
    if name == "nominal":
        return rig
    if name == "beta +30 %":
        return dataclasses.replace(rig, sim=dataclasses.replace(s, bulk_modulus_factor=s.bulk_modulus_factor
                                                                * 1.3))
    if name == "beta -30 %":
        return dataclasses.replace(rig, sim=dataclasses.replace(s, bulk_modulus_factor=s.bulk_modulus_factor
                                                                * 0.7))
    if name == "p_s -20 %":
        return dataclasses.replace(rig, plant=dataclasses.replace(p, supply_pressure=0.8 * p.supply_pressure))
    if name == "mass x2":
        return dataclasses.replace(rig, sim=dataclasses.replace(s, mass_factor=s.mass_factor * 2.0))
    if name == "spool 1/2":
        half = 0.5 * v.spool_bandwidth_hz
        return dataclasses.replace(rig, valve=dataclasses.replace(v, spool_bandwidth_hz=half))
    raise ValueError(f"unknown perturbation {name!r} (known: {', '.join(PERTURBATIONS)})")


def run_one(spec: dict) -> dict:
    rig = load_rig(spec["rig"])
    c = spec["controller"]
    r = simulate(rig, c, load_gains(spec["gains"], c), load_trajectory(spec["reference"]),
                 seed=spec["seed"], plant_rig=perturbed(rig, spec["perturbation"]))
    return spec | {"me": r.indices["max_abs_error"], "mu": r.indices["mean_abs_error"], "fault": r.fault}


def run_all(specs: list[dict], jobs: int, fn: Callable[[dict], dict] = run_one) -> list[dict]:
    """``fn`` of every spec, in the order of ``specs``; with jobs = 2 one worker process takes every
    second spec and this process the others."""
    if jobs < 2 or len(specs) < 2:
        return [fn(s) for s in specs]
    with multiprocessing.get_context("fork").Pool(1) as pool:
        theirs = pool.map_async(fn, specs[1::2], chunksize=1)
        mine = [fn(s) for s in specs[0::2]]
        other = theirs.get()
    out = []
    for i in range(len(specs)):
        out.append(mine[i // 2] if i % 2 == 0 else other[i // 2])
    return out


def _cell(vals: list[float]) -> str:
    med = statistics.median(vals)
    if not math.isfinite(med):
        return f"inf ({sum(not math.isfinite(v) for v in vals)} faulted)"
    txt = f"{med * 1e3:.3f} [{min(vals) * 1e3:.3f}-{max(vals) * 1e3:.3f}]"
    n_inf = sum(not math.isfinite(v) for v in vals)
    return txt + (f" ({n_inf} faulted)" if n_inf else "")


def add_run_options(ap: argparse.ArgumentParser, gains: str, gains_help: str) -> None:
    """The options every offline bench here takes (bench_rest.py too): rig, gains, seeds,
    controllers, worker processes."""
    ap.add_argument("--rig", default="bench")
    ap.add_argument("--gains", default=gains, help=gains_help)
    ap.add_argument("--seeds", default="1-10", help="disturbance seeds, e.g. 1-10 (default)")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--jobs", type=int, default=2, choices=(1, 2),
                    help="processes (2: one worker besides this one)")


def checked_inputs(ap: argparse.ArgumentParser, a: argparse.Namespace,
                   gain_sets: list[str]) -> tuple[list[int], list[str]]:
    """(seeds, controllers) of :func:`add_run_options`' arguments, the rig and every gain set
    loaded once for each controller: bad input is one usage error naming it, before any run."""
    ctrls = [c.strip() for c in a.controllers.split(",") if c.strip()]
    try:
        seeds = parse_seeds(a.seeds)
        load_rig(a.rig)
        for g in gain_sets:
            for c in ctrls:
                load_gains(g, c)
    except (CliError, ConfigError) as exc:
        ap.error(str(exc))
    return seeds, ctrls


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_options(ap, "bench", "gain set (default bench)")
    ap.add_argument("--json", help="write every run's row here")
    a = ap.parse_args()
    seeds, ctrls = checked_inputs(ap, a, [a.gains])
    specs = [{"rig": a.rig, "gains": a.gains, "controller": c, "reference": ref, "perturbation": p,
              "seed": s} for ref in REFERENCES for c in ctrls for p in PERTURBATIONS for s in seeds]
    t0 = time.perf_counter()
    rows = run_all(specs, a.jobs)
    wall = time.perf_counter() - t0
    print(f"Me [mm], median [min-max] over seeds {a.seeds}: rig {a.rig}, gains {a.gains}, the plant "
          f"perturbed (controllers as tuned for the nominal rig); {len(rows)} runs in {wall:.0f} s")
    print()
    print("| reference | controller | " + " | ".join(PERTURBATIONS) + " |")
    print("| --- | --- | " + " | ".join("---:" for _ in PERTURBATIONS) + " |")
    for ref in REFERENCES:
        for c in ctrls:
            cells = []
            for p in PERTURBATIONS:
                vals = [r["me"] for r in rows if r["reference"] == ref and r["controller"] == c
                        and r["perturbation"] == p]
                cells.append(_cell(vals))
            print(f"| {ref} | {c} | " + " | ".join(cells) + " |")
    print()
    for ref in REFERENCES:
        ranks = []
        for p in PERTURBATIONS:
            med = {c: statistics.median(r["me"] for r in rows if r["reference"] == ref
                                        and r["controller"] == c and r["perturbation"] == p) for c in ctrls}
            order = " < ".join(sorted(ctrls, key=lambda c: med[c]))
            ranks.append(f"{p}: {order}")
        print(f"{ref}, order of the median Me: " + "; ".join(ranks))
    def key(r: dict) -> tuple:
        return r["reference"], r["controller"], r["perturbation"], r["fault"]

    for f in sorted({key(r) for r in rows if r["fault"]}):
        seeds_f = [r["seed"] for r in rows if key(r) == f]
        print(f"fault: {f[0]} {f[1]} {f[2]}: {f[3]} on seeds {seeds_f}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
