#!/usr/bin/env python3
"""A slow host beside a recorder and another subscriber, on the publishing path alone (issue 9
point 5): no target, so the figures are zenoh's and protocol/streams.py's, not the target's CPU.

Each round runs four processes (this script with ``--role``): a publisher that declares its stream
exactly as target/daemon.py does (protocol/streams.py: advanced publisher, DROP, cache, heartbeat;
``--block``: the old plain BLOCK publisher) and puts a 1900-byte sample (telemetry batch size)
every 10 ms carrying its seq and CLOCK_MONOTONIC send time; a slow host (plain subscriber whose
callback sleeps 100 ms on zenoh's receive thread, 8 KiB socket receive buffer); after ``--lead`` s
a recorder (protocol/streams.py ``complete=True``) and another plain subscriber, each for
``--window`` s. The publisher has a 16 KiB send buffer so the congestion shows within seconds, as
in tests/integration/test_slow_subscriber.py. Per round it prints the other subscriber's largest
gap and latency (receive - send, same clock), what the recorder and the slow host got, and the
publisher's own largest interval between puts (its lateness: not the path's).

    .venv/bin/python bench/bench_slow_subscriber.py [--rounds 3] [--lead 3] [--window 8] [--block] [--sleep S]
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import time

KEY = "hsa/bench/telemetry"
PERIOD = 0.01
SIZE = 1900
HEAD = struct.Struct("<qd")  # seq, send time (CLOCK_MONOTONIC s)


def _session(endpoint: str, listen: bool, overrides: list[str]):
    import zenoh
    from hsa_rig.protocol.session import session_config

    kw = {"listen": endpoint} if listen else {"connect": endpoint}
    return zenoh.open(session_config(overrides=overrides, **kw))


def publish(endpoint: str, secs: float, block: bool) -> dict:
    import zenoh
    from hsa_rig.protocol import streams

    s = _session(endpoint, True, ["transport/link/tcp/so_sndbuf=16384"])
    if block:
        pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    else:
        pub = streams.declare_publisher(s, KEY, cache=streams.TELEMETRY_CACHE)
    time.sleep(1.0)  # the slow host connects
    pad = b"x" * (SIZE - HEAD.size)
    seq, t0, worst, last = 0, time.monotonic(), 0.0, None
    nxt = t0
    while time.monotonic() - t0 < secs:
        nxt += PERIOD
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        now = time.monotonic()
        worst = max(worst, now - last) if last is not None else 0.0
        last = now
        pub.put(HEAD.pack(seq, now) + pad)
        seq += 1
    time.sleep(1.0)
    s.close()
    return {"sent": seq, "worst_put_interval_ms": worst * 1e3}


def subscribe(endpoint: str, role: str, secs: float, sleep_s: float = 0.1) -> dict:
    import zenoh
    from hsa_rig.protocol import streams

    s = _session(endpoint, False, ["transport/link/tcp/so_rcvbuf=8192"] if role == "slow" else [])
    got: list[tuple[float, int, float, bool]] = []

    def on(sample) -> None:
        seq, sent = HEAD.unpack_from(sample.payload.to_bytes())
        got.append((time.monotonic(), seq, sent, streams.is_recovered(sample)))
        if role == "slow":
            time.sleep(sleep_s)

    if role == "slow":
        sub = s.declare_subscriber(KEY, zenoh.handlers.Callback(on, None, indirect=False))
    else:
        sub = streams.subscribe(s, KEY, on, complete=role == "recorder")
    time.sleep(secs)
    rows = list(got)
    del sub
    seqs = [r[1] for r in rows]
    gaps = [b[0] - a[0] for a, b in zip(rows, rows[1:], strict=False)]
    out = {"role": role, "n": len(rows), "lost": (seqs[-1] - seqs[0] + 1 - len(set(seqs))) if seqs else None,
           "in_order": seqs == sorted(seqs), "recovered": sum(r[3] for r in rows),
           "max_gap_ms": max(gaps) * 1e3 if gaps else None,
           "max_latency_ms": max(r[0] - r[2] for r in rows) * 1e3 if rows else None}
    print(json.dumps(out), flush=True)
    import os

    os._exit(0)  # a slow callback may still sleep on zenoh's thread: no orderly close


def one_round(port: int, lead: float, window: float, block: bool, sleep_s: float) -> dict:
    ep = f"tcp/127.0.0.1:{port}"
    me = [sys.executable, __file__, "--endpoint", ep]
    pub = subprocess.Popen([*me, "--role", "publisher", "--secs", str(lead + window + 1.0)]
                           + (["--block"] if block else []), stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    slow = subprocess.Popen([*me, "--role", "slow", "--secs", str(lead + window + 1.5),
                             "--sleep", str(sleep_s)], stdout=subprocess.PIPE, text=True)
    time.sleep(1.0 + lead)
    others = [subprocess.Popen([*me, "--role", r, "--secs", str(window)], stdout=subprocess.PIPE, text=True)
              for r in ("recorder", "other")]
    res = {}
    for p in (*others, slow, pub):
        d = json.loads(p.communicate(timeout=lead + window + 30)[0].strip().splitlines()[-1])
        res[d.pop("role", "publisher")] = d
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--lead", type=float, default=3.0, help="s the slow host runs before the others")
    ap.add_argument("--window", type=float, default=8.0, help="s the recorder and the other subscriber run")
    ap.add_argument("--block", action="store_true", help="the old publisher: plain, CongestionControl.BLOCK")
    ap.add_argument("--sleep", type=float, default=0.1,
                    help="s the slow host sleeps per sample (0: a baseline with a host that keeps up)")
    ap.add_argument("--role", choices=("publisher", "slow", "recorder", "other"))
    ap.add_argument("--endpoint")
    ap.add_argument("--secs", type=float)
    a = ap.parse_args()
    if a.role == "publisher":
        print(json.dumps({"role": "publisher", **publish(a.endpoint, a.secs, a.block)}), flush=True)
        return
    if a.role:
        subscribe(a.endpoint, a.role, a.secs, a.sleep)
        return
    from hsa_rig.host.launch import free_port

    gaps = []
    for i in range(a.rounds):
        r = one_round(free_port(), a.lead, a.window, a.block, a.sleep)
        o, rec, slow = r["other"], r["recorder"], r["slow"]
        gaps.append(o["max_gap_ms"])
        print(f"round {i + 1}: other: {o['n']} samples, {o['lost']} lost, largest gap "
              f"{o['max_gap_ms']:.1f} ms, latency <= {o['max_latency_ms']:.1f} ms; "
              f"recorder: {rec['n']} samples, {rec['lost']} lost, {rec['recovered']} recovered, "
              f"in order {rec['in_order']}; slow host: {slow['n']} samples, {slow['lost']} lost; "
              f"publisher: largest interval between puts {r['publisher']['worst_put_interval_ms']:.1f} ms",
              flush=True)
    print(f"other subscriber's largest gap over {a.rounds} rounds: median {statistics.median(gaps):.1f} ms, "
          f"max {max(gaps):.1f} ms ({'BLOCK' if a.block else 'protocol/streams.py'} publisher, the slow host "
          f"sleeping {a.sleep:g} s per sample)")


if __name__ == "__main__":
    main()
