"""Issue 9 point 5 with real processes: a host that sleeps 100 ms per telemetry batch
(tests/slow_subscriber.py, its own process, as a second host would be) loses only its own samples;
beside it the recorder (``hsa-host record``, its own process) records every sample and another
host (the same script, not sleeping, its own process at nice -10) gets every batch with no gap over
50 ms beyond a stall of the machine: of the target's own loop, which its recorded lateness shows
(protocol/streams.py says how), or of every CPU the communication process may run on, which a
SCHED_FIFO 1 witness on each shows (tests/cpu_witness.py). README.md (Architecture) has the
figures: beside a CPU-bound process on each CPU the largest gap was 14.8-21.0 ms (11 runs of this
test alone), but 53.0 ms once in two whole-suite runs under that load (before the witnesses; the
publisher and its send held ~35 ms, cause not known); 32.7-36.9 ms (3 runs) with the target's
communication process at nice 0 (``--comms-nice 0``). Before, with both at nice 0 and the other
host in the test's own process, this test failed 4 of 10 such runs (gaps up to 59 ms).

Why the other host runs at nice -10: beside CPU-bound processes a nice-0 host waits for a CPU
(seen: 30 ms between the target's put and this host's callback) whatever the target does; at the
communication process's nice (target/daemon.py ``COMMS_NICE``) its arrival times show what the
target delivered, which is what this test is about.

The target runs with a 16 KiB socket send buffer (``--zenoh-config transport/link/tcp/so_sndbuf``)
and the slow host with an 8 KiB receive buffer: on loopback the kernel's autotuned buffers (4 MB
send, up to 32 MB receive) would hold ~20 s of telemetry before the slow reader pushes back at the
target (measured: the first blocked put 17.7 s after a slow reader subscribed, with the default
buffers), so with them the test would pass on the old BLOCK publisher too. With small buffers the
congestion reaches the target within ~1.5 s of the slow host subscribing, and the test checks that
it did: the target must have dropped batches for the slow host before the recording ended (what it
has in its socket buffers, ~25 batches, it reads at 10 a second first). The recorder and the other
subscriber then have less room to absorb their own stalls than with the default buffers, not more.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.record import read_recording
from hsa_rig.target.daemon import COMMS_NICE  # the healthy host's nice too (tests/slow_subscriber.py)

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]
SLOW = Path(__file__).resolve().parent.parent / "slow_subscriber.py"
WITNESS = Path(__file__).resolve().parent.parent / "cpu_witness.py"
SMALL_SNDBUF = "transport/link/tcp/so_sndbuf=16384"
LEAD_S = 4.0  # the slow host subscribes this long before the others: it is congested by then
RECORD_S = 8.0
MAX_GAP_S = 0.050  # issue 9: the other subscriber has no gap over 50 ms
# a stall of the communication CPUs is excused only when the batch after the gap came at most this
# long after it ended: a batch period (10 ms) and the way to the host (1-7 ms measured under load)
RESUME_S = 0.015


def _batches(path: Path) -> list[tuple[int, int, float, float]]:
    """(seq0, n, t_last, arrival) per batch, as tests/slow_subscriber.py wrote them."""
    rows = []
    for ln in path.read_text().splitlines():
        if ln.strip():
            seq0, n, t_last, arrival = ln.split()
            rows.append((int(seq0), int(n), float(t_last), float(arrival)))
    return rows


def _lost(batches: list[tuple[int, int]]) -> tuple[int, int | None]:
    """(samples missing between consecutive batches, seq of the first missing one)."""
    lost, first = 0, None
    for (s0, n), (s1, _) in zip(batches, batches[1:], strict=False):
        if s1 > s0 + n:
            lost += s1 - s0 - n
            first = s0 + n if first is None else first
    return lost, first


def _stalls(paths: list[Path]) -> list[tuple[float, float]]:
    """The intervals (t0, t1) in which every witnessed CPU was stalled at once (tests/cpu_witness.py
    files, one per CPU): a thread of the communication process could run on none of them."""
    common: list[tuple[float, float]] | None = None
    for path in paths:
        mine = []
        for ln in path.read_text().splitlines():
            due, late = map(float, ln.split())
            mine.append((due, due + late))
        if common is None:
            common = mine
        else:
            common = [(max(a0, b0), min(a1, b1)) for a0, a1 in common for b0, b1 in mine
                      if max(a0, b0) < min(a1, b1)]
    return common or []


def _witnesses(cpus: set[int], tmp_path: Path) -> tuple[list[subprocess.Popen], list[Path]]:
    """One tests/cpu_witness.py per CPU of ``cpus``, ready; none where SCHED_FIFO is not permitted."""
    procs: list[subprocess.Popen] = []
    paths: list[Path] = []
    try:
        for cpu in sorted(cpus):
            path = tmp_path / f"witness-cpu{cpu}.txt"
            p = subprocess.Popen([sys.executable, str(WITNESS), str(path), "--cpu", str(cpu)],
                                 stdout=subprocess.PIPE, text=True)
            procs.append(p)
            if p.stdout.readline().strip() != "ready":
                break
            paths.append(path)
        else:
            return procs, paths
    except BaseException:
        _end(procs)
        raise
    _end(procs)
    return [], []


def _end(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()
        if p.stdout is not None:
            p.stdout.close()


def test_a_slow_subscriber_loses_only_its_own_samples(start_target, tmp_path):
    target = start_target("--zenoh-config", SMALL_SNDBUF)
    slow_out, other_out = tmp_path / "slow.txt", tmp_path / "other.txt"
    host = [sys.executable, str(SLOW), target.endpoint, target.rig]
    slow = subprocess.Popen([*host, str(slow_out), "--sleep", "0.1", "--rcvbuf", "8192"],
                            stdout=subprocess.PIPE, text=True)
    other = None
    witnesses: list[subprocess.Popen] = []
    out = tmp_path / "run.mcap"
    try:
        assert slow.stdout.readline().strip() == "subscribed"
        time.sleep(LEAD_S)
        with RigClient(target.endpoint, target.rig, operator=False) as c:
            rt_steps = c.status()["rt"]
        # a loop at SCHED_FIFO cannot be held by the communication process's publishing
        fifo = rt_steps.get("sched_fifo") == "ok"
        other = subprocess.Popen([*host, str(other_out), "--nice", str(COMMS_NICE)],
                                 stdout=subprocess.PIPE, text=True)
        assert other.stdout.readline().strip() == "subscribed"
        # both as this test means them (a negative nice needs the privilege SCHED_FIFO needs): said
        # with every result, so a run without it is not mistaken for one with it
        nices = f"communication process nice {COMMS_NICE}: {rt_steps.get('comms_nice')}, other host's " \
                f"nice {os.getpriority(os.PRIO_PROCESS, other.pid)}"
        # what the machine took from the CPUs the communication process runs on (off the loop's)
        comms_cpus = os.sched_getaffinity(target.proc.pid)
        witnesses, witnessed = _witnesses(comms_cpus, tmp_path)
        r = subprocess.run([*HOST, "--connect", target.endpoint, "--rig", target.rig, "record", str(out),
                            "--duration", str(RECORD_S), "--json"],
                           capture_output=True, text=True, timeout=60)
        with RigClient(target.endpoint, target.rig, operator=False) as c:
            gcs = c.status()["comms"]  # every thread of the communication process waits out a collection
        for w in witnesses:
            w.terminate()
            code = w.wait(timeout=10)
            assert code == 0, f"a CPU witness (tests/cpu_witness.py) ended with {code}"
    finally:
        _end([p for p in (slow, other, *witnesses) if p is not None])
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)

    rec = read_recording(out)
    slow_batches = _batches(slow_out)
    slow_lost, slow_first_lost = _lost([(b[0], b[1]) for b in slow_batches])
    # the other host's batches while the recorder ran, with the one before and the one after (it
    # subscribed before the recorder started and was stopped after it ended)
    every = _batches(other_out)
    inside = [j for j, b in enumerate(every) if b[0] + b[1] > res["first_seq"] and b[0] <= res["last_seq"]]
    assert len(inside) > 1, f"the other host got {len(inside)} batches while the recorder ran ({nices})"
    arrivals = [(b[3], b[0], b[1], b[2]) for b in every[max(inside[0] - 1, 0):inside[-1] + 2]]
    assert arrivals[0][1] <= res["first_seq"] and arrivals[-1][1] + arrivals[-1][2] > res["last_seq"], \
        f"the other host's batches do not span the recording: {arrivals[0][1:3]} .. {arrivals[-1][1:3]}"
    other_lost, _ = _lost([(a[1], a[2]) for a in arrivals])
    gaps = [b[0] - a[0] for a, b in zip(arrivals, arrivals[1:], strict=False)]
    i = max(range(len(gaps)), key=gaps.__getitem__)
    # what the way to this subscriber added to a gap beyond the target's own publication (the target
    # time between the two batches' last samples): not asserted, printed to tell the two apart
    added = max(g - (b[3] - a[3]) for g, a, b in zip(gaps, arrivals, arrivals[1:], strict=False))
    stalls = _stalls(witnessed)
    longest = max((t1 - t0 for t0, t1 in stalls), default=0.0)
    witness = (f"CPU {','.join(map(str, sorted(comms_cpus)))} (the communication process's): "
               f"{len(stalls)} stalls over 2 ms (of all of them at once), at most {longest * 1e3:.1f} ms"
               if witnessed else "no CPU witness (SCHED_FIFO not permitted)")
    print(f"\nslow host: {len(slow_batches)} batches, {slow_lost} samples lost (first at seq "
          f"{slow_first_lost}); recording: {rec.samples} samples, {res['recovered']} recovered from the "
          f"cache, {rec.lost} lost; other: {len(arrivals)} batches, {other_lost} samples lost, largest gap "
          f"{gaps[i] * 1e3:.1f} ms (the batch after it: {arrivals[i + 1][2]} samples), at most "
          f"{added * 1e3:.1f} ms added on the way; {nices}; the communication process's garbage "
          f"collector: {gcs['gc_collections']} collections, longest {gcs['gc_max_ms']:.1f} ms, "
          f"{gcs['gc_full']} full, longest {gcs['gc_full_max_ms']:.1f} ms; {witness}")

    # the recording has every sample
    assert rec.complete and rec.gaps == [] and rec.lost == 0, (rec.gaps, res)
    assert res["lost"] == 0 and res["end"] == "duration", res
    assert rec.samples == res["last_seq"] - res["first_seq"] + 1 >= RECORD_S * 1000

    # the other subscriber: every batch, no gap over 50 ms beyond a stall of the machine, seen by
    # the loop or by the witnesses; the larger of the two is excused, not their sum.
    # - The loop's: when this VM takes the loop's CPU, the loop makes nothing meanwhile (no
    #   subscriber can get what was not made) and its first cycle after starts that late: the
    #   largest lateness_us among the samples of the batch after a gap is a stall of the loop inside
    #   it (a stall during a cycle's step is not seen that way, so a gap is excused less, never
    #   more). Only a loop at SCHED_FIFO is excused: at normal priority a busy publisher could be
    #   what held it.
    # - The communication process's: the time inside the gap in which every CPU it may run on was
    #   stalled at once, as a SCHED_FIFO 1 witness on each saw it (tests/cpu_witness.py; seen once:
    #   the publisher and zenoh's send both held ~35 ms while the loop ran on). No normal task, the
    #   target's or another's, ran there then. Only a stall that ended at most RESUME_S before the
    #   batch after the gap arrived is excused: a stall inside a gap the target made longer by
    #   itself (waiting on a lock, say) would otherwise be taken off that wait.
    # (A batch of many more than 10 samples after a gap with nothing excused says the publisher
    # was late; it counts against the bound.)
    assert other_lost == 0, f"the other subscriber lost {other_lost} samples"
    seq = np.asarray(rec.data["seq"], dtype=np.int64)
    late_s = np.asarray(rec.data["lateness_us"], dtype=float) * 1e-6
    worst_j, worst = 0, -1.0
    for j, (a, b) in enumerate(zip(arrivals, arrivals[1:], strict=False)):
        lo, hi = np.searchsorted(seq, [a[1] + a[2], b[1] + b[2]])  # the samples of batch b
        stall = float(np.max(late_s[lo:hi])) if hi > lo and fifo else 0.0
        held = max((min(t1, b[0]) - max(t0, a[0]) for t0, t1 in stalls if b[0] - t1 <= RESUME_S),
                   default=0.0)
        stall = max(stall, held)
        if gaps[j] - stall > worst:
            worst_j, worst = j, gaps[j] - stall
    assert worst <= MAX_GAP_S, (f"the other subscriber's gap beyond the machine's stall: {worst * 1e3:.1f} "
                                f"ms (gap {gaps[worst_j] * 1e3:.1f} ms, then a batch of "
                                f"{arrivals[worst_j + 1][2]} samples; {nices}; the communication "
                                f"process's garbage collector: {gcs}; {witness})")

    # and the slow host was congested meanwhile: the target dropped batches for it (BLOCK would not)
    assert slow_lost > 0 and slow_first_lost is not None and slow_first_lost < res["last_seq"], \
        f"the target dropped nothing for the slow host before the recording ended ({len(slow_batches)} " \
        "batches)"


def test_the_cpu_witness_sees_a_stall_and_only_a_common_one_counts(tmp_path):
    """tests/cpu_witness.py, which the test above trusts to excuse a gap: a witness held 80 ms (by
    SIGSTOP, as a taken CPU would hold it) notes one wake-up at least that late, minus its period;
    and with two CPUs, only the time both were stalled is taken."""
    procs, paths = _witnesses({min(os.sched_getaffinity(0))}, tmp_path)
    if not procs:
        pytest.skip("SCHED_FIFO not permitted: the slow-subscriber test excuses nothing then")
    w, path = procs[0], paths[0]
    try:
        time.sleep(0.3)
        t_stop = time.monotonic()
        w.send_signal(signal.SIGSTOP)
        time.sleep(0.08)
        w.send_signal(signal.SIGCONT)
        t_cont = time.monotonic()
        time.sleep(0.2)
        w.terminate()
        assert w.wait(timeout=10) == 0
    finally:
        if w.poll() is None:
            w.kill()
            w.wait()
    stalls = _stalls([path])
    held = [(t0, t1) for t0, t1 in stalls if t1 - t0 >= 0.08 - 0.001]
    assert len(held) == 1, stalls
    assert t_stop - 0.001 <= held[0][0] <= t_cont and held[0][1] >= t_cont - 0.001, (held, t_stop, t_cont)

    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("10.0 0.030\n20.0 0.010\n")
    b.write_text("10.02 0.040\n30.0 0.050\n")
    assert _stalls([a, b]) == [(10.02, 10.03)]
    assert _stalls([a]) == [(10.0, 10.03), (20.0, 20.01)]
