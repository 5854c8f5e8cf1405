"""``hsa-host monitor``: a live terminal view of a rig (rich), from its telemetry and status.

Shows the main signals of the newest sample (x_d, y, e, u, p_L, p_s; mm/MPa for the reader, as
labelled), the error's peak over the last second, state and fault, controller and gains version,
the loop timing the target reports (lateness and task execution time percentiles, overruns) and what
the host sees (batches, samples per second, samples lost = gaps in ``seq``).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from typing import Any

from hsa_rig.host.client import RigClient
from hsa_rig.protocol.fields import STATE_NAMES
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

_STATE_STYLE = {"IDLE": "cyan", "ARMED": "yellow", "RUNNING": "green", "FAULT": "bold red"}


class _View:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last: dict[str, Any] | None = None
        self.status: dict[str, Any] | None = None
        self.samples = 0
        self.batches = 0
        self.lost = 0
        self.last_seq: int | None = None
        self.recent: deque[tuple[float, int]] = deque()  # (rx time, n)
        self.err: deque[tuple[float, float]] = deque(maxlen=4000)  # (t, |e|)
        self.events: deque[str] = deque(maxlen=5)

    def on_tel(self, b) -> None:
        f = b.fields
        now = time.monotonic()
        with self.lock:
            if self.last_seq is not None and b.seq0 > self.last_seq + 1:
                self.lost += b.seq0 - self.last_seq - 1
            self.last_seq = b.seq0 + b.n - 1
            self.samples += b.n
            self.batches += 1
            self.recent.append((now, b.n))
            while self.recent and now - self.recent[0][0] > 1.0:
                self.recent.popleft()
            for t, e in zip(f["t"], f["e"], strict=True):
                if math.isfinite(e):
                    self.err.append((t, abs(e)))
            self.last = {k: v[-1] for k, v in f.items()}

    def on_status(self, s: dict) -> None:
        with self.lock:
            self.status = s

    def on_event(self, e: dict) -> None:
        with self.lock:
            self.events.append(f"t={e.get('t', 0):9.3f}  {e.get('kind')}: {e.get('text')}")

    def render(self, where: str) -> Group:
        with self.lock:
            last, st = self.last, self.status
            rate = sum(n for _, n in self.recent)
            t_now = last["t"] if last else 0.0
            e_peak = max((a for t, a in self.err if t > t_now - 1.0), default=math.nan)
            events = list(self.events)
            samples, lost, batches = self.samples, self.lost, self.batches

        def fmt(v: Any, scale: float = 1.0, spec: str = "10.3f") -> str:
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                return f"{'-':>10}"
            return format(v * scale, spec)

        sig = Table(title=f"hsa-host monitor: {where}", expand=False)
        sig.add_column("signal")
        sig.add_column("value", justify="right")
        sig.add_column("unit")
        if last:
            state = STATE_NAMES[int(last["state"])] if 0 <= int(last["state"]) < 4 else str(last["state"])
            sig.add_row("state", Text(state, style=_STATE_STYLE.get(state, "")), "")
            sig.add_row("seq", str(int(last["seq"])), "")
            sig.add_row("t", fmt(last["t"]), "s")
            sig.add_row("x_d", fmt(last["x_d"], 1e3), "mm")
            sig.add_row("y", fmt(last["y"], 1e3), "mm")
            sig.add_row("e = x_d - y", fmt(last["e"], 1e3, "10.4f"), "mm")
            sig.add_row("max |e| last 1 s", fmt(e_peak, 1e3, "10.4f"), "mm")
            sig.add_row("u", fmt(last["u"], 1.0, "10.4f"), "V")
            sig.add_row("p_L", fmt(last["p_L"], 1e-6), "MPa")
            sig.add_row("p_s", fmt(last["p_s"], 1e-6), "MPa")
            sig.add_row("alpha", fmt(last["alpha"]), "")
            sig.add_row("gains_version", str(int(last["gains_version"])), "")
            sig.add_row("lateness (this sample)", fmt(last["lateness_us"], 1.0, "10.1f"), "us")
            sig.add_row("TET (previous cycle)", fmt(last["tet_us"], 1.0, "10.1f"), "us")
        else:
            sig.add_row("telemetry", "waiting...", "")

        loop = Table(title="loop (target) / link (host)")
        loop.add_column("item")
        loop.add_column("value", justify="right")
        if st:
            lp = st.get("loop", {})
            lat, tet = lp.get("lateness_us", {}), lp.get("tet_us", {})
            loop.add_row("state / fault", f"{st.get('state')} / {st.get('fault') or '-'}")
            if st.get("fault_detail"):
                loop.add_row("fault detail", str(st.get("fault_detail"))[:60])
            loop.add_row("controller", f"{st.get('controller')} (v{st.get('gains_version')})")
            tr = st.get("trajectory") or {}
            if tr:
                loop.add_row("trajectory", f"{tr.get('name')} {100 * (tr.get('progress') or 0):5.1f} %")
            for name, d in (("lateness us", lat), ("TET us", tet)):
                loop.add_row(f"{name} p50/p99/p99.9/max",
                             "/".join(fmt(d.get(k), 1.0, ".0f").strip()
                                      for k in ("p50", "p99", "p999", "max")))
            loop.add_row("cycles / overruns / missed",
                         f"{lp.get('cycles')} / {lp.get('overruns')} / {lp.get('missed')}")
            loop.add_row("operators", str(st.get("operators")))
            ids = st.get("operator_identities") or {}
            present = ", ".join(f"{k} ({len(v)})" for k, v in sorted(ids.items())) or "none"
            loop.add_row("control", f"{st.get('control') or 'nobody'}; present: {present}")
        else:
            loop.add_row("status", "waiting...")
        loop.add_row("samples/s received", str(rate))
        loop.add_row("batches / samples", f"{batches} / {samples}")
        loop.add_row("samples lost (seq gaps)", Text(str(lost), style="bold red" if lost else ""))
        parts: list[Any] = [sig, loop]
        if events:
            parts.append(Text("\n".join(events)))
        return Group(*parts)


def monitor(client: RigClient, duration: float | None = None, refresh_hz: float = 10.0,
            console: Console | None = None) -> dict[str, Any]:
    """Show the live view until ``duration`` s (or Ctrl-C). Returns what the host saw."""
    view = _View()
    subs = [client.subscribe_telemetry(view.on_tel), client.subscribe_status(view.on_status),
            client.subscribe_events(view.on_event)]
    with contextlib.suppress(Exception):  # the live view starts anyway and says "waiting"
        view.on_status(client.status())
    t0 = time.monotonic()
    console = console or Console()
    try:
        with Live(view.render(client.where()), console=console, refresh_per_second=refresh_hz,
                  transient=False) as live:
            while duration is None or time.monotonic() - t0 < duration:
                time.sleep(1.0 / refresh_hz)
                live.update(view.render(client.where()))
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.close()
    return {"samples": view.samples, "batches": view.batches, "lost": view.lost,
            "state": view.status.get("state") if view.status else None,
            "wall_s": round(time.monotonic() - t0, 3)}
