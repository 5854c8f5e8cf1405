"""The real ``hsa-target`` process driven by raw zenoh sessions from the test (no host code):
every verb, every malformed command class answered with its error while the loop keeps its period
and telemetry stays contiguous, operator loss (closed and hung host) -> operator_lost, SIGTERM -> 0.

The targets run a copy of the bench rig with a looser overrun policy (900 missed deadlines in 1000
cycles) so that this VM's multi-millisecond scheduling stalls, which cyclictest sees too, do not trip
an overrun fault in the middle of a test; the policy itself is tested in tests/test_target_loop.py.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hsa_rig import protocol as P
from hsa_rig.drivers.config import CONFIG_DIR
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import target_command
from hsa_rig.protocol import keys

pytestmark = pytest.mark.integration

ENDLESS = {"type": "sine", "amplitude": "5 mm", "frequency": 1.0, "duration": "inf"}


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    text = (CONFIG_DIR / "rig" / "bench.toml").read_text()
    assert "overrun_max = 50" in text
    p = tmp_path_factory.mktemp("rig") / "bench-loose.toml"
    p.write_text(text.replace("overrun_max = 50", "overrun_max = 900"))
    return str(p)


class Raw:
    """A raw protocol client over one zenoh session."""

    def __init__(self, session, rig: str) -> None:
        self.s, self.rig = session, rig

    def q(self, verb: str, payload=None, timeout: float = 5.0, raw: bool = False) -> tuple[bool, dict]:
        body = payload if raw else P.encode({"v": 1, **(payload or {})})
        kw = {} if body is None else {"payload": body}
        replies = list(self.s.get(keys.cmd(self.rig, verb), timeout=timeout, **kw))
        assert len(replies) == 1, f"{verb}: {len(replies)} replies"
        r = replies[0]
        if r.ok is not None:
            return True, P.decode(r.ok.payload.to_bytes())
        return False, P.decode(r.err.payload.to_bytes())

    def ok(self, verb: str, **args) -> dict:
        ok, r = self.q(verb, args)
        assert ok, f"{verb}: {r}"
        return r


class Telemetry:
    def __init__(self, session, rig: str) -> None:
        self.lock = threading.Lock()
        self.batches: list[P.TelemetryBatch] = []
        self.sub = session.declare_subscriber(keys.telemetry(rig), self._on)

    def _on(self, sample) -> None:
        b = P.decode_telemetry(sample.payload.to_bytes())
        with self.lock:
            self.batches.append(b)

    def column(self, name: str) -> np.ndarray:
        with self.lock:
            return np.concatenate([np.asarray(b.fields[name], dtype=float) for b in self.batches])

    def wait_seq(self, seq: int, timeout: float = 5.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                if self.batches and self.batches[-1].seq0 + self.batches[-1].n > seq:
                    return
            time.sleep(0.01)
        raise AssertionError(f"telemetry seq {seq} not received within {timeout} s")

    def contiguous(self) -> bool:
        with self.lock:
            return all(b.seq0 == a.seq0 + a.n for a, b in zip(self.batches, self.batches[1:], strict=False))


@pytest.fixture(scope="module")
def target(start_target_module, rig_file):
    return start_target_module("--rig-config", rig_file)


@pytest.fixture
def client(target, zenoh_connect):
    s = zenoh_connect(target.endpoint)
    token = s.liveliness().declare_token(keys.operator(target.rig, f"test{time.monotonic_ns()}"))
    c = Raw(s, target.rig)
    t_end = time.monotonic() + 3
    while c.ok("status")["operators"] < 1 and time.monotonic() < t_end:
        time.sleep(0.02)
    yield c
    # leave the shared target IDLE for the next test
    st = c.ok("status")["state"]
    if st == "FAULT":
        c.q("reset")
    elif st in ("ARMED", "RUNNING"):
        c.q("disarm")
    token.undeclare()


def test_every_verb(target, client):
    c = client
    st = c.ok("status")
    assert st["state"] == "IDLE" and st["rig"] == target.rig and st["loop"]["rate_hz"] == 1000.0
    assert set(P.messages.STATUS_KEYS) <= set(st)
    assert all(v == "ok" or isinstance(v, str) for v in st["rt"].values())
    # the communication process's start-up objects are out of the collector's reach (target/rt.py
    # freeze_startup_gc: a full collection of them held every thread of it 16 ms), and its pauses
    # are counted
    assert st["rt"]["comms_gc_freeze"] == "ok" and st["comms"]["gc_frozen"] > 10_000, st["comms"]
    assert st["comms"]["gc_collections"] >= st["comms"]["gc_full"] >= 0
    assert st["comms"]["gc_max_ms"] >= st["comms"]["gc_full_max_ms"] >= 0.0
    cfg = c.ok("config")
    assert cfg["backend"] == "sim" and cfg["rig_id"] == target.rig and cfg["rig"]["rate_hz"] == 1000.0
    g = c.ok("gains")
    assert g["controller"] == "astsmc" and "k1" in g["gains"]
    ctrl = c.ok("controller", name="pid")
    assert ctrl["controller"] == "pid" and ctrl["gains_version"] == g["gains_version"] + 1
    ctrl = c.ok("controller", name="astsmc")
    tr = c.ok("trajectory", preset="exp-40mm-5hz")
    assert tr["feasibility"]["ok"] and tr["trajectory"]["duration"] == pytest.approx(2.0)
    assert c.ok("arm")["state"] == "ARMED"
    tel = Telemetry(c.s, target.rig)
    assert c.ok("start")["state"] == "RUNNING"
    time.sleep(0.2)
    k1 = c.ok("gains")["gains"]["k1"]
    r = c.ok("gains", gains={"k1": k1 * 0.9})
    seq = r["applied_at_seq"]
    tel.wait_seq(seq + 10)
    s_col, gv = tel.column("seq"), tel.column("gains_version")
    i = int(np.searchsorted(s_col, seq))
    assert s_col[i] == seq and gv[i] == r["gains_version"] and gv[i - 1] == r["gains_version"] - 1
    assert c.ok("stop")["state"] == "ARMED"
    assert c.ok("disarm")["state"] == "IDLE"
    e = c.ok("estop", reason="integration test")
    assert e["state"] == "FAULT" and e["fault"] == "estop"
    assert c.ok("reset")["state"] == "IDLE"
    assert tel.contiguous()


def test_an_estop_trips_before_its_reply_and_a_malformed_one_changes_nothing(target, client):
    """A well-formed estop trips the loop in the zenoh callback that received it (target/comms.py
    Verbs.estop_now); the reply's ``tripped_ns``, the loop's CLOCK_MONOTONIC at the trip, lies between
    this test's request and the reply (one machine, one clock). A malformed estop, a too long one
    included, is refused and leaves the rig RUNNING."""
    c = client
    c.ok("trajectory", spec=ENDLESS)
    c.ok("arm")
    c.ok("start")
    for body in (P.encode({"v": 1, "reason": 3}), P.encode({"v": 1, "reason": "x" * 300}),
                 P.encode({"v": 1, "reason": "x" * 200, "pad": "y" * 4000}), b"\xc1"):
        ok, r = c.q("estop", body, raw=True)
        assert not ok and r["error"] in ("bad_value", "bad_payload", "unknown_key"), r
        assert c.ok("status")["state"] == "RUNNING"
    t1 = time.monotonic_ns()
    e = c.ok("estop", reason="fast path")
    t2 = time.monotonic_ns()
    assert e["state"] == "FAULT" and e["fault"] == "estop", e
    assert t1 < e["tripped_ns"] < t2, (t1, e["tripped_ns"], t2)
    st = c.ok("status")
    assert st["state"] == "FAULT" and st["fault"] == "estop" and "fast path" in st["fault_detail"], st
    # one that names its sender (cmd/estop/<identity>) says who in the fault, with or without a reason
    # (an unsecured rig: the name is a claim)
    for reason, detail in (("oil on the floor", "oil on the floor (sent by alice, unverified)"),
                           (None, "emergency stop commanded by the operator (sent by alice, unverified)")):
        assert c.ok("reset")["state"] == "IDLE"
        body = P.encode({"v": 1, **({"reason": reason} if reason else {})})
        (r,) = c.s.get(keys.cmd(target.rig, "estop", "alice"), payload=body, timeout=5.0)
        assert r.ok is not None and P.decode(r.ok.payload.to_bytes())["fault"] == "estop"
        st = c.ok("status")
        assert st["state"] == "FAULT" and st["fault_detail"] == detail, st


# The period is judged by cause, not by a lateness percentile: a late cycle (more than one period
# late) is laid at the door of the command whose window (from the status seq just before it to the
# one before the next) it falls in, and a command class fails when it has a late cycle in every one
# of ROUNDS rounds. A stall the commands cause recurs with them; this VM's vCPU stalls of a few ms,
# which cyclictest sees too, fall on random commands (one of them put the p99 of a 0.5 s run at
# 1011 us before).
ROUNDS = 3


def test_every_malformed_command_is_answered_and_the_loop_keeps_its_period(target, client):
    c = client
    tel = Telemetry(c.s, target.rig)
    time.sleep(0.2)
    before = c.ok("status")
    g_before = c.ok("gains")
    huge = {"type": "sine", "amplitude": "100 mm", "frequency": 20.0, "duration": "1 s"}
    cases = [
        ("status", b"\xc1", "bad_payload"), ("gains", None, "bad_payload"),
        ("gains", msgpack.packb([1, 2]), "bad_payload"), ("gains", b"", "bad_payload"),
        ("gains", msgpack.packb({1: 2}), "bad_payload"),
        ("arm", P.encode({"v": 2}), "bad_version"), ("arm", P.encode({}), "bad_version"),
        ("gains", P.encode({"v": 1, "gainz": {}}), "unknown_key"),
        ("gains", P.encode({"v": 1, "gains": {"k1": math.nan}}), "bad_value"),
        ("gains", P.encode({"v": 1, "gains": {"k1": math.inf}}), "bad_value"),
        ("gains", P.encode({"v": 1, "gains": {"k1": "fast"}}), "bad_value"),
        ("gains", P.encode({"v": 1, "gains": {"k1": -1.0}}), "bad_value"),
        ("gains", P.encode({"v": 1, "gains": {"kp": 1.0}}), "bad_value"),
        ("controller", P.encode({"v": 1, "name": "lqr"}), "bad_value"),
        ("trajectory", P.encode({"v": 1, "preset": "../../etc/passwd"}), "bad_value"),
        ("trajectory", P.encode({"v": 1, "preset": "no-such"}), "bad_value"),
        ("trajectory", P.encode({"v": 1, "spec": huge}), "infeasible"),
        ("start", P.encode({"v": 1}), "bad_state"), ("stop", P.encode({"v": 1}), "bad_state"),
        ("fly", P.encode({"v": 1}), "unknown_verb"),
    ]
    starts = []  # per round, per case: the status seq just before the command
    for _ in range(ROUNDS):
        row = []
        for verb, payload, code in cases:
            row.append(c.ok("status")["seq"])
            ok, r = c.q(verb, payload, raw=True)
            assert not ok, (verb, payload)
            assert r["v"] == 1 and r["ok"] is False and r["error"] == code, (verb, payload, r)
            assert r["message"]
        starts.append(row)
    after = c.ok("status")
    assert after["state"] == before["state"] == "IDLE"
    assert c.ok("gains") == g_before
    tel.wait_seq(after["seq"])
    seqs = tel.column("seq")
    assert tel.contiguous() and np.all(np.diff(seqs) == 1) and len(seqs) > 100
    late_seqs = seqs[tel.column("lateness_us") > 1000.0]  # cycles starting more than a period late
    bounds = np.append(np.ravel(starts), after["seq"] + 1)
    hit = np.zeros((ROUNDS, len(cases)), dtype=bool)
    for k in np.searchsorted(bounds, late_seqs, side="right") - 1:
        if 0 <= k < ROUNDS * len(cases):
            hit[k // len(cases), k % len(cases)] = True
    always = [cases[i][:1] + cases[i][2:] for i in np.flatnonzero(hit.all(axis=0))]
    assert not always, (f"late cycles while these commands were handled, in every one of {ROUNDS} "
                        f"rounds: {always} ({len(late_seqs)} late cycles of {len(seqs)})")


def _wait_fault(c: Raw, timeout: float) -> tuple[str | None, float]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        st = c.ok("status")
        if st["state"] == "FAULT":
            return st["fault"], time.monotonic() - t0
        time.sleep(0.01)
    return None, timeout


def test_one_operator_leaving_while_another_remains_trips_nothing(target, zenoh_connect, client):
    watcher = client  # holds its own token (fixture)
    op = zenoh_connect(target.endpoint)
    tok = op.liveliness().declare_token(keys.operator(target.rig, "leaving"))
    c = Raw(op, target.rig)
    c.ok("trajectory", spec=ENDLESS)
    c.ok("arm")
    c.ok("start")
    t_end = time.monotonic() + 3
    while watcher.ok("status")["operators"] < 2 and time.monotonic() < t_end:
        time.sleep(0.02)
    assert watcher.ok("status")["operators"] >= 2
    tok.undeclare()
    op.close()
    time.sleep(0.5)
    st = watcher.ok("status")
    assert st["state"] == "RUNNING" and st["operators"] == 1


def test_last_operator_closing_trips_operator_lost_within_2s(target, zenoh_connect):
    obs = Raw(zenoh_connect(target.endpoint), target.rig)  # observer without a token
    op = zenoh_connect(target.endpoint)
    tok = op.liveliness().declare_token(keys.operator(target.rig, "only"))
    c = Raw(op, target.rig)
    t_end = time.monotonic() + 3
    while obs.ok("status")["operators"] != 1 and time.monotonic() < t_end:
        time.sleep(0.02)
    assert obs.ok("status")["operators"] == 1
    c.ok("trajectory", spec=ENDLESS)
    c.ok("arm")
    c.ok("start")
    tel = Telemetry(obs.s, target.rig)
    time.sleep(0.1)
    del tok
    op.close()  # the session ends: its token goes with it
    fault, dt = _wait_fault(obs, 3.0)
    assert fault == "operator_lost", fault
    print(f"operator_lost {dt * 1e3:.0f} ms after the last operator session closed")
    assert dt < 2.0, f"operator_lost after {dt:.2f} s"
    st = obs.ok("status")
    time.sleep(0.1)
    tel.wait_seq(st["seq"])
    u, state = tel.column("u"), tel.column("state")
    assert state[-1] == 3 and u[-1] == 0.0
    ok, r = obs.q("reset")
    assert ok


HUNG_HOST = textwrap.dedent("""
    import sys, time, zenoh
    from hsa_rig.protocol.session import session_config
    s = zenoh.open(session_config(connect=sys.argv[1]))
    tok = s.liveliness().declare_token(sys.argv[2])
    print("token", flush=True)
    time.sleep(60)
""")


def test_hung_operator_host_trips_operator_lost_within_the_lease(target, zenoh_connect, tmp_path):
    obs = Raw(zenoh_connect(target.endpoint), target.rig)
    script = tmp_path / "hung.py"
    script.write_text(HUNG_HOST)
    proc = subprocess.Popen([sys.executable, str(script), target.endpoint, keys.operator(target.rig, "hung")],
                            stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"token"
        t_end = time.monotonic() + 3
        while obs.ok("status")["operators"] != 1 and time.monotonic() < t_end:
            time.sleep(0.02)
        # commands may come from any session while an operator token is present
        obs.ok("trajectory", spec=ENDLESS)
        obs.ok("arm")
        obs.ok("start")
        proc.send_signal(signal.SIGSTOP)  # hung: the TCP link stays open, keep-alives stop
        fault, dt = _wait_fault(obs, 5.0)
        assert fault == "operator_lost", fault
        # lease 1 s (protocol/session.py LEASE_MS) + liveliness propagation + one cycle
        print(f"operator_lost {dt * 1e3:.0f} ms after the operator host hung (SIGSTOP)")
        assert dt < 2.0, f"operator_lost {dt:.2f} s after the host hung"
        obs.q("reset")
    finally:
        proc.kill()
        proc.wait(5)


def test_sigterm_stops_with_valve_at_null_and_exits_0(start_target, zenoh_connect, rig_file):
    t = start_target("--rig-config", rig_file)
    s = zenoh_connect(t.endpoint)
    tok = s.liveliness().declare_token(keys.operator(t.rig, "op"))  # noqa: F841 - held until the end
    c = Raw(s, t.rig)
    t_end = time.monotonic() + 3
    while c.ok("status")["operators"] < 1 and time.monotonic() < t_end:
        time.sleep(0.02)
    alive = list(s.liveliness().get(keys.alive(t.rig), timeout=2))
    assert len(alive) == 1
    tel = Telemetry(s, t.rig)
    c.ok("trajectory", spec=ENDLESS)
    c.ok("arm")
    c.ok("start")
    time.sleep(0.3)
    assert tel.column("u")[-50:].any()  # the valve is moving
    assert t.stop(signal.SIGTERM) == 0
    time.sleep(0.3)
    u, state = tel.column("u"), tel.column("state")
    assert state[-1] == 0 and u[-1] == 0.0  # last row: IDLE, 0 V written
    assert tel.contiguous()
    assert "valve at null" in t.log()
    assert list(s.liveliness().get(keys.alive(t.rig), timeout=1)) == []


def test_latency_test_json():
    out = subprocess.run([*target_command(), "latency-test", "--duration", "1", "--json",
                          "--priority", "0"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    import json

    r = json.loads(out.stdout)
    assert r["samples"] == 1000 and r["interval_us"] == 1000
    assert sum(r["histogram_us"]["counts"]) == 1000
    lat = r["lateness_us"]
    assert 0 <= lat["p50"] <= lat["p99"] <= lat["p999"] <= lat["max"]
    assert r["over_1ms"] == sum(r["histogram_us"]["counts"][7:])  # buckets from 1000 us up
    assert r["rt"]["sched_fifo"].startswith("skipped")


def _nice_of_threads(pid: int) -> dict[int, int]:
    """{tid: nice} of every thread of ``pid`` (/proc/PID/task/TID/stat, field 19)."""
    out = {}
    for d in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            out[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[16])
    return out


def test_the_communication_process_runs_at_its_nice_and_the_loop_at_sched_fifo(start_target, zenoh_connect):
    """--comms-nice (target/daemon.py COMMS_NICE, default -10): every thread of the communication
    process, zenoh's included, at that nice, still SCHED_OTHER; the loop keeps SCHED_FIFO. 0 leaves
    the process's nice as it was started."""
    t0 = start_target("--comms-nice", "0")
    st0 = Raw(zenoh_connect(t0.endpoint), t0.rig).ok("status")
    assert st0["rt"]["comms_nice"] == "skipped (0)"
    assert set(_nice_of_threads(t0.proc.pid).values()) == {os.getpriority(os.PRIO_PROCESS, 0)}
    t = start_target("--comms-nice", "-7")
    st = Raw(zenoh_connect(t.endpoint), t.rig).ok("status")
    if st["rt"]["comms_nice"] != "ok":
        pytest.skip(f"a negative nice is not permitted here: {st['rt']['comms_nice']}")
    nices = _nice_of_threads(t.proc.pid)
    assert len(nices) > 5 and set(nices.values()) == {-7}, nices
    for tid in nices:
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    rt_pid = int(re.search(r"rt_pid=(\d+)", t.log()).group(1))
    fifo = st["rt"]["sched_fifo"] == "ok"
    assert os.sched_getscheduler(rt_pid) == (os.SCHED_FIFO if fifo else os.SCHED_OTHER)


def test_bad_options_exit_2_with_the_reason(tmp_path):
    cfg = tmp_path / "t.toml"
    cfg.write_text('[target]\npriority = "high"\n')
    awake = tmp_path / "a.toml"
    awake.write_text('[target]\nkeep_awake = "maybe"\n')
    beside = tmp_path / "b.toml"
    beside.write_text('rig = "rigX"\n[target]\nseed = 1\n')  # 'rig' would be ignored
    dashed = tmp_path / "d.toml"
    dashed.write_text('[target]\ncomms-timeout = 0.4\n')
    for args, words in ((["--config", str(cfg)], "priority must be an integer, got 'high'"),
                        (["--config", str(beside)], "'rig' is outside the [target] table"),
                        (["--config", str(dashed)], "did you mean 'comms_timeout'?"),
                        (["--rig-config", "nosuch"], "nosuch"),
                        (["--config", str(awake)], "keep_awake must be on, off, true or false, got 'maybe'"),
                        (["--rig", "a/b"], "rig id"), (["--gains", "nosuch"], "nosuch"),
                        (["--priority", "200"], "1..99"), (["--cpu", "99"], "--cpu 99"),
                        (["--comms-timeout", "0"], "--comms-timeout"), (["--blackbox-s", "60"], "16"),
                        (["--keep-awake", "maybe"], "--keep-awake"), (["--comms-nice", "5"], "-20..0")):
        out = subprocess.run([*target_command(), *args], capture_output=True, text=True, timeout=30)
        assert out.returncode == 2 and words in out.stderr, (args, out.stderr)


def test_a_second_target_on_the_same_cpu_says_so(start_target, zenoh_connect):
    """Two targets on one PC pin their loops to the last CPU by default (target/rt.py
    ``loop_cpu_alone``): the second one names the first one's real-time process in its status and
    logs a warning, and runs on (two loops on one CPU delay each other, they do not break)."""
    a = start_target()
    st_a = Raw(zenoh_connect(a.endpoint), a.rig).ok("status")
    if st_a["rt"]["sched_fifo"] != "ok" or st_a["rt"]["cpu_affinity"] != "ok":
        pytest.skip(f"no pinned SCHED_FIFO loop here: {st_a['rt']}")
    rt_a = int(re.search(r"rt_pid=(\d+)", a.log()).group(1))
    b = start_target()
    raw_b = Raw(zenoh_connect(b.endpoint), b.rig)
    shared = raw_b.ok("status")["rt"]["loop_cpu_alone"]
    assert f"pid {rt_a} at 80 (" in shared and "--cpu" in shared, shared
    assert "rt loop_cpu_alone: CPU" in b.log() and "delay this loop" in b.log(), b.log()[-2000:]
    with RigClient(b.endpoint, b.rig) as c:
        c.arm()
        assert c.status()["state"] == "ARMED"
        c.disarm()
    # a target on a CPU of its own is alone there
    c = start_target("--cpu", str(min(os.sched_getaffinity(0))))
    assert Raw(zenoh_connect(c.endpoint), c.rig).ok("status")["rt"]["loop_cpu_alone"] == "ok"


def test_relative_paths_in_a_config_file_are_read_beside_it(start_target, zenoh_connect, tmp_path,
                                                            monkeypatch):
    """A --config file's relative paths are its neighbours (a service's working directory is
    seldom its config's): rig_config and gains here, the target started from another directory. A
    preset name stays a preset; the command line's paths stay relative to the working directory."""
    from rigfiles import tolerant_rig  # tests/rigfiles.py: the bench rig with overrun max 900

    etc, cwd = tmp_path / "etc", tmp_path / "cwd"
    etc.mkdir()
    cwd.mkdir()
    rig = tolerant_rig(etc)
    bench = (CONFIG_DIR / "gains" / "bench.toml").read_text()
    assert "\neta = 10.0\n" in bench
    (etc / "mine.toml").write_text(bench.replace("\neta = 10.0\n", "\neta = 12.5\n"))
    (etc / "rig1.toml").write_text(f'[target]\nrig_config = "{rig.name}"\ngains = "mine.toml"\n')
    monkeypatch.chdir(cwd)
    t = start_target("--config", str(etc / "rig1.toml"))
    raw = Raw(zenoh_connect(t.endpoint), t.rig)
    assert raw.ok("config")["rig"]["overrun"]["max"] == 900  # the file's neighbour, not configs/rig
    assert raw.ok("gains")["gains"]["eta"] == 12.5
    # the command line's relative path is read from the working directory; a preset name is a preset
    (cwd / "here.toml").write_text(rig.read_text().replace("overrun_max = 900", "overrun_max = 700"))
    t2 = start_target("--config", str(etc / "rig1.toml"), "--rig-config", "here.toml", "--gains", "bench")
    raw2 = Raw(zenoh_connect(t2.endpoint), t2.rig)
    assert raw2.ok("config")["rig"]["overrun"]["max"] == 700
    assert raw2.ok("gains")["gains"]["eta"] == 10.0
    # what each key becomes (target/daemon.py _paths_from); "" stays "" (blackbox_dir: none)
    from hsa_rig.target.daemon import _parser, resolve_options

    (etc / "all.toml").write_text('[target]\nblackbox_dir = ""\nsecurity = "sec"\nrig_config = "bench"\n'
                                  'gains = "g/x.toml"\nzenoh_config = ["z.json5", "a/b=1"]\n')
    o = resolve_options(_parser().parse_args(["--config", str(etc / "all.toml")]))
    assert (o.blackbox_dir, o.security, o.rig_config, o.gains, o.zenoh_config) == (
        "", str(etc / "sec"), "bench", str(etc / "g" / "x.toml"), [str(etc / "z.json5"), "a/b=1"])
