"""``hsa-host foxglove``: a rig's telemetry, status and events, live in Foxglove.

A WebSocket server of the Foxglove protocol (the ``foxglove-sdk`` package, of the ``host`` extra)
that republishes what :class:`host.client.RigClient` subscribes to. It is the recording's twin
(host/record.py): the same topics ``/hsa/<rig>/telemetry``, ``/hsa/<rig>/status``,
``/hsa/<rig>/events``, the same JSON messages and jsonschemas (:func:`host.record.channels`: every
telemetry property described with its unit), and the same time stamps: the target's clock,
``wall0 + t`` (:class:`host.record.TargetClock`, ``wall0`` = ``status.wall - status.t``). So the
layout in configs/foxglove/ shows a live rig and a recording alike.

- Listens on 127.0.0.1 unless ``--host`` says otherwise (the telemetry is not authenticated).
- It is a viewer: its zenoh session holds no operator token, so it never keeps a rig ARMED on its
  own (``hsa-host monitor`` or ``run`` are operator sessions).
- A target that restarts re-anchors the clock: its first samples (seq back, or any discontinuity
  after the target went away) are held until its first status (``t`` back, or ``wall - t`` more
  than :data:`REANCHOR_S` away), then sent with the new anchor, so no sample is stamped with the
  old target's clock. One target keeps one anchor, as a recording does.
- A lost target or a telemetry stall of more than :data:`STALE_S` is shown in Foxglove as a server
  status (and said on stderr), cleared when data flows.
- Only channels a Foxglove client subscribes to are encoded: an idle bridge costs little CPU.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hsa_rig.host import extras
from hsa_rig.host.client import RigClient
from hsa_rig.host.record import TargetClock, channels, clean, telemetry_columns, telemetry_row
from hsa_rig.protocol.strictjson import dumps

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
REANCHOR_S = 1.0  # s: after a seq discontinuity, a jump of wall - t beyond this is a new target
STALE_S = 0.5  # s without telemetry: said in Foxglove as a warning
PENDING_MAX = 5000  # samples of a new target held at most while its first status is awaited
BACKLOG = 10_000  # messages queued per client (~10 s of telemetry) before the oldest are dropped
LAYOUT = ("foxglove", "hsa-rig.json")  # under the configs directory


def layout_path() -> Path:
    """The shipped Foxglove layout (configs/foxglove/hsa-rig.json), for the default rig's topics."""
    from hsa_rig.drivers.config import CONFIG_DIR

    return Path(CONFIG_DIR).joinpath(*LAYOUT)


class Bridge:
    """One Foxglove WebSocket server fed by one :class:`RigClient`. Use as a context manager (or
    :meth:`close`). ``port`` 0 picks a free one (:attr:`port` says which)."""

    def __init__(self, client: RigClient, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 log: Callable[[str], None] | None = None) -> None:
        extras.require("foxglove", "foxglove (the live Foxglove bridge)")
        import foxglove

        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"--port {port!r}: use 0..65535 (0: any free port)")
        self._fg = foxglove
        self.client = client
        self.rig = client.rig
        self._say = log or (lambda text: print(f"hsa-host: foxglove: {text}", file=sys.stderr, flush=True))
        st = client.status()
        self.clock = TargetClock(float(st["wall"]) - float(st["t"]))
        self._last_status_t = float(st["t"])
        self.samples = 0  # telemetry samples received
        self.sent = 0  # telemetry messages handed to the server (only while a client subscribes)
        self.lost = 0
        self.gaps = 0
        self.restarts = 0
        self.dropped = 0  # samples of a new target dropped while waiting for its clock
        self._stale = False  # a new target's samples are held (_pending) until its status
        self._suspect = False  # the target went away: a discontinuity is a new target
        self._pending: list[tuple[int, list]] = []
        self._pending_n = 0
        self.last_seq: int | None = None
        self.last_rx = time.monotonic()
        self._alive = True
        self._lock = threading.Lock()
        self.ctx = foxglove.Context()
        self.channels = {kind: foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                context=self.ctx)
                         for kind, topic, schema in channels(self.rig)}
        try:
            self.server = foxglove.start_server(name=f"hsa-rig {self.rig} ({client.connect})", host=host,
                                                port=port, context=self.ctx, message_backlog_size=BACKLOG)
        except RuntimeError as exc:  # FoxgloveError: bind failures and the like
            detail = str(exc).removeprefix("FoxgloveError: ")
            raise OSError(f"cannot listen on {host}:{port}: {detail}"
                          + (" (give another --port)" if "in use" in detail else "")) from None
        self.host = host
        self.port = int(self.server.port)
        self._status_shown: set[str] = set()
        self._subs = [client.subscribe_telemetry(self._on_telemetry),
                      client.subscribe_status(self._on_status), client.subscribe_events(self._on_event),
                      client.subscribe_alive(self._on_alive)]
        self.channels["status"].log(dumps(clean(st), compact=True, clean=False).encode(),
                                    log_time=self.clock.message_ns(st))

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def topics(self) -> list[str]:
        return [ch.topic() for ch in self.channels.values()]

    # --- zenoh callbacks (zenoh threads) ---------------------------------------------------------

    def _on_telemetry(self, b: Any) -> None:
        n, cols = telemetry_columns({"n": b.n, "fields": b.fields})
        if not n:
            return
        with self._lock:  # one order for the samples, whichever zenoh thread delivers them
            self.last_rx = time.monotonic()
            first = int(cols[0][0])
            if self.last_seq is not None and first != self.last_seq + 1:
                self.gaps += 1
                if first <= self.last_seq or self._suspect:  # a new target: its t starts again
                    self._stale, self._suspect = True, False
                else:
                    self.lost += first - self.last_seq - 1
            self.last_seq = int(cols[0][-1])
            self.samples += n
            if self._stale:  # held until a status gives the new target's clock (_on_status)
                self._pending.append((n, cols))
                self._pending_n += n
                while self._pending_n > PENDING_MAX:
                    self._pending_n -= self._pending[0][0]
                    self.dropped += self._pending.pop(0)[0]
                return
            self._emit(n, cols)

    def _emit(self, n: int, cols: list) -> None:
        ch = self.channels["telemetry"]
        if not ch.has_sinks():
            return
        clock = self.clock
        for i in range(n):
            row = telemetry_row(cols, i)
            ch.log(dumps(row, compact=True, clean=False).encode(), log_time=clock.ns(row["t"]))
        self.sent += n

    def _on_status(self, st: dict) -> None:
        t, wall = st.get("t"), st.get("wall")
        if isinstance(t, int | float) and isinstance(wall, int | float) and math.isfinite(t) \
                and math.isfinite(wall):
            with self._lock:
                wall0 = float(wall) - float(t)
                # a new target: t went back, or held samples and a start time REANCHOR_S away (wall - t
                # of one target drifts by the cycles it missed: no reason to move its samples)
                moved = abs(wall0 - self.clock.wall0) > REANCHOR_S
                if float(t) < self._last_status_t or (self._stale and moved):
                    self.clock = TargetClock(wall0)
                    self.restarts += 1
                    self._say(f"the target's clock restarted (t {self._last_status_t:.3f} s -> {t:.3f} s): "
                              "time stamps re-anchored")
                self._last_status_t = float(t)
                if self._stale:
                    self._stale = False
                    for batch in self._pending:
                        self._emit(*batch)
                    self._pending, self._pending_n = [], 0
        self.channels["status"].log(dumps(clean(st), compact=True, clean=False).encode(),
                                    log_time=self.clock.message_ns(st))

    def _on_event(self, ev: dict) -> None:
        self.channels["events"].log(dumps(clean(ev), compact=True, clean=False).encode(),
                                    log_time=self.clock.message_ns(ev))

    def _on_alive(self, up: bool) -> None:
        self._alive = up
        if not up:
            with self._lock:
                self._suspect = True  # the next seq discontinuity is a new target, not a loss
        if up:
            self._clear("target")
            self._say(f"target {self.client.where()} is back")
        else:
            self._show("target", f"target {self.client.where()} went away (liveliness token lost): "
                                 "no live data until it comes back", self._fg.StatusLevel.Error)

    # --- server status (what Foxglove shows in its problems list) --------------------------------

    def _show(self, key: str, text: str, level: Any) -> None:
        if key not in self._status_shown:
            self._status_shown.add(key)
            self._say(text)
            self.server.publish_status(text, level, id=f"hsa-{key}")

    def _clear(self, key: str) -> None:
        if key in self._status_shown:
            self._status_shown.discard(key)
            self.server.remove_status([f"hsa-{key}"])

    def check(self) -> None:
        """Call periodically: say a telemetry stall, clear it when data flows again."""
        idle = time.monotonic() - self.last_rx
        if idle > STALE_S and self._alive:
            self._show("stale", f"no telemetry from {self.client.where()} for more than {STALE_S:g} s",
                       self._fg.StatusLevel.Warning)
        elif idle <= STALE_S and "stale" in self._status_shown:
            self._clear("stale")
            self._say("telemetry flows again")

    def summary(self) -> str:
        return (f"{self.samples} samples received, {self.sent} sent to Foxglove clients, {self.lost} lost in "
                f"{self.gaps} gap(s)" + (f", {self.restarts} target restart(s)" if self.restarts else "")
                + (f", {self.dropped} dropped waiting for a new target's clock" if self.dropped else ""))

    def close(self) -> None:
        for s in self._subs:
            s.close()
        self._subs = []
        self.server.stop()

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run(client: RigClient, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
        duration: float | None = None) -> str:
    """Serve until SIGINT/SIGTERM (or ``duration`` s); print the ready lines on stdout first.
    Returns the summary line."""
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Bridge(client, host, port) as br:
            print(f"foxglove: serving rig {br.rig!r} ({client.connect}) on {br.url}", flush=True)
            print(f"foxglove: topics {', '.join(br.topics())}", flush=True)
            print(f"foxglove: in Foxglove, Open connection > Foxglove WebSocket > {br.url}; "
                  f"layout {layout_path()} (Ctrl-C ends)", flush=True)
            if host not in ("127.0.0.1", "localhost", "::1"):
                br._say(f"listening on {host}: anyone who reaches it can read this rig's telemetry")
            t_end = None if duration is None else time.monotonic() + duration
            while not stop.wait(0.1):
                br.check()
                if t_end is not None and time.monotonic() >= t_end:
                    break
            return br.summary()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def cmd_foxglove(args: argparse.Namespace) -> int:
    extras.require("foxglove", "foxglove (the live Foxglove bridge)")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration {args.duration:g}: must be a positive, finite number of seconds")
    if not 0 <= args.port <= 65535:  # refused before connecting (Bridge checks it too)
        raise ValueError(f"--port {args.port}: use 0..65535 (0: any free port)")
    with RigClient(args.connect, rig=args.rig_id, timeout=args.timeout, mode=args.zenoh_mode,
                   operator=False, zenoh_config=args.zenoh_config or (), security=args.security,
                   identity=args.identity) as c:
        summary = run(c, host=args.host, port=args.port, duration=args.duration)
    print(f"foxglove: stopped; {summary}", flush=True)
    return 0


def register(add: Callable[..., argparse.ArgumentParser]) -> None:
    """Add the ``foxglove`` command through host/cli.py's ``add`` helper."""
    p = add("foxglove", cmd_foxglove, "serve the rig's telemetry, status and events live to Foxglove "
                                      "(WebSocket; same topics and schemas as the recordings)",
            json_flag=False)
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"WebSocket port (default {DEFAULT_PORT}; "
                                                                   "0: any free port, printed)")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"address to listen on (default {DEFAULT_HOST})")
    # as the global options, accepted after the command too (SUPPRESS: the global value stays unless given)
    p.add_argument("--connect", default=argparse.SUPPRESS, metavar="ENDPOINT",
                   help="zenoh endpoint of the target (as the global --connect)")
    p.add_argument("--rig", dest="rig_id", default=argparse.SUPPRESS, metavar="ID",
                   help="rig id (as the global --rig)")
    p.add_argument("--duration", type=float, metavar="S", help="end after S seconds (default: Ctrl-C)")
