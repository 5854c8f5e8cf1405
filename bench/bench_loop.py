#!/usr/bin/env python3
"""Loop timing of the real hsa-target at 1 kHz, side by side with cyclictest, in one run.

1. ``cyclictest -m -p P -i 1000 -D S -q -h 2000 -a CPU``: the machine's own wake-up latency at the
   same priority, interval, duration and CPU (histogram parsed; samples beyond 2000 us, which
   cyclictest only counts, are placed at its reported max, an upper bound).
2. ``hsa-target`` (sim backend, ASTSMC, bench rig with an overrun policy that cannot trip so the
   whole run is measured) tracking an endless 40 mm / 5 Hz sine, telemetry published, with a host
   recording it (``hsa-host record`` to an MCAP file) AND a subscriber process (bench_latency.py
   --subscribe) that collects every sample: the loop's lateness and TET per cycle come from the
   telemetry columns (every cycle of the run), loss from seq gaps, latency from ``t_mono``.
3. Midway, N ``gains set`` round trips (request -> acknowledgement with applied_at_seq).

Prints a table against the goals of issue 3 and writes ``--json OUT``. Nothing is asserted.

    .venv/bin/python bench/bench_loop.py [--duration 60] [--priority 80] [--commands 500] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))

from bench_latency import (  # noqa: E402
    Operator,
    Target,
    loose_rig,
    start_subscriber,
    stop_subscriber,
)
from hsa_rig.target import rt  # noqa: E402


def run_cyclictest(duration: float, priority: int, cpu: int | None) -> dict:
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"error": "cyclictest not installed"}
    cmd = [exe, "-m", "-p", str(priority), "-i", "1000", "-D", str(int(round(duration))), "-q", "-h", "2000"]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 30).stdout
    hist = np.zeros(2001, dtype=np.int64)
    overflow = 0
    mx = None
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)$", line.strip())
        if m:
            b = int(m.group(1))
            if b <= 2000:
                hist[b] += int(m.group(2))
        elif line.startswith("# Max Latencies:"):
            mx = int(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
    lat = np.repeat(np.arange(2001, dtype=float), hist)
    if overflow:
        lat = np.concatenate([lat, np.full(overflow, float(mx if mx is not None else 2001))])
    p = np.percentile(lat, [50, 99, 99.9]) if lat.size else [np.nan] * 3
    return {"cmd": " ".join(cmd), "samples": int(lat.size), "p50": float(p[0]), "p99": float(p[1]),
            "p999": float(p[2]), "max": float(mx if mx is not None else lat.max()),
            "over_1ms": int(hist[1001:].sum() + overflow), "overflows_over_2ms": overflow}


def hsa_host_record(endpoint: str, rig: str, out: Path, duration: float) -> subprocess.Popen | None:
    exe = Path(sys.executable).parent / "hsa-host"
    if not exe.exists():
        return None
    return subprocess.Popen([str(exe), "--connect", endpoint, "--rig", rig, "record", str(out), "--duration",
                             str(duration)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0,
                    help="seconds for each of the two runs (default 60)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority for both (default 80)")
    ap.add_argument("--cpu", type=int, default=None, help="CPU for both (default: the last CPU)")
    ap.add_argument("--commands", type=int, default=500, help="gains-set round trips (default 500)")
    ap.add_argument("--target-arg", action="append", default=[], metavar="ARG",
                    help="extra hsa-target argument (repeatable), e.g. --target-arg=--switch-interval-us=500")
    ap.add_argument("--no-record", action="store_true", help="no hsa-host record (subscriber process only)")
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    a = ap.parse_args(argv)
    cpu = a.cpu if a.cpu is not None else rt.default_cpu()

    print(f"cyclictest: {a.duration:g} s at 1000 us, priority {a.priority}, cpu {cpu} ...", flush=True)
    ct = run_cyclictest(a.duration, a.priority, cpu)

    print(f"hsa-target: {a.duration:g} s, ASTSMC tracking, telemetry recorded ...", flush=True)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        args = ["--rig-config", str(loose_rig(tmp)), "--priority", str(a.priority), "--cpu",
                str(cpu if cpu is not None else -1), *a.target_arg]
        tgt = Target(args, tmp / "target.log")
        rec_info: dict = {}
        try:
            sub = start_subscriber(tgt.endpoint, tgt.rig, tmp / "sub.json")
            op = Operator(tgt.endpoint, tgt.rig)
            op.start_tracking()
            rec = None if a.no_record else hsa_host_record(tgt.endpoint, tgt.rig, tmp / "run.mcap",
                                                           a.duration)
            t0 = time.monotonic()
            time.sleep(a.duration / 2)
            rtt = op.gains_round_trips(a.commands)
            time.sleep(max(0.0, a.duration - (time.monotonic() - t0)))
            st = op.q("status")
            tel = stop_subscriber(sub, tmp / "sub.json")
            if rec is not None:
                try:
                    _, err = rec.communicate(timeout=30)
                    rec_info = {"exit": rec.returncode, "bytes": (tmp / "run.mcap").stat().st_size
                                if (tmp / "run.mcap").exists() else 0, "stderr": err.decode()[-300:]}
                except subprocess.TimeoutExpired:
                    rec.kill()
                    rec_info = {"exit": None, "error": "hsa-host record did not end"}
            else:
                rec_info = {"error": "hsa-host not installed: only the subscriber process recorded"}
            op.close()
        finally:
            rc = tgt.stop()
        rt_steps = st["rt"]

    lt, tt = tel["lateness_us"], tel["tet_us"]
    res = {
        "duration_s": a.duration, "priority": a.priority, "cpu": cpu,
        "cyclictest_us": ct,
        "loop": {"samples": tel["received"], "lateness_us": lt, "over_1ms": tel["late_over_1ms"],
                 "tet_us": tt, "overruns": st["loop"]["overruns"], "missed": st["loop"]["missed"],
                 "running_samples": tel["running_samples"]},
        "telemetry": {"lost": tel["lost"], "latency_ms": tel["latency_ms"], "batches": tel["batches"]},
        "gains_set_rtt_ms": rtt, "recorder": rec_info, "target_exit": rc, "final_state": st["state"],
        "fault": st["fault"], "rt": rt_steps, "target_args": a.target_arg,
    }
    goals = [
        ("lateness p99 <= 1.5 x cyclictest p99", lt["p99"], 1.5 * ct.get("p99", float("nan")), "us"),
        ("cycles late > 1 ms <= cyclictest's > 1 ms", tel["late_over_1ms"], ct.get("over_1ms", 0), ""),
        ("TET p99 <= 300 us", tt["p99"], 300.0, "us"),
        ("gains set p99 < 5 ms", rtt["p99"], 5.0, "ms"),
        ("telemetry lost == 0", tel["lost"], 0, ""),
        ("telemetry latency p99 < 20 ms", tel["latency_ms"]["p99"], 20.0, "ms"),
    ]
    res["goals"] = [{"goal": g, "value": v, "limit": lim, "met": bool(v <= lim)} for g, v, lim, _ in goals]
    print()
    print(f"{'':24s}{'p50':>10s}{'p99':>10s}{'p99.9':>10s}{'max':>10s}{'> 1 ms':>8s}")
    print(f"{'cyclictest lateness us':24s}{ct['p50']:10.1f}{ct['p99']:10.1f}{ct['p999']:10.1f}"
          f"{ct['max']:10.0f}{ct['over_1ms']:8d}")
    print(f"{'hsa-target lateness us':24s}{lt['p50']:10.1f}{lt['p99']:10.1f}{lt['p999']:10.1f}"
          f"{lt['max']:10.0f}{tel['late_over_1ms']:8d}")
    print(f"{'hsa-target TET us':24s}{tt['p50']:10.1f}{tt['p99']:10.1f}{tt['p999']:10.1f}{tt['max']:10.0f}")
    lm = tel["latency_ms"]
    print(f"{'telemetry latency ms':24s}{lm['p50']:10.2f}{lm['p99']:10.2f}{lm['p999']:10.2f}"
          f"{lm['max']:10.2f}")
    print(f"{'gains set RTT ms':24s}{rtt['p50']:10.2f}{rtt['p99']:10.2f}{'':10s}{rtt['max']:10.2f}")
    print(f"samples {tel['received']} (RUNNING {tel['running_samples']}), lost {tel['lost']}, overruns "
          f"{st['loop']['overruns']}, missed {st['loop']['missed']}, final state {st['state']}, exit {rc}")
    print("recorder (hsa-host record): " + json.dumps({k: v for k, v in rec_info.items() if k != "stderr"}))
    print("rt: " + ", ".join(f"{k}={v}" for k, v in rt_steps.items()))
    print()
    for g in res["goals"]:
        print(f"  [{'met' if g['met'] else 'MISSED'}] {g['goal']}: {g['value']:.4g} (limit {g['limit']:.4g})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
