#!/usr/bin/env python3
"""Loop timing of the real hsa-target at 1 kHz under load, against a cyclictest running at the same
time on the same CPU (issue 8, point 4).

Why concurrent: on a VM, sequential runs of cyclictest differ 2-4x from one run to the next, so a
ratio against an earlier run says nothing. A cyclictest at the same time, on the loop's CPU, one
priority above the loop and at a 997 us interval (so the two phases drift through each other) sees
the same vCPU stalls as the loop:

    cyclictest -m -p PRIO+1 -i 997 -a CPU -D S -q -h 2000

(histogram parsed; samples beyond 2000 us, which cyclictest only counts, are placed at its reported
max, an upper bound). Without cyclictest (Debian package rt-tests) the benchmark installs it when it
runs as root (``apt-get install -y rt-tests``, after one ``apt-get update`` if that fails), else it
prints how to install it and reports the target's figures alone.

Each run: ``hsa-target`` (sim backend, ASTSMC, bench rig with an overrun policy that cannot trip so the
whole run is measured; overruns and missed cycles are counted) tracking an endless 40 mm / 5 Hz sine;
``hsa-host record`` to an MCAP file; two more telemetry subscriber processes (bench_latency.py
--subscribe; the first keeps every sample's lateness and TET); one client process sending 200
``status`` queries/s and another 20 ``gains set``/s (paced, never in bursts); ``--estops`` cycles of
estop -> reset -> arm -> start paced through the run: estop to FAULT = from the request to the
loop's trip (the reply's ``tripped_ns``, CLOCK_MONOTONIC of this same machine), and the round trip
to the reply, which the target sends once its state is FAULT. Scenario ``garbage`` adds a client
sending garbage payloads and 16 MB payloads to ``cmd/trajectory`` at ``--garbage-rate``/s each:
every reply must be ``bad_value`` or ``bad_payload`` and the loaded trajectory must not change.

Figures per run (loop figures over the cycles that started in cyclictest's window, by the telemetry's
``t_mono`` column, from the columns of every cycle): loop lateness p50/p99/p99.9/max, cycles > 1 ms
and periods in which no cycle ran (the loop skips those an overrun passed), cyclictest's same
figures, the ratio of the p99s, TET, ``gains set``, ``estop`` and ``status`` round trips, faults
seen (other than the commanded estops), telemetry samples lost (each subscriber and the recording).
With ``--runs N`` the median and range (min-max) of each figure over the runs, and one verdict per
goal (timing goals on the median of the runs, "no fault" over all runs). Each run also lists other
SCHED_FIFO/RR threads at the loop's priority or above that may run on its CPU (another engineer's
target, say): cyclictest, one priority above, does not see them, so such a run is flagged as not
representative. Nothing is asserted.

    .venv/bin/python bench/bench_loop.py [--duration 60] [--runs 5] [--scenario both] [--json OUT]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))

from bench_latency import (  # noqa: E402
    Operator,
    Target,
    dump_stacks_on_sigusr1,
    kill_with_stacks,
    loose_rig,
    pcts,
    reply_of,
    start_subscriber,
    stop_flag_on_signals,
    stop_subscriber,
    zenoh_session,
)
from hsa_rig import protocol as P  # noqa: E402
from hsa_rig.protocol import keys  # noqa: E402
from hsa_rig.target import rt  # noqa: E402

CT_INTERVAL_US = 997  # not 1000: the phases of cyclictest and the loop drift through each other
CT_HIST_US = 2000
STATUS_RATE = 200.0  # queries/s
GAINS_RATE = 20.0  # gains set/s
BIG_PAYLOAD = 16 << 20  # bytes
REFUSALS = ("bad_value", "bad_payload")
GOAL_RATIO = 1.1
GOAL_TET_US = 150.0
GOAL_GAINS_MS = 3.0
GOAL_ESTOP_MS = 5.0


# --- cyclictest ----------------------------------------------------------------------------------


def ensure_cyclictest(install: bool = True) -> str | None:
    """The cyclictest executable; installed with apt-get (package rt-tests) when missing and this
    process is root. None (with how to install it printed) when it cannot be had."""
    exe = shutil.which("cyclictest")
    if exe is not None:
        return exe
    apt = shutil.which("apt-get")
    if install and apt is not None and os.geteuid() == 0:
        print("cyclictest missing: apt-get install -y rt-tests ...", flush=True)
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for step in ([], [[apt, "update"]]):
            for cmd in step:
                subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                               timeout=600, check=False)
            r = subprocess.run([apt, "install", "-y", "rt-tests"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=env, timeout=600, check=False)
            exe = shutil.which("cyclictest")
            if exe is not None:
                return exe
        print(f"apt-get install -y rt-tests failed: {r.stderr.strip()[-300:]}", flush=True)
    print("cyclictest is not installed: install it (Debian/Ubuntu: `sudo apt-get install rt-tests`) for "
          "the concurrent baseline; the target's figures are reported alone.", flush=True)
    return None


def cyclictest_cmd(exe: str, duration: float, priority: int, cpu: int | None) -> list[str]:
    cmd = [exe, "-m", "-p", str(priority), "-i", str(CT_INTERVAL_US)]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    return cmd + ["-D", str(max(1, int(round(duration)))), "-q", "-h", str(CT_HIST_US)]


def parse_cyclictest(out: str) -> dict[str, Any]:
    """p50/p99/p99.9/max (us) and samples > 1 ms from cyclictest's ``-h`` histogram output."""
    hist = np.zeros(CT_HIST_US + 1, dtype=np.int64)
    overflow = 0
    mx = None
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)$", line.strip())
        if m:
            b = int(m.group(1))
            if b <= CT_HIST_US:
                hist[b] += int(m.group(2))
        elif line.startswith("# Max Latencies:"):
            mx = int(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
    lat = np.repeat(np.arange(CT_HIST_US + 1, dtype=float), hist)
    if overflow:
        lat = np.concatenate([lat, np.full(overflow, float(mx if mx is not None else CT_HIST_US + 1))])
    if lat.size == 0:
        return {"error": "no histogram in cyclictest's output", "output": out[-500:]}
    p = np.percentile(lat, [50, 99, 99.9])
    return {"samples": int(lat.size), "p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]),
            "max": float(mx if mx is not None else lat.max()),
            "over_1ms": int(hist[1001:].sum() + overflow), "overflows_over_2ms": overflow}


# --- load client processes -----------------------------------------------------------------------


def _garbage_payloads() -> list[tuple[str, bytes]]:
    """Payloads for cmd/trajectory that must all be refused (bad_payload or bad_value)."""
    rng = np.random.default_rng(8)
    ok = P.encode({"v": 1, "spec": {"type": "sine", "amplitude": "40 mm", "frequency": 5.0,
                                    "duration": "1 s"}})
    return [
        ("random_bytes", rng.integers(0, 256, 1024, dtype=np.uint8).tobytes()),
        ("empty", b""),
        ("string", b"\xa3abc"),
        ("map_header_only", b"\x81"),
        ("list", bytes([0x93, 1, 2, 3])),
        ("truncated", ok[:-5]),
        ("trailing_bytes", ok + b"\x00"),
        ("int_keys", bytes([0x82, 0xa1, 0x76, 0x01, 0x01, 0x02])),
        ("nesting_999", b"\x82\xa1v\x01\xa4spec" + b"\x91" * 999 + b"\x00"),
        ("spec_not_a_map", P.encode({"v": 1, "spec": "nonsense"})),
        ("sine_1e308_hz", P.encode({"v": 1, "spec": {"type": "sine", "amplitude": "40 mm",
                                                      "frequency": 1e308, "duration": "1 s"}})),
        ("duration_1e5_s", P.encode({"v": 1, "spec": {"type": "ramp", "to": "10 mm",
                                                       "duration": "1e5 s"}})),
        ("points_nan", P.encode({"v": 1, "points": {"t": [0.0, 1.0], "x": [float("nan"), 0.0]}})),
        ("unknown_type", P.encode({"v": 1, "spec": {"type": "rm -rf", "duration": "1 s"}})),
    ]


def _big_payload() -> bytes:
    """A 16 MB msgpack map that looks like a points trajectory (refused on size before decoding)."""
    head = b"\x82\xa1v\x01\xa6points\xc6"  # map{v: 1, points: bin32}
    n = BIG_PAYLOAD - len(head) - 4
    return head + n.to_bytes(4, "big") + b"\x00" * n


def client(kind: str, endpoint: str, rig: str, out: str, garbage_rate: float) -> int:
    """One load client process: paced requests until SIGINT/SIGTERM, then a JSON summary to ``out``.

    ``status`` and ``gains`` are open loop (sent on schedule without waiting for the previous reply,
    at most 200 / 40 unanswered), so a slow reply does not slow the pace; the garbage client waits for
    each reply (a 16 MB backlog would only measure this machine's memory). A send that falls more
    than one period behind its schedule moves the schedule on (counted as ``behind``) instead of
    sending a burst."""
    stop_flag = stop_flag_on_signals()
    stop = threading.Event()  # set by the main thread, never in a signal handler (see stop_flag_on_signals)
    stacks = dump_stacks_on_sigusr1(Path(f"{out}.stacks"))
    s = zenoh_session(endpoint)
    res: dict[str, Any] = {"kind": kind}
    lock = threading.Lock()
    messages: dict[str, list[str]] = {}  # "<name> <code>" -> the first few messages

    def note_msg(name: str, code: str, msg: str) -> None:
        with lock:
            m = messages.setdefault(f"{name} {code}", [])
            if len(m) < 3 and msg not in m:
                m.append(msg[:200])

    def raw_query(verb: str, payload: bytes, timeout: float = 5.0) -> tuple[str, float]:
        t0 = time.perf_counter()
        code = "timeout"
        for r in s.get(keys.cmd(rig, verb), payload=payload, timeout=timeout):
            try:
                reply_of(r)
                code = "ok"
            except P.ProtocolError as exc:
                code = exc.code
                note_msg(verb, code, exc.message)
            except TimeoutError as exc:
                note_msg(verb, code, str(exc))
            break
        return code, (time.perf_counter() - t0) * 1e3

    def paced(name: str, rate: float, send) -> None:
        period = 1.0 / rate
        nxt = time.monotonic()
        sent = behind = 0
        t_start = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if now < nxt:
                stop.wait(nxt - now)
                continue
            if now - nxt > period:
                behind += 1
                nxt = now
            send(sent)
            sent += 1
            nxt += period
        with lock:
            res[name] = {**res.get(name, {}), "sent": sent, "behind": behind,
                         "rate_per_s": sent / max(1e-9, time.monotonic() - t_start)}

    threads: list[threading.Thread] = []
    outstanding = [0]
    replies: dict[str, dict[str, Any]] = {}  # name -> {"rtt": [...], "codes": {...}, "skipped": n}

    def fire(name: str, verb: str, payload: bytes, cap: int) -> None:
        """Send without waiting (open loop, so the pace holds whatever the reply time); the reply or
        the query's end (no reply within 5 s: "timeout") is noted by zenoh's callback."""
        import zenoh

        with lock:
            d = replies.setdefault(name, {"rtt": [], "codes": {}, "skipped": 0})
            if outstanding[0] >= cap:
                d["skipped"] += 1
                return
            outstanding[0] += 1
        t0 = time.perf_counter()
        got = [False]

        def on_reply(r) -> None:
            ms = (time.perf_counter() - t0) * 1e3
            try:
                reply_of(r)
                code = "ok"
            except P.ProtocolError as exc:
                code = exc.code
                note_msg(name, code, exc.message)
            except TimeoutError as exc:
                code = "timeout"
                note_msg(name, code, str(exc))
            with lock:
                got[0] = True
                d["codes"][code] = d["codes"].get(code, 0) + 1
                if code == "ok":
                    d["rtt"].append(ms)

        def on_end() -> None:
            with lock:
                outstanding[0] -= 1
                if not got[0]:  # the query ended without any reply (no queryable answered)
                    d["codes"]["no_reply"] = d["codes"].get("no_reply", 0) + 1

        s.get(keys.cmd(rig, verb), zenoh.handlers.Callback(on_reply, on_end), payload=payload, timeout=5.0)

    if kind == "status":
        body = P.make_request("status")
        threads.append(threading.Thread(name="status", target=paced, args=(
            "status", STATUS_RATE, lambda i: fire("status", "status", body, 200))))
        rtts = ("status",)
    elif kind == "gains":
        g0 = reply_of(next(iter(s.get(keys.cmd(rig, "gains"), payload=P.make_request("gains"),
                                      timeout=5))))["gains"]
        name = "k1" if "k1" in g0 else next(iter(g0))
        base = float(g0[name])
        bodies = [P.make_request("gains", gains={name: base * f}) for f in (1.01, 1.0)]
        threads.append(threading.Thread(name="gains", target=paced, args=(
            "gains", GAINS_RATE, lambda i: fire("gains", "gains", bodies[i % 2], 40))))
        rtts = ("gains",)
        res["gain"] = name
    elif kind == "garbage":
        small = _garbage_payloads()
        big = _big_payload()
        per: dict[str, dict[str, int]] = {}
        rtt_small: list[float] = []
        rtt_big: list[float] = []

        def note(label: str, code: str) -> None:
            with lock:
                d = per.setdefault(label, {})
                d[code] = d.get(code, 0) + 1

        def send_small(i: int) -> None:
            label, body = small[i % len(small)]
            code, ms = raw_query("trajectory", body)
            note(label, code)
            rtt_small.append(ms)

        def send_big(i: int) -> None:
            code, ms = raw_query("trajectory", big, timeout=10.0)
            note("16MB", code)
            rtt_big.append(ms)

        threads += [threading.Thread(name=n, target=paced, args=(n, garbage_rate, f))
                    for n, f in (("garbage", send_small), ("big", send_big))]
        rtts = ()
    else:
        raise SystemExit(f"unknown client kind {kind!r}")
    print("started", flush=True)
    for t in threads:
        t.daemon = True  # one stuck in a send must not keep the summary from being written
        t.start()
    while not stop_flag[0]:
        time.sleep(0.1)
    stop.set()
    for t in threads:
        t.join(12.0)  # the longest send: a 16 MB query, 10 s timeout
    stuck = [t.name for t in threads if t.is_alive()]
    if stuck:
        res["stuck_in_a_send"] = stuck
    t_end = time.monotonic() + 6.0  # the last queries' replies or timeouts
    while outstanding[0] > 0 and time.monotonic() < t_end:
        time.sleep(0.02)
    with lock:
        for name in rtts:
            d = replies.get(name, {"rtt": [], "codes": {}, "skipped": 0})
            res[name] = {**res.get(name, {}), "rtt_ms": pcts(d["rtt"]), "codes": d["codes"],
                         "skipped_too_many_outstanding": d["skipped"]}
    res["messages"] = messages
    if kind == "garbage":
        res["replies"] = per
        res["rtt_ms"] = {"garbage": pcts(rtt_small), "16MB": pcts(rtt_big)}
        res["unexpected"] = {lab: {c: n for c, n in d.items() if c not in REFUSALS}
                             for lab, d in per.items() if any(c not in REFUSALS for c in d)}
    tmp = Path(f"{out}.part")
    tmp.write_text(json.dumps(res))
    tmp.replace(out)  # complete or absent, even if closing zenoh below hangs
    s.close()
    stacks.close()
    return 0


def start_client(kind: str, endpoint: str, rig: str, out: Path, garbage_rate: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--client", kind, endpoint, rig,
                          str(out), "--garbage-rate", str(garbage_rate)], stdout=subprocess.PIPE, cwd=REPO)
    line = p.stdout.readline().strip()
    if line != b"started":
        p.kill()
        raise RuntimeError(f"{kind} client did not start ({line!r})")
    return p


def stop_client(p: subprocess.Popen, out: Path) -> dict:
    p.send_signal(signal.SIGINT)
    try:
        p.wait(30)
    except subprocess.TimeoutExpired:
        stacks = kill_with_stacks(p, Path(f"{out}.stacks"))
        if not out.exists():
            return {"error": "the client wrote no summary within 30 s of SIGINT (killed)", "stacks": stacks}
    return json.loads(out.read_text()) if out.exists() else {"error": f"client exited {p.returncode}"}


# --- one run -------------------------------------------------------------------------------------


def hsa_host_record(endpoint: str, rig: str, out: Path, duration: float) -> subprocess.Popen | None:
    exe = Path(sys.executable).parent / "hsa-host"
    if not exe.exists():
        return None
    return subprocess.Popen([str(exe), "--connect", endpoint, "--rig", rig, "record", str(out), "--duration",
                             str(duration)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _loop_window(raw: Path, t_a: float, t_b: float, rate_hz: float = 1000.0) -> dict[str, Any]:
    """The loop's figures over the cycles that started in [t_a, t_b] (CLOCK_MONOTONIC, the target's
    ``t_mono`` column: the same clock as this process's time.monotonic()). ``periods_skipped``: periods
    of the window in which no cycle ran (the loop skips the periods an overrun has passed; a sample
    lost in transit would count here too, see the telemetry loss)."""
    if not raw.exists():
        return {"error": "the measuring subscriber left no samples", "samples": 0, "expected": 0,
                "periods": 0, "periods_skipped": None, "lateness_us": {"n": 0}, "over_1ms": None,
                "tet_us": {"n": 0}}
    with np.load(raw) as z:
        seq, tm, late, tet = z["seq"], z["t_mono"], z["lateness_us"], z["tet_us"]
    m = (tm >= t_a) & (tm <= t_b)
    lt, tt = late[m], tet[m]
    span = [int(seq[m].min()), int(seq[m].max())] if m.any() else [None, None]
    periods = int(round((t_b - t_a) * rate_hz))
    return {"window_s": [t_a, t_b], "window_seq": span, "samples": int(m.sum()),
            "expected": int(span[1] - span[0] + 1) if m.any() else 0, "periods": periods,
            "periods_skipped": max(0, periods - int(m.sum())), "lateness_us": pcts(lt),
            "over_1ms": int((lt > 1000.0).sum()), "tet_us": pcts(tt)}


def _final_status(op: Operator, res: dict[str, Any]) -> dict[str, Any]:
    """The status at the end of a run; {} (noted in ``res["problems"]``) when three tries of 10 s
    get no reply, so that one stalled target does not lose the other runs' figures."""
    for _ in range(3):
        try:
            return op.q("status", timeout=10.0)
        except (TimeoutError, P.ProtocolError) as exc:
            res.setdefault("problems", []).append(f"final status: {exc}")
    return {}


def one_run(a: argparse.Namespace, scenario: str, cpu: int | None, ct_exe: str | None) -> dict[str, Any]:
    """One run of ``a.duration`` s under the load of ``scenario``; every figure of the run."""
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        args = ["--rig-config", str(loose_rig(tmp)), "--priority", str(a.priority), "--cpu",
                str(cpu if cpu is not None else -1), "--blackbox-dir", str(tmp / "bb"), *a.target_arg]
        tgt = Target(args, tmp / "target.log")
        procs: list[subprocess.Popen] = []
        res: dict[str, Any] = {"scenario": scenario}
        op = None
        try:
            op = Operator(tgt.endpoint, tgt.rig)
            events: list[dict] = []

            def on_event(sample) -> None:
                with contextlib.suppress(P.ProtocolError):
                    events.append(P.decode_event(sample.payload.to_bytes()))

            ev_sub = op.s.declare_subscriber(keys.events(tgt.rig), on_event)
            subs = [start_subscriber(tgt.endpoint, tgt.rig, tmp / "sub0.json", raw=tmp / "sub0.npz"),
                    start_subscriber(tgt.endpoint, tgt.rig, tmp / "sub1.json")]
            procs += subs
            op.start_tracking()
            traj0 = op.q("status")["trajectory"]
            rec = None if a.no_record else hsa_host_record(tgt.endpoint, tgt.rig, tmp / "run.mcap",
                                                           a.duration + 3.0)
            if rec is not None:
                procs.append(rec)
            kinds = ["status", "gains"] + (["garbage"] if scenario == "garbage" else [])
            clients = {k: start_client(k, tgt.endpoint, tgt.rig, tmp / f"client-{k}.json", a.garbage_rate)
                       for k in kinds}
            procs += clients.values()
            time.sleep(1.0)  # the load is running
            m = re.search(r"rt_pid=(\d+)", tgt.log())
            ours = {os.getpid(), tgt.proc.pid, *(p.pid for p in procs)} | ({int(m.group(1))} if m else set())
            res["rt_competitors"] = rt.rt_threads_on(cpu, a.priority, ours)
            ct = None
            ct_out: dict[str, Any] = {}
            t0 = time.monotonic()
            if ct_exe is not None:
                cmd = cyclictest_cmd(ct_exe, a.duration, a.priority + 1, cpu)
                res["cyclictest_cmd"] = " ".join(cmd)
                ct = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

                def wait_ct() -> None:
                    try:
                        ct_out["out"], ct_out["err"] = ct.communicate(timeout=a.duration + 60)
                    except subprocess.TimeoutExpired:
                        ct.kill()
                        ct_out["err"] = "cyclictest did not end"
                    ct_out["t_end"] = time.monotonic()

                ct_thread = threading.Thread(target=wait_ct, daemon=True)
                ct_thread.start()
            estop_ms: list[float] = []  # request to reply
            fault_ms: list[float] = []  # request to the loop's trip (the valve at null)
            estop_bad: list[str] = []
            period = a.duration / (a.estops + 1) if a.estops > 0 else math.inf
            k = 1
            while time.monotonic() - t0 < a.duration:
                t_next = t0 + k * period
                if k <= a.estops and time.monotonic() >= t_next:
                    k += 1
                    try:
                        t1 = time.monotonic_ns()  # the target's clock too: one machine, CLOCK_MONOTONIC
                        r = op.q("estop", reason="bench_loop estop round trip")
                        estop_ms.append((time.monotonic_ns() - t1) * 1e-6)
                        if r.get("state") != "FAULT":
                            estop_bad.append(f"estop replied state {r.get('state')}")
                        tripped = r.get("tripped_ns")
                        if isinstance(tripped, int) and t1 <= tripped <= t1 + round(estop_ms[-1] * 1e6):
                            fault_ms.append((tripped - t1) * 1e-6)
                        else:
                            estop_bad.append(f"estop's tripped_ns {tripped!r} is not within its round trip")
                        op.q("reset")
                        op.q("arm")
                        op.q("start")
                    except (P.ProtocolError, TimeoutError) as exc:
                        estop_bad.append(f"{type(exc).__name__}: {exc}")
                    continue
                time.sleep(min(0.01, max(0.0, t0 + a.duration - time.monotonic())))
            t_b = t0 + a.duration
            if ct is not None:
                ct_thread.join(a.duration + 70)
                t_b = ct_out.get("t_end", t_b)
                if ct.returncode == 0 and "out" in ct_out:
                    res["cyclictest_us"] = parse_cyclictest(ct_out["out"])
                else:
                    err = str(ct_out.get("err")).strip()[-300:]
                    res["cyclictest_us"] = {"error": f"cyclictest exited {ct.returncode}: {err}"}
            else:
                res["cyclictest_us"] = {"error": "cyclictest not installed"}
            seen = {c["tid"] for c in res["rt_competitors"]}
            ours |= {ct.pid} if ct is not None else set()
            res["rt_competitors"] += [c for c in rt.rt_threads_on(cpu, a.priority, ours)
                                      if c["tid"] not in seen]
            t_w = time.monotonic()
            res["phase_s"] = {"window": t_w - t0}
            st = _final_status(op, res)
            for p in clients.values():  # all at once: each may wait for its last replies
                p.send_signal(signal.SIGINT)
            res["clients"] = {k: stop_client(p, tmp / f"client-{k}.json") for k, p in clients.items()}
            for verb in ("stop", "disarm"):  # before the operator leaves, which would trip operator_lost
                with contextlib.suppress(P.ProtocolError, TimeoutError):
                    op.q(verb)
            for p in subs:
                p.send_signal(signal.SIGINT)
            tel = [stop_subscriber(p, tmp / f"sub{i}.json") for i, p in enumerate(subs)]
            rec_info: dict[str, Any] = {}
            if rec is not None:
                try:
                    _, err = rec.communicate(timeout=30)
                    rec_info = {"exit": rec.returncode, "stderr": err.decode()[-300:]}
                    if (tmp / "run.mcap").exists():
                        from hsa_rig.host.record import read_recording

                        rr = read_recording(tmp / "run.mcap")
                        rec_info.update(samples=rr.samples, lost=int(rr.lost), complete=rr.complete)
                except subprocess.TimeoutExpired:
                    rec.kill()
                    rec_info = {"exit": None, "error": "hsa-host record did not end"}
            else:
                rec_info = {"error": "no recorder (--no-record, or hsa-host not installed)"}
            ev_sub.undeclare()
            res["loop"] = _loop_window(tmp / "sub0.npz", t0, t_b)
            res["phase_s"]["teardown"] = time.monotonic() - t_w
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            if op is not None:
                with contextlib.suppress(Exception):
                    op.close()
            rc = tgt.stop()
            res["target_log_tail"] = (tmp / "target.log").read_text(errors="replace")[-1500:]
    faults = [e for e in events if e.get("kind") == "fault" and e.get("fault") != "estop"]
    n_estop = sum(1 for e in events if e.get("kind") == "fault" and e.get("fault") == "estop")
    res["events"] = {"received": len(events), "estop_faults": n_estop}
    for i, t in enumerate(tel):
        if "error" in t:
            res.setdefault("problems", []).append(f"subscriber {i}: {t['error']}")
    losses = [t["lost"] for t in tel if t.get("lost") is not None] + \
        ([rec_info["lost"]] if "lost" in rec_info else [])
    res.update({
        "telemetry": {"subscribers": tel, "lost": max(losses) if losses else None},
        "recorder": rec_info, "target_exit": rc, "final_state": st.get("state"),
        "final_fault": st.get("fault"), "overruns": st.get("loop", {}).get("overruns"),
        "missed": st.get("loop", {}).get("missed"), "rt": st.get("rt"),
        "estop_rtt_ms": pcts(estop_ms), "estop_fault_ms": pcts(fault_ms), "estop_problems": estop_bad,
        "gains_rtt_ms": res["clients"]["gains"].get("gains", {}).get("rtt_ms", {"n": 0}),
        "faults": [{"fault": e.get("fault"), "text": e.get("text"), "t": e.get("t")} for e in faults],
        "trajectory_unchanged": st.get("trajectory") == traj0 if st else None,
        "refusals_not_bad_value": {k: v.get("codes", {}) for k, v in (
            ("status", res["clients"]["status"].get("status", {})),
            ("gains", res["clients"]["gains"].get("gains", {}))) if set(v.get("codes", {})) - {"ok"}},
    })
    ct_p99 = res["cyclictest_us"].get("p99")
    lp99 = res["loop"]["lateness_us"].get("p99")
    res["ratio_p99"] = lp99 / ct_p99 if ct_p99 and lp99 is not None else None
    return res


# --- report --------------------------------------------------------------------------------------


FIGURES: list[tuple[str, tuple[str, ...], str]] = [  # label, path in a run's result, format
    ("loop lateness p50 us", ("loop", "lateness_us", "p50"), ".1f"),
    ("loop lateness p99 us", ("loop", "lateness_us", "p99"), ".1f"),
    ("loop lateness p99.9 us", ("loop", "lateness_us", "p999"), ".1f"),
    ("loop lateness max us", ("loop", "lateness_us", "max"), ".0f"),
    ("loop cycles > 1 ms", ("loop", "over_1ms"), ".0f"),
    ("loop periods skipped", ("loop", "periods_skipped"), ".0f"),
    ("cyclictest p50 us", ("cyclictest_us", "p50"), ".1f"),
    ("cyclictest p99 us", ("cyclictest_us", "p99"), ".1f"),
    ("cyclictest p99.9 us", ("cyclictest_us", "p999"), ".1f"),
    ("cyclictest max us", ("cyclictest_us", "max"), ".0f"),
    ("cyclictest > 1 ms", ("cyclictest_us", "over_1ms"), ".0f"),
    ("ratio p99 loop/ct", ("ratio_p99",), ".2f"),
    ("TET p50 us", ("loop", "tet_us", "p50"), ".1f"),
    ("TET p99 us", ("loop", "tet_us", "p99"), ".1f"),
    ("TET max us", ("loop", "tet_us", "max"), ".0f"),
    ("gains set p50 ms", ("gains_rtt_ms", "p50"), ".2f"),
    ("gains set p99 ms", ("gains_rtt_ms", "p99"), ".2f"),
    ("estop->FAULT p50 ms", ("estop_fault_ms", "p50"), ".2f"),
    ("estop->FAULT p99 ms", ("estop_fault_ms", "p99"), ".2f"),
    ("estop->FAULT max ms", ("estop_fault_ms", "max"), ".2f"),
    ("estop round trip p99 ms", ("estop_rtt_ms", "p99"), ".2f"),
    ("status p99 ms", ("clients", "status", "status", "rtt_ms", "p99"), ".2f"),
    ("faults (not estop)", ("n_faults",), ".0f"),
    ("overruns", ("overruns",), ".0f"),
    ("telemetry lost", ("telemetry", "lost"), ".0f"),
]


def _get(d: Any, path: tuple[str, ...]) -> float | None:
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return float(d) if isinstance(d, int | float) and not isinstance(d, bool) else None


def summarize(runs: list[dict]) -> dict[str, dict[str, float | None]]:
    out = {}
    for label, path, _ in FIGURES:
        v = [x for x in (_get(r, path) for r in runs) if x is not None and math.isfinite(x)]
        out[label] = {"median": statistics.median(v) if v else None, "min": min(v) if v else None,
                      "max": max(v) if v else None, "n": len(v)}
    return out


def verdicts(runs: list[dict], summ: dict[str, dict]) -> list[dict[str, Any]]:
    def med(label: str) -> float | None:
        return summ[label]["median"]

    def line(goal: str, ok: bool | None, text: str) -> dict[str, Any]:
        return {"goal": goal, "met": ok, "text": text}

    out = []
    r, lp, cp = med("ratio p99 loop/ct"), med("loop lateness p99 us"), med("cyclictest p99 us")
    out.append(line(f"lateness p99 <= {GOAL_RATIO}x concurrent cyclictest p99 (median)",
                    None if r is None else r <= GOAL_RATIO,
                    "cyclictest missing" if r is None else
                    f"ratio {r:.2f} (loop {lp:.1f} us, cyclictest {cp:.1f} us)"))
    lo, co = med("loop cycles > 1 ms"), med("cyclictest > 1 ms")
    out.append(line(f"cycles > 1 ms <= {GOAL_RATIO}x cyclictest's (median)",
                    None if co is None or lo is None else lo <= GOAL_RATIO * co,
                    "cyclictest missing" if co is None else f"loop {lo:g}, cyclictest {co:g}"))
    nf = sum(r["n_faults"] for r in runs)
    names = sorted({f["fault"] for r in runs for f in r["faults"]})
    out.append(line("no fault in any run", nf == 0,
                    f"{nf} fault(s) in {sum(1 for r in runs if r['n_faults'])} of {len(runs)} runs"
                    + (f": {', '.join(map(str, names))}" if names else "")))
    lost = [r["telemetry"]["lost"] for r in runs]
    out.append(line("telemetry lost == 0 in every run (10-minute goal: bench_latency.py --duration 600)",
                    None if any(x is None for x in lost) else sum(lost) == 0,
                    f"lost per run {lost}"))
    for goal, label, lim, unit in (
            (f"TET p99 <= {GOAL_TET_US:g} us (median)", "TET p99 us", GOAL_TET_US, "us"),
            (f"gains set p99 < {GOAL_GAINS_MS:g} ms (median)", "gains set p99 ms", GOAL_GAINS_MS, "ms"),
            (f"estop->FAULT p99 < {GOAL_ESTOP_MS:g} ms (median)", "estop->FAULT p99 ms", GOAL_ESTOP_MS,
             "ms")):
        v = med(label)
        ok = None if v is None else (v <= lim if unit == "us" else v < lim)
        out.append(line(goal, ok, "not measured" if v is None else f"{v:.2f} {unit}"))
    return out


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_run(i: int, r: dict) -> None:
    lo, ct, tt = r["loop"]["lateness_us"], r["cyclictest_us"], r["loop"]["tet_us"]
    g, e, rt_e = r["gains_rtt_ms"], r["estop_fault_ms"], r["estop_rtt_ms"]
    def quad(d: dict) -> str:
        return "/".join(_fmt(d.get(k), ".0f") for k in ("p50", "p99", "p999", "max"))

    print(f"  run {i + 1} [{r['scenario']}]: lateness p50/p99/p99.9/max {quad(lo)} us, >1ms "
          f"{r['loop']['over_1ms']}; cyclictest {quad(ct)} us, >1ms {ct.get('over_1ms', '-')}; "
          f"ratio {_fmt(r['ratio_p99'], '.2f')}", flush=True)
    print(f"      TET p99 {_fmt(tt.get('p99'), '.0f')} us; gains p50/p99 {_fmt(g.get('p50'), '.2f')}/"
          f"{_fmt(g.get('p99'), '.2f')} ms (n {g.get('n', 0)}); estop->FAULT p50/p99 "
          f"{_fmt(e.get('p50'), '.2f')}/{_fmt(e.get('p99'), '.2f')} ms (n {e.get('n', 0)}), round trip p99 "
          f"{_fmt(rt_e.get('p99'), '.2f')} ms; faults {r['n_faults']}; overruns "
          f"{r['overruns']}; lost {r['telemetry']['lost']}; cycles {r['loop']['samples']} of "
          f"{r['loop']['periods']} periods", flush=True)
    notes = []
    if r.get("rt_competitors"):
        notes.append(f"NOT REPRESENTATIVE: {len(r['rt_competitors'])} other real-time thread(s) at "
                     f"FIFO/RR >= the loop's priority may run on its CPU: "
                     + ", ".join(f"pid {c['pid']} prio {c['priority']} ({c['cmd'][:60]})"
                                 for c in r["rt_competitors"][:4]))
    if "error" in ct:
        notes.append(f"cyclictest: {ct['error']}")
    for pr in r.get("problems", []):
        notes.append(pr)
    if r["faults"]:
        notes.append("faults: " + "; ".join(f"{f['fault']} ({f['text']})" for f in r["faults"]))
    if r["estop_problems"]:
        notes.append("estop: " + "; ".join(r["estop_problems"][:3]))
    if r["refusals_not_bad_value"]:
        notes.append(f"status/gains replies not ok: {r['refusals_not_bad_value']}")
    gb = r["clients"].get("garbage")
    if gb is not None:
        rates = {k: round(gb.get(k, {}).get("rate_per_s", 0.0), 1) for k in ("garbage", "big")}
        notes.append(f"garbage sent/s {rates['garbage']}, 16 MB sent/s {rates['big']}, "
                     f"trajectory unchanged {r['trajectory_unchanged']}")
        if gb.get("unexpected"):
            notes.append(f"garbage replies other than bad_value/bad_payload: {gb['unexpected']}")
    for k, c in r["clients"].items():
        if "error" in c or c.get("stuck_in_a_send"):
            why = c.get("error") or f"a thread stuck in a send: {c['stuck_in_a_send']}"
            notes.append(f"{k} client: {why}")
    for k in ("status", "gains"):
        c = r["clients"].get(k, {}).get(k, {})
        if c.get("behind") or c.get("skipped_too_many_outstanding"):
            notes.append(f"{k} client fell behind its pace {c['behind']} times, skipped "
                         f"{c.get('skipped_too_many_outstanding')} sends for too many unanswered "
                         f"({c.get('rate_per_s', 0):.0f}/s)")
    if r["recorder"].get("exit") not in (0, None) or "error" in r["recorder"]:
        notes.append(f"recorder: {r['recorder']}")
    for n in notes:
        print(f"      {n}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--client", nargs=4, metavar=("KIND", "ENDPOINT", "RIG", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of each run (default 60)")
    ap.add_argument("--runs", type=int, default=5, help="runs of each scenario (default 5)")
    ap.add_argument("--scenario", choices=("load", "garbage", "both"), default="both",
                    help="load: recorder, subscribers, status and gains clients, estops; garbage: the same "
                         "plus garbage and 16 MB payloads to cmd/trajectory; both (default)")
    ap.add_argument("--priority", type=int, default=80,
                    help="SCHED_FIFO priority of the loop (default 80); cyclictest runs one above")
    ap.add_argument("--cpu", type=int, default=None, help="CPU of both (default: the last CPU)")
    ap.add_argument("--estops", type=int, default=30,
                    help="estop -> reset -> arm -> start cycles paced through each run (default 30)")
    ap.add_argument("--garbage-rate", type=float, default=10.0,
                    help="garbage payloads/s and 16 MB payloads/s, each (default 10)")
    ap.add_argument("--target-arg", action="append", default=[], metavar="ARG",
                    help="extra hsa-target argument (repeatable), e.g. --target-arg=--comms-timeout=1")
    ap.add_argument("--no-record", action="store_true", help="no hsa-host record")
    ap.add_argument("--no-install", action="store_true", help="never apt-get install cyclictest")
    ap.add_argument("--json", metavar="OUT", help="write every figure as JSON")
    a = ap.parse_args(argv)
    if a.client:
        return client(*a.client, garbage_rate=a.garbage_rate)
    if a.runs < 1 or not a.duration > 0:
        ap.error("--runs must be >= 1 and --duration > 0")
    cpu = a.cpu if a.cpu is not None else rt.default_cpu()
    ct_exe = ensure_cyclictest(install=not a.no_install)
    scenarios = ["load", "garbage"] if a.scenario == "both" else [a.scenario]
    res: dict[str, Any] = {"duration_s": a.duration, "runs": a.runs, "priority": a.priority, "cpu": cpu,
                           "estops_per_run": a.estops, "garbage_rate": a.garbage_rate,
                           "cyclictest": ct_exe, "target_args": a.target_arg, "scenarios": {}}
    print(f"{a.runs} run(s) x {a.duration:g} s of {', '.join(scenarios)}; loop FIFO {a.priority} on cpu "
          f"{cpu}; "
          + (f"cyclictest -p {a.priority + 1} -i {CT_INTERVAL_US} on the same cpu at the same time"
             if ct_exe else "no cyclictest"), flush=True)
    for sc in scenarios:
        runs: list[dict] = []
        failed: list[dict] = []
        for i in range(a.runs):
            try:
                r = one_run(a, sc, cpu, ct_exe)
            except Exception as exc:  # noqa: BLE001 - one broken run must not lose the others' figures
                print(f"  run {i + 1} [{sc}]: FAILED ({type(exc).__name__}: {exc}); not counted", flush=True)
                failed.append({"run": i + 1, "error": f"{type(exc).__name__}: {exc}"})
                continue
            r["n_faults"] = len(r["faults"])
            runs.append(r)
            print_run(i, r)
        if not runs:
            res["scenarios"][sc] = {"runs": [], "failed": failed}
            print(f"[{sc}] every run failed\n", flush=True)
            continue
        summ = summarize(runs)
        ver = verdicts(runs, summ)
        res["scenarios"][sc] = {"runs": runs, "failed": failed, "summary": summ, "verdicts": ver}
        if failed:
            print(f"  !! {len(failed)} run(s) failed and are not counted: {failed}")
        print(f"\n[{sc}] median [min-max] over {len(runs)} run(s):")
        for label, _, spec in FIGURES:
            s = summ[label]
            rng = f"[{_fmt(s['min'], spec)}-{_fmt(s['max'], spec)}]"
            print(f"  {label:24s}{_fmt(s['median'], spec):>10s}  {rng}")
        shared = sum(1 for r in runs if r.get("rt_competitors"))
        if shared:
            print(f"  !! {shared} of {len(runs)} run(s) shared the loop's CPU with other real-time threads "
                  f"at its priority or above: the loop's figures are not representative")
        print(f"[{sc}] goals:")
        for v in ver:
            tag = "n/a" if v["met"] is None else "met" if v["met"] else "NOT met"
            print(f"  [{tag}] {v['goal']}: {v['text']}")
        print(flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
