#!/usr/bin/env python3
"""What makes the ripple at rest: each hold's ripple with one source of excitation removed (issue 11
point 3: below 0.05 V rms of command and 20 um peak to peak of position in every hold).

Each controller runs paper-sine with the rest check (host/sim.py ``simulate(..., rest=True)``: the
hold after arm, the run, the landing, the hold after it; host/analysis.py ``rest_ripple``), with its
gains and nominal model as they are, against the bench rig's simulated plant as stated and with one
excitation taken out of the plant only (``plant_rig``):

    nominal         the rig as stated (configs/rig/bench.toml)
    no flow dist.   sim.flow_disturbance_amplitude = 0 (the 0.3 L/min, 3 Hz flow disturbance)
    no load ripple  sim.load_force_amplitude = 0 (the 300 N, 2 Hz part of the load; 100 N stay)
    no noise        sensors.position_noise = pressure_noise = 0 (quantisation stays)
    none            all three out: what is left is the loop's own motion (a limit cycle, or a
                    transient not yet died out 0.1 s into the hold)

Per cell: the worst of the two holds (true position peak to peak in um, command rms about its mean in
mV), median [min-max] over the seeds, and the frequency of the largest peak of the true position's
spectrum in the landing hold (median over the seeds).

Then, over a longer hold after the landing (``--long-hold``, default 3 s; nominal plant and
``none``): the true position's peak to peak in successive windows from 0.1 s to 3 s into that hold
(``LONG_WINDOWS``; a window past the hold's end shows as "-"), and
for ASTSMC its adaptive gain alpha at the hold's start and end: does the motion die out, and how
fast. One worker process besides this one. ``--json OUT``: ``{"holds": [...], "long_hold": [...]}``,
one row per run (a faulted run's figures are written as Infinity, which Python's json reads).

    .venv/bin/python bench/bench_rest.py [--gains bench,bench-rest,bench-spool] [--seeds 1-10]
        [--controllers pid,pid_ff,smc,astsmc] [--long-hold 3] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from bench_robustness import add_run_options, checked_inputs, run_all
from hsa_rig.drivers.config import RigConfig, load_rig
from hsa_rig.host.analysis import REST_SETTLE_S, REST_U_RMS, REST_Y_PP
from hsa_rig.host.sim import MAX_REST_S, REST_S, SimResult, simulate
from hsa_rig.target.control import load_gains
from hsa_rig.target.control.trajectory import load_trajectory

VARIANTS = ("nominal", "no flow dist.", "no load ripple", "no noise", "none")
REFERENCE = "paper-sine"


def variant(rig: RigConfig, name: str) -> RigConfig:
    s, se = rig.sim, rig.sensors
    quiet = dataclasses.replace(se, position_noise=0.0, pressure_noise=0.0)
    if name == "nominal":
        return rig
    if name == "no flow dist.":
        return dataclasses.replace(rig, sim=dataclasses.replace(s, flow_disturbance_amplitude=0.0))
    if name == "no load ripple":
        return dataclasses.replace(rig, sim=dataclasses.replace(s, load_force_amplitude=0.0))
    if name == "no noise":
        return dataclasses.replace(rig, sensors=quiet)
    if name == "none":
        return dataclasses.replace(rig, sensors=quiet, sim=dataclasses.replace(
            s, flow_disturbance_amplitude=0.0, load_force_amplitude=0.0))
    raise ValueError(f"unknown variant {name!r} (known: {', '.join(VARIANTS)})")


def peak_hz(y: np.ndarray, dt: float) -> float:
    """Frequency of the largest peak of the spectrum of ``y`` less its linear trend (Hann window)."""
    n = y.size
    if n < 16:
        return float("nan")
    x = np.arange(n)
    yd = y - np.polyval(np.polyfit(x, y, 1), x)
    spec = np.abs(np.fft.rfft(yd * np.hanning(n)))
    spec[0] = 0.0
    return float(np.fft.rfftfreq(n, dt)[int(np.argmax(spec))])


def _simulate(spec: dict, rest_s: float = REST_S) -> tuple[RigConfig, SimResult]:
    """One paper-sine run of ``spec`` with the rest check, the plant as ``spec["variant"]`` says."""
    rig = load_rig(spec["rig"])
    c = spec["controller"]
    return rig, simulate(rig, c, load_gains(spec["gains"], c), load_trajectory(REFERENCE),
                         seed=spec["seed"], rest=True, rest_s=rest_s, plant_rig=variant(rig, spec["variant"]))


def run_rest(spec: dict) -> dict:
    rig, r = _simulate(spec)
    out = spec | {"fault": r.fault, "y_pp": float("inf"), "u_rms": float("inf"), "hz": float("nan")}
    if r.fault is None and r.rest:
        out["y_pp"] = max(h["y_pp"] for h in r.rest)
        out["u_rms"] = max(h["u_rms"] for h in r.rest)
        land = [h for h in r.rest if h["hold"] == "landing"]
        if land:
            t = r.data["t"]
            sl = (t >= land[-1]["t0"]) & (t <= land[-1]["t1"])
            out["hz"] = peak_hz(np.asarray(r.data["y_true"])[sl], rig.dt)
    return out


LONG_WINDOWS = ((0.1, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 2.5), (2.5, 3.0))  # s into the hold


def run_long(spec: dict) -> dict:
    """The hold after the landing, ``spec["hold"]`` s long: y_true peak to peak per LONG_WINDOWS
    window inside it, alpha (ASTSMC) at its start and end."""
    rig, r = _simulate(spec, spec["hold"])
    out = spec | {"fault": r.fault, "pp": [float("inf")] * len(LONG_WINDOWS), "alpha": None}
    land = [h for h in (r.rest or ()) if h["hold"] == "landing"]
    if r.fault is None and land:
        t, yt, dt = r.data["t"], np.asarray(r.data["y_true"]), rig.dt
        # sample indices, not times: where x_d stopped moving (rest_ripple's t0 less its settle)
        i0 = int(np.searchsorted(t, land[-1]["t0"] - REST_SETTLE_S - dt / 2))
        out["pp"] = [float(np.ptp(yt[i0 + round(a / dt):i0 + round(b / dt)]))
                     if i0 + round(b / dt) <= t.size else float("nan") for a, b in LONG_WINDOWS]
        al = np.asarray(r.data["alpha"]) if "alpha" in r.data else None
        if al is not None and np.isfinite(al[-1]):  # (a column of NaN for the other controllers)
            out["alpha"] = (float(al[i0]), float(al[-1]))
    return out


def _median(vals) -> float:
    """Median of the values that are not NaN (NaN: nothing measured there); NaN if none are."""
    v = [x for x in vals if not np.isnan(x)]
    return statistics.median(v) if v else float("nan")


def _cell(vals: list[float], scale: float) -> str:
    med = statistics.median(vals)
    if not np.isfinite(med):
        return f"fault ({sum(not np.isfinite(v) for v in vals)})"
    return f"{med * scale:.0f} [{min(vals) * scale:.0f}-{max(vals) * scale:.0f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_options(ap, "bench,bench-rest,bench-spool", "gain sets, comma separated")
    ap.add_argument("--long-hold", type=float, default=3.0,
                    help="s of the long hold after the landing (default 3; 0: skip that part)")
    ap.add_argument("--json", help="write every run's row here")
    a = ap.parse_args()
    if not 0.0 <= a.long_hold <= MAX_REST_S:
        ap.error(f"--long-hold {a.long_hold:g}: must be 0 (skip) to {MAX_REST_S:g} s")
    sets = [g.strip() for g in a.gains.split(",") if g.strip()]
    seeds, ctrls = checked_inputs(ap, a, sets)
    specs = [{"rig": a.rig, "gains": g, "controller": c, "variant": v, "seed": s}
             for g in sets for c in ctrls for v in VARIANTS for s in seeds]
    t0 = time.perf_counter()
    rows = run_all(specs, a.jobs, run_rest)
    wall = time.perf_counter() - t0
    print(f"Ripple at rest on {REFERENCE}, worst of the two holds (each less its first {REST_SETTLE_S:g} s), "
          f"median [min-max] over seeds {a.seeds}; position: true, um peak to peak (goal < "
          f"{REST_Y_PP * 1e6:.0f}); command: mV rms (goal < {REST_U_RMS * 1e3:.0f}); Hz: the landing "
          f"hold's largest spectral peak of position (median; resolution 1 / the hold's length, "
          f"about 2.5 Hz: a drift shows as the lowest bin); {len(rows)} runs in {wall:.0f} s")
    print()
    print("| gains | controller | " + " | ".join(VARIANTS) + " |")
    print("| --- | --- | " + " | ".join("---:" for _ in VARIANTS) + " |")
    for g in sets:
        for c in ctrls:
            cells = []
            for v in VARIANTS:
                sel = [r for r in rows if r["gains"] == g and r["controller"] == c and r["variant"] == v]
                hz = _median(r["hz"] for r in sel if r["fault"] is None)
                hz_txt = "-" if np.isnan(hz) else f"{hz:.0f} Hz"
                cells.append(f"{_cell([r['y_pp'] for r in sel], 1e6)} um, "
                             f"{_cell([r['u_rms'] for r in sel], 1e3)} mV, {hz_txt}")
            print(f"| {g} | {c} | " + " | ".join(cells) + " |")
    for r in rows:
        if r["fault"]:
            print(f"fault: {r['gains']} {r['controller']} {r['variant']} seed {r['seed']}: {r['fault']}")
    long_rows: list[dict] = []
    if a.long_hold > 0:
        lspecs = [{"rig": a.rig, "gains": g, "controller": c, "variant": v, "seed": s, "hold": a.long_hold}
                  for g in sets for c in ctrls for v in ("nominal", "none") for s in seeds]
        t0 = time.perf_counter()
        long_rows = run_all(lspecs, a.jobs, run_long)
        wall = time.perf_counter() - t0
        print()
        print(f"A {a.long_hold:g} s hold after the landing: true position peak to peak (um) per window "
              f"(s into the hold), median over seeds {a.seeds}; ASTSMC's alpha at the hold's start -> "
              f"end (median); {len(long_rows)} runs in {wall:.0f} s")
        print()
        names = [f"{x:g}-{y:g} s" for x, y in LONG_WINDOWS]
        print("| gains | controller | plant | " + " | ".join(names) + " | alpha |")
        print("| --- | --- | --- | " + " | ".join("---:" for _ in names) + " | ---: |")
        for g in sets:
            for c in ctrls:
                for v in ("nominal", "none"):
                    sel = [r for r in long_rows
                           if r["gains"] == g and r["controller"] == c and r["variant"] == v]
                    cells = []
                    for i in range(len(LONG_WINDOWS)):
                        med = _median(r["pp"][i] for r in sel)  # a faulted run: inf
                        cells.append("-" if np.isnan(med) else f"{med * 1e6:.0f}")
                    al = [r["alpha"] for r in sel if r["alpha"]]
                    alpha = "-" if not al else (f"{statistics.median(x[0] for x in al):.0f} -> "
                                                f"{statistics.median(x[1] for x in al):.0f}")
                    if any(r["fault"] for r in sel):
                        alpha += f" ({sum(bool(r['fault']) for r in sel)} faulted)"
                    print(f"| {g} | {c} | {v} | " + " | ".join(cells) + f" | {alpha} |")
    if a.json:
        Path(a.json).write_text(json.dumps({"holds": rows, "long_hold": long_rows}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
