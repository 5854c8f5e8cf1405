#!/usr/bin/env python3
"""CAN path benchmark: the real ``hsa-target --backend can`` against ``hsa-rig-emulator`` in a private
network namespace (tests/canenv.py: python-can's udp_multicast on the namespace's own ``lo``), every
process its own, driven by ``hsa-host`` as an operator would (as tests/integration/test_can_e2e.py).

Two parts, each repeated ``--runs`` times (a fresh namespace, emulator and target per experiment):

1. **Long experiment** (``--seconds``, default 60): ``--controller`` (default ASTSMC) tracks a 40 mm /
   5 Hz sine for the whole time on the bench rig with its own safety settings (stale_max 5, overrun
   50 per 1000). A fault (``stale_sensor``) is counted with its time and detail, reset, and the sine
   started again for the time left, so every trip in the window is seen. Reported: bad readings
   (% of the target's A/D reads, from the ``hal`` map of ``hsa-host status``, difference over the
   window), stale_sensor trips, SYNC-to-last-frame latency p50/p99/max (``hal.latency_us``: the last
   65536 cycles), late and missing A/D frames per 10 000 cycles, loop lateness and TET p50/p99/max
   (every recorded cycle, from the recordings' ``lateness_us`` and ``tet_us`` columns), and the
   emulator's own view: command arrival after SYNC (the CAN path's real command delay, from the A/D
   sample to the D/A), the SYNC answer time, its stalls (``--stats-json``, drivers/can/emulator.py).
2. **Comparison**: each controller of ``--controllers`` (pid, smc, astsmc) runs ``--trajectory``
   (default exp-40mm-5hz) on the CAN backend (emulator) and on the sim backend, whose rig carries
   the bench rig's ``valve.command_delay`` (printed). Me and mu_e per backend, median and range over
   the runs, and the verdict against issue 8's goal: the CAN value within 25 % of the sim's in every
   run. For each CAN experiment the reasons are measured, not guessed: its bad readings, the command
   delay's spread (emulator), the loop's lateness, where Me occurred (how many cycles after the
   nearest bad reading, the worst lateness in the 10 cycles before it), and Me again without the
   samples within 10 cycles after a bad reading or a cycle later than ``--late-us`` (``Me clean``).

The emulator runs with its defaults (SCHED_FIFO 70 when permitted, off the loop's CPU, kept awake) unless
``--emulator-priority`` / ``--emulator-cpu`` say otherwise; ``--emulator-arg`` passes anything else.
Its plant clock is ``sync`` by default here (one plant period per SYNC, the command landing when it
arrives, rounded to the 200 us substep): this VM stalls processes for milliseconds now and then, and
on the wall clock such a stall runs the plant on with a held command, which a rig's hardware-timed
I/O would not; ``--plant-clock wall`` measures that case. The read deadline is the backend's 500 us
unless ``--deadline-us`` says otherwise (written into the rig file's ``[can]`` section).

    sudo .venv/bin/python bench/bench_can.py [--seconds 60] [--runs 5] [--controller astsmc]
        [--controllers pid,smc,astsmc] [--trajectory exp-40mm-5hz] [--no-long] [--no-compare]
        [--deadline-us 500] [--emulator-priority P] [--emulator-cpu auto|none|N]
        [--plant-clock sync|wall] [--emulator-arg=ARG ...] [--target-arg=ARG ...] [--json OUT]

Needs root (network namespaces). Prints tables; ``--json OUT`` writes every figure. Nothing is
asserted: the goals are printed beside the figures.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

import canenv  # noqa: E402
from hsa_rig.drivers.config import load_rig  # noqa: E402
from hsa_rig.host.analysis import evaluation_mask  # noqa: E402
from hsa_rig.host.record import read_recording  # noqa: E402

B = canenv.VENV_BIN
PORTS = {"can": 7447, "sim": 7448}  # zenoh inside the private namespace: nobody else listens there
BAD_GOAL = 0.5  # % of readings (issue 8 point 5)
INDEX_GOAL = 0.25  # CAN Me and mu_e within 25 % of the sim's
BROKEN = (RuntimeError, TimeoutError, OSError, subprocess.SubprocessError)  # an experiment that broke
NEAR = 10  # cycles after a bad reading or a late cycle whose samples "Me clean" leaves out


def pct(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(x.size), "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


# --- processes -------------------------------------------------------------------------------------


class Bench:
    """One namespace with its rig file; starts the emulator, targets and host commands inside it."""

    def __init__(self, a: argparse.Namespace, tmp: Path) -> None:
        self.a = a
        self.tmp = tmp
        self.tr = canenv.make("udp_multicast")
        self.rig = self._rig_file()
        self.n = 0
        self.targets: dict = {}

    def _rig_file(self) -> str:
        src = (REPO / "configs" / "rig" / "bench.toml").read_text()
        if self.a.command_delay_us is not None:
            old = 'command_delay = "0.4 ms"'
            if old not in src:
                raise RuntimeError(f"configs/rig/bench.toml has no line {old!r} to replace")
            src = src.replace(old, f'command_delay = "{self.a.command_delay_us:g} us"')
        head = f'[can]\ndeadline = "{self.a.deadline_us:g} us"\n'
        if self.a.can_wait is not None:
            head += f'wait = "{self.a.can_wait}"\n'
        can = self.tr.toml().replace("[can]\n", head, 1)
        p = self.tmp / "bench-can.toml"
        p.write_text(src + "\n" + can)
        return str(p)

    def close(self) -> None:
        self.tr.close()

    def emulator(self) -> tuple:
        self.n += 1
        stats = self.tmp / f"emu-{self.n}.json"
        argv = [str(B / "hsa-rig-emulator"), "--rig-config", self.rig, "--plant-clock", self.a.plant_clock,
                "--stats-json", str(stats), "--status-period", "10"]
        if self.a.emulator_priority is not None:
            argv += ["--priority", str(self.a.emulator_priority)]
        if self.a.emulator_cpu is not None:
            argv += ["--cpu", self.a.emulator_cpu]
        argv += self.a.emulator_arg
        p = self.tr.popen(argv)
        canenv.wait_for_line(p, "emulator ready", 20)
        return p, stats

    def stop_emulator(self, emu: tuple) -> dict:
        p, stats = emu
        out = self.tr.stop(p)
        d = json.loads(stats.read_text()) if stats.exists() else {"error": f"no stats file: {out[-800:]}"}
        warn = [ln.split(" WARNING ", 1)[1].strip() for ln in out.splitlines() if " WARNING " in ln]
        d["rt_warnings"] = [w for w in warn if w.startswith("rt:")]
        d["da_timeouts"] = sum("D/A: no command" in w for w in warn)  # the last one: the target stopped
        return d

    def target(self, backend: str) -> tuple[object, str]:
        ep = f"tcp/127.0.0.1:{PORTS[backend]}"
        p = self.tr.popen([str(B / "hsa-target"), "--backend", backend, "--rig-config", self.rig,
                           "--listen", ep, *self.a.target_arg])
        canenv.wait_for_line(p, "hsa-target ready", 30)
        self.targets[ep] = p
        return p, ep

    def host(self, ep: str, *argv: str, timeout: float = 30.0):
        return self.tr.run([str(B / "hsa-host"), "--connect", ep, *argv], timeout=timeout)

    def status(self, ep: str, tries: int = 3) -> dict:
        """``hsa-host status --json``; a missing reply is retried (a loaded machine), then raised with
        the target's last output."""
        for i in range(tries):
            r = self.host(ep, "status", "--json")
            if r.returncode == 0:
                return json.loads(r.stdout)
            time.sleep(0.5 * (i + 1))
        tgt = self.targets.get(ep)
        tail = "".join(tgt.lines[-10:]) if tgt is not None else ""
        rc = tgt.poll() if tgt is not None else None
        raise RuntimeError(f"hsa-host status: exit {r.returncode}: {r.stderr.strip()[-500:]}; target "
                           f"{'alive' if rc is None else f'exited {rc}'}, its last output: {tail[-1500:]}")

    def run(self, ep: str, controller: str, trajectory: str, out: Path,
            timeout: float) -> tuple[int, dict, str]:
        r = self.host(ep, "run", "--json", "--controller", controller, "--trajectory", trajectory,
                      "--out", str(out), timeout=timeout)
        try:
            row = json.loads(r.stdout)
        except json.JSONDecodeError:
            row = {}
        return r.returncode, row, r.stderr


# --- figures from recordings -------------------------------------------------------------------------


def loop_timing(mcaps: list[Path]) -> dict:
    """Lateness and TET of every recorded cycle (tet_us of a row is the previous cycle's)."""
    lat, tet = [], []
    for m in mcaps:
        if not m.exists():
            continue
        d = read_recording(m).data
        lat.append(np.asarray(d["lateness_us"], dtype=float))
        tet.append(np.asarray(d["tet_us"], dtype=float)[1:])
    la = np.concatenate(lat) if lat else np.zeros(0)
    te = np.concatenate(tet) if tet else np.zeros(0)
    return {"cycles": int(la.size), "lateness_us": pct(la), "tet_us": pct(te),
            "late_over_1ms": int(np.sum(la > 1000.0))}


def running_seconds(mcap: Path) -> float:
    """Target time spent RUNNING in a recording (0 when it has none)."""
    if not mcap.exists():
        return 0.0
    try:
        d = read_recording(mcap).data
    except Exception:  # noqa: BLE001 - an unreadable recording ran nothing we can count
        return 0.0
    t = np.asarray(d["t"], dtype=float)[np.asarray(d["state"]) == 2]
    return float(t[-1] - t[0] + (t[1] - t[0] if t.size > 1 else 0.0)) if t.size else 0.0


def where_me(mcap: Path, skip: float, late_us: float) -> dict:
    """Where the CAN run's Me occurred and Me without the samples near a bad reading or a late cycle."""
    d = read_recording(mcap).data
    state = np.asarray(d["state"])
    e = np.asarray(d["e"], dtype=float)
    lat = np.asarray(d["lateness_us"], dtype=float)
    m = evaluation_mask(d, skip)
    if not m.any():
        return {}
    bad = (state == 2) & ~np.isfinite(e)
    late = lat > late_us
    near = np.zeros(e.size, dtype=bool)
    for ev in (bad, late):
        for k in np.flatnonzero(ev):
            near[k:k + NEAR + 1] = True
    a = np.where(m, np.abs(np.nan_to_num(e)), -1.0)
    i = int(np.argmax(a))
    before = np.flatnonzero(bad[:i + 1])
    clean = m & ~near
    return {"me_at_s": float(np.asarray(d["t"])[i] - np.asarray(d["t"])[state == 2][0]),
            "cycles_after_bad_reading": int(i - before[-1]) if before.size else None,
            "worst_lateness_before_us": float(lat[max(0, i - NEAR):i + 1].max()),
            "bad_readings_in_run": int(bad.sum()), "late_cycles_in_run": int(late.sum()),
            "me_clean_mm": float(np.abs(e[clean]).max() * 1e3) if clean.any() else None,
            "mu_clean_mm": float(np.abs(e[clean]).mean() * 1e3) if clean.any() else None,
            "clean_fraction": float(clean.sum() / m.sum())}


def hal_delta(h0: dict, h1: dict) -> dict:
    keys = ("reads", "bad_reads", "frames", "drained", "missing", "late", "out_of_sequence",
            "out_of_range", "malformed", "bus_errors")
    d = {k: int(h1.get(k, 0) or 0) - int(h0.get(k, 0) or 0) for k in keys}
    n = max(d["reads"], 1)
    d["bad_pct"] = 100.0 * d["bad_reads"] / n
    d["missing_per_10k"] = 1e4 * d["missing"] / n
    d["late_per_10k"] = 1e4 * d["late"] / n
    d["latency_us"] = h1.get("latency_us")
    d["io"] = h1.get("io")
    return d


# --- part 1 ------------------------------------------------------------------------------------------


def sine_file(tmp: Path, seconds: float, tag: str) -> str:
    p = tmp / f"sine-{tag}.toml"
    p.write_text(f'type = "sine"\namplitude = "40 mm"\nfrequency = "5 Hz"\nduration = "{seconds:.3f} s"\n'
                 f'fade_in = "0.25 s"\n')
    return str(p)


def long_run(a: argparse.Namespace, k: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-can-") as td:
        tmp = Path(td)
        bench = Bench(a, tmp)
        try:
            emu = bench.emulator()
            tgt, ep = bench.target("can")
            try:
                h0 = bench.status(ep)["hal"]
                trips: list[dict] = []
                other: list[str] = []
                mcaps: list[Path] = []
                t0 = time.monotonic()
                ran = 0.0  # s of RUNNING cycles recorded so far (target time, not wall time)
                while len(mcaps) < 30 and len(other) <= 5:
                    left = a.seconds - ran
                    if left < 1.0:
                        break
                    mcap = tmp / f"long-{len(mcaps)}.mcap"
                    mcaps.append(mcap)
                    rc, row, err = bench.run(ep, a.controller, sine_file(tmp, left, str(len(mcaps))), mcap,
                                             timeout=left + 90)
                    seg = running_seconds(mcap)
                    ran += seg
                    st = bench.status(ep)
                    if st["state"] == "FAULT":
                        trips.append({"after_running_s": round(ran, 3), "fault": st["fault"],
                                      "detail": st["fault_detail"]})
                        bench.host(ep, "reset")
                    elif rc != 0:
                        other.append(f"exit {rc}: {err.strip()[-300:]}")
                        time.sleep(0.2)
                    else:
                        break
                window = time.monotonic() - t0
                h1 = bench.status(ep)["hal"]
            finally:
                bench.tr.stop(tgt)
            emu_stats = bench.stop_emulator(emu)
            timing = loop_timing(mcaps)
        finally:
            bench.close()
    return {"run": k, "controller": a.controller, "window_s": window, "running_s": ran,
            "hal": hal_delta(h0, h1),
            "faults": trips, "stale_sensor_trips": sum(t["fault"] == "stale_sensor" for t in trips),
            "other_failures": other, "loop": timing, "emulator": emu_stats}


# --- part 2 ------------------------------------------------------------------------------------------


def compare_one(a: argparse.Namespace, k: int, controller: str) -> dict:
    res: dict = {"run": k, "controller": controller}
    with tempfile.TemporaryDirectory(prefix="bench-can-") as td:
        tmp = Path(td)
        bench = Bench(a, tmp)
        try:
            for backend in ("can", "sim"):
                emu = bench.emulator() if backend == "can" else None
                tgt, ep = bench.target(backend)
                mcap = tmp / f"{controller}-{backend}.mcap"
                try:
                    h0 = bench.status(ep)["hal"]
                    rc, row, err = bench.run(ep, controller, a.trajectory, mcap, timeout=120)
                    st = bench.status(ep)
                finally:
                    bench.tr.stop(tgt)
                r = {"exit": rc, "fault": st["fault"], "fault_detail": st["fault_detail"],
                     "me_mm": _mm(row.get("max_abs_error")), "mu_mm": _mm(row.get("mean_abs_error")),
                     "std_mm": _mm(row.get("std_error")), "error": err.strip()[-300:] if rc else ""}
                if mcap.exists():
                    r["loop"] = loop_timing([mcap])
                if backend == "can":
                    r["hal"] = hal_delta(h0, st["hal"])
                    r["emulator"] = bench.stop_emulator(emu)
                    if mcap.exists():
                        r["me_where"] = where_me(mcap, float(row.get("skip_s") or 0.25), a.late_us)
                res[backend] = r
        finally:
            bench.close()
    return res


def _mm(v) -> float | None:
    return None if v is None else float(v) * 1e3


# --- report ------------------------------------------------------------------------------------------


def _f(v, fmt: str = "{:.0f}") -> str:
    return "-" if v is None else fmt.format(v)


def _p(d: dict | None, fmt: str = "{:.0f}") -> str:
    if not d or not d.get("n"):
        return "-"
    return f"{_f(d['p50'], fmt)} / {_f(d['p99'], fmt)} / {_f(d['max'], fmt)}"


def _mr(xs: list[float], fmt: str = "{:.3f}") -> str:
    xs = [x for x in xs if x is not None]
    if not xs:
        return "-"
    return f"{fmt.format(statistics.median(xs))} [{fmt.format(min(xs))}, {fmt.format(max(xs))}]"


def report_long(rows: list[dict], a: argparse.Namespace) -> None:
    print(f"\n== {a.seconds:g} s CAN experiment: {a.controller} tracking 40 mm / 5 Hz, bench rig "
          f"(stale_max 5), read deadline {a.deadline_us:g} us, plant clock {a.plant_clock} ==")
    for r in rows:
        h, lp, em = r["hal"], r["loop"], r["emulator"]
        rt = em.get("rt", {})
        print(f"run {r['run']}: {r['running_s']:.1f} s RUNNING in {r['window_s']:.0f} s, {h['reads']} reads, "
              f"bad readings {h['bad_pct']:.2f} % "
              f"(goal < {BAD_GOAL} %), stale_sensor trips {r['stale_sensor_trips']} (goal 0)"
              + (f", other failures {len(r['other_failures'])}" if r["other_failures"] else ""))
        for t in r["faults"]:
            print(f"    fault after {t['after_running_s']} s RUNNING: {t['fault']}: {t['detail']}")
        for o in r["other_failures"]:
            print(f"    {o}")
        print(f"  SYNC -> last A/D frame p50/p99/max (us): {_p(h['latency_us'])}  (target's hal, last 65536)")
        print(f"  per 10 000 cycles: missing frames {h['missing_per_10k']:.1f}, of which late "
              f"{h['late_per_10k']:.1f}; out of sequence {h['out_of_sequence']}, out of range "
              f"{h['out_of_range']}, malformed {h['malformed']}, bus errors {h['bus_errors']}; "
              f"readings completed after the deadline from frames stamped in time {h.get('drained')}; "
              f"frame I/O {h.get('io')}")
        print(f"  loop lateness p50/p99/max (us): {_p(lp['lateness_us'])}, cycles > 1 ms late "
              f"{lp['late_over_1ms']} of {lp['cycles']};  TET p50/p99/max (us): {_p(lp['tet_us'])}")
        print(f"  emulator (SCHED_FIFO {rt.get('priority', '?')}, CPUs {rt.get('cpus')}): command after "
              f"SYNC p50/p99/max (us) {_p(em.get('command_after_sync_us'))}, applied "
              f"{_p(em.get('command_applied_after_sync_us'))}; SYNC taken after its arrival "
              f"{_p(em.get('sync_taken_us'))}, answered in {_p(em.get('sync_answer_us'))}; SYNCs "
              f"answered from a prepared sample {em.get('syncs_prepared')} of {em.get('syncs')}, taken "
              f"while polling {em.get('syncs_while_spinning')}, skipped {em.get('syncs_skipped')}; "
              f"late commands {em.get('commands_late')}, stalls {em.get('stalls')}"
              + (f"; {em['rt_warnings']}" if em.get("rt_warnings") else ""))
    if len(rows) > 1:
        bad = [r["hal"]["bad_pct"] for r in rows]
        print(f"over {len(rows)} runs: bad readings % median [range] {_mr(bad, '{:.2f}')}, stale_sensor "
              f"trips {[r['stale_sensor_trips'] for r in rows]}, lateness p99 "
              f"{_mr([r['loop']['lateness_us']['p99'] for r in rows], '{:.0f}')} us, TET p99 "
              f"{_mr([r['loop']['tet_us']['p99'] for r in rows], '{:.0f}')} us")


def report_compare(rows: list[dict], a: argparse.Namespace, controllers: list[str]) -> list[dict]:
    delay = load_rig("bench").valve.command_delay if a.command_delay_us is None else a.command_delay_us * 1e-6
    print(f"\n== CAN vs sim: {a.trajectory}, {a.runs} run(s) per controller; sim backend (and the "
          f"controllers' model) with command delay {delay * 1e6:g} us; plant clock {a.plant_clock} ==")
    print("Me and mu_e in mm: median [range] over the runs; ratio = CAN / sim per run")
    verdicts = []
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c]
        line = [f"{c}:"]
        v = {"controller": c}
        # a run that faulted, failed or broke has no comparable indices (those of a partial run)
        whole = [not r.get("error") and not r["can"].get("fault") and not r["sim"].get("fault")
                 and r["can"].get("exit") == 0 and r["sim"].get("exit") == 0 for r in rs]
        v["complete_runs"] = sum(whole)
        for key, name in (("me_mm", "Me"), ("mu_mm", "mu_e")):
            can = [r["can"][key] if w else None for r, w in zip(rs, whole, strict=True)]
            sim = [r["sim"][key] if w else None for r, w in zip(rs, whole, strict=True)]
            ratios = [x / y if (x is not None and y) else None for x, y in zip(can, sim, strict=True)]
            ok = bool(ratios) and all(q is not None and abs(q - 1.0) <= INDEX_GOAL for q in ratios)
            v[name] = {"can": can, "sim": sim, "ratio": ratios, "met": ok}
            line.append(f"  {name} CAN {_mr(can)} sim {_mr(sim)} ratio {_mr(ratios, '{:.2f}')} "
                        f"-> {'met' if ok else 'MISSED'}")
        if not all(whole):
            line.append(f"  {len(rs) - sum(whole)} of {len(rs)} run(s) faulted or failed (indices below are "
                        f"of the partial run, not compared): a miss")
        print("\n".join(line))
        for r in rs:
            cr = r["can"]
            h, em, w = cr.get("hal", {}), cr.get("emulator", {}), cr.get("me_where", {})
            fault = f" FAULT {cr['fault']}: {cr.get('fault_detail')}" if cr.get("fault") else ""
            if r.get("error"):
                fault += f" ERROR {r['error'][:300]}"
            sfault = f" (sim FAULT {r['sim']['fault']})" if r["sim"].get("fault") else ""
            sr = r["sim"]
            print(f"    run {r['run']}: CAN Me {_f(cr.get('me_mm'), '{:.3f}')} "
                  f"mu {_f(cr.get('mu_mm'), '{:.3f}')}; "
                  f"sim Me {_f(sr.get('me_mm'), '{:.3f}')} mu {_f(sr.get('mu_mm'), '{:.3f}')}{fault}{sfault}")
            if h:
                print(f"      bad readings {h['bad_pct']:.2f} % ({h['bad_reads']}), command after SYNC "
                      f"p50/p99/max {_p(em.get('command_after_sync_us'))} us (applied "
                      f"{_p(em.get('command_applied_after_sync_us'))}), late commands "
                      f"{em.get('commands_late')}; lateness p99 CAN "
                      f"{_f(cr.get('loop', {}).get('lateness_us', {}).get('p99'))} / sim "
                      f"{_f(sr.get('loop', {}).get('lateness_us', {}).get('p99'))} us")
            if w:
                print(f"      Me at {w['me_at_s']:.3f} s, {_f(w['cycles_after_bad_reading'], '{}')} cycles "
                      f"after the last bad reading, worst lateness in the {NEAR} cycles before "
                      f"{w['worst_lateness_before_us']:.0f} us; without samples within {NEAR} cycles after "
                      f"a bad reading or a cycle > {a.late_us:g} us "
                      f"late ({w['clean_fraction'] * 100:.1f} % kept): Me {_f(w['me_clean_mm'], '{:.3f}')} "
                      f"mu {_f(w['mu_clean_mm'], '{:.3f}')}")
        verdicts.append(v)
    return verdicts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="long experiment length (default 60)")
    ap.add_argument("--runs", type=int, default=1, help="repetitions of each part (default 1)")
    ap.add_argument("--controller", default="astsmc", help="controller of the long experiment (astsmc)")
    ap.add_argument("--controllers", default="pid,smc,astsmc", help="comparison controllers")
    ap.add_argument("--trajectory", default="exp-40mm-5hz", help="comparison reference (exp-40mm-5hz)")
    ap.add_argument("--no-long", action="store_true", help="skip the long experiment")
    ap.add_argument("--no-compare", action="store_true", help="skip the CAN/sim comparison")
    ap.add_argument("--deadline-us", type=float, default=500.0, help="A/D read deadline after SYNC (500)")
    ap.add_argument("--emulator-priority", type=int, default=None,
                    help="emulator --priority (default: the emulator's own default)")
    ap.add_argument("--can-wait", choices=("auto", "block", "spin"), default=None,
                    help="[can] wait of the rig file (target and emulator; default: the rig's auto)")
    ap.add_argument("--emulator-cpu", default=None, help="emulator --cpu (default: the emulator's own)")
    ap.add_argument("--plant-clock", choices=("sync", "wall"), default="sync", help="emulator plant clock")
    ap.add_argument("--emulator-arg", action="append", default=[], metavar="ARG",
                    help="extra emulator argument (repeatable), e.g. --emulator-arg=--substep-us=100")
    ap.add_argument("--command-delay-us", type=float, default=None,
                    help="valve.command_delay of the rig file both targets use (default: the bench rig's "
                         "0.4 ms): the sim backend's delay and the controllers' model of it")
    ap.add_argument("--late-us", type=float, default=250.0,
                    help="a cycle later than this counts as late for 'Me clean' (default 250 us)")
    ap.add_argument("--target-arg", action="append", default=[], metavar="ARG",
                    help="pass ARG to every hsa-target, e.g. --target-arg=--keep-awake=off")
    ap.add_argument("--json", metavar="OUT", help="write every figure as JSON")
    a = ap.parse_args(argv)
    if a.runs < 1 or not (a.seconds >= 5.0):
        ap.error("--runs must be >= 1 and --seconds >= 5")
    controllers = [c.strip() for c in a.controllers.split(",") if c.strip()]
    # SIGTERM (a timeout, a Ctrl-C'd wrapper) ends through the finally blocks: processes stopped,
    # namespaces deleted, the JSON written with what was measured
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out: dict = {"args": vars(a)}
    try:
        if not a.no_long:
            out["long"] = []
            for k in range(1, a.runs + 1):
                print(f"long experiment, run {k}/{a.runs} ({a.seconds:g} s) ...", flush=True)
                try:
                    out["long"].append(long_run(a, k))
                except BROKEN as exc:
                    print(f"  run {k}: {exc}", flush=True)
                    out.setdefault("long_errors", []).append({"run": k, "error": str(exc)})
            report_long(out["long"], a)
            for e in out.get("long_errors", []):
                print(f"run {e['run']}: ERROR {e['error'][:500]}")
        if not a.no_compare:
            out["compare"] = []
            for k in range(1, a.runs + 1):
                for c in controllers:
                    print(f"comparison run {k}/{a.runs}: {c} on CAN and sim ...", flush=True)
                    try:
                        out["compare"].append(compare_one(a, k, c))
                    except BROKEN as exc:  # one broken experiment: say so, go on
                        print(f"  run {k} {c}: {exc}", flush=True)
                        none = {"me_mm": None, "mu_mm": None, "fault": None, "error": str(exc)}
                        out["compare"].append({"run": k, "controller": c, "error": str(exc), "can": none,
                                               "sim": dict(none)})
            out["verdicts"] = report_compare(out["compare"], a, controllers)
    except canenv.Unavailable as exc:
        print(f"bench_can: the udp_multicast namespace is unavailable: {exc}", file=sys.stderr)
        return 2
    finally:
        if a.json:
            Path(a.json).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
