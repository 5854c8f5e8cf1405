"""``hsa-host monitor``: a live terminal view of a rig (rich), from its telemetry and status.

Shows the main signals of the newest sample (x_d, y, e, u, p_L, p_s; mm/MPa for the reader, as
labelled), the error's peak over the last second, state and fault, controller and gains version,
the loop timing the target reports (lateness and task execution time percentiles, overruns) and what
the host sees (batches, samples per second, samples lost = gaps in ``seq``).

It says what it does not know instead of showing old numbers as if they were new:

- no telemetry for :data:`STALE_S` s: the values are marked STALE with the age of the last sample
  (samples/s is counted over the last second of wall time, so it falls to 0);
- the target's ``alive`` liveliness token gone (protocol/keys.py ``alive``): TARGET LOST, and no
  values at all, until a target serves the rig again;
- a new target session (the token reappears, or ``seq`` starts again below the last one seen):
  counters, the error peak and the last values are cleared, and the view counts sessions.

Where the output is not a terminal (a pipe, a file: ``hsa-host monitor > monitor.log &``) it prints
one line per second instead of a live table (:func:`line`), so it never paints over a shell.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections import deque
from typing import IO, Any

from hsa_rig.host.client import RigClient, Subscription
from hsa_rig.protocol import keys
from hsa_rig.protocol.fields import state_name

STALE_S = 0.5  # telemetry older than this is shown as stale (issue 12: 0.5 s)
STATUS_STALE_S = 1.5  # the status is published at ~5 Hz: older than this it is stale
_STATE_STYLE = {"IDLE": "cyan", "ARMED": "yellow", "RUNNING": "green", "FAULT": "bold red"}


class View:
    """What the monitor knows, fed by the zenoh callbacks (any thread), read by :meth:`snapshot`.

    ``clock`` is the time source (time.monotonic; a test may pass its own)."""

    def __init__(self, clock=time.monotonic) -> None:
        self.clock = clock
        self.lock = threading.Lock()
        self.alive: bool | None = None  # None: no liveliness news yet
        self.lost_at: float | None = None  # clock time the alive token went
        self.sessions = 0  # target sessions seen (the first one counts when data or its token arrives)
        self.events: deque[str] = deque(maxlen=5)
        self._clear()

    def _clear(self) -> None:
        self.last: dict[str, Any] | None = None
        self.last_rx: float | None = None
        self.status: dict[str, Any] | None = None
        self.status_rx: float | None = None
        self.samples = 0
        self.batches = 0
        self.lost = 0
        self.last_seq: int | None = None
        self.recent: deque[tuple[float, int]] = deque()  # (rx time, n)
        self.err: deque[tuple[float, float]] = deque(maxlen=4000)  # (t, |e|)

    def _new_session(self, why: str) -> None:
        """A target session began: forget everything the previous one left (lock held)."""
        had = self.sessions > 0
        self.sessions += 1
        self._clear()
        if had:
            self.events.append(f"new target session ({why}): counters and max |e| cleared")

    def on_tel(self, b) -> None:
        f = b.fields
        now = self.clock()
        with self.lock:
            if self.sessions == 0:
                self._new_session("first telemetry")
            elif self.last_seq is not None and b.seq0 < self.last_seq:
                self._new_session(f"seq restarted at {b.seq0} after {self.last_seq}")
            if self.alive is False:  # data without the token: it is back, whatever the token says
                self.alive, self.lost_at = True, None
            if self.last_seq is not None and b.seq0 > self.last_seq + 1:
                self.lost += b.seq0 - self.last_seq - 1
            self.last_seq = b.seq0 + b.n - 1
            self.samples += b.n
            self.batches += 1
            self.last_rx = now
            self.recent.append((now, b.n))
            for t, e in zip(f["t"], f["e"], strict=True):
                if math.isfinite(e):
                    self.err.append((t, abs(e)))
            self.last = {k: v[-1] for k, v in f.items()}

    def on_status(self, s: dict) -> None:
        with self.lock:
            self.status, self.status_rx = s, self.clock()

    def on_event(self, e: dict) -> None:
        with self.lock:
            self.events.append(f"t={e.get('t', 0):9.3f}  {e.get('kind')}: {e.get('text')}")

    def on_alive(self, up: bool) -> None:
        now = self.clock()
        with self.lock:
            if up and self.alive is not True:
                if self.alive is False or self.sessions == 0:
                    self._new_session("target token reappeared" if self.alive is False else "target token")
                self.alive, self.lost_at = True, None
            elif not up and self.alive is not False:
                self.alive, self.lost_at = False, now
                self.events.append(f"target lost: its alive token went after {self.samples} samples")

    def snapshot(self) -> dict[str, Any]:
        """A consistent copy of what to show now: ``age`` (s since the last sample, None if none),
        ``stale``, ``lost`` (token gone), ``lost_s``, ``rate`` (samples in the last second of wall
        time), ``e_peak`` (max |e| over the last second of target time, m), the counters."""
        now = self.clock()
        with self.lock:
            while self.recent and now - self.recent[0][0] > 1.0:
                self.recent.popleft()
            last = self.last
            t_now = last["t"] if last else 0.0
            age = None if self.last_rx is None else now - self.last_rx
            st_age = None if self.status_rx is None else now - self.status_rx
            return {
                "last": last, "status": self.status, "age": age,
                "stale": age is None or age > STALE_S,
                "status_stale": st_age is None or st_age > STATUS_STALE_S, "status_age": st_age,
                "lost": self.alive is False,
                "lost_s": None if self.lost_at is None else now - self.lost_at,
                "rate": sum(n for _, n in self.recent),
                "e_peak": max((a for t, a in self.err if t > t_now - 1.0), default=math.nan),
                "events": list(self.events), "samples": self.samples, "lost_samples": self.lost,
                "batches": self.batches, "sessions": self.sessions,
            }


def _num(v: Any, scale: float = 1.0, spec: str = "10.3f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return f"{'-':>10}"
    return format(v * scale, spec)


def _n(v: Any, scale: float = 1.0, spec: str = ".3f") -> str:
    return _num(v, scale, spec).strip()


def _ago(s: float | None) -> str:
    return "never" if s is None else f"{s:.1f} s ago"


def line(snap: dict[str, Any], where: str) -> str:
    """One line of the line output (a pipe or a file): the newest sample, or why there is none."""
    head = f"{time.strftime('%H:%M:%S')} {where}"
    counts = (f"samples/s {snap['rate']}  samples {snap['samples']}  lost {snap['lost_samples']}  "
              f"session {snap['sessions']}")
    if snap["lost"]:
        return (f"{head}: TARGET LOST (alive token gone {_ago(snap['lost_s'])}; last sample "
                f"{_ago(snap['age'])})  {counts}")
    last = snap["last"]
    if last is None:
        return f"{head}: waiting for telemetry  {counts}"
    stale = f"  STALE: last sample {_ago(snap['age'])}" if snap["stale"] else ""
    st = snap["status"] or {}
    state = state_name(last["state"])
    said = f"{st.get('state')}" + (f" {st.get('fault')}" if st.get("fault") else "")
    status = f" (status: {said})" if st and said != state else ""
    return (f"{head}: {state}{status} t {last['t']:.3f} s"
            f"  x_d {_n(last['x_d'], 1e3, '.3f')} mm  y {_n(last['y'], 1e3, '.3f')} mm"
            f"  e {_n(last['e'], 1e3, '.4f')} mm  max|e| 1 s {_n(snap['e_peak'], 1e3, '.4f')} mm"
            f"  u {_n(last['u'], 1.0, '.3f')} V  p_L {_n(last['p_L'], 1e-6, '.2f')} MPa"
            f"  p_s {_n(last['p_s'], 1e-6, '.2f')} MPa  lateness {_n(last['lateness_us'], 1.0, '.0f')} us"
            f"  {counts}{stale}")


def render(snap: dict[str, Any], where: str):
    """The live view (rich renderables) of one :meth:`View.snapshot`."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    last, st = snap["last"], snap["status"]
    parts: list[Any] = []
    if snap["lost"]:
        parts.append(Text(f"TARGET LOST: {where}: its alive token went {_ago(snap['lost_s'])}; last sample "
                          f"{_ago(snap['age'])}. Waiting for a target to serve the rig again (Ctrl-C "
                          "ends).", style="bold red"))
    else:
        if last is not None and snap["stale"]:
            parts.append(Text(f"STALE: last sample {_ago(snap['age'])} (no telemetry for more than "
                              f"{STALE_S:g} s); the values below are that sample's", style="bold yellow"))
        sig = Table(title=f"hsa-host monitor: {where}", expand=False, style="dim" if snap["stale"] else "")
        sig.add_column("signal")
        sig.add_column("value", justify="right")
        sig.add_column("unit")
        if last:
            state = state_name(last["state"])
            sig.add_row("state", Text(state, style=_STATE_STYLE.get(state, "")), "")
            sig.add_row("seq", str(int(last["seq"])), "")
            sig.add_row("t", _num(last["t"]), "s")
            sig.add_row("x_d", _num(last["x_d"], 1e3), "mm")
            sig.add_row("y", _num(last["y"], 1e3), "mm")
            sig.add_row("e = x_d - y", _num(last["e"], 1e3, "10.4f"), "mm")
            sig.add_row("max |e| last 1 s", _num(snap["e_peak"], 1e3, "10.4f"), "mm")
            sig.add_row("u", _num(last["u"], 1.0, "10.4f"), "V")
            sig.add_row("p_L", _num(last["p_L"], 1e-6), "MPa")
            sig.add_row("p_s", _num(last["p_s"], 1e-6), "MPa")
            sig.add_row("alpha", _num(last["alpha"]), "")
            sig.add_row("gains_version", str(int(last["gains_version"])), "")
            sig.add_row("lateness (this sample)", _num(last["lateness_us"], 1.0, "10.1f"), "us")
            sig.add_row("TET (previous cycle)", _num(last["tet_us"], 1.0, "10.1f"), "us")
        else:
            sig.add_row("telemetry", "waiting...", "")
        parts.append(sig)

    loop = Table(title="loop (target) / link (host)")
    loop.add_column("item")
    loop.add_column("value", justify="right")
    if st and not snap["lost"]:
        lp = st.get("loop", {})
        lat, tet = lp.get("lateness_us", {}), lp.get("tet_us", {})
        if snap["status_stale"]:
            loop.add_row("status", Text(f"STALE: received {_ago(snap['status_age'])}", style="bold yellow"))
        loop.add_row("state / fault", f"{st.get('state')} / {st.get('fault') or '-'}")
        if st.get("fault_detail"):
            loop.add_row("fault detail", str(st.get("fault_detail"))[:60])
        loop.add_row("controller", f"{st.get('controller')} (v{st.get('gains_version')})")
        tr = st.get("trajectory") or {}
        if tr:
            loop.add_row("trajectory", f"{tr.get('name')} {100 * (tr.get('progress') or 0):5.1f} %")
        for name, d in (("lateness us", lat), ("TET us", tet)):
            loop.add_row(f"{name} p50/p99/p99.9/max",
                         "/".join(_num(d.get(k), 1.0, ".0f").strip() for k in ("p50", "p99", "p999", "max")))
        loop.add_row("cycles / overruns / missed",
                     f"{lp.get('cycles')} / {lp.get('overruns')} / {lp.get('missed')}")
        loop.add_row("operators", str(st.get("operators")))
        ids = st.get("operator_identities") or {}
        present = ", ".join(f"{k} ({len(v)})" for k, v in sorted(ids.items())) or "none"
        loop.add_row("control", f"{st.get('control') or 'nobody'}; present: {present}")
    else:
        loop.add_row("status", "target lost" if snap["lost"] else "waiting...")
    loop.add_row("samples/s received", str(snap["rate"]))
    loop.add_row("batches / samples", f"{snap['batches']} / {snap['samples']}")
    loop.add_row("samples lost (seq gaps)",
                 Text(str(snap["lost_samples"]), style="bold red" if snap["lost_samples"] else ""))
    loop.add_row("target sessions seen", str(snap["sessions"]))
    parts.append(loop)
    if snap["events"]:
        parts.append(Text("\n".join(snap["events"])))
    return Group(*parts)


def in_background(stream: IO) -> bool:
    """True if ``stream`` is this process's terminal and the process is not in its foreground
    process group (started with ``&``): a live view would then draw over the shell's prompt."""
    try:
        fd = stream.fileno()
        return os.isatty(fd) and os.tcgetpgrp(fd) != os.getpgrp()
    except (OSError, ValueError, AttributeError):  # not our controlling terminal, or no descriptor
        return False


def _subscribe_alive(client: RigClient, view: View) -> Subscription:
    """The target's ``alive`` token, its present state included (history), into ``view``."""
    import zenoh

    def cb(sample: zenoh.Sample) -> None:
        view.on_alive(sample.kind == zenoh.SampleKind.PUT)

    return Subscription(client.session.liveliness().declare_subscriber(keys.alive(client.rig), cb,
                                                                       history=True))


def _held(client: RigClient, timeout: float = 2.0) -> None:
    """Wait (at most ``timeout``) until the target lists this session's operator token: from then on
    this monitor holds the rig for its identity's commands given after it (host/cli.py's arm and
    start check it)."""
    with contextlib.suppress(Exception):
        client._await_own_token(timeout)


def monitor(client: RigClient, duration: float | None = None, refresh_hz: float = 10.0,
            console=None, lines: IO | None = None) -> dict[str, Any]:
    """Show the live view until ``duration`` s (or Ctrl-C). Returns what the host saw.

    ``lines``: print one :func:`line` per second to this stream instead of the live view (for a
    stream that is not a terminal); else ``console`` (rich; default stdout) shows the live view."""
    view = View()
    subs = [client.subscribe_telemetry(view.on_tel), client.subscribe_status(view.on_status),
            client.subscribe_events(view.on_event), _subscribe_alive(client, view)]
    with contextlib.suppress(Exception):  # the view starts anyway and says "waiting"
        view.on_status(client.status())
    t0 = time.monotonic()
    where = client.where()
    try:
        if lines is not None:
            _held(client)
            print(f"hsa-host monitor: {where}: one line per second (output is not a terminal); "
                  "Ctrl-C ends", file=lines, flush=True)
            next_t = time.monotonic() + 1.0
            while duration is None or time.monotonic() - t0 < duration:
                time.sleep(0.05)
                if time.monotonic() >= next_t:
                    print(line(view.snapshot(), where), file=lines, flush=True)
                    next_t += 1.0
        else:
            from rich.console import Console
            from rich.live import Live

            console = console or Console()
            with Live(render(view.snapshot(), where), console=console, refresh_per_second=refresh_hz,
                      transient=False) as live:
                while duration is None or time.monotonic() - t0 < duration:
                    time.sleep(1.0 / refresh_hz)
                    live.update(render(view.snapshot(), where))
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.close()
    snap = view.snapshot()
    return {"samples": snap["samples"], "batches": snap["batches"], "lost": snap["lost_samples"],
            "state": snap["status"].get("state") if snap["status"] else None,
            "sessions": snap["sessions"], "target_lost": snap["lost"],
            "last_sample_age_s": None if snap["age"] is None else round(snap["age"], 3),
            "wall_s": round(time.monotonic() - t0, 3)}
