"""``hsa-target latency-test``: the loop's scheduling without control, like cyclictest or LinuxCNC's
latency-test, so a rig owner can judge a rig PC.

Same sleeper (absolute CLOCK_MONOTONIC deadlines, :class:`target.rt.Sleeper`), same RT setup
(:meth:`target.loop.Loop.setup_rt`: SCHED_FIFO, CPU pinning, timer slack, frozen gc, plus mlockall
and the GIL switch interval of the daemon); each cycle only measures how late it woke.
"""

from __future__ import annotations

import threading

import numpy as np
from hsa_rig.target import rt

EDGES_US = (0, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)


def run(duration: float = 10.0, interval_us: int = 1000, priority: int = 80, cpu: int | None = None,
        switch_interval: float = 0.0005) -> dict:
    """Measure wake-up lateness for ``duration`` s; returns the report (see :func:`format_report`)."""
    n = max(1, int(round(duration * 1e6 / interval_us)))
    lat = np.zeros(n)
    steps: dict[str, str] = {"mlockall": rt.mlockall(),
                             "switch_interval": rt.set_switch_interval(switch_interval)}

    def body() -> None:
        steps["sched_fifo"] = rt.sched_fifo(priority)
        steps["cpu_affinity"] = rt.pin_cpu(cpu)
        steps["timer_slack"] = rt.timer_slack(1)
        steps["gc_freeze"] = rt.freeze_gc()
        try:
            sleeper = rt.Sleeper()
            now = rt.now_ns
            period = interval_us * 1000
            deadline = now() + period
            for i in range(n):
                sleeper.until(deadline)
                lat[i] = (now() - deadline) * 1e-3
                deadline += period
        finally:
            rt.thaw_gc()

    th = threading.Thread(target=body, name="hsa-latency")
    th.start()
    th.join()
    return report(lat, interval_us, priority, cpu, steps)


def report(lat_us: np.ndarray, interval_us: int, priority: int, cpu: int | None, steps: dict) -> dict:
    p = np.percentile(lat_us, [50, 99, 99.9]) if len(lat_us) else [np.nan] * 3
    counts, _ = np.histogram(lat_us, bins=[*EDGES_US, np.inf])
    return {
        "samples": int(len(lat_us)), "interval_us": interval_us, "priority": priority, "cpu": cpu,
        "lateness_us": {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]),
                        "max": float(lat_us.max()) if len(lat_us) else float("nan"),
                        "mean": float(lat_us.mean()) if len(lat_us) else float("nan")},
        "over_1ms": int((lat_us > 1000.0).sum()),
        "histogram_us": {"edges": [*EDGES_US, None], "counts": [int(c) for c in counts]},
        "rt": steps,
    }


def format_report(r: dict) -> str:
    lines = [f"latency-test: {r['samples']} cycles at {r['interval_us']} us, priority {r['priority']}, "
             f"cpu {r['cpu']}",
             "rt: " + ", ".join(f"{k}={v}" for k, v in r["rt"].items()),
             "lateness histogram (us):"]
    counts = r["histogram_us"]["counts"]
    top = max(counts) or 1
    edges = r["histogram_us"]["edges"]
    for i, c in enumerate(counts):
        hi = edges[i + 1]
        label = f"{edges[i]:>5}-{hi:<5}" if hi is not None else f"{edges[i]:>5}+     "
        lines.append(f"  {label} {c:>9d} {'#' * int(round(40 * c / top))}")
    s = r["lateness_us"]
    lines.append(f"p50 {s['p50']:.1f} us  p99 {s['p99']:.1f} us  p99.9 {s['p999']:.1f} us  "
                 f"max {s['max']:.1f} us  > 1 ms: {r['over_1ms']}")
    return "\n".join(lines)
