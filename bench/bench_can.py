"""CAN I/O benchmark: SYNC-to-last-A/D-frame latency, late/missing frames, loop lateness and TET with
the CAN backend beside the sim backend, measured in one run.

For each CAN transport available (udp_multicast in a private network namespace; SocketCAN vcan0 in
one when the kernel has vcan), ``hsa-rig-emulator`` runs as its own process in the namespace and this
process runs the target's real loop (target.loop.Loop, SCHED_FIFO and CPU pinning where permitted,
ASTSMC, the bench rig) against ``drivers.can.backend.CanBackend`` for ``--seconds`` (default 60) at
1 kHz, tracking a 40 mm / 5 Hz sine for the whole run. Then the same loop, controller and reference
against the sim backend for the same time. Every cycle's lateness and TET are collected from the
telemetry ring (not a window), every cycle's SYNC-to-last-frame latency from the backend.

    .venv/bin/python bench/bench_can.py [--seconds 60] [--deadline-us 500] [--emulator-priority 70]
                                        [--transport udp_multicast|socketcan|all] [--json]

Needs root (network namespaces). Prints a table; ``--json`` prints the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import canenv  # noqa: E402
from hsa_rig.drivers.can.backend import CanBackend  # noqa: E402
from hsa_rig.drivers.config import load_rig  # noqa: E402
from hsa_rig.drivers.sim.backend import SimBackend  # noqa: E402
from hsa_rig.protocol.fields import FIELD_INDEX  # noqa: E402
from hsa_rig.target import rt  # noqa: E402
from hsa_rig.target.control import make_controller  # noqa: E402
from hsa_rig.target.control.trajectory import trajectory_from_dict  # noqa: E402
from hsa_rig.target.cycle import Cycle, Mode, StateError  # noqa: E402
from hsa_rig.target.loop import Loop, TelemetryRing  # noqa: E402
from hsa_rig.target.safety import Safety  # noqa: E402

LAT, TET, STATE = FIELD_INDEX["lateness_us"], FIELD_INDEX["tet_us"], FIELD_INDEX["state"]


def pct(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {"n": 0}
    return {"n": int(len(x)), "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "p999": float(np.percentile(x, 99.9)), "max": float(np.max(x))}


def run_loop(hal, rig, seconds: float, priority: int) -> dict:
    """The target loop on ``hal`` for ``seconds``: ARMED, then RUNNING a sine; lateness/TET per cycle."""
    ctrl = make_controller("astsmc", rig, rig.name, rig.dt)
    traj = trajectory_from_dict({"type": "sine", "amplitude": "40 mm", "frequency": "5 Hz",
                                 "duration": f"{seconds + 5:g} s", "fade_in": "0.25 s"}, "bench")
    cycle = Cycle(hal, ctrl, Safety(rig), rig.dt, fade_in=0.25)
    ring = TelemetryRing()
    lp = rig.loop
    loop = Loop(cycle, lp.rate_hz, int(lp.overrun_window), int(lp.overrun_max), ring,
                priority=priority, cpu=rt.default_cpu())
    faults: list[str] = []

    def arm_and_start(c: Cycle) -> None:
        if c.mode == Mode.FAULT:
            faults.append(f"{c.fault}: {c.fault_detail}")
            c.reset()
        if c.mode == Mode.IDLE:
            try:
                c.arm()
            except StateError:  # no valid reading yet: next time
                return
        if c.mode == Mode.ARMED:
            c.start(traj)

    loop.start()
    time.sleep(0.2)
    loop.call(arm_and_start)
    lat, tet, states = [], [], []
    tail = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        time.sleep(0.2)
        block, tail, lost = ring.read(tail)
        if lost:
            raise RuntimeError(f"telemetry ring overrun: {lost} rows lost")
        lat.append(block[:, LAT].copy())
        tet.append(block[:, TET].copy())
        states.append(block[:, STATE].copy())
        if cycle.mode != Mode.RUNNING:
            loop.call(arm_and_start)
    loop.stop()
    st = np.concatenate(states) if states else np.zeros(0)
    la = np.concatenate(lat) if lat else np.zeros(0)
    te = np.concatenate(tet) if tet else np.zeros(0)
    te = te[1:]  # tet_us of row k is cycle k-1's
    running = float(np.mean(st == int(Mode.RUNNING))) if len(st) else 0.0
    return {"cycles": int(len(la)), "running_fraction": running,
            "lateness_us": pct(la), "late_over_1ms": int(np.sum(la > 1000.0)), "tet_us": pct(te),
            "overruns": loop.overruns, "missed": loop.missed, "faults": faults, "rt": loop.rt}


def bench_can(kind: str, seconds: float, deadline_us: float, emu_priority: int, priority: int) -> dict:
    rig = load_rig("bench")
    tr = canenv.make(kind)
    try:
        conf = tr.write_config()
        emu = tr.popen([str(canenv.VENV_BIN / "hsa-rig-emulator"), "--config", conf, "--status-period", "10",
                        "--priority", str(emu_priority)])
        canenv.wait_for_line(emu, "emulator ready", 15)
        cfg = tr.can_cfg()
        cfg["deadline"] = deadline_us * 1e-6
        with tr.inside():
            hal = CanBackend(rig, cfg)
        try:
            res = run_loop(hal, rig, seconds, priority)
        finally:
            hal.close()
        st = hal.stats
        lat = np.asarray(st.latencies()) * 1e6
        x = st.extra
        n = st.reads
        per10k = 1e4 / max(n, 1)
        res.update({
            "transport": kind, "deadline_us": deadline_us, "emulator_priority": emu_priority,
            "sync_to_last_frame_us": pct(lat),
            "reads": n, "bad_reads": st.bad_reads,
            "missing_frames": x["missing"], "late_frames": x["late"],
            "missing_per_10k_cycles": x["missing"] * per10k, "late_per_10k_cycles": x["late"] * per10k,
            "bad_readings_per_10k_cycles": st.bad_reads * per10k,
            "out_of_sequence": x["out_of_sequence"], "out_of_range": x["out_of_range"],
            "malformed": x["malformed"], "bus_errors": x["bus_errors"],
        })
        res["emulator_tail"] = tr.stop(emu).splitlines()[-3:]
        return res
    finally:
        tr.close()


def bench_sim(seconds: float, priority: int) -> dict:
    rig = load_rig("bench")
    res = run_loop(SimBackend(rig, seed=0), rig, seconds, priority)
    res["transport"] = "sim backend"
    return res


def fmt(d: dict, key: str) -> str:
    v = d.get(key, {})
    if not v or not v.get("n"):
        return "-"
    return f"{v['p50']:7.0f} {v['p99']:7.0f} {v['p999']:7.0f} {v['max']:8.0f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--deadline-us", type=float, default=500.0,
                    help="read deadline after SYNC (backend default 500)")
    ap.add_argument("--emulator-priority", type=int, default=70, help="SCHED_FIFO of the emulator (0 = off)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO of the loop thread (as hsa-target)")
    ap.add_argument("--transport", default="all", choices=("all", "udp_multicast", "socketcan"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    kinds = ["udp_multicast", "socketcan"] if a.transport == "all" else [a.transport]
    results = []
    for kind in kinds:
        try:
            results.append(bench_can(kind, a.seconds, a.deadline_us, a.emulator_priority, a.priority))
        except canenv.Unavailable as exc:
            results.append({"transport": kind, "skipped": str(exc)})
    results.append(bench_sim(a.seconds, a.priority))
    if a.json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"bench_can: {a.seconds:g} s at 1 kHz per backend, ASTSMC on the bench rig tracking 40 mm / 5 Hz, "
          f"loop SCHED_FIFO {a.priority}")
    for r in results:
        if "skipped" in r:
            print(f"\n[{r['transport']}] skipped: {r['skipped']}")
            continue
        print(f"\n[{r['transport']}] {r['cycles']} cycles, RUNNING {r['running_fraction'] * 100:.1f} %, "
              f"faults {len(r['faults'])}{': ' + '; '.join(r['faults'][:3]) if r['faults'] else ''}")
        if "sync_to_last_frame_us" in r:
            s = r["sync_to_last_frame_us"]
            print(f"  deadline {r['deadline_us']:.0f} us, emulator SCHED_FIFO {r['emulator_priority']}")
            print(f"  SYNC -> last A/D frame (us): p50 {s['p50']:.0f}  p99 {s['p99']:.0f}  max {s['max']:.0f}"
                  f"  (n = {s['n']})")
            print(f"  per 10 000 cycles: missing frames {r['missing_per_10k_cycles']:.1f}, of which late "
                  f"{r['late_per_10k_cycles']:.1f}; bad readings {r['bad_readings_per_10k_cycles']:.1f}; "
                  f"out of sequence {r['out_of_sequence']}, out of range {r['out_of_range']}, "
                  f"malformed {r['malformed']}, bus errors {r['bus_errors']}")
        print("                   p50     p99   p99.9      max")
        print(f"  lateness (us) {fmt(r, 'lateness_us')}   cycles > 1 ms late: {r['late_over_1ms']}, "
              f"overruns {r['overruns']}, missed {r['missed']}")
        print(f"  TET (us)      {fmt(r, 'tet_us')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
