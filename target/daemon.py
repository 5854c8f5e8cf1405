"""``hsa-target``: the rig daemon, two processes (README.md, Architecture).

- **The communication process** (this one, normal scheduling at nice
  ``--comms-nice``, default -10, kept off the loop's CPU): zenoh
  (queryables, publishers, liveliness), request decoding and validation, controller building,
  trajectory loading and feasibility (target/comms.py), telemetry/status/event publishing
  (target/telemetry.py), the black box on a fault (target/blackbox.py), supervision of the other
  process (target/rtlink.py).
- **The real-time process** (target/rtproc.py, SCHED_FIFO, pinned, memory locked): the Cycle, the
  HAL and the shared memory (target/shm.py), nothing else.

Requests: zenoh's callbacks only enqueue, but for ``estop``: a well-formed one trips the loop in
the callback itself (shared-memory words and the wake pipe, microseconds), and is answered by a worker
of its own once the loop says FAULT. ``estop`` has that worker, ``status`` and
``config`` a second, ``trajectory`` (the one verb whose work is long: decoding up to 100,000 points
and a feasibility check of up to 60 s of reference, ~0.5 s) a third, every other verb a fourth, so
``estop`` is never queued behind a status poll, and ``estop`` and ``status`` are answered, and
``gains``/``start``/``stop`` served, while a trajectory is being checked; ``estop`` then takes the
shared memory's urgent channel, never the command mailbox. The process's GIL switch interval is
0.5 ms (CPython's default 5 ms would let a worker decoding a large payload hold an ``estop`` back
that long), and a payload over the size limit is refused before it is copied out of zenoh (a 16 MB
copy holds the GIL for about 10 ms).

Operator liveliness and control: the target watches ``hsa/<rig>/operator/**``. A killed host closes
its TCP link and its token disappears at once; a hung host is dropped when its zenoh lease expires
(1 s, set in protocol/session.py, keep-alive every 250 ms). One operator identity holds control
(target/control_owner.py: the one that armed, or took over); the last token of that identity gone
while ARMED or RUNNING trips ``operator_lost`` (valve to null) at the next cycle boundary, whatever
other identities are present. A target does not start with a rig id whose ``alive`` token is
already on the network (:func:`duplicate_refusal`).

Who may reach it (target/access.py): loopback only, unless ``--security DIR --identity NAME``
(mutual TLS, default-deny access control from DIR/roles.toml) or ``--insecure`` (a warning at start
and in status). Every ``command`` event names the identity that sent it.

Either death leaves the valve at null: the real-time process trips ``comms_lost`` when this process
dies or stops serving the mailbox for ``--comms-timeout`` (and exits when it is gone); this process
reports ``loop_died`` (status, events, exit code 1) when the real-time process exits or stops
cycling, and kills a stalled one. On CAN the D/A's own command timeout is the last line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

from hsa_rig.drivers.config import ConfigError, load_rig, names_a_file
from hsa_rig.drivers.registry import BACKENDS as BACKEND_REGISTRY
from hsa_rig.drivers.registry import add_backend_arguments, backend_names, backend_option_keys
from hsa_rig.protocol import keys, streams
from hsa_rig.protocol.exitcodes import EPILOG, version
from hsa_rig.protocol.messages import VERBS, encode_error
from hsa_rig.protocol.session import (
    DEFAULT_ENDPOINT,
    ZenohConfigError,
    add_zenoh_argument,
    config_from_items,
    zerror_text,
)
from hsa_rig.protocol.strictjson import dumps
from hsa_rig.target import access, blackbox, rt
from hsa_rig.target.commands import Event, Trip
from hsa_rig.target.control.registry import controller_names
from hsa_rig.target.control_owner import ControlOwner
from hsa_rig.target.rtlink import EventQueue, RtLink
from hsa_rig.target.rtproc import Startup
from hsa_rig.target.shm import W

log = logging.getLogger("hsa.target")

DEFAULT_LISTEN = DEFAULT_ENDPOINT
DEFAULT_PRIORITY = 80
RT_COST = {  # what a failed real-time step costs, said when it fails
    "sched_fifo": "the loop runs at normal priority: any busy process delays it by milliseconds",
    "mlockall": "pages are not locked: a page fault can stall a cycle",
    "cpu_affinity": "the loop is not pinned: it shares its CPU with everything else",
    "comms_off_loop_cpu": "the communication process may run on the loop's CPU",
    "comms_nice": "the communication process shares a busy CPU with every other process on equal terms: "
                  "telemetry, events and replies can come tens of ms late",
    "timer_slack": "wake-ups may be up to 50 us later",
    "keep_awake": "the loop's CPU may halt between cycles: on a VM its wake-ups can come milliseconds late",
    "loop_cpu_alone": "the other real-time task's cycles can delay this loop's, and this loop's delay it",
}
FAST_VERBS = frozenset({"status", "config"})  # never wait behind a command
# an estop has a worker of its own: never queued behind the 200 status queries/s a monitor may send
LONG_VERBS = frozenset({"trajectory"})  # long but bounded work: a worker of its own
GIL_SWITCH_S = 0.0005  # s: how long a busy worker may keep the GIL from the others
# nice of the communication process: still the normal class (it never preempts the loop at
# SCHED_FIFO), but a CPU-bound process at nice 0 in the same session gets ~1/9 of its share: beside
# two such processes the other host's largest telemetry gap in tests/integration/test_slow_subscriber.py
# was 32.7-36.9 ms at nice 0, 16.3-19.8 ms at -10 (README.md, Architecture). At most 0: the real-time
# process inherits it until it takes SCHED_FIFO, and its HAL's threads keep it.
COMMS_NICE = -10
PROBE_S = 1.0  # s: the start's duplicate check through what the target connects to (duplicate_refusal)
COMMS_TIMEOUT = 0.5  # s without a heartbeat of this process before the loop trips comms_lost
BLACKBOX_S = 5.0  # s of cycles in a black-box file
CONFIG_KEYS = {
    "rig",
    "rig_config",
    "listen",
    "connect",
    "security",
    "identity",
    "insecure",
    "backend",
    "controller",
    "gains",
    "seed",
    "log_level",
    "priority",
    "cpu",
    "zenoh_config",
    "no_operator_check",
    "comms_timeout",
    "comms_nice",
    "blackbox_dir",
    "blackbox_s",
    "keep_awake",
}
CONFIG_KEYS |= set(backend_option_keys())  # each backend's options: can_interface, can_channel, ...
CONFIG_TYPES = {"seed": int, "priority": int, "cpu": int, "comms_timeout": float, "comms_nice": int,
                "blackbox_s": float,
                "no_operator_check": bool, "zenoh_config": list, "insecure": bool}


_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false",
               list: "a list of strings"}


class StartupError(RuntimeError):
    """Bad option or config at startup: printed as one line, exit 2."""


# --- building blocks -----------------------------------------------------------------------------


class Daemon:
    """Everything the communication process holds; :meth:`run` blocks until :meth:`request_stop`."""

    def __init__(self, opts: argparse.Namespace) -> None:
        self.o = opts
        try:
            keys.check_id(opts.rig)
        except ValueError as exc:
            raise StartupError(f"--rig: {exc}") from None
        if not (math.isfinite(opts.comms_timeout) and 0.01 <= opts.comms_timeout <= 10.0):
            raise StartupError(f"--comms-timeout: {opts.comms_timeout!r} s is not in [0.01, 10] s")
        if not -20 <= opts.comms_nice <= 0:
            raise StartupError(f"--comms-nice: {opts.comms_nice} is not in -20..0 (the real-time process "
                               "inherits it: a positive nice would slow a loop without SCHED_FIFO)")
        if not (math.isfinite(opts.blackbox_s) and 0.0 < opts.blackbox_s <= 16.0):
            raise StartupError(f"--blackbox-s: {opts.blackbox_s!r} s is not in (0, 16] s (the shared ring)")
        try:
            self.rig = load_rig(opts.rig_config)
            from hsa_rig.target.control import make_controller

            self.gains_source = opts.gains or self.rig.name
            self.controller = make_controller(opts.controller, self.rig, self.gains_source, self.rig.dt)
        except (ConfigError, ValueError) as exc:
            raise StartupError(str(exc)) from None
        if opts.backend not in BACKEND_REGISTRY:
            raise StartupError(f"--backend: {BACKEND_REGISTRY.unknown(opts.backend)}")
        connect = [opts.connect] if opts.connect else []
        try:  # who may reach this target (target/access.py): refused here, before anything starts
            self.access = access.setup([opts.listen], connect, opts.rig, opts.security, opts.identity,
                                       bool(opts.insecure))
        except ValueError as exc:  # SecurityError
            raise StartupError(str(exc)) from None
        try:  # before anything starts: a bad zenoh setting changes nothing
            items = [*streams.TARGET_ZENOH, *(opts.zenoh_config or [])]  # the operator's come last
            self.zenoh_conf = config_from_items(items, listen=opts.listen, connect=connect or None,
                                                security=self.access.inserts)
            # the duplicate check's own session: a client of what this target connects to (a peer's
            # liveliness query through a router was answered with nothing: the router holds the
            # other target's token, and only a client is answered from it); no access control of
            # its own, which would apply to its own query
            probe_security = [kv for kv in self.access.inserts if kv[0] != "access_control"]
            # last, over the operator's items: a client, and bounded (a router that is down or never
            # completes the handshake must not hold the start: PROBE_S to connect or open, then the
            # check is skipped with a warning; an open probe waits up to 1 s more for its answer)
            ms = round(PROBE_S * 1e3)
            bounded = ['mode="client"', f"connect/timeout_ms={ms}", "connect/exit_on_failure=true",
                       f"transport/unicast/open_timeout={ms}"]
            self.probe_conf = config_from_items([*items, *bounded], mode="client", connect=connect, listen=(),
                                                security=probe_security) if connect else None
        except ZenohConfigError as exc:
            raise StartupError(str(exc)) from None
        pmax = os.sched_get_priority_max(os.SCHED_FIFO) if hasattr(os, "sched_get_priority_max") else 99
        if not 0 <= opts.priority <= pmax:
            raise StartupError(f"--priority {opts.priority}: SCHED_FIFO priorities are 1..{pmax} "
                               f"(0 = normal scheduling)")
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if opts.cpu is not None and opts.cpu != -1 and cpus and opts.cpu not in cpus:
            raise StartupError(f"--cpu {opts.cpu}: this process may use CPUs {', '.join(map(str, cpus))} "
                               f"(-1 = no pinning)")
        self.cpu = opts.cpu if opts.cpu is not None else rt.default_cpu()
        if opts.cpu is not None and opts.cpu < 0:
            self.cpu = None
        self.stop_event = threading.Event()
        # secured: a request's identity is the name in its key, cmd/<verb>/<identity>, which only that
        # certificate may query (protocol/security.py command_key_exprs; target/comms.py _identity)
        self.control = ControlOwner(require_session=not opts.no_operator_check, verified=self.access.secured,
                                    rig=opts.rig)
        self.urgent: queue.SimpleQueue = queue.SimpleQueue()
        self.fast: queue.SimpleQueue = queue.SimpleQueue()
        self.slow: queue.SimpleQueue = queue.SimpleQueue()
        self.long: queue.SimpleQueue = queue.SimpleQueue()
        self.events = EventQueue()
        self.session = None
        self.link: RtLink | None = None
        self.rt_steps: dict[str, str] = {}

    def request_stop(self, *_: Any) -> None:
        self.stop_event.set()

    # --- zenoh callbacks (tiny: they run on zenoh threads) -----------------------------------------

    def _on_query(self, query) -> None:
        verb = keys.verb_of(self.o.rig, str(query.key_expr))
        if verb == "estop":  # tripped here, at once; its worker answers it (target/comms.py estop_now)
            try:
                named = (keys.command_of(self.o.rig, str(query.key_expr)) or (None, None))[1]
                req = self.verbs.estop_now(query.payload, query.attachment, named)
            except Exception:  # a bug: the worker still answers (and asks the loop itself)
                log.exception("estop fast path failed")
                req = None
            self.urgent.put((query, req))
            return
        (self.fast if verb in FAST_VERBS else self.long if verb in LONG_VERBS else self.slow).put(query)

    def _on_operator(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        host_id = keys.operator_id(self.o.rig, key) or key
        joined = sample.kind == zenoh.SampleKind.PUT
        loss = None
        if joined:
            ident = self.control.joined(host_id)
        else:
            ident = self.control.identity_of_token(host_id)
            loss = self.control.left(host_id)
        n = self.control.count()
        self.publisher.emit("info", f"operator {'joined' if joined else 'left'}: {key} (identity {ident}; "
                                    f"{n} present)", operator=ident)
        trip = None
        if loss is not None:
            self.publisher.emit("info", f"control released: {loss.detail()}", control=None,
                                previous=loss.identity)
            trip = loss.detail()
        elif not joined and n == 0:
            trip = "no operator liveliness token remains"
        if trip is not None and self.link is not None and self.link.died is None:
            self.link.post(Trip(fault="operator_lost", detail=trip))  # ignored unless ARMED/RUNNING

    def _on_fault(self, e: Event) -> None:
        """A fault latched: write the black box from the shared ring (valve already at null)."""
        if not self.o.blackbox_dir or self.link is None:
            return
        rows = self.link.shm.last_rows(round(self.o.blackbox_s * self.rig.loop.rate_hz))
        path = blackbox.write(self.o.blackbox_dir, self.o.rig, rows, e.fault or "fault", e.text)
        self.publisher.emit("info", f"black box written: {path}", path=str(path))

    # --- threads -------------------------------------------------------------------------------

    def _worker(self, q: queue.SimpleQueue) -> None:
        rig_id = self.o.rig
        while not self.stop_event.is_set():
            try:
                query = q.get(timeout=0.2)
            except queue.Empty:
                continue
            query, estop_req = query if isinstance(query, tuple) else (query, None)
            try:
                verb, named = keys.command_of(rig_id, str(query.key_expr)) or (None, None)
                if verb is None or verb not in VERBS:
                    ok, payload = (
                        False,
                        encode_error("unknown_verb",
                                     f"no verb at {query.key_expr} (verbs: {', '.join(VERBS)})"),
                    )
                else:
                    # ZBytes as they are: handle copies them only within its size limits
                    ok, payload = self.verbs.handle(verb, query.payload, query.attachment, named,
                                                    estop_req=estop_req)
                if ok:
                    query.reply(query.key_expr, payload)
                else:
                    query.reply_err(payload)
            except Exception:
                log.exception("reply failed")
            finally:
                with contextlib.suppress(Exception):
                    query.drop()

    def run(self) -> int:
        import zenoh
        from hsa_rig.target.comms import Verbs
        from hsa_rig.target.telemetry import Publisher

        o = self.o
        rig_id = o.rig
        self.gc_pauses = rt.GcPauses()  # installed once set up (below)
        # first, so that every thread of this process inherits it (zenoh's runtime, workers,
        # publisher); the real-time process too, until it takes SCHED_FIFO
        self.rt_steps["comms_nice"] = rt.set_nice(o.comms_nice)
        # this process and its threads (zenoh's runtime, workers, publisher) stay off the loop's CPU
        self.rt_steps["comms_off_loop_cpu"] = rt.keep_off_cpu(self.cpu)
        self.rt_steps["comms_gil_switch"] = rt.set_switch_interval(GIL_SWITCH_S)
        if self.access.warning:
            log.warning("%s", self.access.warning)
        try:
            self.session = session = zenoh.open(self.zenoh_conf)
        except Exception as exc:
            text = zerror_text(exc)
            hint = " (another process on that port? --listen tcp/127.0.0.1:PORT takes another)" \
                if "in use" in text else ""
            raise StartupError(f"zenoh: cannot listen on {o.listen}: {text}{hint}") from None
        refusal = duplicate_refusal(session, rig_id, self.zenoh_conf, probe_conf=self.probe_conf)
        if refusal is not None:
            session.close()
            raise StartupError(refusal)
        startup = Startup(rig=self.rig, rig_id=rig_id, backend=o.backend,
                          backend_options={k: getattr(o, k) for k in backend_option_keys([o.backend])},
                          seed=o.seed, controller=self.controller, priority=o.priority, cpu=self.cpu,
                          comms_timeout=o.comms_timeout, blackbox_dir=o.blackbox_dir or "",
                          blackbox_s=o.blackbox_s, ppid=os.getpid(), keep_awake=o.keep_awake == "on")
        # before this target's own loop exists: another loop on its CPU (a second target on this PC)
        self.rt_steps["loop_cpu_alone"] = rt.loop_cpu_alone(self.cpu, o.priority)
        self.link = link = RtLink(startup, rig_id, on_event=self.events.put)
        try:
            link.start()
        except RuntimeError as exc:
            session.close()
            link.release()
            raise StartupError(str(exc)) from None
        self.rt_steps.update(link.rt_steps)
        # never BLOCK: a slow subscriber loses only its own samples; recorders recover from the
        # caches (protocol/streams.py)
        pub_t = streams.declare_publisher(session, keys.telemetry(rig_id), cache=streams.TELEMETRY_CACHE)
        pub_s = streams.declare_status_publisher(session, keys.status(rig_id))
        pub_e = streams.declare_publisher(session, keys.events(rig_id), cache=streams.EVENTS_CACHE)
        self.verbs = Verbs(
            link, self.rig, rig_id, o.backend, self.gains_source,
            emit=lambda *a, **k: self.publisher.emit(*a, **k), rt_steps=self.rt_steps,
            security=self.access.status(), control=self.control, gc_pauses=self.gc_pauses.summary,
        )
        self.publisher = Publisher(link.shm, self.events, rig_id, pub_t.put, pub_s.put, pub_e.put,
                                   self.verbs.status, on_fault=self._on_fault,
                                   clock=lambda: (link.seq() + 1) * self.rig.dt)
        queryable = session.declare_queryable(keys.cmd_all(rig_id), self._on_query)
        op_sub = session.liveliness().declare_subscriber(
            keys.operator_all(rig_id), self._on_operator, history=True
        )
        token = session.liveliness().declare_token(keys.alive(rig_id))
        # set up: what is alive now stays, and a full collection walks only what comes after it
        self.rt_steps["comms_gc_freeze"] = rt.freeze_startup_gc()
        self.gc_pauses.install()
        self.publisher.start()
        workers = [threading.Thread(target=self._worker, args=(q,), name=f"hsa-{n}", daemon=True)
                   for n, q in (("estop", self.urgent), ("fast", self.fast), ("commands", self.slow),
                                ("trajectory", self.long))]
        for w in workers:
            w.start()
        for k, v in self.rt_steps.items():
            if v == "ok" or v.startswith("skipped"):
                log.info("rt %s: %s", k, v)
            else:
                log.warning("rt %s: %s: %s", k, v, RT_COST.get(k, "the loop's timing is not as specified"))
        self.publisher.emit(
            "info",
            f"target up: rig {self.rig.name}, controller {self.controller.name}, backend {o.backend}",
        )
        log.info("ready: rig id %s, rig %s, listen %s, backend %s, controller %s, cpu %s, priority %d, %s",
                 rig_id, self.rig.name, o.listen, o.backend, self.controller.name, self.cpu, o.priority,
                 f"secured as {self.access.identity} (mutual TLS, access control from {o.security})"
                 if self.access.secured else "NOT secured")
        print(f"hsa-target ready rig={rig_id} listen={o.listen} rt_pid={link.proc.pid}", flush=True)
        code = 0
        while not self.stop_event.wait(0.2):
            if link.died is not None and code == 0:
                log.error("loop_died: %s (serving status until stopped)", link.died)
                code = 1
        if link.died is not None:
            code = 1
        log.info("stopping: valve to null, real-time process down, zenoh closed")
        rt_code = link.close()
        if link.died is None and rt_code not in (0, None):
            log.error("the real-time process exited with %s", rt_code)
            code = 1
        self.publisher.stop()
        for obj in (token, op_sub, queryable, pub_t, pub_s, pub_e):
            with contextlib.suppress(Exception):
                obj.undeclare()
        for w in workers:
            w.join(1.0)
        session.close()
        st = link.snapshot
        log.info("stopped: %d cycles, %d overruns, %d missed, valve at null",
                 int(link.shm.words[W.RT_BEAT]), int(link.shm.words[W.OVERRUNS]),
                 int(link.shm.words[W.MISSED]))
        del st
        link.release()
        self.gc_pauses.remove()
        return code


def duplicate_refusal(session: Any, rig_id: str, conf: Any, wait: float = 1.0,
                      probe_conf: Any = None) -> str | None:
    """Why this target must not serve ``rig_id`` (one line), or None: another target's ``alive``
    token of the same rig id is visible. With ``connect`` endpoints configured, the links are
    given up to ``wait`` s to come up first (a target that only listens has no peer yet), and
    ``probe_conf`` (a client-mode session to the same endpoints) asks as well: through a router a
    peer's liveliness query gets no answer, a client's gets the router's tokens."""
    import zenoh

    def taken(where: str) -> str:
        return (f"--rig {rig_id}: another target already serves this rig id (its liveliness token "
                f"{keys.alive(rig_id)} {where}); stop it or give this one another --rig")

    if probe_conf is not None:
        try:
            probe = zenoh.open(probe_conf)
        except zenoh.ZError as exc:  # the peer session's own check below still runs
            probe = None
            log.warning("duplicate check through %s skipped: %s (is the router up? its certificate?)",
                        ", ".join(json.loads(probe_conf.get_json("connect/endpoints"))), zerror_text(exc))
        if probe is not None:
            try:
                if any(r.ok is not None for r in probe.liveliness().get(keys.alive(rig_id), timeout=wait)):
                    return taken("is held by what this target connects to")
            except zenoh.ZError:
                pass
            finally:
                probe.close()

    try:
        connect = json.loads(conf.get_json("connect/endpoints"))  # a JSON text: '[]' is truthy
    except Exception:  # noqa: BLE001 - no such setting: nothing to wait for
        connect = None
    if connect:
        end = time.monotonic() + wait
        while not (list(session.info.peers_zid()) or list(session.info.routers_zid())) \
                and time.monotonic() < end:
            time.sleep(0.01)
    try:
        for r in session.liveliness().get(keys.alive(rig_id), timeout=wait):
            if r.ok is not None:
                return taken("exists")
    except zenoh.ZError:
        return None
    return None


# --- CLI -----------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hsa-target", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="hsa-rig target daemon: the 1 kHz control loop "
        "over zenoh (protocol v1, see protocol/__init__.py).",
    )
    p.add_argument("--version", action="version", version=f"hsa-target {version()}")
    p.add_argument(
        "--config",
        metavar="F",
        help="TOML file with a [target] table of these options (or the keys alone, without a table; "
        "underscores for dashes; its relative paths are read from the file's directory, the command "
        "line's from the working directory); "
        "command-line options override it",
    )
    p.add_argument("--rig", metavar="ID", help="rig id in the key expressions hsa/<ID>/... (default rig1)")
    p.add_argument("--rig-config", metavar="NAME|FILE", help="rig config preset or file (default bench)")
    p.add_argument(
        "--listen", metavar="ENDPOINT", help=f"zenoh endpoint to listen on (default {DEFAULT_LISTEN})"
    )
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="zenoh endpoint to connect to as well, e.g. a lab router (hsa-router)")
    p.add_argument("--security", metavar="DIR",
                   help="secured lab network: the security directory (hsa-host pki); mutual TLS with the "
                        "--identity certificate, access control (default deny) from DIR/roles.toml")
    p.add_argument("--identity", metavar="NAME", help="with --security: the rig's certificate (role target)")
    p.add_argument("--insecure", action="store_true", default=None,
                   help="listen/connect beyond this machine without --security (a warning at start and in "
                        "status); refused otherwise (exit 2)")
    add_zenoh_argument(p)
    p.add_argument("--backend", choices=backend_names(), help="I/O backend (default sim)")
    add_backend_arguments(p)  # each backend's own options: --can-interface, --can-channel, ...
    p.add_argument(
        "--controller", choices=controller_names(), help="initial controller (default astsmc)"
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
    p.add_argument("--keep-awake", choices=("on", "off"),
                   help="keep the loop's CPU from idling from 200 us before each deadline (a SCHED_IDLE "
                        "busy child; only for a loop pinned at SCHED_FIFO; default off: beside the CAN "
                        "emulator's own keep-awake it made the loop later on this project's VM)")
    p.add_argument("--comms-timeout", type=float, metavar="S",
                   help=f"the loop trips comms_lost when the communication process gives no heartbeat for "
                        f"this long while ARMED/RUNNING (default {COMMS_TIMEOUT:g} s)")
    p.add_argument("--comms-nice", type=int, metavar="N",
                   help=f"nice of the communication process, -20..0, 0 = leave it; still normal scheduling, "
                        f"never above the loop (default {COMMS_NICE})")
    p.add_argument("--blackbox-dir", metavar="DIR",
                   help="where a fault's black box (the last seconds of cycles, CSV) is written "
                        "(default $XDG_STATE_HOME/hsa-rig/blackbox, i.e. ~/.local/state/...; '' = none)")
    p.add_argument("--blackbox-s", type=float, metavar="S",
                   help=f"seconds of cycles in a black box (default {BLACKBOX_S:g}, at most 16)")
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
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
    "connect": None,
    "security": None,
    "identity": None,
    "insecure": False,
    "backend": "sim",
    "controller": "astsmc",
    "gains": None,
    "seed": 0,
    "log_level": "info",
    "priority": DEFAULT_PRIORITY,
    "cpu": None,
    "zenoh_config": None,
    **dict.fromkeys(backend_option_keys()),
    "no_operator_check": False,
    "comms_timeout": COMMS_TIMEOUT,
    "comms_nice": COMMS_NICE,
    "blackbox_dir": str(Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
                        / "hsa-rig" / "blackbox"),
    "blackbox_s": BLACKBOX_S,
    "keep_awake": "off",
}


def _paths_from(table: dict[str, Any], base: Path) -> None:
    """A relative path in a --config file is the file's neighbour (a unit's working directory is
    seldom the config's): directories (security, blackbox_dir), a preset-or-file value that names a
    file (rig_config, gains: a suffix or a slash, drivers/config.py ``resolve_preset``; a preset name
    stays one) and a zenoh json5 file (an item without ``=``). The command line's stay relative to
    the working directory."""
    def rel(v: str) -> bool:  # "" stays "" (blackbox_dir: none)
        return bool(v) and not Path(v).expanduser().is_absolute() and not v.startswith("~")

    for k in ("security", "blackbox_dir"):
        if isinstance(table.get(k), str) and rel(table[k]):
            table[k] = str(base / table[k])
    for k in ("rig_config", "gains"):
        v = table.get(k)
        if isinstance(v, str) and names_a_file(v) and rel(v):
            table[k] = str(base / v)
    if isinstance(table.get("zenoh_config"), list):
        table["zenoh_config"] = [str(base / i) if isinstance(i, str) and "=" not in i and rel(i) else i
                                 for i in table["zenoh_config"]]


def resolve_options(args: argparse.Namespace) -> argparse.Namespace:
    """Defaults <- --config file [target] table <- command line."""
    merged = dict(DEFAULTS)
    table_zc: list[str] = []
    if args.config:
        try:
            with open(args.config, "rb") as f:
                raw = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise StartupError(f"--config {args.config}: {exc}") from None
        table = raw.get("target", raw)
        if not isinstance(table, dict):
            raise StartupError(f"--config {args.config}: [target] must be a table")
        beside = sorted(set(raw) - {"target"}) if "target" in raw else []
        if beside:  # read from [target] only: a key beside it would be ignored without a word
            raise StartupError(f"--config {args.config}: {beside[0]!r} is outside the [target] table; the "
                               "file is either one [target] table or keys without a table")
        unknown = sorted(set(table) - CONFIG_KEYS)
        if unknown:
            k = unknown[0]
            hint = f"did you mean {k.replace('-', '_')!r}? " if k.replace("-", "_") in CONFIG_KEYS else ""
            raise StartupError(
                f"--config {args.config}: unknown key {k!r} "
                f"({hint}known: {', '.join(sorted(CONFIG_KEYS))})"
            )
        if "keep_awake" in table:  # on/off, or a TOML boolean
            ka = table["keep_awake"]
            if isinstance(ka, bool):
                table["keep_awake"] = "on" if ka else "off"
            elif ka not in ("on", "off"):
                raise StartupError(f"--config {args.config}: keep_awake must be on, off, true or false, "
                                   f"got {ka!r}")
        if isinstance(table.get("zenoh_config"), str):  # one item: a json5 file or KEY=VALUE
            table["zenoh_config"] = [table["zenoh_config"]]
        for k, v in table.items():
            want = CONFIG_TYPES.get(k, str)
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                v = table[k] = float(v)
            if (want is int and (isinstance(v, bool) or not isinstance(v, int))) or not isinstance(v, want):
                raise StartupError(f"--config {args.config}: {k} must be {_TYPE_WORDS[want]}, got {v!r}")
        _paths_from(table, Path(args.config).absolute().parent)  # a symlink's neighbours, as given
        merged.update(table)
        table_zc = table.get("zenoh_config") or []
    for k in DEFAULTS:
        v = getattr(args, k, None)
        if v is not None:
            merged[k] = v
    # zenoh items add up: the file's first, the command line's after (applied last, so they win)
    merged["zenoh_config"] = [*table_zc, *(args.zenoh_config or [])]
    return argparse.Namespace(**merged, command=args.command)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "latency-test":
        from hsa_rig.target import latency

        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        cpu = args.lt_cpu if args.lt_cpu is not None else rt.default_cpu()
        rep = latency.run(args.duration, args.interval_us, args.lt_priority, None if cpu == -1 else cpu)
        print(dumps(rep) if args.json else latency.format_report(rep))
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
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, d.request_stop)
    try:
        return d.run()
    except StartupError as exc:
        print(f"hsa-target: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
