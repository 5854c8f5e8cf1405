"""Each process of ``hsa-target`` killed or stopped while RUNNING, and the valve checked.

The real-time process holds the HAL, so with the sim backend the valve is seen through what that
process writes: the shared telemetry ring and the black box (target/blackbox.py), whose rows carry
CLOCK_MONOTONIC cycle start times comparable with this test's ``time.monotonic()``. With the CAN
backend the valve is seen from outside, in the D/A node's own heartbeat (tests/integration/
test_can_e2e.py style: emulator, target and a driver script in a private network namespace).

Stated bounds (target/daemon.py): comms_lost within ``--comms-timeout`` (0.5 s here) of a silent
communication process, at once when it dies (PR_SET_PDEATHSIG); loop_died within the link's
loop_timeout (0.3 s of the link's own awake time, target/rtlink.py LoopWatch) of a dead or stalled
real-time process."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from pathlib import Path

import canenv
import numpy as np
import pytest
from hsa_rig.protocol import keys
from hsa_rig.target import blackbox
from hsa_rig.target.shm import W
from rigfiles import tolerant_rig  # tests/rigfiles.py
from test_target_daemon import ENDLESS, Raw, Telemetry

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    return str(tolerant_rig(tmp_path_factory.mktemp("rig")))


def _rt_pid(t) -> int:
    m = re.search(r"rt_pid=(\d+)", t.log())
    assert m, t.log()[-2000:]
    return int(m.group(1))


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def _running(start_target, zenoh_connect, rig_file, tmp_path):
    bb = tmp_path / "bb"
    t = start_target("--rig-config", rig_file, "--blackbox-dir", str(bb))
    s = zenoh_connect(t.endpoint)
    tok = s.liveliness().declare_token(keys.operator(t.rig, "op"))
    c = Raw(s, t.rig)
    end = time.monotonic() + 3
    while c.ok("status")["operators"] < 1 and time.monotonic() < end:
        time.sleep(0.02)
    tel = Telemetry(s, t.rig)
    c.ok("trajectory", spec=ENDLESS)
    c.ok("arm")
    c.ok("start")
    time.sleep(0.4)
    assert np.any(tel.column("u")[-100:] != 0.0)  # the valve is moving
    return t, c, tel, bb, tok


def _box(bb: Path, fault: str, timeout: float = 5.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        files = sorted(bb.glob(f"blackbox-*-{fault}*.csv")) if bb.is_dir() else []
        if files:
            return blackbox.read(files[-1])
        time.sleep(0.05)
    raise AssertionError(f"no black box for {fault} in {bb}: {list(bb.glob('*')) if bb.is_dir() else []}")


def test_comms_killed_while_running_nulls_the_valve(start_target, zenoh_connect, rig_file, tmp_path):
    t, c, tel, bb, tok = _running(start_target, zenoh_connect, rig_file, tmp_path)
    rt = _rt_pid(t)
    t_kill = time.monotonic()
    os.kill(t.proc.pid, signal.SIGKILL)
    end = time.monotonic() + 5
    while _alive(rt) and time.monotonic() < end:
        time.sleep(0.01)
    assert not _alive(rt), "the real-time process outlived the communication process"
    box = _box(bb, "comms_lost")
    st, u, tm = box["state"], box["u"], box["t_mono"]
    trip = int(np.argmax(st == 3))
    assert st[trip] == 3 and np.all(st[trip:] == 3) and np.all(u[trip:] == 0.0), (st[-5:], u[-5:])
    assert np.any(u[:trip] != 0.0)
    dt = tm[trip] - t_kill
    assert -0.01 < dt < 0.2, f"comms_lost {dt * 1e3:.0f} ms after the kill"
    assert not list(Path("/dev/shm").glob(f"hsa-{t.rig}-*"))  # the orphan unlinked the shared memory


def test_comms_stopped_while_running_trips_comms_lost(start_target, zenoh_connect, rig_file, tmp_path):
    t, c, tel, bb, tok = _running(start_target, zenoh_connect, rig_file, tmp_path)
    t_stop = time.monotonic()
    os.kill(t.proc.pid, signal.SIGSTOP)
    time.sleep(0.8)  # beyond the 0.5 s comms timeout, within zenoh's 1 s lease (the test's link stays)
    os.kill(t.proc.pid, signal.SIGCONT)
    end = time.monotonic() + 3
    st = c.ok("status")
    while st["state"] != "FAULT" and time.monotonic() < end:
        st = c.ok("status")
    assert st["state"] == "FAULT" and st["fault"] == "comms_lost", st
    box = _box(bb, "comms_lost")
    s, u, tm = box["state"], box["u"], box["t_mono"]
    trip = int(np.argmax(s == 3))
    assert np.all(u[trip:] == 0.0) and np.any(u[:trip] != 0.0)
    dt = tm[trip] - t_stop
    assert 0.45 < dt < 0.8, f"comms_lost {dt:.3f} s after SIGSTOP (timeout 0.5 s)"
    assert c.ok("reset")["state"] == "IDLE"


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGSTOP])
def test_real_time_process_dying_is_loop_died(start_target, zenoh_connect, rig_file, tmp_path, how):
    t, c, tel, bb, tok = _running(start_target, zenoh_connect, rig_file, tmp_path)
    rt = _rt_pid(t)
    t0 = time.monotonic()
    os.kill(rt, how)
    st = c.ok("status")
    while st["fault"] != "loop_died" and time.monotonic() - t0 < 3:
        st = c.ok("status")
    dt = time.monotonic() - t0
    assert st["state"] == "FAULT" and st["fault"] == "loop_died", st
    assert dt < 1.0, f"loop_died after {dt:.2f} s"
    ok, r = c.q("arm")
    assert not ok and "loop_died" in r["message"]
    end = time.monotonic() + 2
    while _alive(rt) and time.monotonic() < end:  # a stopped one is killed: it must never resume
        time.sleep(0.01)
    assert not _alive(rt)
    assert t.stop(signal.SIGTERM) == 1
    assert "loop_died" in t.log()


def test_both_processes_stopped_together_is_not_loop_died(start_target, zenoh_connect, rig_file, tmp_path):
    """A stall of the whole machine stops both processes. The communication process may run again
    first: its link then reads a cycle counter that stood still for the whole stall, though the
    real-time process was only stopped with it. The link counts only the silence it was awake for
    (target/rtlink.py LoopWatch): the loop, resumed after three more passes of the link, is not
    declared dead. Counted in full, the 0.6 s was loop_died and the real-time process killed."""
    from hsa_rig.target.shm import Shm, shm_dir

    t = start_target("--rig-config", rig_file, "--blackbox-dir", str(tmp_path / "bb"))
    c = Raw(zenoh_connect(t.endpoint), t.rig)
    rt = _rt_pid(t)
    shm = Shm.attach(shm_dir() / f"hsa-{t.rig}-{t.proc.pid}")
    try:
        k0 = c.ok("status")["loop"]["cycles"]

        def passes(n: int) -> int:  # wait for n passes of the link (at most 2 s) -> how many ran
            beat, end = int(shm.words[W.COMMS_BEAT]), time.monotonic() + 2.0
            while int(shm.words[W.COMMS_BEAT]) - beat < n and time.monotonic() < end:
                time.sleep(0.002)
            return int(shm.words[W.COMMS_BEAT]) - beat

        os.kill(rt, signal.SIGSTOP)
        try:
            before = passes(2)  # the link has read the loop's last cycle count
            os.kill(t.proc.pid, signal.SIGSTOP)
            time.sleep(0.6)  # twice loop_timeout (0.3 s), well within zenoh's 1 s lease
            os.kill(t.proc.pid, signal.SIGCONT)
            after = passes(3)  # the link's passes over the loop still stopped
        finally:
            for pid in (t.proc.pid, rt):  # never leave either stopped
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
        assert before >= 2 and after >= 3, f"the link ran {before} and {after} passes"
        time.sleep(0.3)
        st = c.ok("status")
        assert st["state"] == "IDLE" and st["fault"] is None and _alive(rt), st
        k1 = st["loop"]["cycles"]
        time.sleep(0.2)
        assert c.ok("status")["loop"]["cycles"] > k1 > k0  # the loop runs on
        assert "loop_died" not in t.log(), t.log()[-2000:]
    finally:
        shm.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP])
def test_sigint_and_sighup_end_with_the_valve_at_null(start_target, zenoh_connect, rig_file, tmp_path, sig):
    t, c, tel, bb, tok = _running(start_target, zenoh_connect, rig_file, tmp_path)
    assert t.stop(sig) == 0
    time.sleep(0.3)
    u, state = tel.column("u"), tel.column("state")
    assert state[-1] == 0 and u[-1] == 0.0  # last row: IDLE, 0 V written
    assert tel.contiguous()


def test_estop_and_status_answered_while_a_long_request_runs(start_target, zenoh_connect, rig_file, tmp_path):
    """A trajectory whose feasibility check takes seconds (an hour of points) ties up its worker;
    status and estop (their own worker) and gains (the commands worker) are answered while it still
    runs, not queued behind it. Their latency is a benchmark figure (bench/bench_loop.py), not
    asserted."""
    import threading

    t, c, tel, bb, tok = _running(start_target, zenoh_connect, rig_file, tmp_path)
    n = 50_000
    pts = {"t": list(np.linspace(0.0, 3600.0, n)), "x": [0.0] * n}
    long, cut = {}, []

    def long_request() -> None:
        try:
            long.update(r=c.q("trajectory", {"points": pts}, timeout=60))
        except Exception as exc:  # no reply: the target was stopped at the end of the test
            cut.append(exc)

    th = threading.Thread(target=long_request, daemon=True)
    th.start()
    time.sleep(0.5)  # the worker is inside the feasibility check now
    times = []
    for _ in range(10):
        t0 = time.monotonic()
        st = c.ok("status")
        assert st["state"] == "RUNNING", (st["fault"], st["fault_detail"])
        times.append(time.monotonic() - t0)
    g = c.ok("gains")["gains"]
    name = sorted(g)[0]
    assert c.ok("gains", gains={name: g[name]})["gains"][name] == g[name]
    assert not long, "the long request ended before gains was answered"
    t0 = time.monotonic()
    r = c.ok("estop", reason="while busy")
    t_estop = time.monotonic() - t0
    assert r["fault"] == "estop" and not long, ("the long request ended before status and estop were "
                                                "answered", times, t_estop)
    box = _box(bb, "estop")
    assert box["u"][-1] == 0.0 and box["state"][-1] == 3


DRIVER = r"""
import json, os, signal, sys, time
import can
from hsa_rig.drivers.can import codec as C
from hsa_rig.host.client import RigClient
ep, rt_pid, iface, chan = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
codec = C.RigCodec()
bus = can.Bus(interface=iface, channel=chan, hop_limit=0) if iface == "udp_multicast" else \
    can.Bus(interface=iface, channel=chan)
out = {}
""" + canenv.DRIVER_ASK + r"""

with RigClient(connect=ep, timeout=3.0) as client:
    client.set_trajectory(spec={"type": "sine", "amplitude": "5 mm", "frequency": 1.0, "duration": "inf"})
    tries = []
    st = client.status()
    # a VM stall can trip stale_sensor before the kill: reset, arm and start again when the test
    # says so (it decides on the emulator's evidence)
    while True:
        attempt_begins()
        try:
            # (inside the try: a reset in the same stall is refused, no valid reading yet: try again)
            st = client.status()
            if st["state"] == "FAULT":
                time.sleep(0.1)
                client.reset()
            if client.status()["state"] == "IDLE":
                client.arm()
            if client.status()["state"] == "ARMED":  # (RUNNING already: the D/A is checked again)
                client.start()
        except Exception as exc:
            tries.append(f"reset/arm/start: {exc}")
            time.sleep(0.2)
            if again(tries[-1]):
                continue
            break
        time.sleep(0.5)
        # the valve must be driven at the kill: RUNNING and a D/A command above its 1 mV step (the
        # sine's command crosses 0 V twice a second); up to 1 s for that, else (a trip) again
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            st = client.status()
            if st["state"] != "RUNNING" or st["hal"]["da_applied"] not in (None, 0.0):
                break
            time.sleep(0.02)
        if st["state"] == "RUNNING" and st["hal"]["da_applied"] not in (None, 0.0):
            break
        tries.append(f"{st['state']} {st['fault']} da {st['hal']['da_applied']}")
        if not again(tries[-1]):
            break
    out["tries"] = tries
    out["before"] = st["hal"]["da_applied"] if st["state"] == "RUNNING" else None
    t_kill = time.monotonic()
    os.kill(rt_pid, signal.SIGKILL)
    hb = []
    end = time.monotonic() + 0.4
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == codec.hb_id["valve"]:
            hb.append((time.monotonic() - t_kill, codec.decode_heartbeat("valve", bytes(m.data))))
    out["after"] = [(dt, h["applied"], h["timeout"]) for dt, h in hb]
    st = client.status()
    out["fault"] = st["fault"]
print(json.dumps(out))
bus.shutdown()
"""


transport = canenv.transport_fixture("udp_multicast")


def test_real_time_process_killed_on_can_leaves_the_d_a_at_0v(transport, tmp_path):
    """The last line: the D/A node's own command timeout (20 ms) puts the valve at 0 V when the
    process that commands it is killed; its heartbeat (every 50 ms) says so. The loop runs PID with
    configs/gains/bench-rest.toml's gains, as test_can_e2e's PID experiment does: this test is about
    the kill, and bench.toml's ASTSMC tripped tracking_error over this VM's CAN path before the kill
    in 3 of 4 tries of a CI run (its delay margin: tests/integration/test_can_e2e.py). Nothing is
    wrong before the kill but this VM's stalls, so a try that could not hold RUNNING with the D/A
    driven is taken again: 6 tries, as before the retry budgets, and more only when the emulator's
    status lines show it taking or skipping SYNCs late in the failed try (canenv.drive), within
    canenv.STALL_RETRY_S."""
    B = canenv.VENV_BIN
    rig = transport.rig_config("bench", tmp_path / "bench-can.toml")
    emu = transport.popen([str(B / "hsa-rig-emulator"), "--rig-config", rig, "--priority", "70",
                           "--status-period", "0.5"])
    canenv.wait_for_line(emu, "emulator ready", 20)
    ep = "tcp/127.0.0.1:7450"
    tgt = transport.popen([str(B / "hsa-target"), "--backend", "can", "--rig-config", rig, "--listen", ep,
                           "--controller", "pid", "--gains", "bench-rest",
                           "--blackbox-dir", str(tmp_path / "bb")])
    line = canenv.wait_for_line(tgt, "hsa-target ready", 20)
    rt = int(re.search(r"rt_pid=(\d+)", line).group(1))
    try:
        out, set_aside = canenv.drive(transport, [str(B / "python"), "-c", DRIVER, ep, str(rt),
                                                  transport.interface, transport.channel],
                                      emu, canenv.Retries(6), bad=5)
        out["set_aside"] = set_aside
    finally:
        transport.stop(tgt)
        transport.stop(emu)
    assert out["before"] not in (None, 0.0), out
    assert out["after"], out
    dt, applied, timed_out = out["after"][-1]
    assert applied == 0.0 and timed_out, out
    first_zero = min(d for d, a, _ in out["after"] if a == 0.0)
    assert first_zero < 0.02 + 0.05 + 0.02, out  # D/A timeout + one heartbeat period + margin
    assert out["fault"] == "loop_died", out


def _children(pid: int) -> list[int]:
    path = f"/proc/{pid}/task/{pid}/children"
    assert os.path.exists(f"/proc/{pid}"), f"process {pid} is gone"
    if not os.path.exists(path):  # a kernel without CONFIG_PROC_CHILDREN: nothing to count with
        pytest.skip(f"{path} is not available on this kernel")
    with open(path) as f:
        return [int(x) for x in f.read().split()]


@pytest.mark.parametrize("keep_awake", ["on", "off"])
def test_the_loops_keep_awake_child_idles_on_its_cpu_and_dies_with_it(start_target, zenoh_connect, rig_file,
                                                                        keep_awake):
    """--keep-awake on: the real-time process has one child, SCHED_IDLE, pinned to the
    loop's CPU (drivers/keepawake.py), reported as the rt step ``keep_awake``; SIGKILL of the
    real-time process takes the child with it (PR_SET_PDEATHSIG). Off: no child, "skipped (off)".
    (A loop that is not real-time, where SCHED_FIFO is not permitted, has no child either.)"""
    t = start_target("--rig-config", rig_file, "--keep-awake", keep_awake)
    c = Raw(zenoh_connect(t.endpoint), t.rig)
    rt_steps = c.ok("status")["rt"]
    rt = _rt_pid(t)
    kids = _children(rt)
    if keep_awake == "off":
        assert rt_steps["keep_awake"] == "skipped (off)" and kids == [], (rt_steps, kids)
        return
    if rt_steps["sched_fifo"] != "ok":
        assert rt_steps["keep_awake"].startswith("skipped") and kids == [], (rt_steps, kids)
        pytest.skip(f"the loop is not at SCHED_FIFO ({rt_steps['sched_fifo']}): no keep-awake child to check")
    assert rt_steps["keep_awake"] == "ok" and len(kids) == 1, (rt_steps, kids)
    (kid,) = kids
    assert os.sched_getscheduler(kid) == os.SCHED_IDLE
    assert os.sched_getaffinity(kid) == os.sched_getaffinity(rt) and len(os.sched_getaffinity(rt)) == 1
    os.kill(rt, signal.SIGKILL)
    end = time.monotonic() + 5
    while _alive(kid) and time.monotonic() < end:
        time.sleep(0.01)
    assert not _alive(kid), "the keep-awake child outlived the real-time process"
