#!/usr/bin/env python3
"""The cost of the secured link (issue 10): command round trip and publication latency over plain
TCP, over mutual TLS, and over mutual TLS with the access control a target applies, in one run.

Each mode runs a "target" process (this script with ``--serve``) that listens on 127.0.0.1, answers
``hsa/rig1/cmd/**`` with a 200-byte reply and, on ``cmd/pub``, publishes telemetry-sized samples
(1200 bytes, express, congestion BLOCK so that none is dropped; the target publishes with DROP,
protocol/streams.py) carrying their CLOCK_MONOTONIC send time; this process is the host (operator
identity ``alice``, which asks on ``cmd/<verb>/alice`` as a secured host does: protocol/keys.py cmd).
Latency of a sample = receive time - send time (same machine, same clock). Modes run in order tcp,
tls, tls+acl, twice (ABCABC), so a slow stretch of the shared machine shows as a spread between the
rounds rather than as a mode's cost.

    .venv/bin/python bench/bench_tls.py [--queries 3000] [--samples 2000] [--rate 500] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from hsa_rig.host import pki
from hsa_rig.protocol import keys, security

RIG = "rig1"
HOST = "alice"  # the host's operator identity (a certificate of the temporary lab)
MODES = ("tcp", "tls", "tls+acl")
REPLY = b"r" * 200
SAMPLE = 1200


def _conf(mode: str, sec_dir: Path, identity: str, listen: str | None = None,
          connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    c.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    if mode != "tcp":
        acl = mode == "tls+acl" and listen is not None  # the target filters, the host does not
        for path, value in security.json5_inserts(sec_dir, identity, rig=RIG, acl=acl):
            c.insert_json5(path, value)
    return c


def serve(mode: str, sec_dir: Path, port: int) -> None:
    proto = "tcp" if mode == "tcp" else "tls"
    s = zenoh.open(_conf(mode, sec_dir, "rig1", listen=f"{proto}/127.0.0.1:{port}"))
    pub = s.declare_publisher(f"hsa/{RIG}/telemetry", congestion_control=zenoh.CongestionControl.BLOCK,
                              express=True)
    done = threading.Event()

    def publish(n: int, rate: float) -> None:
        body = bytearray(SAMPLE)
        t_next = time.monotonic()
        for i in range(n):
            t_next += 1.0 / rate
            while (dt := t_next - time.monotonic()) > 0:
                time.sleep(dt)
            body[0:8] = i.to_bytes(8, "little")
            body[8:16] = time.monotonic_ns().to_bytes(8, "little")
            pub.put(bytes(body))

    def on_query(q: zenoh.Query) -> None:
        verb = (keys.command_of(RIG, str(q.key_expr)) or ("?", None))[0]
        if verb == "pub":
            n, rate = json.loads(q.payload.to_bytes())
            threading.Thread(target=publish, args=(n, rate), daemon=True).start()
        elif verb == "quit":
            done.set()
        q.reply(q.key_expr, REPLY)

    qa = s.declare_queryable(keys.cmd_all(RIG), on_query)
    print("ready", flush=True)
    done.wait(120)
    qa.undeclare()
    pub.undeclare()
    s.close()


def _free_port() -> int:
    import socket

    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        return so.getsockname()[1]


def measure(mode: str, sec_dir: Path, queries: int, samples: int, rate: float) -> dict[str, np.ndarray]:
    port = _free_port()
    srv = subprocess.Popen([sys.executable, __file__, "--serve", mode, str(sec_dir), str(port)],
                           stdout=subprocess.PIPE, text=True)
    try:
        if srv.stdout.readline().strip() != "ready":
            raise RuntimeError(f"{mode} server did not start")
        proto = "tcp" if mode == "tcp" else "tls"
        s = zenoh.open(_conf(mode, sec_dir, HOST, connect=f"{proto}/127.0.0.1:{port}"))
        deadline = time.monotonic() + 5
        while not list(s.info.peers_zid()):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{mode}: no link")
            time.sleep(0.01)
        key = keys.cmd(RIG, "status", HOST)
        q = s.declare_querier(key, timeout=2.0) if hasattr(s, "declare_querier") else None
        get = (lambda: q.get()) if q is not None else (lambda: s.get(key, timeout=2.0))
        for _ in range(200):  # warm up: routes, caches
            list(get())
        rtt = np.empty(queries)
        for i in range(queries):
            t0 = time.perf_counter_ns()
            r = list(get())
            rtt[i] = (time.perf_counter_ns() - t0) * 1e-9
            if len(r) != 1 or r[0].ok is None:
                raise RuntimeError(f"{mode}: query {i} got {len(r)} replies")
        lat: list[float] = []

        def on_sample(x: zenoh.Sample) -> None:
            t = time.monotonic_ns()
            b = x.payload.to_bytes()
            lat.append((t - int.from_bytes(b[8:16], "little")) * 1e-9)

        sub = s.declare_subscriber(f"hsa/{RIG}/telemetry", on_sample)
        time.sleep(0.3)
        list(s.get(keys.cmd(RIG, "pub", HOST), payload=json.dumps([samples, rate]), timeout=2.0))
        deadline = time.monotonic() + samples / rate + 3.0
        while len(lat) < samples and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        list(s.get(keys.cmd(RIG, "quit", HOST), timeout=2.0))
        s.close()
        if len(lat) != samples:
            raise RuntimeError(f"{mode}: {len(lat)} of {samples} samples arrived")
        return {"rtt": rtt, "pub": np.asarray(lat)}
    finally:
        try:
            srv.wait(5)
        except subprocess.TimeoutExpired:
            srv.kill()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=3000, help="queries per mode and round (3000)")
    ap.add_argument("--samples", type=int, default=2000, help="publications per mode and round (2000)")
    ap.add_argument("--rate", type=float, default=500.0, help="publications per second (500)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds over the modes (2)")
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    ap.add_argument("--serve", nargs=3, metavar=("MODE", "DIR", "PORT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.serve[0], Path(args.serve[1]), int(args.serve[2]))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "sec"
        pki.init_ca(d)
        pki.issue(d, "rig1", "target")
        pki.issue(d, HOST, "operator")
        pooled: dict[str, dict[str, list[np.ndarray]]] = {m: {"rtt": [], "pub": []} for m in MODES}
        rounds = []
        for rnd in range(args.rounds):
            for mode in MODES:
                r = measure(mode, d, args.queries, args.samples, args.rate)
                for k in ("rtt", "pub"):
                    pooled[mode][k].append(r[k])
                rounds.append({"round": rnd, "mode": mode,
                               **{f"{k}_p50_ms": float(np.median(r[k]) * 1e3) for k in ("rtt", "pub")}})
                print(f"round {rnd} {mode:<8} query p50 {np.median(r['rtt']) * 1e3:6.3f} ms   "
                      f"publication p50 {np.median(r['pub']) * 1e3:6.3f} ms", flush=True)
    out = {"queries": args.queries, "samples": args.samples, "rate": args.rate, "rounds": rounds, "modes": {}}
    print(f"\n{'mode':<8} {'query p50':>10} {'p99':>8} {'max':>8}   "
          f"{'publ. p50':>10} {'p99':>8} {'max':>8}  [ms]")
    for mode in MODES:
        rtt, pub = np.concatenate(pooled[mode]["rtt"]) * 1e3, np.concatenate(pooled[mode]["pub"]) * 1e3
        f = {"query_p50_ms": float(np.median(rtt)), "query_p99_ms": float(np.percentile(rtt, 99)),
             "query_max_ms": float(rtt.max()), "pub_p50_ms": float(np.median(pub)),
             "pub_p99_ms": float(np.percentile(pub, 99)), "pub_max_ms": float(pub.max()),
             "n_queries": int(rtt.size), "n_samples": int(pub.size)}
        out["modes"][mode] = f
        print(f"{mode:<8} {f['query_p50_ms']:10.3f} {f['query_p99_ms']:8.3f} {f['query_max_ms']:8.2f}   "
              f"{f['pub_p50_ms']:10.3f} {f['pub_p99_ms']:8.3f} {f['pub_max_ms']:8.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
