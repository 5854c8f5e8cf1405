"""The real-time process's part of a command's round trip, without zenoh.

    sudo .venv/bin/python bench/bench_link.py [--n 500] [--gap-ms 1.3] [--priority 80] [--cpu 1]
                                             [--repeats 3] [--json]

Starts the real-time process as the daemon does (target/rtlink.py ``RtLink.start``: shared memory,
``python -m hsa_rig.target.rtproc``, sim backend, bench rig, ASTSMC, SCHED_FIFO ``--priority``
pinned to ``--cpu``), with this process on another CPU as the communication process would be,
and times ``RtLink.call(SetGains(...))``: the mailbox write and the wake pipe, the loop taking the
command between two cycles (at once when at least 0.4 ms is left, else in the next slack:
target/loop.py ``EARLY_GUARD_NS``), the result in the outbox and the doorbell, and the link thread
handing it to the caller. ``--gap-ms`` between calls (the calls fall at random phases of the
period). What a `gains set` over zenoh adds on top is the query, the workers and their hand-overs
(bench/bench_loop.py, bench/bench_commands.py measure those end to end).

Prints p50/p90/p99/max per repeat and the median over repeats; asserts nothing. Priority 0 runs
the loop at normal scheduling (no root needed).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
from hsa_rig.drivers.config import load_rig
from hsa_rig.target.commands import SetGains
from hsa_rig.target.control import make_controller
from hsa_rig.target.rtlink import EventQueue, RtLink
from hsa_rig.target.rtproc import Startup


def one_repeat(n: int, gap_s: float, priority: int, cpu: int) -> dict[str, float]:
    rig = load_rig("bench")
    st = Startup(rig=rig, rig_id=f"benchlink{os.getpid()}", backend="sim", backend_options={}, seed=1,
                 controller=make_controller("astsmc", rig, "bench", rig.dt), priority=priority, cpu=cpu,
                 comms_timeout=0.5, blackbox_dir="", blackbox_s=5.0, ppid=os.getpid(), freeze_gc=False)
    link = RtLink(st, st.rig_id, on_event=EventQueue().put)
    link.start()
    try:
        time.sleep(0.3)
        k1 = float(link.snapshot.get("gains", {}).get("k1", 1.0))
        ms = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            r = link.call(SetGains(gains={"k1": k1 * (1.0 + 0.01 * (i % 2))}))
            ms[i] = (time.perf_counter() - t0) * 1e3
            if not r.ok:
                raise SystemExit(f"bench_link: SetGains refused: {r.code}: {r.message}")
            time.sleep(gap_s)
    finally:
        link.close()
        link.release()
    return {"p50": float(np.percentile(ms, 50)), "p90": float(np.percentile(ms, 90)),
            "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=500, help="calls per repeat (1-100000; default 500)")
    ap.add_argument("--gap-ms", type=float, default=1.3, help="pause between calls, ms (0-1000; default 1.3)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority of the loop (0: none)")
    ap.add_argument("--cpu", type=int, default=None, help="the loop's CPU (default: the last)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats (1-20; default 3)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[-1] if a.cpu is None else a.cpu
    for bad, why in ((not 1 <= a.n <= 100_000, "--n must be 1-100000"),
                     (not 0.0 <= a.gap_ms <= 1000.0, "--gap-ms must be 0-1000"),
                     (not 1 <= a.repeats <= 20, "--repeats must be 1-20"),
                     (not 0 <= a.priority <= 99, "--priority must be 0-99"),
                     (cpu not in cpus, f"--cpu {cpu} is not one of this process's CPUs {cpus}")):
        if bad:
            ap.error(why)
    others = set(cpus) - {cpu}
    if others:  # this process plays the communication process: off the loop's CPU
        os.sched_setaffinity(0, others)
    runs = [one_repeat(a.n, a.gap_ms * 1e-3, a.priority, cpu) for _ in range(a.repeats)]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    if a.json:
        print(json.dumps({"runs": runs, "median": med, "n": a.n, "gap_ms": a.gap_ms,
                          "priority": a.priority, "cpu": cpu}))
        return 0
    sched = f"SCHED_FIFO {a.priority}" if a.priority else "normal scheduling"
    print(f"RtLink.call(SetGains) round trip, loop at {sched} on cpu {cpu}, {a.n} calls {a.gap_ms:g} ms "
          f"apart, {a.repeats} repeat(s):")

    def line(r: dict[str, float]) -> str:
        return f"p50 {r['p50']:.3f}  p90 {r['p90']:.3f}  p99 {r['p99']:.3f}  max {r['max']:.3f} ms"

    for i, r in enumerate(runs, 1):
        print(f"  repeat {i}: {line(r)}")
    print(f"  median:   {line(med)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
