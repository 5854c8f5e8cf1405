"""Offline subcommands of ``hsa-host``: ``sim``, ``sim paper-table2``, ``tune``, ``check``.

They need no target: the closed loop runs in this process on a virtual clock (host/sim.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

from hsa_rig.drivers.config import ConfigError, load_rig, reference_name
from hsa_rig.host.analysis import format_table, plot_comparison, plot_run
from hsa_rig.host.cliutil import CliError, print_json
from hsa_rig.host.extras import require_plotting
from hsa_rig.host.sim import PAPER_TABLE2, simulate
from hsa_rig.target.control import controller_names, load_gains
from hsa_rig.target.control.base import GainError
from hsa_rig.target.control.feasibility import check as feasibility_check
from hsa_rig.target.control.trajectory import load_trajectory

TABLE2_REFERENCES = ("paper-sine", "paper-multisine")
TABLE2_CONTROLLERS = ("pid", "smc", "astsmc")
TABLE2_SEED = 1  # tuning uses seeds 100..102: the evaluation sees other disturbances than training did


def _load(args, controller: str | None = None):
    rig = load_rig(args.rig)
    gains = None
    if controller is not None:
        gains = load_gains(args.gains or rig.name, controller)
    return rig, gains


def _feasible_or_raise(traj, rig, force: bool, name: str) -> None:
    rep = feasibility_check(traj, rig)
    if not rep.ok:
        msg = rep.message()
        if not force:
            raise CliError(msg + "\n(use --force to run anyway)", code=2)
        print(f"warning: {msg}", file=sys.stderr)


def cmd_sim(args) -> int:
    if args.scenario == "paper-table2":
        return cmd_table2(args)
    if not args.controller or not args.trajectory:
        raise CliError("sim: --controller and --trajectory are required (or use 'sim paper-table2')")
    if args.plot:
        require_plotting("sim --plot")
    rig, gains = _load(args, args.controller)
    traj = load_trajectory(args.trajectory)
    _feasible_or_raise(traj, rig, args.force, reference_name(args.trajectory))
    r = simulate(rig, args.controller, gains, traj, reference_name=reference_name(args.trajectory),
                 duration=args.duration, seed=args.seed)
    plots = [str(p) for p in plot_run(r.data, args.plot, rig=r.rig, reference=r.reference,
                                      controller=r.controller, skip=r.skip_s,
                                      source=f"hsa-host sim, seed {args.seed}")] if args.plot else []
    row = r.row()
    if args.json:
        row.update(samples=int(len(r.data["t"])), wall_s=r.wall_s, fault=r.fault, plots=plots)
        print_json(row)
    else:
        print(format_table([row], with_paper=row["paper"] is not None))
        sim_s = len(r.data["t"]) * rig.dt
        print(f"{len(r.data['t'])} cycles, {sim_s:.2f} s simulated in {r.wall_s:.2f} s wall "
              f"({sim_s / r.wall_s:.1f}x real time)" + (f"; FAULT {r.fault}" if r.fault else ""))
        for p in plots:
            print(f"plot: {p}")
    return 1 if r.fault else 0


def cmd_table2(args) -> int:
    if args.plot:
        require_plotting("sim paper-table2 --plot")
    rig = load_rig(args.rig)
    problems = []
    trajs = {}
    for ref in TABLE2_REFERENCES:
        trajs[ref] = load_trajectory(ref)
        rep = feasibility_check(trajs[ref], rig)
        if not rep.ok:
            problems.append(rep.message())
    if problems and not args.force:
        raise CliError("infeasible references:\n" + "\n".join(problems) + "\n(use --force to run anyway)", 2)
    for p in problems:
        print(f"warning: {p}", file=sys.stderr)
    rows = []
    for ref in TABLE2_REFERENCES:
        runs = {}
        for c in TABLE2_CONTROLLERS:
            gains = load_gains(args.gains or rig.name, c)
            r = simulate(rig, c, gains, trajs[ref], reference_name=ref, seed=args.seed)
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
        by = {r["controller"]: r for r in rows if r["reference"] == ref}
        pid = by["pid"]["max_abs_error"]
        red = {c: 100 * (1 - by[c]["max_abs_error"] / pid) for c in ("smc", "astsmc")}
        pp = PAPER_TABLE2[ref]
        pred = {c: 100 * (1 - pp[c][0] / pp["pid"][0]) for c in ("smc", "astsmc")}
        print(f"{ref}: Me reduction vs PID: SMC {red['smc']:.1f} % (paper {pred['smc']:.1f} %), "
              f"ASTSMC {red['astsmc']:.1f} % (paper {pred['astsmc']:.1f} %)")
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

    def progress(i, best, sigma):
        print(f"\r[{i}/{args.budget}] best cost {best * 1e3:.4f} mm  sigma {sigma:.3f}", end="",
              file=sys.stderr, flush=True)

    res = tune(rig, args.controller, start, trajs, args.budget, seed=args.seed, n_seeds=args.seeds,
               progress=progress)
    print(file=sys.stderr)
    command = "hsa-host " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    out = {"controller": args.controller, "rig": rig.name, "trajectories": names,
           "budget": args.budget, "seed": args.seed, "seeds": args.seeds, "start_cost": res.start_cost,
           "cost": res.cost, "gains": res.gains, "command": command}
    if args.out:
        path = Path(args.out)
        write_gain_section(path, args.controller, res.gains,
                           f"tuned by `{command}`\ncost (mean over {', '.join(names)} of the worst "
                           f"J = mean|e| + 0.2 max|e| over {args.seeds} seeds): "
                           f"{res.start_cost * 1e3:.4f} mm -> {res.cost * 1e3:.4f} mm")
    if args.json:
        print_json(out)
        return 0
    print(f"{args.controller}: J {res.start_cost * 1e3:.4f} mm -> {res.cost * 1e3:.4f} mm after "
          f"{res.evaluations} evaluations\n" + "\n".join(f"  {k} = {v:.6g}" for k, v in res.gains.items()))
    return 0


def cmd_check(args) -> int:
    rig = load_rig(args.rig)
    traj = load_trajectory(args.trajectory)
    rep = feasibility_check(traj, rig)
    if args.json:
        print_json(dataclasses.asdict(rep) | {"ok": rep.ok, "message": rep.message()})
    else:
        print(rep.message())
    return 0 if rep.ok else 2  # infeasible: exit 2, as host/cli.py's EXIT_CODES says


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default="bench", help="rig preset or file (default bench)")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")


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
    p.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--force", action="store_true", help="run even if the feasibility check refuses")
    p.set_defaults(func=_sim_entry)

    from hsa_rig.host import tune as host_tune

    p = sub.add_parser("tune", help="tune gains on a training trajectory (one procedure for all)",
                       description=host_tune.__doc__, epilog=epilog, formatter_class=raw)
    _common(p)
    p.add_argument("--controller", required=True, choices=ctrl_names)
    p.add_argument("--gains", help="start gain set (default: the rig's)")
    p.add_argument("--trajectory", required=True, action="append",
                   help="training trajectory, not an evaluated reference (repeat for several)")
    p.add_argument("--budget", type=int, default=100, help="candidates evaluated (default 100)")
    p.add_argument("--seed", type=int, default=100, help="search seed = first disturbance seed (default 100)")
    p.add_argument("--seeds", type=int, default=3, help="disturbance seeds per candidate; the worst counts")
    p.add_argument("--out", help="write the tuned [controller] table into this gain-set TOML")
    p.set_defaults(func=_guard(cmd_tune))

    p = sub.add_parser("check", help="feasibility of a trajectory on a rig (force, flow, stroke)",
                       epilog=epilog, formatter_class=raw,
                       description="Feasibility of a trajectory on a rig: the force, flow and stroke it "
                                   "needs against what the rig has (the target's check).")
    _common(p)
    p.add_argument("--trajectory", required=True)
    p.set_defaults(func=_guard(cmd_check))


def _sim_entry(args) -> int:
    if args.seed is None:
        args.seed = TABLE2_SEED if args.scenario == "paper-table2" else 0
    return _guard(cmd_sim)(args)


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
    register(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args(argv)
    return args.func(args)


__all__ = ["register", "main", "PAPER_TABLE2"]

if __name__ == "__main__":
    sys.exit(main())
