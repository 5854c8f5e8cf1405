"""Offline subcommands of ``hsa-host``: ``sim``, ``sim paper-table2``, ``tune``, ``check``.

They need no target: the closed loop runs in this process on a virtual clock (host/sim.py).
``--seeds 1-10`` runs every seed (at most MAX_JOBS worker processes) and reports each index as the
median over the seeds with its min/max and every seed's row (:func:`aggregate`); ``--windows W``
adds indices per W s window, ``--rest`` the ripple of every hold at rest (host/analysis.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing
import os
import re
import shlex
import statistics
import sys
import time
import tomllib
from pathlib import Path

from hsa_rig.drivers.config import ConfigError, load_rig, reference_name
from hsa_rig.host.analysis import INDEX_KEYS, format_dist_table, format_table, plot_comparison, plot_run
from hsa_rig.host.cliutil import CliError, print_json
from hsa_rig.host.extras import require_plotting
from hsa_rig.host.sim import PAPER_TABLE2, simulate
from hsa_rig.target.control import controller_class, controller_names, load_gains
from hsa_rig.target.control.base import GainError
from hsa_rig.target.control.feasibility import check as feasibility_check
from hsa_rig.target.control.trajectory import load_trajectory

TABLE2_REFERENCES = ("paper-sine", "paper-multisine")
TABLE2_CONTROLLERS = ("pid", "smc", "astsmc", "pid_ff")  # pid_ff: not in the paper (issue 11 point 5)
TABLE2_SEED = 1  # tuning uses seeds 100..102: the evaluation sees other disturbances than training did
MAX_JOBS = 2  # worker processes for --seeds (the machine is shared: at most two)
REST_KEYS = ("rest_u_rms", "rest_y_pp")  # the worst hold of a run (with --rest)


def parse_seeds(text: str) -> list[int]:
    """``"1-10"``, ``"1,4,7-9"`` -> the seeds in order, each once. Refuses anything else."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise CliError(f"--seeds: {text!r} is not a list of seeds like 1-10 or 1,3,5-7") from None
        if a < 0 or b < a:
            raise CliError(f"--seeds: range {part!r} must be ascending and non-negative")
        out.extend(v for v in range(a, b + 1) if v not in out)
    if not out:
        raise CliError("--seeds: no seed given")
    return out


def _job(spec: dict) -> dict:
    """One closed-loop run from names (a worker process builds everything itself)."""
    rig = load_rig(spec["rig"])
    gains = load_gains(spec["gains"] or rig.name, spec["controller"])
    gains.update(spec.get("overrides") or {})
    traj = load_trajectory(spec["trajectory"])
    r = simulate(rig, spec["controller"], gains, traj, reference_name=spec["reference"],
                 duration=spec.get("duration"), seed=spec["seed"], windows=spec.get("windows"),
                 rest=bool(spec.get("rest")))
    row = r.row() | {"seed": spec["seed"]}
    if r.fault:
        row["fault"] = r.fault
    if r.rest is not None:
        row["rest_u_rms"] = max((h["u_rms"] for h in r.rest), default=math.nan)
        row["rest_y_pp"] = max((h["y_pp"] for h in r.rest), default=math.nan)
    return row


def run_jobs(specs: list[dict], jobs: int = MAX_JOBS) -> list[dict]:
    """Rows of ``specs`` in their order, on up to ``jobs`` (<= MAX_JOBS) worker processes."""
    jobs = max(1, min(jobs, MAX_JOBS, len(specs)))
    if jobs == 1:
        return [_job(s) for s in specs]
    with multiprocessing.get_context("fork").Pool(jobs) as pool:
        return pool.map(_job, specs, chunksize=1)


def aggregate(rows: list[dict]) -> dict:
    """One row over seeds: the index keys hold the median over ``rows`` (one per seed), ``min`` and
    ``max`` map each index to its extremes, ``per_seed`` keeps every seed's row; ``windows`` (when
    the runs have them) holds the median per window."""
    first = rows[0]
    keys = [k for k in (*INDEX_KEYS, *REST_KEYS) if k in first]
    out = {k: first[k] for k in ("rig", "reference", "controller", "paper")}
    out |= {k: statistics.median(r[k] for r in rows) for k in keys}
    out["min"] = {k: min(r[k] for r in rows) for k in keys}
    out["max"] = {k: max(r[k] for r in rows) for k in keys}
    out["seeds"] = [r["seed"] for r in rows]
    faults = [r["seed"] for r in rows if r.get("fault")]
    if faults:
        out["faulted_seeds"] = faults
    if "windows" in first:
        n = min(len(r["windows"]) for r in rows)
        out["windows"] = [{"t0": first["windows"][i]["t0"], "t1": first["windows"][i]["t1"],
                           **{k: statistics.median(r["windows"][i][k] for r in rows)
                              for k in ("max_abs_error", "mean_abs_error")}} for i in range(n)]
    out["per_seed"] = [{k: v for k, v in r.items() if k not in ("rig", "reference", "controller", "paper")}
                       for r in rows]
    return out


def _load(args, controller: str | None = None):
    rig = load_rig(args.rig)
    gains = None
    if controller is not None:
        gains = load_gains(args.gains or rig.name, controller)
        gains.update(_gain_overrides(getattr(args, "set", []), controller))
    return rig, gains


def _overrides_for(args, controller: str) -> dict[str, float]:
    """--set gains that ``controller`` has (paper-table2 runs controllers with different gains)."""
    names = set(controller_class(controller).GAINS)
    return _gain_overrides([it for it in args.set or [] if it.partition("=")[0].strip() in names], controller)


def _feasible_or_raise(traj, rig, force: bool, name: str) -> None:
    rep = feasibility_check(traj, rig)
    if not rep.ok:
        msg = rep.message()
        if not force:
            raise CliError(msg + "\n(use --force to run anyway)", code=2)
        print(f"warning: {msg}", file=sys.stderr)


def _check_run_args(args) -> None:
    """Refused before any run (exit 2): a --duration that is not a positive number of seconds, and
    --seed or --plot beside --seeds (each seed of the list is run; no plot is drawn over seeds)."""
    d = args.duration
    if d is not None and not (math.isfinite(d) and d > 0):
        raise CliError(f"--duration: {d:g} s; give a positive number of seconds", code=2)
    if args.seeds and args.seed is not None:
        raise CliError("--seed and --seeds: give one (--seeds runs every seed of its list)", code=2)
    if args.seeds and args.plot:
        raise CliError("--plot and --seeds: give one (a plot shows one run; sim --seed N --plot DIR draws "
                       "that seed's)", code=2)


def _check_duration_past_fade(duration: float | None, traj, name: str) -> None:
    """A --duration that ends inside the trajectory's fade-in leaves nothing to evaluate (the
    indices skip the fade-in: host/sim.py)."""
    fade = float(getattr(traj, "fade_in", 0.0) or 0.0)
    if duration is not None and duration <= fade:
        raise CliError(f"--duration {duration:g} s ends inside {name}'s {fade:g} s fade-in: no sample to "
                       "evaluate", code=2)


def cmd_sim(args) -> int:
    if args.scenario == "paper-table2":
        return cmd_table2(args)
    if not args.controller or not args.trajectory:
        raise CliError("sim: --controller and --trajectory are required (or use 'sim paper-table2')")
    if args.plot:
        require_plotting("sim --plot")
    rig, gains = _load(args, args.controller)
    traj = load_trajectory(args.trajectory)
    _check_duration_past_fade(args.duration, traj, reference_name(args.trajectory))
    _feasible_or_raise(traj, rig, args.force, reference_name(args.trajectory))
    if args.seeds:
        return _sim_seeds(args, rig)
    r = simulate(rig, args.controller, gains, traj, reference_name=reference_name(args.trajectory),
                 duration=args.duration, seed=args.seed, windows=args.windows, rest=args.rest)
    plots = [str(p) for p in plot_run(r.data, args.plot, rig=r.rig, reference=r.reference,
                                      controller=r.controller, skip=r.skip_s,
                                      source=f"hsa-host sim, seed {args.seed}")] if args.plot else []
    row = r.row()
    if args.json:
        row.update(samples=int(len(r.data["t"])), wall_s=r.wall_s, fault=r.fault, plots=plots)
        print_json(row)
    else:
        print(format_table([row], with_paper=row["paper"] is not None))
        _print_extras(row)
        sim_s = len(r.data["t"]) * rig.dt
        print(f"{len(r.data['t'])} cycles, {sim_s:.2f} s simulated in {r.wall_s:.2f} s wall "
              f"({sim_s / r.wall_s:.1f}x real time)" + (f"; FAULT {r.fault}" if r.fault else ""))
        for p in plots:
            print(f"plot: {p}")
    return 1 if r.fault else 0


def _print_extras(row: dict) -> None:
    for w in row.get("windows") or []:
        print(f"  window {w['t0']:7.2f}-{w['t1']:7.2f} s: Me {w['max_abs_error'] * 1e3:8.3f} mm  "
              f"mu_e {w['mean_abs_error'] * 1e3:8.3f} mm")
    for h in row.get("rest") or []:
        print(f"  rest ({h['hold']}, {h['t0']:.2f}-{h['t1']:.2f} s): u {h['u_rms']:.4f} V rms, "
              f"y {h['y_pp'] * 1e6:.1f} um p-p" + ("" if h["ok"] else "  (over the goal)"))


def _spec(args, rig, controller: str, trajectory: str, seed: int) -> dict:
    return {"rig": args.rig, "gains": args.gains, "controller": controller, "trajectory": trajectory,
            "reference": reference_name(trajectory), "seed": seed, "duration": args.duration,
            "windows": args.windows, "rest": args.rest, "overrides": _overrides_for(args, controller)}


def _sim_seeds(args, rig) -> int:
    seeds = parse_seeds(args.seeds)
    rows = run_jobs([_spec(args, rig, args.controller, args.trajectory, s) for s in seeds], args.jobs)
    row = aggregate(rows)
    if args.json:
        print_json(row)
    else:
        print(format_dist_table([row], seeds))
        for w in row.get("windows") or []:
            print(f"  window {w['t0']:7.2f}-{w['t1']:7.2f} s: median Me {w['max_abs_error'] * 1e3:8.3f} mm  "
                  f"mu_e {w['mean_abs_error'] * 1e3:8.3f} mm")
    return 1 if "faulted_seeds" in row else 0


def _ranking(rows: list[dict], ref: str, seeds: list[int]) -> str:
    """ASTSMC < SMC < PID on the medians of Me and mu_e, and on how many seeds it holds."""
    by = {r["controller"]: r for r in rows if r["reference"] == ref}
    parts = []
    for k, label in (("max_abs_error", "Me"), ("mean_abs_error", "mu_e")):
        med = by["astsmc"][k] < by["smc"][k] < by["pid"][k]
        per = [{p["seed"]: p[k] for p in by[c]["per_seed"]} for c in ("astsmc", "smc", "pid")]
        n = sum(per[0][s] < per[1][s] < per[2][s] for s in seeds)
        n_as = sum(per[0][s] < per[1][s] for s in seeds)
        parts.append(f"{label}: ASTSMC < SMC < PID on medians {'holds' if med else 'does not hold'}, "
                     f"on {n}/{len(seeds)} seeds (ASTSMC < SMC on {n_as}/{len(seeds)})")
        if "pid_ff" in by:  # the practitioner's baseline beside the paper's ranking
            ff = {p["seed"]: p[k] for p in by["pid_ff"]["per_seed"]}
            n_ff = sum(per[0][s] < ff[s] for s in seeds)
            parts.append(f"{label}: ASTSMC {'<' if by['astsmc'][k] < by['pid_ff'][k] else '>='} PID-FF on "
                         f"medians ({by['astsmc'][k] * 1e3:.3f} vs {by['pid_ff'][k] * 1e3:.3f} mm), "
                         f"ASTSMC < PID-FF on {n_ff}/{len(seeds)} seeds")
    return f"{ref}: " + "; ".join(parts)


def cmd_table2(args) -> int:
    if args.plot:
        require_plotting("sim paper-table2 --plot")
    rig = load_rig(args.rig)
    problems = []
    trajs = {}
    for ref in TABLE2_REFERENCES:
        trajs[ref] = load_trajectory(ref)
        _check_duration_past_fade(args.duration, trajs[ref], ref)
        rep = feasibility_check(trajs[ref], rig)
        if not rep.ok:
            problems.append(rep.message())
    if problems and not args.force:
        raise CliError("infeasible references:\n" + "\n".join(problems) + "\n(use --force to run anyway)", 2)
    for p in problems:
        print(f"warning: {p}", file=sys.stderr)
    if args.seeds:
        return _table2_seeds(args, rig)
    rows = []
    for ref in TABLE2_REFERENCES:
        runs = {}
        for c in TABLE2_CONTROLLERS:
            gains = load_gains(args.gains or rig.name, c) | _overrides_for(args, c)
            r = simulate(rig, c, gains, trajs[ref], reference_name=ref, seed=args.seed,
                         duration=args.duration, windows=args.windows, rest=args.rest)
            runs[c] = r.data
            rows.append(r.row() | ({"fault": r.fault} if r.fault else {}))
            if args.plot and c == "astsmc":
                plot_run(r.data, args.plot, rig=rig.name, reference=ref, controller=c, skip=r.skip_s,
                         source=f"hsa-host sim paper-table2, seed {args.seed}")
        if args.plot:
            plot_comparison(runs, args.plot, f"{ref}, rig {rig.name}", prefix=f"{rig.name}-{ref}",
                            skip=float(getattr(trajs[ref], "fade_in", 0.0)))
    if args.json:
        print_json(rows, indent=1)
        return 0
    print(f"Paper Table 2 beside ours: rig {rig.name}, gains {args.gains or rig.name}, seed {args.seed}, "
          f"disturbances and mismatch as stated in {rig.source} [sim]")
    print(format_table(rows))
    print()
    for ref in TABLE2_REFERENCES:
        print(_reduction_line(rows, ref))
    return 0


def _reduction_line(rows: list[dict], ref: str, what: str = "Me") -> str:
    """``ref: Me reduction vs PID: SMC x % (paper y %), ASTSMC ...`` from the rows' max_abs_error."""
    by = {r["controller"]: r for r in rows if r["reference"] == ref}
    pid = by["pid"]["max_abs_error"]
    pp = PAPER_TABLE2[ref]
    pred = {c: 100 * (1 - pp[c][0] / pp["pid"][0]) for c in ("smc", "astsmc")}
    if math.isfinite(pid):
        red = {c: f"{100 * (1 - by[c]['max_abs_error'] / pid):.1f} %" for c in ("smc", "astsmc")}
    else:  # the PID run faulted (its error interlock): no reduction to state
        red = dict.fromkeys(("smc", "astsmc"), "- (PID faulted)")
    line = (f"{ref}: {what} reduction vs PID: SMC {red['smc']} (paper {pred['smc']:.1f} %), "
            f"ASTSMC {red['astsmc']} (paper {pred['astsmc']:.1f} %)")
    if "pid_ff" in by:
        ff = 100 * (1 - by["astsmc"]["max_abs_error"] / by["pid_ff"]["max_abs_error"])
        line += f"; vs PID-FF: ASTSMC {ff:.1f} %"
    return line


def _table2_seeds(args, rig) -> int:
    """Table 2 over seeds: every controller, reference and seed (worker processes), one row per
    reference and controller with the median and [min, max] over the seeds (:func:`aggregate`)."""
    seeds = parse_seeds(args.seeds)
    specs = [_spec(args, rig, c, ref, s) for ref in TABLE2_REFERENCES for c in TABLE2_CONTROLLERS
             for s in seeds]
    flat = run_jobs(specs, args.jobs)
    rows = [aggregate(flat[i:i + len(seeds)]) for i in range(0, len(flat), len(seeds))]
    if args.json:
        print_json(rows, indent=1)
        return 0
    print(f"Paper Table 2 beside ours over seeds {args.seeds}: rig {rig.name}, "
          f"gains {args.gains or rig.name}, median [min-max] [sim]")
    print(format_dist_table(rows, seeds))
    print()
    for ref in TABLE2_REFERENCES:
        print(_reduction_line(rows, ref, "median Me"))
        print(_ranking(rows, ref, seeds))
    return 0


def cmd_tune(args) -> int:
    from hsa_rig.host.tune import tune, write_gain_section

    rig, start = _load(args, args.controller)
    names = [reference_name(t) for t in args.trajectory]
    for t, name in zip(args.trajectory, names, strict=True):
        if name in TABLE2_REFERENCES:
            raise CliError(f"tune: {t} is an evaluated reference; tune on training trajectories")
    trajs = [load_trajectory(t) for t in args.trajectory]
    for traj, name in zip(trajs, names, strict=True):
        _feasible_or_raise(traj, rig, False, name)

    if args.out:
        _check_writable(Path(args.out))  # before the search, not after it
    t_start = time.monotonic()
    tty = sys.stderr.isatty()
    shown = [-1]

    def progress(i, best, sigma):
        done = tune_progress(i, args.budget, time.monotonic() - t_start)
        if tty:
            print(f"\r{done}  best cost {best * 1e3:.4f} mm  sigma {sigma:.3f}", end="", file=sys.stderr,
                  flush=True)
        elif 10 * i // args.budget > shown[0]:  # a log gets a line per tenth of the budget
            shown[0] = 10 * i // args.budget
            print(f"{done}  best cost {best * 1e3:.4f} mm  sigma {sigma:.3f}", file=sys.stderr, flush=True)

    dseeds = parse_seeds(args.disturbance_seeds) if args.disturbance_seeds else \
        list(range(args.seed, args.seed + args.seeds))
    start = start | _gain_overrides(args.set, args.controller)
    res = tune(rig, args.controller, start, trajs, args.budget, seed=args.seed, progress=progress,
               disturbance_seeds=dseeds)
    if tty:
        print(file=sys.stderr)
    command = "hsa-host " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    out = {"controller": args.controller, "rig": rig.name, "trajectories": names,
           "budget": args.budget, "seed": args.seed, "disturbance_seeds": dseeds,
           "start_cost": res.start_cost, "cost": res.cost, "gains": res.gains, "command": command}
    failed = None
    if args.out:
        path = Path(args.out)
        try:
            write_gain_section(path, args.controller, res.gains,
                               f"tuned by `{command}`\ncost (mean over {', '.join(names)} of the worst "
                               f"J = (mean|e| + 0.2 max|e|) (1 + rest excess) over seeds "
                               f"{','.join(map(str, dseeds))}): "
                               f"{res.start_cost * 1e3:.4f} mm -> {res.cost * 1e3:.4f} mm")
        except (OSError, UnicodeError) as exc:  # the gains are printed below all the same: not lost
            why = getattr(exc, "strerror", None) or f"{type(exc).__name__}: {exc}"
            failed = f"tune: --out {path}: not written ({why}); the gains are above"
    if failed:
        out["written"] = False
    if args.json:
        print_json(out)
        if failed:
            raise CliError(failed, code=1)
        return 0
    print(f"{args.controller}: J {res.start_cost * 1e3:.4f} mm -> {res.cost * 1e3:.4f} mm after "
          f"{res.evaluations} evaluations\n" + "\n".join(f"  {k} = {v:.6g}" for k, v in res.gains.items()))
    if failed:
        raise CliError(failed, code=1)
    return 0


def _check_writable(path: Path) -> None:
    """Refuse (exit 2) an --out that cannot be written: its directory missing or not writable, or
    the file there and not readable and writable (its other tables are kept)."""
    parent = path.parent  # "g.toml"'s is Path(".")
    if not parent.is_dir():
        raise CliError(f"--out {path}: no such directory: {parent}", code=2)
    if path.exists():
        if path.is_dir():
            raise CliError(f"--out {path}: is a directory; give a gain-set file (.toml)", code=2)
        if not os.access(path, os.R_OK | os.W_OK):
            raise CliError(f"--out {path}: not a file this user can read and write", code=2)
        try:  # its other tables are kept: it must read as a gain set
            tomllib.loads(path.read_text())
        except (UnicodeError, tomllib.TOMLDecodeError) as exc:
            raise CliError(f"--out {path}: not a gain-set TOML file ({exc}); its tables would be kept, "
                           "so it must be one", code=2) from None
    elif not os.access(parent, os.W_OK):
        raise CliError(f"--out {path}: the directory {parent} is not writable", code=2)


def cmd_check(args) -> int:
    rig = load_rig(args.rig)
    traj = load_trajectory(args.trajectory)
    rep = feasibility_check(traj, rig)
    if args.json:
        print_json(dataclasses.asdict(rep) | {"ok": rep.ok, "message": rep.message()})
    else:
        print(rep.message())
    return 0 if rep.ok else 2  # infeasible: exit 2, as host/cli.py's EXIT_CODES says


def tune_progress(done: int, total: int, elapsed: float) -> str:
    """``[done/total] 12 s elapsed, ETA 34 s``: the rest at the mean cost per candidate so far."""
    eta = "ETA -" if done <= 0 else f"ETA {_dur(elapsed / done * max(0, total - done))}"
    return f"[{done}/{total}] {_dur(elapsed)} elapsed, {eta}"


def _dur(s: float) -> str:
    if s < 10:
        return f"{s:.1f} s"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s" if s >= 60 \
        else f"{s} s"


def plain_help(doc: str | None) -> str:
    """A reST docstring as ``--help`` text: inline literals and roles without their markup
    (````--seed```` -> --seed, ``:func:`x``` -> x), emphasis without its stars."""
    text = doc or ""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text)
    text = re.sub(r"``([^`]+)``", r"\1", text)
    return re.sub(r"(?<![\w*])\*([^*\s][^*]*?)\*(?![\w*])", r"\1", text)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default="bench", help="rig preset or file (default bench)")
    p.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                           help="print JSON on stdout, in SI units (m, s, V, Pa) where a key names no other "
                                "(lateness_us, ...); also before the command: hsa-host --json ...")


def register(sub: argparse._SubParsersAction, epilog: str = "") -> None:
    """Add ``sim``, ``tune`` and ``check`` to ``sub``; ``epilog`` (the exit-code table) ends each help."""
    ctrl_names = controller_names()
    raw = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("sim", help="offline closed-loop simulation (no target needed)", epilog=epilog,
                       formatter_class=raw,
                       description="Run one closed loop on a virtual clock with the target's cycle code, "
                                   "or 'sim paper-table2' for the paper's comparison.")
    p.add_argument("scenario", nargs="?", choices=["paper-table2"], help="run the paper's Table 2 comparison")
    _common(p)
    p.add_argument("--controller", choices=ctrl_names)
    p.add_argument("--gains", help="gain-set preset (configs/gains/NAME.toml) or file (default: the rig's)")
    p.add_argument("--trajectory", help="trajectory preset (configs/trajectories) or .toml/.csv file")
    p.add_argument("--duration", type=float, help="seconds to run (default: the trajectory's duration)")
    p.add_argument("--seed", type=int, default=None, help="noise/disturbance seed (default 0; table2: 1)")
    p.add_argument("--seeds", help="run every seed of a list like 1-10 or 1,3,5-7; rows hold the median, "
                                   "min/max and per_seed")
    p.add_argument("--jobs", type=int, default=MAX_JOBS, help=f"worker processes for --seeds (at most "
                                                              f"{MAX_JOBS})")
    p.add_argument("--windows", type=_positive, metavar="W",
                   help="also indices per window of W s after the fade-in (a windows list)")
    p.add_argument("--rest", action="store_true",
                   help="also simulate the landing and a hold after it, and measure the ripple of every "
                        "hold at rest (command rms, position peak to peak)")
    p.add_argument("--set", action="append", default=[], metavar="GAIN=VALUE",
                   help="override a gain of the gain set (e.g. eso_spool=1; repeat); with paper-table2 it "
                        "applies to every controller that has that gain")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--force", action="store_true", help="run even if the feasibility check refuses")
    p.set_defaults(func=_sim_entry)

    from hsa_rig.host import tune as host_tune

    p = sub.add_parser("tune", help="tune gains on a training trajectory (one procedure for all)",
                       description=plain_help(host_tune.__doc__), epilog=epilog, formatter_class=raw)
    _common(p)
    p.add_argument("--controller", required=True, choices=ctrl_names)
    p.add_argument("--gains", help="start gain set (default: the rig's)")
    p.add_argument("--trajectory", required=True, action="append",
                   help="training trajectory, not an evaluated reference (repeat for several)")
    p.add_argument("--budget", type=int, default=100, help="candidates evaluated (default 100)")
    p.add_argument("--seed", type=int, default=100, help="search seed (default 100)")
    p.add_argument("--seeds", type=int, default=3,
                   help="disturbance seeds per candidate, from --seed on, unless --disturbance-seeds; the "
                        "worst counts")
    p.add_argument("--disturbance-seeds", help="the disturbance seeds of every candidate, e.g. 100-102 "
                                               "(separate from the search seed)")
    p.add_argument("--set", action="append", default=[], metavar="GAIN=VALUE",
                   help="override a gain of the start set (e.g. eso_spool=1; repeat)")
    p.add_argument("--out", help="write the tuned [controller] table into this gain-set TOML")
    p.set_defaults(func=_guard(cmd_tune))

    p = sub.add_parser("check", help="feasibility of a trajectory on a rig (force, flow, stroke)",
                       epilog=epilog, formatter_class=raw,
                       description="Feasibility of a trajectory on a rig: the force, flow and stroke it "
                                   "needs against what the rig has (the target's check).")
    _common(p)
    p.add_argument("--trajectory", required=True)
    p.set_defaults(func=_guard(cmd_check))


def _gain_overrides(items: list[str], controller: str) -> dict[str, float]:
    """``["eso_spool=1", ...]`` -> gains, checked against the controller's declared gains."""
    out: dict[str, float] = {}
    for it in items or []:
        k, sep, v = it.partition("=")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise CliError(f"--set: {it!r} is not GAIN=NUMBER") from None
        if not sep:
            raise CliError(f"--set: {it!r} is not GAIN=NUMBER")
    if out:
        controller_class(controller).validate_gains(out, partial=True)
    return out


def _positive(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and v > 0.0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return v


def _sim_entry(args) -> int:
    def run(a) -> int:
        _check_run_args(a)  # before --seed's default is filled in
        if a.seed is None:
            a.seed = TABLE2_SEED if a.scenario == "paper-table2" else 0
        return cmd_sim(a)

    return _guard(run)(args)


def _guard(fn):
    def run(args) -> int:
        try:
            return fn(args)
        except CliError as exc:
            print(f"hsa-host: {exc}", file=sys.stderr)
            return exc.code
        except (ConfigError, GainError, KeyError, ValueError) as exc:
            print(f"hsa-host: {exc}", file=sys.stderr)
            return 2

    return run


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m host.offline``), used until/besides host.cli."""
    ap = argparse.ArgumentParser(prog="hsa-host")
    ap.add_argument("--json", action="store_true",
                    help="print JSON on stdout, in SI units (m, s, V, Pa) where a key names no other "
                         "(also after the command)")
    register(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(argv)
    return args.func(args)


__all__ = ["register", "main", "PAPER_TABLE2"]

if __name__ == "__main__":
    sys.exit(main())
