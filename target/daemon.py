"""``hsa-target``: the rig daemon. Runs the 1 kHz loop (target/loop.py) and speaks protocol v1 over
zenoh (keys and messages: protocol/__init__.py).

Threads and why (GIL contention is the main threat to lateness in CPython):

- ``hsa-loop``: the control loop, SCHED_FIFO and pinned to its own CPU where permitted. It sleeps in
  ``clock_nanosleep`` with the GIL released and on waking needs the GIL back; the switch interval is
  set to 0.5 ms (CPython's default is 5 ms) so another thread holding it must hand over within that.
- ``hsa-publisher``: every 10 ms packs the rows the loop wrote into one telemetry batch; status at
  5 Hz; events. ~0.2 ms of Python per batch.
- ``hsa-commands``: decodes, validates and prepares commands; only the final change crosses into the
  loop (as a closure run at a cycle boundary). zenoh's own callbacks just enqueue (microseconds).
- zenoh's runtime threads (Rust, no GIL unless they call back into Python), kept off the loop's CPU.

A separate loop process (shared-memory ring, command pipe) would remove the GIL from the loop's path
entirely; bench/bench_loop.py measures the threaded design against cyclictest, and the figures (see
the report in the README) decide whether that is needed.

Operator liveliness: the target watches ``hsa/<rig>/operator/**``. A killed host closes its TCP link
and its token disappears at once; a hung host is dropped when its zenoh lease expires (1 s in
configs/zenoh/host.json5, keep-alive every 250 ms). The loop then trips ``operator_lost`` (valve to
null) at the next cycle boundary: within ~1.1 s of a host hanging, milliseconds of one dying.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import queue
import signal
import sys
import threading
import tomllib
from typing import Any

from hsa_rig.drivers.config import ConfigError, RigConfig, load_rig
from hsa_rig.protocol import keys
from hsa_rig.protocol.messages import VERBS, encode_error
from hsa_rig.target import rt
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.loop import Loop, TelemetryRing
from hsa_rig.target.safety import Safety

log = logging.getLogger("hsa.target")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_PRIORITY = 80
SWITCH_INTERVAL_US = 500  # measured (bench_loop.py): 100 us gave a worse p99 than 500 us
OTHERS_PRIORITY_BELOW = 20  # the daemon's other threads run SCHED_FIFO at (priority - this)
ZENOH_DEFAULTS: dict[str, Any] = {  # = configs/zenoh/target.json5, so the daemon needs no file
    "mode": "peer",
    "listen": {"endpoints": [DEFAULT_LISTEN]},
    "connect": {"endpoints": []},
    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    "transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}}},
}
CONFIG_KEYS = {
    "rig",
    "rig_config",
    "listen",
    "backend",
    "controller",
    "gains",
    "seed",
    "log_level",
    "priority",
    "cpu",
    "zenoh_config",
    "can_interface",
    "can_channel",
    "no_operator_check",
    "switch_interval_us",
}
CONFIG_TYPES = {"seed": int, "priority": int, "cpu": int, "switch_interval_us": int,
                "no_operator_check": bool}


class StartupError(RuntimeError):
    """Bad option or config at startup: printed as one line, exit 2."""


# --- building blocks -----------------------------------------------------------------------------


def zenoh_config(listen: str, path: str | None = None):
    import zenoh

    if path:
        try:
            conf = zenoh.Config.from_file(path)
        except Exception as exc:
            raise StartupError(f"--zenoh-config {path}: {exc}") from None
    else:
        conf = zenoh.Config.from_json5(json.dumps(ZENOH_DEFAULTS))
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    # never multicast scouting or gossip, whatever a file says
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def make_backend(name: str, rig: RigConfig, seed: int, can_interface: str | None, can_channel: str | None):
    if name == "sim":
        from hsa_rig.drivers.sim.backend import SimBackend

        return SimBackend(rig, seed=seed)
    if name == "can":
        try:
            from hsa_rig.drivers.can.backend import CanBackend
        except ImportError as exc:
            raise StartupError(f"--backend can: the CAN backend is not available ({exc})") from None
        section = dict(rig.extra.get("can", {}))
        if can_interface:
            section["interface"] = can_interface
        if can_channel:
            section["channel"] = can_channel
        try:
            return CanBackend(rig, section)
        except Exception as exc:  # no such interface, bus error, bad [can] section: say which
            raise StartupError(f"--backend can: {type(exc).__name__}: {exc}") from None
    raise StartupError(f"--backend {name!r}: use sim or can")


class Daemon:
    """Everything the process holds; :meth:`run` blocks until :meth:`request_stop` (signal)."""

    def __init__(self, opts: argparse.Namespace) -> None:
        self.o = opts
        try:
            keys.check_id(opts.rig)
        except ValueError as exc:
            raise StartupError(f"--rig: {exc}") from None
        try:
            self.rig = load_rig(opts.rig_config)
            from hsa_rig.target.control import make_controller

            self.gains_source = opts.gains or self.rig.name
            ctrl = make_controller(opts.controller, self.rig, self.gains_source, self.rig.dt)
        except (ConfigError, ValueError) as exc:
            raise StartupError(str(exc)) from None
        self.hal = make_backend(opts.backend, self.rig, opts.seed, opts.can_interface, opts.can_channel)
        self.cycle = Cycle(self.hal, ctrl, Safety(self.rig), self.rig.dt)
        lp = self.rig.loop
        self.cpu = opts.cpu if opts.cpu is not None else rt.default_cpu()
        if opts.cpu is not None and opts.cpu < 0:
            self.cpu = None
        self.loop = Loop(
            self.cycle,
            lp.rate_hz,
            int(lp.overrun_window),
            int(lp.overrun_max),
            TelemetryRing(),
            priority=opts.priority,
            cpu=self.cpu,
        )
        self.stop_event = threading.Event()
        self.operators: set[str] = set()
        self._op_lock = threading.Lock()
        self.queries: queue.SimpleQueue = queue.SimpleQueue()
        self.session = None
        self.rt_steps: dict[str, str] = {}

    def request_stop(self, *_: Any) -> None:
        self.stop_event.set()

    # --- zenoh callbacks (tiny: they run on zenoh threads and must not hold the GIL long) ---------

    def _on_query(self, query) -> None:
        self.queries.put(query)

    def _on_operator(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self._op_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.operators.add(key)
                n = len(self.operators)
                gone = False
            else:
                self.operators.discard(key)
                n = len(self.operators)
                gone = n == 0
        self.publisher.emit(
            "info",
            f"operator {'joined' if sample.kind == zenoh.SampleKind.PUT else 'left'}: {key} ({n} present)",
        )
        if gone:
            self.loop.post(_trip_if_active)

    def operator_count(self) -> int:
        return len(self.operators)

    # --- threads -------------------------------------------------------------------------------

    def _command_worker(self) -> None:
        rig_id = self.o.rig
        while not self.stop_event.is_set():
            try:
                q = self.queries.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                verb = keys.verb_of(rig_id, str(q.key_expr))
                if verb is None or verb not in VERBS:
                    ok, payload = (
                        False,
                        encode_error("unknown_verb", f"no verb at {q.key_expr} (verbs: {', '.join(VERBS)})"),
                    )
                else:
                    p = q.payload
                    ok, payload = self.commands.handle(verb, p.to_bytes() if p is not None else None)
                if ok:
                    q.reply(q.key_expr, payload)
                else:
                    q.reply_err(payload)
            except Exception:
                log.exception("reply failed")
            finally:
                with contextlib.suppress(Exception):
                    q.drop()

    def run(self) -> int:
        import zenoh
        from hsa_rig.target.commands import Commands
        from hsa_rig.target.telemetry import Publisher

        o = self.o
        rig_id = o.rig
        self.rt_steps["switch_interval"] = rt.set_switch_interval(o.switch_interval_us * 1e-6)
        threading.stack_size(1 << 20)  # 1 MiB stacks for our threads: less to lock and populate
        self.rt_steps["mlockall"] = rt.mlockall()
        # this thread and every thread started from it (zenoh's runtime, publisher, commands) stay
        # off the loop's CPU; the loop thread pins itself onto it
        self.rt_steps["others_off_loop_cpu"] = rt.keep_off_cpu(self.cpu)
        # ... and run at a real-time priority below the loop's: a thread holding the GIL must not be
        # preempted by ordinary processes (a host recorder on the same machine) while the loop waits
        # for that GIL (priority inversion through the GIL; measured: 87 ms stalls without this)
        self.rt_steps["others_fifo"] = rt.sched_fifo(max(1, o.priority - OTHERS_PRIORITY_BELOW)) \
            if o.priority > 0 else "skipped (priority 0)"
        conf = zenoh_config(o.listen, o.zenoh_config)
        try:
            self.session = session = zenoh.open(conf)
        except Exception as exc:
            raise StartupError(f"zenoh: cannot listen on {o.listen}: {exc}") from None
        pub_t = session.declare_publisher(
            keys.telemetry(rig_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        pub_s = session.declare_publisher(keys.status(rig_id))
        pub_e = session.declare_publisher(
            keys.events(rig_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.commands = Commands(
            self.loop,
            self.rig,
            rig_id,
            o.backend,
            self.gains_source,
            operators=self.operator_count,
            emit=lambda *a, **k: self.publisher.emit(*a, **k),
            rt_steps=self.rt_steps,
            require_operator=not o.no_operator_check,
        )
        self.publisher = Publisher(self.loop, rig_id, pub_t.put, pub_s.put, pub_e.put, self.commands.status)
        queryable = session.declare_queryable(keys.cmd_all(rig_id), self._on_query)
        op_sub = session.liveliness().declare_subscriber(
            keys.operator_all(rig_id), self._on_operator, history=True
        )
        token = session.liveliness().declare_token(keys.alive(rig_id))
        # The loop starts last, when every declaration and thread exists: creating a Python thread
        # holds the GIL while its stack is mapped (and, after mlockall(MCL_FUTURE), populated).
        self.publisher.start()
        worker = threading.Thread(target=self._command_worker, name="hsa-commands", daemon=True)
        worker.start()
        self.loop.start()
        self.rt_steps.update(self.loop.rt)
        for k, v in self.rt_steps.items():
            log.info("rt %s: %s", k, v)
        self.publisher.emit(
            "info",
            f"target up: rig {self.rig.name}, controller {self.cycle.controller.name}, backend {o.backend}",
        )
        log.info(
            "ready: rig id %s, rig %s, listen %s, backend %s, controller %s, cpu %s, priority %d",
            rig_id,
            self.rig.name,
            o.listen,
            o.backend,
            self.cycle.controller.name,
            self.cpu,
            o.priority,
        )
        print(f"hsa-target ready rig={rig_id} listen={o.listen}", flush=True)
        code = 0
        while not self.stop_event.wait(0.2):
            if self.loop.finished.is_set():
                log.error("control loop ended unexpectedly: %r", self.loop.error)
                code = 1
                break
        log.info("stopping: valve to null, loop down, zenoh closed")
        self.loop.stop()
        self.publisher.stop()
        for obj in (token, op_sub, queryable, pub_t, pub_s, pub_e):
            with contextlib.suppress(Exception):
                obj.undeclare()
        worker.join(1.0)
        session.close()
        self.hal.close()
        log.info(
            "stopped: %d cycles, %d overruns, %d missed, valve at null",
            self.loop.cycles,
            self.loop.overruns,
            self.loop.missed,
        )
        return code


def _trip_if_active(c: Cycle) -> None:
    if c.mode in (Mode.ARMED, Mode.RUNNING):
        c.trip("operator_lost", "no operator liveliness token remains")


# --- CLI -----------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hsa-target",
        description="hsa-rig target daemon: the 1 kHz control loop "
        "over zenoh (protocol v1, see protocol/__init__.py).",
    )
    p.add_argument(
        "--config",
        metavar="F",
        help="TOML file with a [target] table of these options "
        "(underscores for dashes); command-line options override it",
    )
    p.add_argument("--rig", metavar="ID", help="rig id in the key expressions hsa/<ID>/... (default rig1)")
    p.add_argument("--rig-config", metavar="NAME|FILE", help="rig config preset or file (default bench)")
    p.add_argument(
        "--listen", metavar="ENDPOINT", help=f"zenoh endpoint to listen on (default {DEFAULT_LISTEN})"
    )
    p.add_argument(
        "--zenoh-config", metavar="FILE", help="zenoh json5 config (e.g. configs/zenoh/target.json5)"
    )
    p.add_argument("--backend", choices=("sim", "can"), help="I/O backend (default sim)")
    p.add_argument("--can-interface", help="python-can interface for --backend can (e.g. socketcan)")
    p.add_argument("--can-channel", help="python-can channel for --backend can (e.g. vcan0)")
    p.add_argument(
        "--controller", choices=("pid", "smc", "astsmc"), help="initial controller (default astsmc)"
    )
    p.add_argument(
        "--gains", metavar="NAME|FILE", help="gain set preset or file (default: named like the rig)"
    )
    p.add_argument("--seed", type=int, help="sim backend seed (default 0)")
    p.add_argument(
        "--priority",
        type=int,
        help=f"SCHED_FIFO priority of the loop, 0 = normal scheduling (default {DEFAULT_PRIORITY})",
    )
    p.add_argument("--cpu", type=int, help="CPU to pin the loop to, -1 = none (default: the last CPU)")
    p.add_argument(
        "--switch-interval-us",
        type=int,
        metavar="N",
        help=f"CPython's GIL switch interval (default {SWITCH_INTERVAL_US} us; CPython's own is 5000 us)",
    )
    p.add_argument(
        "--no-operator-check",
        action="store_true",
        default=None,
        help="allow arm/start without an operator liveliness token (bench use only)",
    )
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), help="default info")
    sub = p.add_subparsers(dest="command", metavar="{latency-test}")
    lt = sub.add_parser(
        "latency-test",
        help="measure the loop's scheduling lateness without control",
        description="Runs the loop's sleeper and RT setup without control and prints a lateness "
        "histogram and p50/p99/p99.9/max, like cyclictest.",
    )
    lt.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds (default 10)")
    lt.add_argument("--interval-us", type=int, default=1000, metavar="N", help="period in us (default 1000)")
    lt.add_argument(
        "--priority",
        dest="lt_priority",
        type=int,
        default=DEFAULT_PRIORITY,
        metavar="P",
        help=f"SCHED_FIFO priority, 0 = normal (default {DEFAULT_PRIORITY})",
    )
    lt.add_argument(
        "--cpu",
        dest="lt_cpu",
        type=int,
        default=None,
        help="CPU to pin to, -1 = none (default: the last CPU)",
    )
    lt.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


DEFAULTS = {
    "rig": keys.DEFAULT_RIG,
    "rig_config": "bench",
    "listen": DEFAULT_LISTEN,
    "backend": "sim",
    "controller": "astsmc",
    "gains": None,
    "seed": 0,
    "log_level": "info",
    "priority": DEFAULT_PRIORITY,
    "cpu": None,
    "zenoh_config": None,
    "can_interface": None,
    "can_channel": None,
    "no_operator_check": False,
    "switch_interval_us": SWITCH_INTERVAL_US,
}


def resolve_options(args: argparse.Namespace) -> argparse.Namespace:
    """Defaults <- --config file [target] table <- command line."""
    merged = dict(DEFAULTS)
    if args.config:
        try:
            with open(args.config, "rb") as f:
                raw = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise StartupError(f"--config {args.config}: {exc}") from None
        table = raw.get("target", raw)
        if not isinstance(table, dict):
            raise StartupError(f"--config {args.config}: [target] must be a table")
        unknown = sorted(set(table) - CONFIG_KEYS)
        if unknown:
            raise StartupError(
                f"--config {args.config}: unknown key {unknown[0]!r} "
                f"(known: {', '.join(sorted(CONFIG_KEYS))})"
            )
        for k, v in table.items():
            want = CONFIG_TYPES.get(k, str)
            if (want is int and (isinstance(v, bool) or not isinstance(v, int))) or not isinstance(v, want):
                raise StartupError(f"--config {args.config}: {k} must be a {want.__name__}, got {v!r}")
        merged.update(table)
    for k in DEFAULTS:
        v = getattr(args, k, None)
        if v is not None:
            merged[k] = v
    return argparse.Namespace(**merged, command=args.command)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "latency-test":
        from hsa_rig.target import latency

        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        cpu = args.lt_cpu if args.lt_cpu is not None else rt.default_cpu()
        rep = latency.run(args.duration, args.interval_us, args.lt_priority, None if cpu == -1 else cpu)
        print(json.dumps(rep) if args.json else latency.format_report(rep))
        return 0
    try:
        opts = resolve_options(args)
        logging.basicConfig(
            level=getattr(logging, str(opts.log_level).upper(), logging.INFO),
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
            stream=sys.stderr,
        )
        d = Daemon(opts)
    except StartupError as exc:
        print(f"hsa-target: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, d.request_stop)
    signal.signal(signal.SIGINT, d.request_stop)
    try:
        return d.run()
    except StartupError as exc:
        print(f"hsa-target: {exc}", file=sys.stderr)
        d.loop.stop()
        return 2


if __name__ == "__main__":
    sys.exit(main())
