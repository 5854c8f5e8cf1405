"""Cost of a ``status`` query's CAN part: ``CanBackend.stats.as_dict()`` with a full latency window.

What the target's status costs on the CAN backend (the real-time loop's snapshot, target/loop.py,
calls ``hal.stats.as_dict()`` every ``snapshot_every`` cycles, in the loop's own thread) on a real
CanBackend (python-can ``virtual`` bus, no traffic) whose window holds 65536 + 1000 recorded
SYNC-to-last-frame latencies (lognormal around 150 us, 0.5 % beyond the 500 us deadline):

* ``before``: the percentiles as the backend computed them up to this change (copy the window to a
  Python list, ``sorted`` it, index p50 / p99 / max), reproduced here as :func:`sorted_percentiles`;
* ``after``: ``CanStats.as_dict()`` (1 us histogram bins up to the deadline plus an overflow bin,
  percentiles from cumulative counts, values beyond the deadline kept exactly in a FIFO;
  drivers/can/backend.py).

Each timed ``--calls`` times (default 1000) with time.perf_counter; prints median and p99 in us, and
the per-reading cost of ``CanStats.record`` (the loop's side). Also checks both give the same p50 /
p99 within the histogram's 1 us and the same max (beyond the deadline here, so exact). Runs in
~10-30 s (the "before" sorts dominate).

    .venv/bin/python bench/bench_can_stats.py [--calls 1000] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
import uuid

import numpy as np
from hsa_rig.drivers.can.backend import LATENCY_RING, CanBackend
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.hal import HALStats


def sorted_percentiles(stats) -> dict:
    """The pre-histogram computation (a full sort of the window under the GIL)."""
    lat = sorted(stats.latencies())
    n = len(lat)
    return {"n": n, "p50": lat[n // 2] * 1e6, "p99": lat[min(n - 1, int(n * 0.99))] * 1e6,
            "max": lat[-1] * 1e6}


def as_dict_before(stats) -> dict:
    """What ``CanStats.as_dict()`` returned before: the counters plus the sorted percentiles."""
    d = HALStats.as_dict(stats)
    d["latency_us"] = sorted_percentiles(stats)
    return d


def timed(fn, calls: int) -> dict:
    t = np.empty(calls)
    clock = time.perf_counter
    for i in range(calls):
        t0 = clock()
        fn()
        t[i] = clock() - t0
    t *= 1e6
    return {"calls": calls, "median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
            "max_us": float(np.max(t))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rig = load_rig("bench")
    be = CanBackend(rig, {"interface": "virtual", "channel": f"bench-{uuid.uuid4().hex[:8]}"})
    st = be.stats
    rng = np.random.default_rng(1)
    lat = rng.lognormal(np.log(150e-6), 0.35, LATENCY_RING + 1000)
    lat[rng.random(len(lat)) < 0.005] = rng.uniform(500e-6, 700e-6)
    t0 = time.perf_counter()
    for x in lat.tolist():
        st.record(x)
    rec_ns = (time.perf_counter() - t0) / len(lat) * 1e9
    ref, new = sorted_percentiles(st), st.as_dict()["latency_us"]
    assert new["n"] == ref["n"] == LATENCY_RING and new["max"] == ref["max"], (new, ref)
    for k in ("p50", "p99"):
        assert ref[k] <= new[k] <= ref[k] + 1.0, (k, new, ref)
    res = {
        "window": LATENCY_RING,
        "before_sorted": timed(lambda: as_dict_before(st), a.calls),
        "after_histogram": timed(st.as_dict, a.calls),
        "record_ns": rec_ns,
        "percentiles_before": ref,
        "percentiles_after": new,
    }
    be.close()
    if a.json:
        print(json.dumps(res, indent=2))
        return
    for k in ("before_sorted", "after_histogram"):
        r = res[k]
        print(f"{k:16s} stats.as_dict(): median {r['median_us']:9.1f} us  p99 {r['p99_us']:9.1f} us  "
              f"max {r['max_us']:9.1f} us  ({r['calls']} calls, window {LATENCY_RING})")
    print(f"CanStats.record (per good reading, loop side): {rec_ns:.0f} ns")
    print(f"percentiles before {ref}\n            after  {new}")


if __name__ == "__main__":
    main()
