"""End to end over CAN: ``hsa-rig-emulator``, ``hsa-target --backend can`` and the host (``hsa-host run``
and host.client), each its own process, in a private network namespace on udp_multicast (SocketCAN
vcan0 where the kernel has it). zenoh stays on 127.0.0.1 inside the namespace (a private loopback: no
other run can collide on its port); the test's own client session is opened inside it too.

The rig file is the bench rig plus the transport's [can] section, with two stated changes for this
2-core VM, whose scheduler stalls processes for up to ~10 ms now and then (cyclictest at SCHED_FIFO
90 sees it): overrun_max 900 (the loop's timing is measured in bench/, not asserted here) and, for
the experiment only, stale_max 20 and the D/A command timeout 50 ms (a stall must not end the run).
The fault test keeps the bench's stale_max = 5 and the D/A command timeout 20 ms.
"""

from __future__ import annotations

import json
import time

import canenv
import numpy as np
import pytest
from hsa_rig.host.launch import start_target
from hsa_rig.host.record import read_recording
from hsa_rig.protocol.keys import DEFAULT_RIG

pytestmark = [pytest.mark.integration, pytest.mark.can]

B = canenv.VENV_BIN
PORTS = {"can": 7447, "sim": 7448, "fault": 7449}  # inside the private namespace: nobody else listens there


transport = canenv.transport_fixture("udp_multicast", "socketcan")


def rig_file(tr: canenv.Transport, tmp, stale_max: int) -> str:
    src = (canenv.REPO / "configs" / "rig" / "bench.toml").read_text()
    assert "stale_max = 5" in src and "overrun_max = 50" in src
    src = src.replace("stale_max = 5", f"stale_max = {stale_max}")
    src = src.replace("overrun_max = 50", "overrun_max = 900")
    p = tmp / f"bench-can-{stale_max}.toml"
    can = tr.toml()
    if stale_max > 5:  # the experiment: a stalled target must not trip the D/A's 20 ms timeout either
        can = can.replace("[can]\n", '[can]\ncommand_timeout = "50 ms"\n', 1)
    p.write_text(src + "\n" + can)
    return str(p)


def start(tr, argv, ready, timeout=20.0):
    p = tr.popen(argv)
    canenv.wait_for_line(p, ready, timeout)
    return p


def start_can_target(tr, backend: str, rig: str, tmp, name: str, extra: tuple[str, ...] = ()):
    """hsa-target inside the namespace (host/launch.py, ``ip netns exec`` as its prefix) on the
    fixed port ``PORTS[name]`` with the default rig id (the host commands here name no --rig)."""
    return start_target(["--backend", backend, "--rig-config", rig, *extra], port=PORTS[name],
                        rig=DEFAULT_RIG, prefix=tr.wrap([]), log_path=tmp / f"target-{name}.log")


def run_both(transport, tmp_path, controller: str, gains: str = "bench") -> tuple[dict, dict, dict, str]:
    """The same experiment on the CAN backend (emulator) and on the sim backend, each with its own
    hsa-target; returns (can indices, sim indices, the CAN target's hal status, CAN mcap path)."""
    rig = rig_file(transport, tmp_path, stale_max=20)
    # plant clock "sync": one plant period per SYNC, the command landing when it arrives within it.
    # On the wall clock a stall of this VM (tens of ms, now and then) runs the plant on with a held
    # command, which a rig's hardware-timed I/O would not do, and that, not the CAN path, then sets Me
    emu = start(transport, [str(B / "hsa-rig-emulator"), "--rig-config", rig, "--priority", "70",
                            "--plant-clock", "sync", "--status-period", "1"], "emulator ready")
    out = {}
    try:
        for backend in ("can", "sim"):
            tgt = start_can_target(transport, backend, rig, tmp_path, backend)
            ep = tgt.endpoint
            try:
                mcap = tmp_path / f"run-{controller}-{backend}.mcap"
                mark = canenv.emulator_stalls(emu.lines)
                r = transport.run([str(B / "hsa-host"), "--connect", ep, "run", "--json", "--controller",
                                   controller, "--gains", gains, "--trajectory", "exp-40mm-5hz", "--out",
                                   str(mcap)],
                                  timeout=90)
                if backend == "can":  # the emulator's stall marks over the experiment
                    (tmp_path / "emulator-marks").write_text(str(canenv.emulator_marks_since(emu, mark)))
                st = transport.run([str(B / "hsa-host"), "--connect", ep, "status", "--json"])
                st = json.loads(st.stdout)
                assert r.returncode == 0, (f"{backend}: exit {r.returncode}: {r.stderr[-1000:]}; "
                                           f"fault {st['fault']}: {st['fault_detail']}")
                assert st["fault"] is None, (backend, st["fault"], st["fault_detail"])
                out[backend] = (json.loads(r.stdout), st["hal"], str(mcap))
            except AssertionError as exc:
                raise AssertionError(f"{backend} run: {exc}") from None
            finally:
                tgt.stop()
    finally:
        transport.stop(emu)
    (can_row, hal, mcap), (sim_row, _, _) = out["can"], out["sim"]
    report = {k: {"can_mm": can_row[k] * 1e3, "sim_mm": sim_row[k] * 1e3} for k in KEYS}
    report["can_bus"] = {k: hal.get(k) for k in ("reads", "bad_reads", "missing", "late", "latency_us")}
    print(f"CAN vs sim, {controller}:", json.dumps(report))
    rec = read_recording(mcap)
    assert rec.complete and rec.lost == 0 and not rec.gaps, f"{NO_RETRY}: the CAN recording {mcap}"
    assert np.all(np.diff(np.asarray(rec.data["seq"])) == 1), f"{NO_RETRY}: the CAN recording's seq"
    assert hal["frames"] > 2 * 2000 and hal["bad_reads"] < 0.05 * hal["reads"], hal
    for k in KEYS:
        assert np.isfinite(can_row[k]) and np.isfinite(sim_row[k])
    return can_row, sim_row, hal, mcap


KEYS = ("max_abs_error", "mean_abs_error", "std_error")
NO_RETRY = "not a stall's"  # a failure that no stall can excuse (the recording's integrity, the sim's sanity)
# what a stall can do to the sim target (its plant steps once per cycle run, whenever that runs)
SIM_STALL_FAULTS = ("overrun", "comms_lost")


def test_experiment_pid_on_can_matches_sim(transport, tmp_path):
    """PID on exp-40mm-5hz: the CAN experiment's indices against the sim experiment's (same rig,
    gains, trajectory, seed): mu_e and sigma_e within 15 %, Me within 40 % (measured: mu_e, sigma_e
    2-5 %, Me 1-27 %). The difference: the CAN loop's command delay (SYNC -> A/D frames -> compute ->
    command, ~0.3-0.5 ms here), the loop's timing jitter (the emulator's plant runs on wall time), the
    1 mV command LSB (sim D/A 0.3 mV) and the 1-3 % of readings missed on this VM's bus, for which the
    cycle holds the last good sample: at the sine's peak speed (1.26 m/s) one missed cycle shows as
    1.26 mm more error in that sample, which is what moves the maximum Me most. The sensor noise is
    the same sequence for the same seed. The PID gains are configs/gains/bench-rest.toml's, which hold
    still at rest: bench.toml's PID limit-cycles at about 80 Hz while holding (issue 11), and the
    amplitude such a cycle reaches depends on its phase, not on the I/O path under test here (with
    those gains CAN Me was 17.6 mm against the sim's 8.8 mm in one run of eight). A pair that misses
    them after this VM stalled the loop is taken again (:func:`undisturbed`)."""

    def check(can_row: dict, sim_row: dict) -> None:
        for k, tol in (("mean_abs_error", 0.15), ("std_error", 0.15), ("max_abs_error", 0.40)):
            assert abs(can_row[k] - sim_row[k]) <= tol * sim_row[k], (k, can_row[k], sim_row[k])

    undisturbed(transport, tmp_path, "pid", check, gains="bench-rest")


def undisturbed(transport, tmp_path, controller: str, check, gains: str = "bench") -> None:
    """:func:`run_both`, then ``check(can_row, sim_row)`` (the test's tolerances, AssertionError
    when missed). A pair that fails is taken again (up to 3 pairs, more while canenv.STALL_RETRY_S
    have not passed) only on evidence of a VM stall that the failed check does not supply itself:
    the CAN loop more than canenv.STALL_US late while ARMED or RUNNING (its recording; the sim
    target's, when that run faulted on what a stall can do to it: SIM_STALL_FAULTS), or the
    emulator's own stall marks over the CAN experiment (its status lines: SYNCs it took after the
    deadline, or skipped), enough to account for half of the recording's bad readings
    (canenv.emulator_marks). For a miss of ``check`` (tracking, not the readings), or a trip of the
    control's detectors in the CAN run (canenv.CONTROL_FAULTS), the evidence must lie in the cycles
    up to the largest error (or the trip) instead: a cycle that late, canenv.HOLE_CYCLES readings
    missing in a row (``e`` NaN), or the loop's lateness p99 over canenv.JITTER_US
    (canenv.tracking_stall). The recording's integrity and the sim's sanity (NO_RETRY) are never
    retried. A failure without such evidence, or after the budget, fails the test."""
    tries = canenv.Retries(3)
    for attempt in tries:
        d = tmp_path / f"attempt{attempt}"
        d.mkdir()
        mcap = d / f"run-{controller}-can.mcap"
        tracking = False
        try:
            can_row, sim_row, _, _ = run_both(transport, d, controller, gains)
            tracking = True
            check(can_row, sim_row)
            return
        except AssertionError as exc:
            if not mcap.is_file() or NO_RETRY in str(exc):
                raise
            sim = str(exc).startswith("sim run:")  # the sim target's run failed: its own recording
            sim_mcap = d / f"run-{controller}-sim.mcap"
            if sim and (not sim_mcap.is_file() or not any(f in str(exc) for f in SIM_STALL_FAULTS)):
                raise
            rec = read_recording(sim_mcap if sim else mcap)
            # under control: ARMED (the hold after arm; one soak round diverged there, 3 readings
            # missing in a row) or RUNNING
            running = np.isin(np.asarray(rec.data["state"]), (1, 2))
            e = np.asarray(rec.data["e"])[running]
            # a trip of the control's detectors in the CAN run is a miss of tracking too, at the trip
            tripped = not sim and any(f in str(exc) for f in canenv.CONTROL_FAULTS)
            valid, err = (np.isfinite(e), np.abs(e)) if (tracking or tripped) and not sim else (None, None)
            marks_file = d / "emulator-marks"
            marks = int(marks_file.read_text()) if marks_file.is_file() and not sim else 0  # (sim: none)
            bad = int(np.sum(~np.isfinite(e)))
            stall = canenv.stall_found(np.asarray(rec.data["lateness_us"])[running], valid, marks, bad, err,
                                       tripped)
            print(f"{controller} over CAN, attempt {attempt}: {stall or 'no stall'}; {exc}")
            if not tries.more(stall is not None):
                raise  # no stall: the failure is the CAN path's or the controller's; or no budget left


def test_experiment_astsmc_on_can_matches_sim(transport, tmp_path):
    """ASTSMC on exp-40mm-5hz: CAN experiment against the sim experiment (same rig, gains,
    trajectory, seed). Stated tolerance: mu_e within 150 %, sigma_e within 10x, Me within 10 mm of
    the sim's. Measured over 8 runs here: mu_e within 0-15 % in most, sigma_e within 0-30 %, Me
    +0.1-0.5 mm on ~0.15 mm; about one run in four has a transient (Me ~4 mm, mu_e +110 %, sigma_e
    6x). The sim's rig carries the CAN path's 0.4 ms command delay (valve.command_delay) and the
    controller's model knows it; what remains is the real delay's spread (commands land 0.25-0.5 ms
    after SYNC, later when this VM stalls the target), the 1 mV command LSB and the 1-4 % of readings
    missed on this VM's bus (the ESO predicts through them; those samples carry no error value). The
    transients come from the delay's spread: the tuned ASTSMC (ESO w0 ~4400 rad/s) has little margin
    for a command landing later than its model says. PID (test above) is held to 15 %.

    A pair that misses them after this VM took the target loop's CPU for more than canenv.STALL_US
    (the loop records its lateness every cycle), or the emulator's (canenv.HOLE_CYCLES readings
    missing in a row), in the cycles up to the largest error or the trip, is taken again
    (:func:`undisturbed`: 3 pairs, more within canenv.STALL_RETRY_S): one such stall (3.6 ms, in a
    20-round soak) threw ASTSMC to Me 13 mm, another to a tracking_error interlock (56 mm), a
    5-reading hole to Me 12 mm: the machine's doing, not the CAN path's. A miss or fault without
    such a stall, or after the budget, fails the test."""

    def check(can_row: dict, sim_row: dict) -> None:
        assert sim_row["mean_abs_error"] < 1e-3, f"{NO_RETRY}: the sim's mu_e {sim_row}"
        d_mu = abs(can_row["mean_abs_error"] - sim_row["mean_abs_error"])
        assert d_mu <= 1.5 * sim_row["mean_abs_error"], (can_row, sim_row)
        assert can_row["std_error"] <= 10.0 * sim_row["std_error"], (can_row, sim_row)
        assert can_row["max_abs_error"] <= sim_row["max_abs_error"] + 10e-3, (can_row, sim_row)

    undisturbed(transport, tmp_path, "astsmc", check)


# The host side of the fault test, run as its own process inside the namespace: a zenoh session opened
# by a thread moved into the namespace would start zenoh's runtime threads there for the whole pytest
# process, and every later test's sessions would then connect inside it.
FAULT_DRIVER = r"""
import json, signal, os, sys, time
from hsa_rig.host.client import CommandRefused, RigClient
ep, emu_pid = sys.argv[1], int(sys.argv[2])
out = {}
""" + canenv.DRIVER_ASK + r"""

def reset():
    try:
        client.reset()
        return True
    except CommandRefused as exc:  # refused while a stall keeps the readings bad: an attempt failed
        out.setdefault("reset_refusals", []).append(str(exc))
        time.sleep(0.2)
        return False


with RigClient(connect=ep, timeout=3.0) as client:
    # a VM stall can trip stale_sensor before the injection: the test says whether to try again
    while True:
        attempt_begins()
        st = client.status()
        if st["state"] == "FAULT" and not reset():
            if again("reset refused"):
                continue
            break
        if st["state"] == "ARMED":  # (the last try's hold never drove the D/A) arm is from IDLE only
            client.disarm()
        try:
            client.arm()
        except Exception as exc:
            out.setdefault("arm_errors", []).append(f"{type(exc).__name__}: {exc}")
            time.sleep(0.2)
            if again(f"arm: {exc}"):
                continue
            break
        time.sleep(0.3)
        st = client.status()
        end = time.monotonic() + 1.0  # a hold's command can sit below the D/A's 1 mV for a while
        while st["state"] == "ARMED" and st["hal"]["da_applied"] in (None, 0.0) and time.monotonic() < end:
            time.sleep(0.05)
            st = client.status()
        if st["state"] == "ARMED" and st["hal"]["da_applied"] not in (None, 0.0):
            out["armed"] = True
            break
        if not again(f"hold: {st['state']} {st['fault']}: {st['fault_detail']}"):
            break
    if not out.get("armed"):
        st = client.status()
        print(json.dumps({"armed": False, "state": st["state"], "fault": st["fault"],
                          "detail": st["fault_detail"], "da_applied": st["hal"].get("da_applied"),
                          "arm_errors": out.get("arm_errors", [])}))
        sys.exit(0)
    t_sig = time.monotonic()
    os.kill(emu_pid, signal.SIGUSR1)
    while client.status()["state"] != "FAULT" and time.monotonic() - t_sig < 5.0:
        time.sleep(0.01)
    out["fault_after_s"] = time.monotonic() - t_sig
    st = client.status()
    out["fault"], out["detail"] = st["fault"], st["fault_detail"]
    time.sleep(0.2)  # > 2 heartbeat periods
    out["da_applied"] = client.status()["hal"]["da_applied"]
    os.kill(emu_pid, signal.SIGUSR2)
    time.sleep(0.2)  # the A/D nodes answer again
print(json.dumps(out))
"""

# The recovery (reset, arm, hold 0.3 s), as its own process like the driver above; the test takes
# another attempt only as canenv.drive allows (its count, then the emulator's evidence of a stall).
REARM_DRIVER = r"""
import json, sys, time
from hsa_rig.host.client import RigClient
""" + canenv.DRIVER_ASK + r"""
with RigClient(connect=sys.argv[1], timeout=3.0) as client:
    while True:
        attempt_begins()
        out = {}
        try:
            if client.status()["state"] == "FAULT":
                client.reset()
            client.arm()  # needs a valid reading within stale_max cycles, as arm always does
            time.sleep(0.3)
        except Exception as exc:
            out["error"] = f"{type(exc).__name__}: {exc}"
        st = client.status()
        out["state"], out["fault"], out["detail"] = st["state"], st["fault"], st["fault_detail"]
        if st["state"] == "ARMED":
            client.disarm()
            break
        if not again(out):
            break
print(json.dumps(out))
"""


def test_fault_end_to_end_and_reset(transport, tmp_path):
    """Target + emulator + host client: the A/D nodes stop answering while ARMED -> FAULT stale_sensor
    (stale_max 5), the valve at null (the D/A's own heartbeat, relayed in status, reports 0 V),
    events name the fault; answers back -> reset -> arm works again. Holding ARMED before the
    injection and the re-arm after it: 4 tries each, as before the retry budgets; more only when
    the emulator's status lines show it taking or skipping SYNCs late in the failed try
    (canenv.emulator_stalled_since), within one canenv.STALL_RETRY_S for the test."""
    rig = rig_file(transport, tmp_path, stale_max=5)
    emu = start(transport, [str(B / "hsa-rig-emulator"), "--rig-config", rig, "--priority", "70",
                            "--fault-on-signal", "--stop-after", "0", "--status-period", "0.5"],
                "emulator ready")
    # PID with bench-rest's gains, as the CAN kill test: this test is about the fault path, and
    # bench.toml's ASTSMC holding over CAN beside two CPU-bound processes rang to hold_oscillation
    # (10 V rms) before the injection's stale_sensor could trip (its margin: the ASTSMC experiment)
    tgt = start_can_target(transport, "can", rig, tmp_path, "fault",
                           ("--controller", "pid", "--gains", "bench-rest"))
    ep = tgt.endpoint
    deadline = time.monotonic() + canenv.STALL_RETRY_S  # one retry budget for the test
    try:
        out, set_aside = canenv.drive(transport, [str(B / "python"), "-c", FAULT_DRIVER, ep, str(emu.pid)],
                                      emu, canenv.Retries(4, deadline), bad=5)
        print(f"holds set aside before the injection: {set_aside}")
        rearm, rearms_failed = None, []
        if out["armed"]:
            rearm, rearms_failed = canenv.drive(transport, [str(B / "python"), "-c", REARM_DRIVER, ep], emu,
                                                canenv.Retries(4, deadline), bad=5)
    finally:
        tgt.stop()
        log = transport.stop(emu)
    assert out["armed"], f"could not hold ARMED: {out}; set aside: {set_aside}"
    assert out["fault_after_s"] < 2.0, f"no fault within 2 s: {out}"
    assert out["fault"] == "stale_sensor", out
    assert "missing" in out["detail"]
    assert out["da_applied"] == 0.0, out
    assert rearm is not None and rearm["state"] == "ARMED", (out, rearm, rearms_failed)
    assert "fault injection ON" in log and "fault injection OFF" in log
