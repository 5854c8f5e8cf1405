#!/usr/bin/env python3
"""Telemetry delivery from a real hsa-target to a subscriber process: samples lost and
sample-to-subscriber latency, plus the ``gains set`` command round trip.

Latency of a sample = subscriber receive time - the target's CLOCK_MONOTONIC time at which that
sample's cycle started (the batch's optional ``t_mono`` column; same machine, same clock). Every
sample counts, not only a batch's newest, so the figure includes the wait for the batch (<= 10 ms).
Lost = gaps in ``seq`` between the first and the last sample received.

Two modes:

    .venv/bin/python bench/bench_latency.py [--duration 600] [--commands 500] [--json OUT]
        starts hsa-target (sim, ASTSMC tracking an endless 40 mm / 5 Hz sine), a subscriber process,
        sends the commands midway, prints the figures. Goals (issues 3 and 8): 0 lost over 10
        minutes, latency p99 < 20 ms, gains-set p99 < 3 ms.
    .venv/bin/python bench/bench_latency.py --subscribe ENDPOINT RIG OUT.json [--raw OUT.npz]
        the subscriber process alone (used by bench_loop.py): runs until SIGINT/SIGTERM, then writes
        its summary JSON (also the per-sample lateness/TET percentiles over everything received) and,
        with ``--raw``, every sample's ``seq``, ``t_mono``, ``lateness_us``, ``tet_us`` and ``state``
        (numpy .npz), so that a caller can take the figures over an exact window of time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent

from hsa_rig import protocol as P  # noqa: E402
from hsa_rig.protocol import keys  # noqa: E402

ENDLESS = {"type": "sine", "amplitude": "40 mm", "frequency": 5.0, "duration": "inf", "fade_in": "0.25 s"}


def pcts(x, qs=(50, 99, 99.9)) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"n": 0}
    p = np.percentile(a, qs)
    out = {"n": int(a.size)}
    for q, v in zip(qs, p, strict=True):
        out[f"p{str(q).replace('.', '')}"] = float(v)
    out["max"] = float(a.max())
    return out


def zenoh_session(endpoint: str):
    import zenoh
    from hsa_rig.protocol.session import session_config

    return zenoh.open(session_config(connect=endpoint))


def reply_of(r) -> dict:
    """The target's ok reply map from a zenoh reply; ProtocolError with the target's code for its
    error replies. zenoh's own error reply (``b"Timeout"`` when no answer came in time: not a msgpack
    map, so never the target's) raises TimeoutError instead of passing for a ``bad_payload``."""
    if r.ok is not None:
        return P.parse_reply(r.ok.payload.to_bytes())
    body = r.err.payload.to_bytes()
    try:
        P.decode(body)
    except P.ProtocolError:
        raise TimeoutError(f"no reply (zenoh: {body[:80].decode(errors='replace')})") from None
    return P.parse_reply(body, is_error=True)


def stop_flag_on_signals() -> list[bool]:
    """A flag that SIGINT/SIGTERM set. A plain list item, not a threading.Event: Event.set() takes a
    lock, and a second signal arriving while the handler is inside set() deadlocked a subscriber
    (its stack: set -> handler -> set, waiting on the lock the first set holds)."""
    flag = [False]

    def on(*_: object) -> None:
        flag[0] = True

    signal.signal(signal.SIGINT, on)
    signal.signal(signal.SIGTERM, on)
    return flag


def dump_stacks_on_sigusr1(path: Path):
    """SIGUSR1 writes every thread's Python stack to ``path`` (faulthandler: C level, works while a
    thread holds the GIL), so a helper process that hangs can say where. Returns the open file."""
    import faulthandler

    f = open(path, "w")  # noqa: SIM115 - the caller closes it at its end
    faulthandler.register(signal.SIGUSR1, file=f, all_threads=True)
    return f


def kill_with_stacks(p: subprocess.Popen, stacks: Path) -> str:
    """Ask a hung helper for its stacks (SIGUSR1), then SIGKILL it; the stacks' text ("" if none)."""
    with contextlib.suppress(ProcessLookupError):
        p.send_signal(signal.SIGUSR1)
    time.sleep(1.0)
    p.kill()
    p.wait(5)
    return stacks.read_text(errors="replace")[-6000:] if stacks.exists() else ""


# --- subscriber process --------------------------------------------------------------------------


def fmt(d: dict, key: str, spec: str = ".2f") -> str:
    """``d[key]`` formatted, or "-" when the figure is absent (no samples, tool missing)."""
    v = d.get(key) if isinstance(d, dict) else None
    return "-" if v is None else format(v, spec)


def subscribe(endpoint: str, rig: str, out: str, raw: str | None = None) -> int:
    stop = stop_flag_on_signals()
    stacks = dump_stacks_on_sigusr1(Path(f"{out}.stacks"))
    lock = threading.Lock()
    seq0s, ns, lat_ms, late_us, tet_us, states, seqs, tmono = [], [], [], [], [], [], [], []
    bad = [0]
    closing = [False]

    def on(sample) -> None:
        now = time.monotonic()
        try:
            b = P.decode_telemetry(sample.payload.to_bytes())
            tm = P.decode(sample.payload.to_bytes()).get("t_mono")
        except P.ProtocolError:
            bad[0] += 1
            return
        with lock:
            if closing[0]:
                return
            seq0s.append(b.seq0)
            ns.append(b.n)
            if tm:
                lat_ms.extend((now - t) * 1e3 for t in tm if math.isfinite(t))
            tmono.extend(tm if tm and len(tm) == b.n else [math.nan] * b.n)
            seqs.extend(range(b.seq0, b.seq0 + b.n))
            late_us.extend(b.fields["lateness_us"])
            tet_us.extend(b.fields["tet_us"])
            states.extend(b.fields["state"])

    s = zenoh_session(endpoint)
    sub = s.declare_subscriber(keys.telemetry(rig), on)
    print("subscribed", flush=True)
    while not stop[0]:
        time.sleep(0.1)
    with lock:  # callbacks after this note nothing; the summary is written before zenoh closes
        closing[0] = True
        received = int(sum(ns))
        if seq0s:
            first, last = seq0s[0], seq0s[-1] + ns[-1] - 1
            gaps = sum(max(0, seq0s[i + 1] - (seq0s[i] + ns[i])) for i in range(len(seq0s) - 1))
            out_of_order = sum(1 for i in range(len(seq0s) - 1) if seq0s[i + 1] < seq0s[i] + ns[i])
        else:
            first = last = -1
            gaps = out_of_order = 0
        late = np.asarray(late_us)
        summary = {
            "batches": len(seq0s), "received": received, "first_seq": first, "last_seq": last,
            "lost": int(gaps), "out_of_order": out_of_order, "undecodable": bad[0],
            "latency_ms": pcts(lat_ms), "lateness_us": pcts(late_us), "tet_us": pcts(tet_us),
            "late_over_1ms": int((late > 1000.0).sum()),
            "running_samples": int(sum(1 for x in states if x == 2)),
        }
    if raw:
        with open(raw, "wb") as f:
            np.savez(f, seq=np.asarray(seqs, dtype=np.int64), t_mono=np.asarray(tmono, dtype=float),
                     lateness_us=late,
                     tet_us=np.asarray(tet_us, dtype=float), state=np.asarray(states, dtype=np.int8))
    tmp = Path(f"{out}.part")
    tmp.write_text(json.dumps(summary))
    tmp.replace(out)  # complete or absent, even if closing zenoh below hangs
    sub.undeclare()
    s.close()
    stacks.close()
    return 0


# --- helpers shared with bench_loop.py -----------------------------------------------------------


def Target(args: list[str], log: Path):  # noqa: N802 - kept as the name bench_loop.py imports
    """hsa-target on a free loopback port with a unique rig id (host/launch.py, as the tests)."""
    from hsa_rig.host.launch import start_target

    return start_target(args, rig=f"bench{uuid.uuid4().hex[:8]}", log_path=log)


class Operator:
    """A raw protocol client holding an operator token."""

    def __init__(self, endpoint: str, rig: str) -> None:
        self.s = zenoh_session(endpoint)
        self.rig = rig
        self.token = self.s.liveliness().declare_token(keys.operator(rig, f"bench{os.getpid()}"))
        t_end = time.monotonic() + 5
        while self.q("status")["operators"] < 1 and time.monotonic() < t_end:
            time.sleep(0.02)

    def q(self, verb: str, timeout: float = 5.0, **args) -> dict:
        body = P.make_request(verb, **args)
        for r in self.s.get(keys.cmd(self.rig, verb), payload=body, timeout=timeout):
            try:
                return reply_of(r)
            except TimeoutError as exc:
                raise TimeoutError(f"{verb}: {exc}") from None
        raise TimeoutError(f"{verb}: no reply (no queryable answered)")

    def start_tracking(self) -> None:
        self.q("trajectory", spec=ENDLESS)
        self.q("arm")
        self.q("start")

    def gains_round_trips(self, n: int) -> dict:
        g = self.q("gains")["gains"]
        name = "k1" if "k1" in g else next(iter(g))
        base = g[name]
        rtt_ms, seqs = [], []
        for i in range(n):
            val = base * (1.0 + (0.01 if i % 2 == 0 else 0.0))
            t0 = time.perf_counter()
            r = self.q("gains", gains={name: val})
            rtt_ms.append((time.perf_counter() - t0) * 1e3)
            seqs.append(r["applied_at_seq"])
        self.q("gains", gains={name: base})
        return {"gain": name, **pcts(rtt_ms), "monotonic_seq": all(b >= a for a, b in zip(seqs, seqs[1:],
                                                                                              strict=False))}

    def close(self) -> None:
        self.token.undeclare()
        self.s.close()


def start_subscriber(endpoint: str, rig: str, out: Path, raw: Path | None = None) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--subscribe", endpoint, rig,
                          str(out), *(["--raw", str(raw)] if raw else [])], stdout=subprocess.PIPE, cwd=REPO)
    assert p.stdout.readline().strip() == b"subscribed"
    return p


def stop_subscriber(p: subprocess.Popen, out: Path, timeout: float = 30.0) -> dict:
    """SIGINT, then its summary. A subscriber that has written its summary but hangs closing zenoh is
    killed (the summary counts); one that wrote nothing gives {"error": ...}."""
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        stacks = kill_with_stacks(p, Path(f"{out}.stacks"))
        if not out.exists():
            return {"error": f"the subscriber wrote no summary within {timeout:g} s of SIGINT (killed)",
                    "lost": None, "received": 0, "stacks": stacks}
    if not out.exists():
        return {"error": f"the subscriber exited with {p.returncode} and no summary", "lost": None,
                "received": 0}
    return json.loads(out.read_text())


def loose_rig(tmp: Path) -> Path:
    """The bench rig with an overrun policy that cannot trip (1000 misses in 1000 cycles), so that a
    benchmark measures the loop's timing for its whole duration; the counts are reported."""
    text = (REPO / "configs" / "rig" / "bench.toml").read_text()
    text = text.replace("overrun_max = 50", "overrun_max = 1000")
    p = tmp / "bench-bench.toml"
    p.write_text(text)
    return p


# --- standalone benchmark ------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subscribe", nargs=3, metavar=("ENDPOINT", "RIG", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--raw", metavar="OUT.npz", help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of telemetry (default 600)")
    ap.add_argument("--commands", type=int, default=500, help="gains-set round trips (default 500)")
    ap.add_argument("--priority", type=int, default=80)
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    a = ap.parse_args(argv)
    if a.subscribe:
        return subscribe(*a.subscribe, raw=a.raw)
    import tempfile

    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        tgt = Target(["--rig-config", str(loose_rig(tmp)), "--priority", str(a.priority)], tmp / "target.log")
        try:
            sub = start_subscriber(tgt.endpoint, tgt.rig, tmp / "sub.json")
            op = Operator(tgt.endpoint, tgt.rig)
            op.start_tracking()
            t0 = time.monotonic()
            time.sleep(a.duration / 2)
            rtt = op.gains_round_trips(a.commands)
            time.sleep(max(0.0, a.duration - (time.monotonic() - t0)))
            st = op.q("status")
            # before the operator leaves, which would trip operator_lost; a faulted run is reported
            for verb in {"RUNNING": ("stop", "disarm"), "ARMED": ("disarm",), "FAULT": ("reset",)}.get(
                    st["state"], ()):
                op.q(verb)
            op.close()
            if st["fault"]:
                keep = Path(tempfile.gettempdir()) / f"bench_latency-target-{os.getpid()}.log"
                keep.write_bytes((tmp / "target.log").read_bytes())
                print(f"FAULT {st['fault']}: {st.get('fault_detail', '')} (target log: {keep})", flush=True)
            tel = stop_subscriber(sub, tmp / "sub.json")
        finally:
            rc = tgt.stop()
    res = {"duration_s": a.duration, "telemetry": tel, "gains_set_rtt_ms": rtt, "target_exit": rc,
           "final_state": st["state"], "fault": st["fault"], "fault_detail": st.get("fault_detail", "")}
    lm = tel.get("latency_ms", {})
    print(f"telemetry over {a.duration:g} s: received {tel['received']}, lost {tel['lost']}, "
          f"latency p50 {fmt(lm, 'p50')} ms p99 {fmt(lm, 'p99')} ms max {fmt(lm, 'max')} ms "
          f"(goal: 0 lost, p99 < 20 ms)")
    print(f"gains set round trip (N={rtt['n']}): p50 {fmt(rtt, 'p50')} ms p99 {fmt(rtt, 'p99')} ms "
          f"max {fmt(rtt, 'max')} ms (goal p99 < 3 ms)")
    print(f"target: state {st['state']} fault {st['fault']}, exit {rc} (goal: no fault)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 1 if st["fault"] else 0


if __name__ == "__main__":
    sys.exit(main())
