"""``hsa-host``: the operator's command line (a thin layer over :class:`host.client.RigClient`).

Exit status: :data:`EXIT_CODES`, printed in every ``--help``. A target refusal counts by its cause:
bad input (``bad_value``, ``infeasible``, ...) is 2 like the same mistake caught here; 4 is what the
target's state or operator rules refuse. Errors are one line on stderr, ``hsa-host: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hsa_rig.drivers.config import reference_name
from hsa_rig.host import extras
from hsa_rig.host.client import (
    DEFAULT_CONNECT,
    EARLY_ENDS,
    CommandRefused,
    RigClient,
    RigConflict,
    RigError,
    RigFault,
    RigUnreachable,
    WaitTimeout,
    analyze_file,
    resolve_gains,
)
from hsa_rig.host.cliutil import CliError, print_json
from hsa_rig.protocol.exitcodes import (  # one table for every program
    EPILOG,
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_UNREACHABLE,
)
from hsa_rig.protocol.exitcodes import version as _version
from hsa_rig.protocol.keys import DEFAULT_RIG
from hsa_rig.protocol.session import add_zenoh_argument
from hsa_rig.target.control.registry import controller_names

# target refusal codes (protocol/errors.py) that mean bad input, not a refusal by state
INPUT_ERRORS = frozenset({"bad_payload", "bad_version", "unknown_key", "bad_value", "infeasible",
                          "unknown_verb"})


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def _progress_bar(label: str):
    """A rich progress bar on stderr; returns (context manager, callback(frac, text)). Shown only
    when stderr is a terminal (in a pipe or a log it would only add lines to the error output) and
    rich, of the ``host`` extra, is installed (a bar is no reason to refuse a command)."""
    import contextlib

    if not sys.stderr.isatty() or not extras.available("rich"):
        return contextlib.nullcontext(), lambda frac, text: None

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    prog = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f} %"),
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=_stderr_console(),
                    transient=False)
    task = prog.add_task(label, total=1.0)

    def cb(frac: float, text: str) -> None:
        prog.update(task, completed=max(0.0, min(1.0, frac)), description=f"{label}: {text:<10}")

    return prog, cb


def _out(args, obj: Any, human: Callable[[], str] | str) -> None:
    if getattr(args, "json", False):
        print_json(obj)
    else:
        print(human() if callable(human) else human)


def _client(args, check: Callable[[RigClient], None] | None = None, operator: bool = True) -> RigClient:
    """A client for the command; ``check``: what must hold before anything is sent, run before a
    --take-over (a command the host refuses must not have taken control from another identity).
    ``operator=False``: no operator token (a one-shot read: not counted among the operators present,
    no joined/left event on the target)."""
    c = RigClient(args.connect, rig=args.rig_id, timeout=args.timeout, mode=args.zenoh_mode,
                  zenoh_config=args.zenoh_config or (), security=args.security, identity=args.identity,
                  operator=operator)
    if check is not None or getattr(args, "take_over", False):
        try:
            if check is not None:
                check(c)
            r = c.take_over() if getattr(args, "take_over", False) else {}
        except BaseException:
            c.close()
            raise
        if r.get("previous") not in (None, c.identity):
            print(f"hsa-host: {c.identity} took control from {r['previous']}", file=sys.stderr)
    return c


# the commands that command the rig: they take --take-over (target/control_owner.py GUARDED)
TAKE_OVER_COMMANDS = ("gains", "controller", "trajectory", "arm", "start", "stop", "disarm", "reset", "home",
                      "jog", "run")


# --- commands -------------------------------------------------------------------------------------


def _fmt_status(st: dict) -> str:
    lp = st.get("loop", {})
    lat, tet = lp.get("lateness_us", {}), lp.get("tet_us", {})
    tr = st.get("trajectory")

    def pc(d: dict) -> str:
        return "/".join("-" if d.get(k) is None else f"{d[k]:.0f}" for k in ("p50", "p99", "p999", "max"))

    lines = [
        f"rig {st.get('rig')}: {st.get('state')}" + (f" {st.get('fault')}: {st.get('fault_detail')}"
                                                     if st.get("fault") else "  fault none"),
    ]
    sig = st.get("signals") or {}
    if sig:
        lines.append("newest sample: " + "  ".join(
            f"{k} {_si(sig.get(k), scale, spec)} {unit}" for k, scale, spec, unit in _STATUS_SIGNALS))
    lines += [
        f"controller {st.get('controller')}  gains v{st.get('gains_version')}: "
        + ", ".join(f"{k}={v:g}" for k, v in (st.get("gains") or {}).items()),
        "trajectory " + (f"{tr.get('name')} ({tr.get('duration'):g} s, progress "
                         f"{100 * (tr.get('progress') or 0):.1f} %)" if tr else "none"),
        f"t {st.get('t', 0):.3f} s  seq {st.get('seq')}  operators {st.get('operators')}",
        f"control {st.get('control') or 'nobody'}; operators present: "
        + (", ".join(f"{k} ({len(v)} session{'s' if len(v) != 1 else ''})"
                     for k, v in sorted((st.get("operator_identities") or {}).items())) or "none"),
        f"loop {lp.get('rate_hz')} Hz, {lp.get('cycles')} cycles, overruns {lp.get('overruns')}, "
        f"missed {lp.get('missed')}; lateness us p50/p99/p99.9/max {pc(lat)}; TET us {pc(tet)}",
    ]
    hal = st.get("hal") or {}
    if hal:
        lines.append("hal: " + _fmt_counters(hal))
    sec = st.get("security") or {}
    if sec.get("warning"):
        lines.append(f"WARNING {sec['warning']}")
    elif sec.get("tls"):
        lines.append(f"secured: mutual TLS as {sec.get('identity')}, access control default deny")
    rt = st.get("rt") or {}
    if rt:
        lines.append("rt setup: " + ", ".join(f"{k} {v}" for k, v in rt.items()))
    return "\n".join(lines)


# (key, scale from SI, format, unit) of the status's newest-sample line
_STATUS_SIGNALS = (("y", 1e3, ".3f", "mm"), ("x_d", 1e3, ".3f", "mm"), ("e", 1e3, ".4f", "mm"),
                   ("u", 1.0, ".3f", "V"), ("p_L", 1e-6, ".2f", "MPa"), ("p_s", 1e-6, ".2f", "MPa"))


def _si(v: Any, scale: float, spec: str) -> str:
    """``v * scale`` formatted, or ``-`` for a missing or non-finite value (a lost sample's ``e``)."""
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
        return "-"
    return format(v * scale, spec)


def _fmt_counters(d: dict) -> str:
    """The HAL's counters, one ``name value`` each, a nested map (CAN latency percentiles) as
    ``name a/b/c`` over its keys."""
    def one(v: Any) -> str:
        if isinstance(v, dict):
            return "(" + ", ".join(f"{k} {one(x)}" for k, x in v.items()) + ")"
        if isinstance(v, float):
            return f"{v:.4g}" if math.isfinite(v) else "-"
        return str(v)

    return ", ".join(f"{k} {one(v)}" for k, v in d.items())


def cmd_status(args) -> int:
    with _client(args, operator=False) as c:  # it would count itself among the operators present
        st = c.status()
    _out(args, st, lambda: _fmt_status(st))
    return 0


def _fmt_config(cf: dict) -> str:
    """The ``config`` reply (target/comms.py rig_summary) for a reader: mm, MPa, %, with the action
    each limit takes."""
    r = cf.get("rig") or {}
    lim = dict(r.get("limits") or {})
    ov = r.get("overrun") or {}
    lines = [
        f"rig {cf.get('rig_id')}: rig config {r.get('name')} ({r.get('description')}), backend "
        f"{cf.get('backend')}",
        f"loop {_si(r.get('rate_hz'), 1.0, 'g')} Hz (dt {_si(r.get('dt'), 1e3, 'g')} ms); overrun fault "
        f"after {ov.get('max')} overruns in {ov.get('window')} cycles; stale_sensor after "
        f"{r.get('stale_max')} bad readings in a row",
        f"valve u_max {_si(r.get('u_max'), 1.0, 'g')} V; supply pressure "
        f"{_si(r.get('supply_pressure'), 1e-6, '.2f')} MPa; half stroke "
        f"{_si(r.get('half_stroke'), 1e3, '.1f')} mm; piston area "
        f"{_si(r.get('piston_area'), 1e6, '.1f')} mm^2",
    ]
    units = {"position": (1e3, ".1f", "mm"), "error": (1e3, ".1f", "mm"), "velocity": (1.0, ".3g", "m/s"),
             "jog_speed": (1e3, ".1f", "mm/s"), "load_pressure": (1e-6, ".2f", "MPa"),
             "min_supply_pressure": (1e-6, ".2f", "MPa"),
             "load_pressure_fraction": (100.0, ".0f", "% of p_s"),
             "valve_fraction": (100.0, ".0f", "% of u_max"), "saturation_time": (1.0, "g", "s")}
    actions = {k: v for k, v in lim.items() if k.endswith("_action")}
    items = []
    for k, v in lim.items():
        if k in actions:
            continue
        scale, spec, unit = units.get(k, (1.0, "g", ""))
        act = actions.get(f"{k.removesuffix('_time')}_action")
        items.append(f"{k} {_si(v, scale, spec) if isinstance(v, int | float) else v}"
                     + (f" {unit}" if unit else "") + (f" ({act})" if act else ""))
    if items:
        lines.append("limits: " + ", ".join(items))
    return "\n".join(lines)


def cmd_config(args) -> int:
    with _client(args, operator=False) as c:
        cf = c.config()
    _out(args, cf, lambda: _fmt_config(cf))
    return 0


def _fmt_gains(r: dict) -> str:
    s = f"{r.get('controller')} gains v{r.get('gains_version')}: " + \
        ", ".join(f"{k}={v:g}" for k, v in (r.get("gains") or {}).items())
    if "applied_at_seq" in r:
        s += f"\napplied at seq {r['applied_at_seq']}"
    return s


def _parse_gains_args(items: list[str], controller: str) -> dict[str, float]:
    gains: dict[str, float] = {}
    for item in items:
        if "=" in item and not Path(item).is_file():
            k, _, v = item.partition("=")
            try:
                gains[k.strip()] = float(v)
            except ValueError:
                raise CliError(f"gains: {item!r}: value is not a number") from None
        else:
            try:
                gains.update(resolve_gains(item, controller) or {})
            except ValueError as exc:  # ConfigError: no such preset or file
                from hsa_rig.target.control import controller_class

                with contextlib.suppress(ValueError):
                    if item in controller_class(controller).GAINS:
                        raise CliError(f"gains: {item!r} is a gain of {controller}, not a preset or file: "
                                       f"give its value, {item}=VALUE", code=EXIT_BAD_INPUT) from None
                raise exc from None
    return gains


def cmd_gains(args) -> int:
    with _client(args) as c:
        if args.action == "get":
            r = c.gains()
        else:
            if not args.source:
                raise CliError("gains set: give a gain-set preset/file and/or NAME=VALUE items")
            controller = args.controller or c.gains()["controller"]
            r = c.set_gains(_parse_gains_args(args.source, controller))
    _out(args, r, lambda: _fmt_gains(r))
    return 0


def cmd_controller(args) -> int:
    with _client(args) as c:
        r = c.set_controller(args.name, args.gains)
    _out(args, r, lambda: _fmt_gains(r))
    return 0


def cmd_trajectory(args) -> int:
    with _client(args) as c:
        r = c.set_trajectory(args.trajectory, force=args.force)

    def human() -> str:  # the feasibility table `check` prints, as the target computed it
        tr, fe = r["trajectory"], r.get("feasibility") or {}
        s = (f"trajectory {tr.get('name')} loaded: {_si(tr.get('duration'), 1.0, 'g')} s, fade-in "
             f"{_si(tr.get('fade_in'), 1.0, 'g')} s from y = {_si(fe.get('x0'), 1e3, '.2f')} mm")
        if r.get("forced"):
            s += " (FORCED: accepted although the check below refuses it)"
        if fe.get("message"):
            s += "\n" + fe["message"]
        return s

    _out(args, r, human)
    return 0


# verbs that leave the rig under closed-loop control, which the target keeps only while an operator
# liveliness token exists: this command's own session ends with it
_NEEDS_OPERATOR = {"arm": "IDLE", "start": "ARMED"}  # verb -> the state it is accepted in


def _simple(verb: str) -> Callable:
    def run(args) -> int:
        def check(c: RigClient) -> None:
            # a viewer holds no operator token and may not send it: its client refuses it (host/client.py)
            if verb in _NEEDS_OPERATOR and not getattr(args, "lone", False) and c.role != "viewer":
                _need_other_session(c, verb)

        with _client(args, check) as c:
            r = c.estop(args.reason) if verb == "estop" else getattr(c, verb)()
        _out(args, r, lambda: f"{verb}: state {r.get('state')}"
                              + (f" ({r['message']})" if r.get("message") else ""))
        if r.get("warning"):
            print(f"hsa-host: {verb}: {r['warning']}", file=sys.stderr)
        return 0

    return run


def _own_others(c: RigClient, st: dict) -> int:
    """Other sessions of this command's identity the target counts (its own token awaited first);
    for a target that does not report identities, the other operator sessions of any identity."""
    n = c.sessions_of_identity(st)
    return n - 1 if n >= 0 else int(st.get("operators", 0)) - 1


def _need_other_session(c: RigClient, verb: str) -> None:
    """Refuse (exit 4) to leave the rig under closed loop from a one-shot command when no other
    session of this identity is open: control is this identity's, and its last session (this
    command's) ends with the command."""
    c._await_own_token()
    st = c.status()
    # only where the target would accept it; otherwise its own refusal (bad_state) says why
    if st.get("state") == _NEEDS_OPERATOR[verb] and _own_others(c, st) < 1:
        raise CliError(
            f"{verb}: no other operator session of {c.identity} is open, so the target would trip "
            f"operator_lost as soon as this command exits. Keep `hsa-host monitor` open in "
            f"another terminal (same --operator; or use `hsa-host run`). --lone sends it anyway: only for "
            f"a target started with --no-operator-check; any other trips operator_lost as this command "
            f"exits", code=4)


def cmd_jog(args) -> int:
    """``home`` (to 0) and ``jog --to MM``: the move under closed loop; waits for its end. From IDLE
    the rig is back in IDLE at the end (unless --stay-armed)."""
    target = 0.0 if args.command == "home" else args.to * 1e-3
    speed = None if args.speed is None else args.speed * 1e-3
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        raise CliError(f"{args.command}: --speed {args.speed!r}: must be a positive number of mm/s")
    def check(c: RigClient) -> None:
        if args.stay_armed:
            c._await_own_token()
            if _own_others(c, c.status()) < 1:
                raise CliError(f"{args.command}: --stay-armed needs another operator session of "
                               f"{c.identity} (`hsa-host monitor`), else the target trips operator_lost "
                               "when this command exits", code=4)

    with _client(args, check) as c:
        try:
            r = c.jog(target, speed, stay_armed=args.stay_armed)
            then, move_s = r.get("then", "ARMED"), float(r.get("move_s", 0.0))
            if then == "IDLE":
                st = c.wait_state("IDLE", timeout=move_s + 5.0)
            else:
                time.sleep(move_s + 0.05)
                st = c.status()
                if st.get("state") == "FAULT":
                    raise RigFault(st.get("fault"), st.get("fault_detail", ""))
        except KeyboardInterrupt:
            # Ctrl-C stops the move: the valve to null (disarm), not the move run to its end unwatched
            try:
                state = c.disarm().get("state")
            except RigError as exc:
                print(f"hsa-host: {args.command}: interrupted, and the disarm that stops the move failed: "
                      f"{exc}; stop it with hsa-host estop", file=sys.stderr)
                return EXIT_FAILED
            print(f"hsa-host: {args.command}: interrupted: the move was stopped (disarmed, valve at null; "
                  f"state {state})", file=sys.stderr)
            return EXIT_INTERRUPTED
    r["state"] = st.get("state")
    _out(args, r, lambda: f"{args.command}: moved to {target * 1e3:.2f} mm in {move_s:.2f} s; "
                          f"state {st.get('state')}")
    return 0


def _seconds(name: str, v: float | None, zero_ok: bool = False) -> None:
    """Refuse a duration that is not a finite number of seconds > 0 (>= 0 with ``zero_ok``)."""
    if v is not None and not (math.isfinite(v) and (v >= 0 if zero_ok else v > 0)):
        raise CliError(f"{name} {v:g}: must be a {'non-negative' if zero_ok else 'positive'}, finite "
                       "number of seconds")


def _new_file(command: str, path: str, overwrite: bool) -> None:
    if Path(path).exists() and not overwrite:
        raise CliError(f"{command}: {path} exists; give --overwrite to replace it")


def cmd_monitor(args) -> int:
    extras.require("rich", "monitor (the live terminal view)")
    from hsa_rig.host.monitor import in_background, monitor

    _seconds("monitor: --duration", args.duration)
    stream = sys.stderr if args.json else sys.stdout  # with --json stdout is the JSON
    if in_background(stream):
        raise CliError("monitor: started in the background on this terminal, where its live view would "
                       "paint over the shell; run it in a terminal of its own, or send its output to a "
                       "file (one line per second): hsa-host monitor > monitor.log &")
    live = stream.isatty()
    with _client(args) as c:
        c.status()  # fail fast, with the unreachable message, before the live view starts
        res = monitor(c, duration=args.duration, lines=None if live else stream,
                      console=_stderr_console() if args.json and live else None)
    if args.json:
        print_json(res)
    return 0


def cmd_record(args) -> int:
    _seconds("record: --duration", args.duration)
    _new_file("record", args.out, args.overwrite)
    with _client(args) as c:
        prog, cb = _progress_bar("record")
        with prog:
            r = c.record(args.out, duration=args.duration, until_state=args.until,
                         progress=cb if args.duration else None, overwrite=args.overwrite,
                         max_duration=None if (args.duration or args.until) else 3600.0,
                         interrupt_ends=True)
    _out(args, r, lambda: f"{r['samples']} samples to {r['path']} ({r['lost']} lost in {len(r['gaps'])} "
                          f"gap(s), {r['recovered']} recovered); ended: {r['message']}")
    if r["end"] in ("target_lost", "stalled", "write_error"):
        print(f"hsa-host: record: {r['message']}", file=sys.stderr)
        return EXIT_FAILED
    if r["end"] == "interrupted":  # Ctrl-C before the --duration or --until it was given
        print(f"hsa-host: record: interrupted before its end; {r['path']} holds what came until then",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


def _row_human(row: dict) -> str:
    from hsa_rig.host.analysis import format_table

    r = {**row, "rig": str(row.get("rig")), "reference": str(row.get("reference")),
         "controller": str(row.get("controller"))}
    s = format_table([r], with_paper=False)
    s += (f"\n{row.get('evaluated')} of {row.get('samples')} samples evaluated (RUNNING, after the "
          f"{row.get('skip_s', 0):g} s fade-in); {row.get('lost')} lost")
    if row.get("fault"):
        s += f"\nFAULT {row['fault']}: {row.get('fault_detail') or ''}"
    if row.get("file_complete") is False:
        s += f"\nfile is TRUNCATED: {row.get('truncated_reason') or 'no footer'}"
    if row.get("ended") in EARLY_ENDS:
        s += (f"\nrecording ended early ({row['ended']}): the indices cover only what came before"
              + (" the stop" if row["ended"] == "stopped" else ""))
    elif row.get("stopped"):
        s += f"\nthe run was stopped before its trajectory's end ({row['stopped']})"
    if row.get("mcap"):
        s += f"\nrecording: {row['mcap']}"
    for p in row.get("plots", []):
        s += f"\nplot: {p}"
    if row.get("warning"):
        s += f"\nwarning: {row['warning']}"
    return s


def _faulted(command: str, row: dict) -> bool:
    """Say so (one line) if the run in ``row`` faulted."""
    if not row.get("fault"):
        return False
    where = row.get("mcap") or row.get("file")
    print(f"hsa-host: {command}: the rig faulted: {row['fault']}: {row.get('fault_detail') or ''}"
          + (f" (recording {where})" if where else ""), file=sys.stderr)
    return True


def cmd_run(args) -> int:
    if args.plot:
        extras.require_plotting("run --plot")
    _seconds("run: --settle", args.settle, zero_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or f"hsa-run-{args.controller}-{reference_name(args.trajectory)}-{stamp}.mcap"
    _new_file("run", out, args.overwrite)
    with _client(args) as c:
        prog, cb = _progress_bar("run")
        try:
            with prog:
                row = c.run_experiment(args.controller, args.gains, args.trajectory, out, plot_dir=args.plot,
                                       progress=cb, force=args.force, settle=args.settle,
                                       overwrite=args.overwrite)
        except KeyboardInterrupt:
            print(f"hsa-host: run: interrupted: {_after_interrupt(c, out)}", file=sys.stderr)
            return EXIT_INTERRUPTED
    _out(args, row, lambda: _row_human(row))
    if _faulted("run", row):
        return EXIT_FAILED
    if row.get("end") != "state":
        print(f"hsa-host: run: {row.get('warning') or row.get('end_message')}", file=sys.stderr)
        return 1
    return 0


def _after_interrupt(c: RigClient, out: str) -> str:
    """What an interrupted ``run`` left: the rig's state and what its recording says of its end."""
    from hsa_rig.host.record import read_recording

    try:
        state = f"the rig is {c.status()['state']}"
    except (RigError, KeyError):
        state = "the rig's state is unknown (no status)"
    if not Path(out).exists():
        return f"{state}; nothing was recorded"
    try:
        rec = read_recording(out)
    except (ValueError, OSError) as exc:
        return f"{state}; {out} cannot be read: {exc}"
    ended = rec.metadata.get("hsa-run-end", {}).get("reason")
    said = {"stopped": "ends after the stop's landing (analyze reports it as stopped, not complete)",
            "state": "holds the whole trajectory and its landing",
            "interrupted": "ends where it was interrupted (not complete)"}
    return f"{state}; {out} " + said.get(ended, f"ends as {ended or 'unknown (no footer)'}")


def cmd_analyze(args) -> int:
    from hsa_rig.host.analysis import plot_run

    if not Path(args.file).is_file():
        raise CliError(f"analyze: no such file: {args.file}")
    if args.plot:
        extras.require_plotting("analyze --plot")
    # a recording with no RUNNING sample (a hold, or a run that never started) is still plotted
    row = analyze_file(args.file, skip=args.skip, allow_no_run=bool(args.plot))
    data = row.pop("_data")
    if args.plot:
        row["plots"] = [str(p) for p in plot_run(data, args.plot, rig=row.get("rig"),
                                                 reference=row.get("reference"),
                                                 controller=row.get("controller"), skip=row["skip_s"],
                                                 source=f"recording {Path(args.file).name}",
                                                 fault=row.get("fault"))]
    if row.get("no_run"):  # no indices: the same refusal as without --plot, after the plots
        raise ValueError(f"{row['no_run']}; plotted the whole recording: {', '.join(row['plots'])}")
    _out(args, row, lambda: _row_human(row))
    return EXIT_FAILED if _faulted("analyze", {**row, "file": args.file}) else EXIT_OK


def cmd_demo(args) -> int:
    from hsa_rig.host.demo import run_demo

    prog, cb = _progress_bar("demo")
    def log(text: str) -> None:
        if args.json:
            print(text, file=sys.stderr, flush=True)  # stdout is the JSON
        else:
            print(text, flush=True)

    with prog:
        res = run_demo(args.out, progress=cb, log=log, timeout=args.timeout, rig_config=args.rig_config)
    if args.json:
        print_json(res)
    if res.get("end") != "state":  # say why, as `run` does: the recording ended before the trajectory did
        why = res.get("warning") or res.get("end_message") or res.get("end")
        print(f"hsa-host: demo: {why}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


# --- parser ---------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="hsa-host", description="Operate an hsa-rig target over zenoh: commands, live view, MCAP "
                                     "recording, experiments, analysis; and offline sim/tune/check.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", action="version", version=f"hsa-host {_version()}")
    ap.add_argument("--json", action="store_true",
                    help="print JSON on stdout, in SI units (m, s, V, Pa) where a key names no other "
                         "(also after the command)")
    ap.add_argument("--connect", default=DEFAULT_CONNECT, metavar="ENDPOINT",
                    help=f"zenoh endpoint of the target (default {DEFAULT_CONNECT})")
    ap.add_argument("--rig", dest="rig_id", default=DEFAULT_RIG, metavar="ID",
                    help=f"rig id: keys hsa/ID/... (default {DEFAULT_RIG}); offline commands take their "
                         "own --rig (a rig config preset)")
    ap.add_argument("--timeout", type=float, default=3.0, metavar="S",
                    help="seconds to wait for a reply (default 3)")
    ap.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                    help="zenoh session mode (default peer: a dead target is noticed at once)")
    add_zenoh_argument(ap)
    ap.add_argument("--security", metavar="DIR",
                    help="secured lab network: the security directory (hsa-host pki) whose certificate "
                         "--identity names; mutual TLS, --connect tls/HOST:PORT")
    ap.add_argument("--identity", "--operator", metavar="NAME", dest="identity",
                    help="who this host is, stated in every request and its operator token: with "
                         "--security a certificate's name (an operator or viewer); without, letters, "
                         "digits, '-', '.' (default USER-at-HOST), an unverified claim")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, func: Callable, help: str, json_flag: bool = True, **kw) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help, epilog=EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter, **kw)
        if json_flag:
            p.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                           help="print JSON on stdout, in SI units (m, s, V, Pa) where a key names no other "
                                "(lateness_us, ...); also before the command: hsa-host --json ...")
        p.set_defaults(func=func)
        return p

    add("status", cmd_status, "the target's status: state, fault, controller, gains, loop timing")
    add("config", cmd_config, "the target's rig configuration summary and backend")
    p = add("gains", cmd_gains, "get or set the active controller's gains (set lands at a cycle boundary)")
    p.add_argument("action", choices=("get", "set"))
    p.add_argument("source", nargs="*", metavar="FILE_OR_PRESET|NAME=VALUE",
                   help="set: a gain-set preset (configs/gains/NAME.toml) or TOML file, and/or NAME=VALUE")
    p.add_argument("--controller", help="which section of the gain set to read (default: the active one)")
    p = add("controller", cmd_controller, "choose the controller (only while IDLE or FAULT)")
    p.add_argument("action", choices=("set",))
    p.add_argument("name", choices=controller_names())
    p.add_argument("--gains", help="gain-set preset or TOML file to apply with it")
    p = add("trajectory", cmd_trajectory, "load a reference trajectory (feasibility-checked on the target)")
    p.add_argument("action", choices=("set",))
    p.add_argument("trajectory", metavar="NAME|FILE", help="preset (configs/trajectories) or .toml/.csv file")
    p.add_argument("--force", action="store_true", help="accept although the feasibility check refuses")
    for verb, text in (("arm", "IDLE -> ARMED: close the loop, hold the position"),
                       ("start", "ARMED -> RUNNING: track the loaded trajectory"),
                       ("stop", "RUNNING -> ARMED: hold the reference reached"),
                       ("disarm", "ARMED/RUNNING -> IDLE: valve to null"),
                       ("estop", "emergency stop: FAULT estop, valve to null"),
                       ("reset", "FAULT -> IDLE (in IDLE: nothing to do, success)")):
        p = add(verb, _simple(verb), text)
        if verb == "estop":
            p.add_argument("--reason", metavar="TEXT",
                           help="why, in the fault's text (at most 256 characters; with the sender's "
                                "name the fault keeps the first 255 bytes)")
        if verb in _NEEDS_OPERATOR:
            p.add_argument("--lone", action="store_true",
                           help="send although no other operator session holds the rig")
    for name, text in (("home", "move the piston to 0 under closed loop at a bounded speed (from IDLE or "
                                "ARMED at rest; from IDLE back to IDLE at the end)"),
                       ("jog", "move the piston to --to MM under closed loop at a bounded speed")):
        p = add(name, cmd_jog, text)
        if name == "jog":
            p.add_argument("--to", type=float, required=True, metavar="MM", help="target position, mm")
        p.add_argument("--speed", type=float, metavar="MM/S",
                       help="peak speed, mm/s (default and bound: the rig's limits.jog_speed)")
        p.add_argument("--stay-armed", action="store_true", help="stay ARMED at the target (from IDLE)")
    p = add("monitor", cmd_monitor, "live terminal view of the main signals and loop timing (Ctrl-C ends); "
                                    "stale data, a lost target and a new target session are shown as such; "
                                    "where the output is not a terminal, one line per second")
    p.add_argument("--duration", type=float, metavar="S", help="end after S seconds")
    p = add("record", cmd_record, "record telemetry, status and events to an MCAP file")
    p.add_argument("out", metavar="OUT.mcap")
    p.add_argument("--duration", type=float, metavar="S", help="seconds of samples to record")
    p.add_argument("--until", choices=("IDLE", "ARMED", "RUNNING", "FAULT"),
                   help="end when the rig enters this state (e.g. ARMED: the trajectory's end)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT.mcap if it exists")
    p = add("run", cmd_run, "one experiment: controller, gains, trajectory; arm; start; record to the end; "
                            "disarm; print the indices")
    p.add_argument("--controller", required=True, choices=controller_names())
    p.add_argument("--gains", help="gain-set preset or TOML file (default: the target's defaults)")
    p.add_argument("--trajectory", required=True, help="preset or .toml/.csv file")
    p.add_argument("--out", metavar="OUT.mcap",
                   help="recording (default hsa-run-<controller>-<traj>-<time>.mcap)")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--force", action="store_true", help="accept an infeasible trajectory")
    p.add_argument("--settle", type=float, default=0.2, metavar="S", help="seconds ARMED before start (0.2)")
    p.add_argument("--overwrite", action="store_true", help="replace the --out recording if it exists")
    p = add("analyze", cmd_analyze, "indices of a recording (RUNNING samples after the fade-in), same JSON "
                                    "row keys as 'sim --json'; reads truncated files too")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    p.add_argument("--skip", type=float, metavar="S",
                   help="seconds after the start to leave out (default: the recorded fade-in)")
    p = add("demo", cmd_demo, "start a sim target, run ASTSMC on exp-40mm-5hz, record, print indices, plot, "
                              "stop the target")
    p.add_argument("--out", default="demo-out", metavar="DIR", help="output directory (default demo-out)")
    p.add_argument("--rig-config", metavar="NAME", default="bench",
                   help="the target's rig preset or file (default bench; the gains stay "
                        "configs/gains/bench.toml)")
    from hsa_rig.host import foxglove_bridge  # the live Foxglove bridge (its options are its own)

    for name in TAKE_OVER_COMMANDS:
        sub.choices[name].add_argument(
            "--take-over", action="store_true",
            help="take control of the rig from the identity holding it (logged as an event naming both)")
    foxglove_bridge.register(add)
    try:
        from hsa_rig.host import offline
    except ImportError as exc:  # the offline commands are optional for the rig commands
        missing = str(exc)

        def unavailable(_args) -> int:
            raise CliError(f"offline commands unavailable: {missing}", 1)

        for name in ("sim", "tune", "check"):
            sub.add_parser(name, help="offline command (unavailable here)", epilog=EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter).set_defaults(func=unavailable)
    else:
        offline.register(sub, epilog=EPILOG)
    from hsa_rig.host import rigs  # every rig seen on the network

    rigs.register(add)
    from hsa_rig.host import pki  # cryptography is imported only when a pki command runs

    pki.register(sub, epilog=EPILOG)
    return ap


def _line(command: str, exc: BaseException) -> str:
    """``hsa-host: <command>: <message>``, the command named once (messages that start with it, as
    ConfigError's "gains: no preset named ..." for ``gains``, are not prefixed again)."""
    msg = str(exc)
    return f"hsa-host: {msg}" if msg.startswith(f"{command}:") or msg.startswith(f"{command} ") \
        else f"hsa-host: {command}: {msg}"


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null, so the interpreter's last flush of what the closed pipe did not take
    fails nowhere (the Python documentation's recipe for SIGPIPE, signal module notes)."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


class _ClosedPipeSafe:
    """stdout that, once its reader has closed the pipe (``| head -1``), drops what is written instead
    of raising: the command runs to its end and exits with its own status, quietly."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def _guarded(self, op: Callable[[], Any], default: Any) -> Any:
        try:
            return op()
        except BrokenPipeError:
            _stdout_to_devnull()
            return default

    def write(self, text: str) -> int:
        return self._guarded(lambda: self._stream.write(text), len(text))

    def flush(self) -> None:
        self._guarded(self._stream.flush, None)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    stdout, sys.stdout = sys.stdout, _ClosedPipeSafe(sys.stdout)
    try:
        if hasattr(args, "timeout") and not (args.timeout > 0 and math.isfinite(args.timeout)):
            raise CliError(f"--timeout {args.timeout}: must be a positive number of seconds")
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # here, where a closed pipe is dropped quietly, not at exit
        return rc
    except BrokenPipeError:  # a write that bypassed the guard: the reader has what it wanted
        _stdout_to_devnull()
        return EXIT_OK
    except CliError as exc:
        print(f"hsa-host: {exc}", file=sys.stderr)
        return exc.code
    except extras.MissingExtra as exc:
        print(_line(args.command, exc), file=sys.stderr)
        return EXIT_FAILED
    except RigUnreachable as exc:
        print(_line(args.command, exc), file=sys.stderr)
        return EXIT_UNREACHABLE
    except RigConflict as exc:  # two targets answer for one rig id: nothing was sent
        print(_line(args.command, exc), file=sys.stderr)
        return EXIT_REFUSED
    except CommandRefused as exc:  # "<verb> refused: <code>: <message>"
        print(f"hsa-host: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT if exc.code in INPUT_ERRORS else EXIT_REFUSED
    except (RigFault, WaitTimeout, RigError) as exc:
        print(_line(args.command, exc), file=sys.stderr)
        return EXIT_FAILED
    except FileExistsError as exc:
        print(_line(args.command, f"{exc}; give --overwrite to replace it"), file=sys.stderr)
        return EXIT_BAD_INPUT
    except (ValueError, OSError) as exc:  # bad file, bad gain set, config errors (ValueError subclasses)
        print(_line(args.command, exc), file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("hsa-host: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        sys.stdout = stdout


if __name__ == "__main__":
    sys.exit(main())
