"""Command round trip and telemetry delivery, host side, against a real hsa-target process.

Starts ``hsa-target`` (sim backend, free loopback port), connects a :class:`host.client.RigClient`
and measures, in one run:

- ``gains set`` round trip (request sent -> acknowledgement with ``applied_at_seq`` received),
  ``--n`` requests alternating between two values of one gain, ARMED (closed loop running), one
  at a time; and ``status`` round trip the same way;
- telemetry over ``--telemetry-s`` seconds: samples lost (gaps in ``seq``) and sample-to-host
  latency = host receive time - (wall0 + t of the batch's newest sample), i.e. the age of a batch's
  newest sample when the host gets it; wall0 = status ``wall - t``, re-anchored at every status
  publication (5 Hz) because missed cycles make t fall behind the wall clock. Both clocks are this
  machine's. The status snapshot's own publishing delay makes this slightly pessimistic.

Prints the figures (and ``--json``). Goals (issue 3): gains-set p99 < 5 ms; 0 lost; latency p99 <
20 ms. No figure is asserted here: this prints what it measured.

    .venv/bin/python bench/bench_commands.py [--n 1000] [--telemetry-s 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import TargetProcess


def pcts(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000, help="round trips per command (default 1000)")
    ap.add_argument("--telemetry-s", type=float, default=30.0, help="telemetry window, s (default 30)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with TargetProcess() as tp, RigClient(tp.endpoint, rig=tp.rig, timeout=3.0) as c:
        c.arm()
        g = c.gains()
        name = sorted(g["gains"])[0]
        vals = (g["gains"][name], g["gains"][name] * 1.01)
        gains_ms: list[float] = []
        for i in range(args.n):
            t0 = time.perf_counter()
            c.set_gains({name: vals[i % 2]})
            gains_ms.append((time.perf_counter() - t0) * 1e3)
        status_ms: list[float] = []
        for _ in range(args.n):
            t0 = time.perf_counter()
            c.status()
            status_ms.append((time.perf_counter() - t0) * 1e3)

        st = c.status()
        anchor = {"wall0": st["wall"] - st["t"]}
        lat_ms: list[float] = []
        seqs: list[tuple[int, int]] = []
        lock = threading.Lock()

        def on_tel(b) -> None:
            now = time.time()
            with lock:
                lat_ms.append((now - (anchor["wall0"] + b.fields["t"][-1])) * 1e3)
                seqs.append((b.seq0, b.n))

        def on_status(st: dict) -> None:
            # re-anchor: a missed deadline makes the cycle clock t (= seq / rate) fall behind the wall
            # clock for good; the status publication carries both clocks
            anchor["wall0"] = st["wall"] - st["t"]

        with c.subscribe_telemetry(on_tel), c.subscribe_status(on_status):
            time.sleep(args.telemetry_s)
        end = c.status()
        if end["state"] in ("ARMED", "RUNNING"):
            c.disarm()
        rc = tp.stop()
    seqs.sort()
    lost = sum(max(0, s1 - (s0 + n0)) for (s0, n0), (s1, _) in zip(seqs, seqs[1:], strict=False))
    samples = sum(n for _, n in seqs)
    res = {
        "gains_set_rtt_ms": pcts(gains_ms), "status_rtt_ms": pcts(status_ms),
        "telemetry": {"seconds": args.telemetry_s, "batches": len(seqs), "samples": samples, "lost": lost,
                      "sample_to_host_ms": pcts(lat_ms)},
        "target_loop": {k: end["loop"].get(k) for k in ("cycles", "overruns", "missed")},
        "target_state_end": end["state"], "target_fault": end.get("fault"), "target_exit": rc,
    }
    if args.json:
        print(json.dumps(res))
    else:
        for k in ("gains_set_rtt_ms", "status_rtt_ms"):
            r = res[k]
            print(f"{k:<18} n={r['n']}  p50 {r['p50']:.3f}  p99 {r['p99']:.3f}  max {r['max']:.3f} ms")
        t = res["telemetry"]
        lt = t["sample_to_host_ms"]
        print(f"telemetry {t['seconds']:g} s: {t['samples']} samples in {t['batches']} batches, "
              f"{t['lost']} lost; "
              f"sample-to-host p50 {lt['p50']:.2f}  p99 {lt['p99']:.2f}  max {lt['max']:.2f} ms "
              "(age of each batch's newest sample)")
        print(f"target loop: {res['target_loop']}, state at end {res['target_state_end']}"
              f"{' (fault ' + str(end.get('fault')) + ')' if end.get('fault') else ''}, exit {rc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
