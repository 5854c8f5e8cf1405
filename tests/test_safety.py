"""Supervision on the real loop (tests/rtharness.py: the real-time loop in a thread on the real shared
memory, commands through target/comms.py Verbs): detectors and their actions, destabilising gains,
the idle rig beyond its limit and the way back (jog/home), start from a hold without a step; and the
sim plant at null (drivers/sim/plant.py).

Each test injects a fault and checks what the rig did, with times, from the telemetry rows."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.sim.plant import Plant
from hsa_rig.protocol.fields import FIELD_INDEX as F
from hsa_rig.target.cycle import Mode
from rtharness import Harness

FAULT, ARMED, RUNNING, IDLE = int(Mode.FAULT), int(Mode.ARMED), int(Mode.RUNNING), int(Mode.IDLE)
SINE = {"type": "sine", "amplitude": 0.02, "frequency": 2.0, "duration": 3.0, "fade_in": 0.25}


def rig_with(**limits):
    rig = load_rig("bench")
    return dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, **limits))


def harness(**limits) -> Harness:
    return Harness(rig=rig_with(**limits), overrun_window=1000, overrun_max=1000)


class Rows:
    """Every telemetry row from ``k0`` on, read out of the shared ring as the loop writes it."""

    def __init__(self, h: Harness, k0: int | None = None) -> None:
        self.h = h
        self.tail = h.link.seq() if k0 is None else k0
        self.blocks: list[np.ndarray] = []

    def poll(self) -> np.ndarray:
        block, self.tail, lost = self.h.link.shm.read_rows(self.tail)
        assert lost == 0
        if len(block):
            self.blocks.append(block.copy())
        return self.all()

    def all(self) -> np.ndarray:
        return np.concatenate(self.blocks) if self.blocks else np.zeros((0, len(F)))

    def until(self, pred, timeout: float) -> np.ndarray:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            a = self.poll()
            if len(a) and pred(a):
                return a
            time.sleep(0.01)
        return self.poll()


def first(a: np.ndarray, mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else -1


# --- 1. detectors, actions, destabilising gains --------------------------------------------------


@pytest.mark.parametrize("gains", [{"k1": 4e6}, {"k2": 5e3}, {"k1": 4e6, "k2": 5e3}])
@pytest.mark.parametrize("running", [False, True])
def test_destabilising_gains_are_caught_within_half_a_second(gains, running):
    """The largest k1/k2 the ASTSMC accepts destabilise the bench rig; a detector (valve saturation,
    hold oscillation or tracking error) interlocks within 0.5 s of the gains landing, far from the
    140 mm position limit and the end stop. k1 = 1e9 and k2 = 1e6 are refused as out of range."""
    h = harness()
    try:
        ok, r = h.req("gains", gains={"k1": 1e9})
        assert not ok and r["error"] == "bad_value" and "outside" in r["message"]
        ok, r = h.req("gains", gains={"k2": 1e6})
        assert not ok and r["error"] == "bad_value"
        assert h.req("arm")[0]
        time.sleep(0.3)
        if running:
            assert h.req("trajectory", spec=SINE)[0]
            assert h.req("start")[0]
            time.sleep(0.5)
        ok, r = h.req("gains", gains=gains)
        assert ok, r
        k0 = r["applied_at_seq"]
        rows = Rows(h, k0).until(lambda a: (a[:, F["state"]] == FAULT).any(), 3.0)
        i = first(rows, rows[:, F["state"]] == FAULT)
        assert i >= 0, "no fault after 3 s"
        dt_caught = rows[i, F["t"]] - rows[0, F["t"]]
        assert h.wait(lambda: h.verbs.status()["state"] == "FAULT", 1.0)
        st = h.verbs.status()
        print(f"{gains} {'RUNNING' if running else 'ARMED'}: {st['fault']} after {dt_caught:.3f} s "
              f"({st['fault_detail']}); max |y| {np.abs(rows[:i + 1, F['y']]).max() * 1e3:.1f} mm")
        assert dt_caught <= 0.5
        assert st["fault"] in ("valve_saturation", "hold_oscillation", "tracking_error")
        assert np.abs(rows[:i + 1, F["y"]]).max() < 0.1  # nowhere near the 140 mm limit
        assert rows[i, F["u"]] == 0.0  # the valve at null in the cycle that tripped
    finally:
        h.close()


def test_error_detector_actions_hold_stop_indicate_interlock():
    """Injected: mid-run the valve loses 95 % of its flow gain (the sim plant's k_t; a clogged pilot
    stage), so the 2 Hz, 20 mm sine can no longer be followed. Error bound 1 mm (the bench ASTSMC
    tracks it within 0.13 mm before); each action acts in the cycle whose error crosses the bound
    (saturation only indicated here, so the error detector is the one that acts)."""
    for action in ("indicate", "hold", "stop", "interlock"):
        h = harness(error=1e-3, error_action=action, saturation_action="indicate")
        try:
            assert h.req("trajectory", spec=SINE)[0]
            assert h.req("arm")[0]
            time.sleep(0.2)
            ok, r = h.req("start")
            assert ok, r
            time.sleep(0.4)
            k0 = h.link.seq()
            h.hal.plant.kt *= 0.05
            rows = Rows(h, k0).until(lambda a: (np.abs(a[:, F["e"]]) > 1e-3).any()
                                     and len(a) > np.flatnonzero(np.abs(a[:, F["e"]]) > 1e-3)[0] + 400, 6.0)
            i = first(rows, np.abs(rows[:, F["e"]]) > 1e-3)
            if action == "indicate":
                # the firing row itself is still RUNNING; later rows too (an event only)
                assert i >= 0 and (rows[i:i + 300, F["state"]] == RUNNING).all()
                ev = [e for e in h.events.drain() if e.extra.get("detector") == "error"]
                assert len(ev) == 1 and ev[0].kind == "info"
                print(f"error_action=indicate: crossing {rows[i, F['t']] - rows[0, F['t']]:.3f} s after the "
                      f"injection, one info event, still RUNNING")
            else:
                # the crossing is seen on the row that acted: its state is the action's
                j = first(rows, rows[:, F["state"]] != RUNNING)
                assert j >= 0
                e_j = rows[j, F["e"]]
                want = FAULT if action == "interlock" else ARMED
                assert rows[j, F["state"]] == want, (action, rows[j])
                # the row before was RUNNING with |e| <= 1 mm: the detector acted in the first cycle over it
                assert abs(rows[j - 1, F["e"]]) <= 1e-3
                if action == "hold":
                    assert abs(e_j) < 1e-9  # x_d = y measured: the hold is where the piston is
                    assert np.ptp(rows[j:j + 100, F["x_d"]]) == 0.0  # held still
                if action == "stop":
                    # a landing: x_d goes on smoothly (no step) to a fixed point
                    dx = np.abs(np.diff(rows[j - 1:j + 300, F["x_d"]]))
                    assert dx.max() < 0.5e-3
                if action == "interlock":
                    assert rows[j, F["u"]] == 0.0
                    assert h.wait(lambda h=h: h.verbs.status()["fault"] == "tracking_error", 1.0)
                print(f"error_action={action}: crossing {rows[j, F['t']] - rows[0, F['t']]:.3f} s after the "
                      f"injection, state {Mode(int(rows[j, F['state']])).name} in that cycle")
        finally:
            h.close()


def test_velocity_and_load_pressure_detectors():
    """Velocity bound 0.1 m/s (action stop) on the 2 Hz, 20 mm sine (0.25 m/s peak): the run lands,
    ARMED. Load-pressure bound 3 MPa (interlock), injected a 2 kN load while ARMED: FAULT
    load_pressure_limit in the cycle whose p_L crosses it, with the valve at null."""
    h = harness(velocity=0.1, velocity_action="stop")
    try:
        assert h.req("trajectory", spec=SINE)[0] and h.req("arm")[0]
        time.sleep(0.2)
        k0 = h.link.seq()  # before start: the rows begin ARMED, then RUNNING, then ARMED (stopped)

        def stopped(a: np.ndarray) -> int:  # the first ARMED row after a RUNNING one, -1 if none yet
            r = first(a, a[:, F["state"]] == RUNNING)
            j = first(a[r:], a[r:, F["state"]] == ARMED) if r >= 0 else -1
            return r + j if j >= 0 else -1

        assert h.req("start")[0]
        rows = Rows(h, k0).until(lambda a: stopped(a) > 0, 3.0)
        j = stopped(rows)
        assert j >= 6 and h.wait(lambda: h.verbs.status()["state"] == "ARMED", 1.0)  # the snapshot follows
        y = rows[:, F["y"]]
        v_est = (y[j] - y[j - 5]) / (5 * h.rig.dt)
        assert abs(v_est) > 0.1 and abs((y[j - 1] - y[j - 6]) / (5 * h.rig.dt)) <= 0.1
        print(f"velocity stop {rows[j, F['t']] - rows[0, F['t']]:.3f} s after start, "
              f"|v| {abs(v_est):.3f} m/s")
    finally:
        h.close()
    h = harness(load_pressure=3e6, load_pressure_action="interlock")  # bench.toml: indicate
    try:
        assert h.req("arm")[0]
        time.sleep(0.2)
        k0 = h.link.seq()
        h.hal.plant.F0 = 2000.0  # injected: a 2 kN external load on the piston (~6.4 MPa to hold it)
        rows = Rows(h, k0).until(lambda a: (a[:, F["state"]] == FAULT).any(), 3.0)
        j = first(rows, rows[:, F["state"]] == FAULT)
        assert j > 0 and abs(rows[j, F["p_L"]]) > 3e6 and abs(rows[j - 1, F["p_L"]]) <= 3e6
        assert rows[j, F["u"]] == 0.0
        assert h.wait(lambda: h.verbs.status()["fault"] == "load_pressure_limit", 1.0)
        print(f"load pressure interlock {rows[j, F['t']] - rows[0, F['t']]:.3f} s after the 2 kN load, "
              f"p_L {rows[j, F['p_L']] / 1e6:.2f} MPa")
    finally:
        h.close()


# --- 2. a rig that stays usable ------------------------------------------------------------------


def test_plant_at_null_drifts_as_the_leakage_under_the_load_says():
    """At null a critically lapped valve passes no flow (Eq. 3), so the piston moves only by the
    cross-port leakage C_t p_L under the static load: v = -C_t F0 / A^2. Bench (true C_t = 2 x
    4e-3 L/(min bar), F0 = 100 N): 1.35 mm/s. Without the load it holds still."""
    rig = load_rig("bench")
    p = Plant(rig, seed=1)
    y0 = p.y
    for _ in range(20000):
        p.step(0.0, 1e-3)
    v = (p.y - y0) / 20.0
    ct = rig.plant.leakage * rig.sim.leakage_factor
    v_pred = -ct * rig.sim.load_force / rig.plant.piston_area ** 2
    print(f"drift at null: {v * 1e3:.3f} mm/s, C_t F0 / A^2 = {v_pred * 1e3:.3f} mm/s")
    assert v_pred == pytest.approx(-1.352e-3, rel=1e-3)
    assert v == pytest.approx(v_pred, rel=0.05)
    still = dataclasses.replace(rig, sim=dataclasses.replace(rig.sim, load_force=0.0))
    p = Plant(still, seed=1)
    ys = []
    for _ in range(20000):
        p.step(0.0, 1e-3)
        ys.append(p.y)
    # the 2 Hz load and 3 Hz flow only oscillate it (about an offset): means over whole seconds
    drift = (np.mean(ys[-1000:]) - np.mean(ys[9000:10000])) / 10.0
    print(f"without the static load: drift {drift * 1e6:.2f} um/s")
    assert abs(drift) < 1e-6


def test_idle_beyond_the_limit_is_reported_then_home_brings_it_back():
    """Injected: the piston put at -145 mm (beyond the 140 mm limit) while IDLE. The rig reports it
    (an info event), does not latch; arm is refused naming home; estop + reset: reset succeeds with a
    warning; home moves it back under closed loop at <= limits.jog_speed and ends IDLE; arm works."""
    h = harness(jog_speed=0.2)
    try:
        time.sleep(0.1)
        h.hal.plant.y = -0.145
        time.sleep(0.2)
        st = h.verbs.status()
        assert st["state"] == "IDLE" and st["fault"] is None
        ev = [e for e in h.events.drain() if "position detector while IDLE" in e.text]
        assert ev and "home" in ev[0].text
        ok, r = h.req("arm")
        assert not ok and r["error"] == "bad_state" and "home" in r["message"]
        assert h.req("estop")[0]
        ok, r = h.req("reset")
        assert ok and r["state"] == "IDLE" and "home" in r["warning"]
        ok, r = h.req("jog", target=0.0, speed=1.0)  # beyond the bound
        assert not ok and r["error"] == "bad_value" and "jog_speed" in r["message"]
        k0 = h.link.seq()
        ok, r = h.req("jog", target=0.0)
        assert ok and r["then"] == "IDLE", r
        rows = Rows(h, k0).until(lambda a: (a[:, F["state"]] == ARMED).any()
                                 and a[-1, F["state"]] == IDLE, r["move_s"] + 3.0)
        assert rows[-1, F["state"]] == IDLE and h.verbs.status()["fault"] is None
        moving = rows[rows[:, F["state"]] == ARMED]
        v = np.diff(moving[:, F["x_d"]]) / h.rig.dt
        vy = np.abs(np.diff(h_smooth(moving[:, F["y"]]))) / h.rig.dt
        print(f"home: {moving[0, F['y']] * 1e3:.1f} -> {moving[-1, F['y']] * 1e3:.2f} mm in "
              f"{len(moving) * h.rig.dt:.2f} s, peak |dx_d/dt| {np.abs(v).max():.3f} m/s")
        assert np.abs(v).max() <= 0.2 * 1.001
        assert vy.max() < 0.3
        assert abs(moving[-1, F["y"]]) < 1e-3
        ok, r = h.req("arm")
        assert ok, r
    finally:
        h.close()


def h_smooth(y: np.ndarray, n: int = 10) -> np.ndarray:
    return np.convolve(y, np.ones(n) / n, mode="valid")


def test_reset_that_cannot_clear_the_fault_fails_naming_it():
    """Injected: the supply pressure dropped to 0 while ARMED -> FAULT supply_pressure_low; reset is
    refused while p_s stays low, naming p_s and the pump; with the supply back reset succeeds."""
    h = harness()
    try:
        assert h.req("arm")[0]
        time.sleep(0.1)
        h.hal.plant.p_s = 0.0
        assert h.wait(lambda: h.verbs.status()["state"] == "FAULT", 2.0)
        assert h.verbs.status()["fault"] == "supply_pressure_low"
        ok, r = h.req("reset")
        assert not ok and r["error"] == "bad_state" and "p_s" in r["message"] and "pump" in r["message"]
        assert h.verbs.status()["state"] == "FAULT"
        h.hal.plant.p_s = h.rig.plant.supply_pressure
        time.sleep(0.05)
        ok, r = h.req("reset")
        assert ok and r["state"] == "IDLE"
    finally:
        h.close()


# --- 3. start from a hold never steps the reference -----------------------------------------------


def test_start_without_fade_in_from_a_hold_is_faded_and_checked():
    """A trajectory without ``fade_in`` whose first point is 64 mm from the hold: the target applies
    its minimum fade-in (0.2 s), the feasibility reply covers it, and the reference never steps."""
    h = harness()
    try:
        spec = {"type": "sine", "amplitude": 0.001, "frequency": 1.0, "offset": 0.064, "duration": 1.0}
        ok, r = h.req("trajectory", spec=spec)
        assert ok, r
        assert r["trajectory"]["fade_in"] == pytest.approx(0.2)
        v_pred = r["feasibility"]["peak_velocity"]
        assert v_pred > 0.5  # 35/16 * 64 mm / 0.2 s = 0.70 m/s, not the sine's 6.3 mm/s
        assert h.req("arm")[0]
        time.sleep(0.2)
        k0 = h.link.seq()
        assert h.req("start")[0]
        rows = Rows(h, k0).until(lambda a: len(a) > 600, 3.0)
        run = rows[rows[:, F["state"]] == RUNNING]
        dx = np.abs(np.diff(run[:, F["x_d"]]))
        v_true = np.abs(run[:, F["v_true"]]).max()
        print(f"start from hold: max dx_d per cycle {dx.max() * 1e3:.3f} mm, predicted peak "
              f"{v_pred:.3f} m/s, piston peak {v_true:.3f} m/s")
        assert dx.max() <= v_pred * h.rig.dt * 1.01
        assert v_true < 1.3 * v_pred
    finally:
        h.close()


def test_start_checks_the_fade_in_again_from_the_hold_position():
    """Loaded from y = 0 the fade-in to -100 mm is feasible (48 % of the valve's capacity); after a
    jog to +100 mm the same 0.2 s fade-in would need 97 %, above the 90 % limit: ``start`` refuses,
    names the hold, and leaves the rig ARMED. The start check covers only the fade-in (0.25 s
    checked, not the reference's whole span), so it cannot hold later commands back."""
    rig = rig_with(jog_speed=0.1)
    rig = dataclasses.replace(rig, plant=dataclasses.replace(rig.plant, flow_gain=rig.plant.flow_gain / 6))
    h = Harness(rig=rig, overrun_window=1000, overrun_max=1000)
    try:
        spec = {"type": "sine", "amplitude": 0.001, "frequency": 1.0, "offset": -0.1, "fade_in": 0.2,
                "duration": 30.0}
        ok, r = h.req("trajectory", spec=spec)
        assert ok and r["feasibility"]["ok"], r
        assert r["feasibility"]["duration"] == pytest.approx(0.2 + 2.0)  # a sine: fade-in + 2 periods
        assert h.req("jog", target=0.1, speed=0.0, stay_armed=True)[0]
        assert h.wait(lambda: h.req("start")[1].get("error") != "bad_state", 6.0)
        ok, r = h.req("start")
        assert not ok and r["error"] == "infeasible", r
        assert "from the hold at 100.00 mm" in r["message"] and "valve" in r["message"], r["message"]
        assert h.req("status")[1]["state"] == "ARMED"
        feas = h.verbs._feasibility(h.verbs._loaded[0], x0=0.1, span=0.25)
        assert feas["duration"] == pytest.approx(0.25) and not feas["ok"]
    finally:
        h.close()


def test_the_start_check_reads_two_consecutive_rows() -> None:
    """start's "still moving" check compares the last two telemetry rows (target/comms.py _last_row):
    read under one head, they are always consecutive, however the loop advances between the reads
    (two reads of the head could return one row twice, and a moving jog then looked still: CI saw a
    start answered ``infeasible`` mid-jog, then ``bad_state``)."""
    h = Harness(overrun_window=1000, overrun_max=1000)
    try:
        assert h.wait(lambda: h.cycle.k > 10, 5.0)
        k0 = h.cycle.k
        while h.cycle.k < k0 + 300:  # 0.3 s of loop time, reading as fast as this thread can
            newest, prev = h.verbs._last_row("seq", 2)
            assert newest == prev + 1, (newest, prev)
    finally:
        h.close()


def test_a_detector_fires_once_per_excursion_and_rearms_after_rearm_s() -> None:
    """target/safety.py: a detector fires on the cycle its condition becomes true, not again while it
    holds nor when it returns within REARM_S of clearing, and again once it stayed clear that long;
    with another detector latched meanwhile (the cycle's fast path skips the bookkeeping only when
    none is)."""
    from hsa_rig.target.safety import Safety

    sf = Safety(load_rig("bench"))
    big, small = 2.0 * sf.error_limit, 0.5 * sf.error_limit
    n = sf.rearm_cycles

    def err(e: float) -> list[str]:
        return [d for d, _ in sf.detect_error(e)]

    def sat(u: float) -> list[str]:
        return [d for d, _ in sf.detect_command(u)]

    assert err(small) == [] and err(big) == ["error"]
    assert all(err(big) == [] for _ in range(5))  # still beyond: one excursion
    assert all(err(small) == [] for _ in range(n - 1))
    assert err(big) == []  # back within REARM_S of clearing: the same excursion
    assert all(err(small) == [] for _ in range(n))
    assert err(big) == ["error"]  # clear for REARM_S: a new excursion fires
    # the saturation monitor latched while the error detector re-arms: each keeps its own count
    fired = [d for _ in range(sf.sat_cycles) for d in sat(sf.u_sat)]
    assert fired == ["saturation"]
    assert all(err(small) == [] for _ in range(n))
    assert err(big) == ["error"]
    assert sat(sf.u_sat) == []  # still saturated: latched, no second firing
