"""The cycle's state machine ends a run without a velocity jump (Landing), on the offline clock."""

from __future__ import annotations

import cycles
import numpy as np
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.testing import FaultyHAL
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.target.commands import SetTrajectory, Start
from hsa_rig.target.control import load_gains, make_controller
from hsa_rig.target.control.trajectory import Sine
from hsa_rig.target.cycle import Cycle, Landing, Mode
from hsa_rig.target.safety import Safety

STATE, X_D, Y, E = (FIELD_INDEX[k] for k in ("state", "x_d", "y", "e"))  # columns of Cycle.step()'s row


def test_landing_is_continuous_and_comes_to_rest() -> None:
    traj = Sine(0.06, 10.0, duration=2.0)
    land = Landing(traj, 2.0, 0.25)
    r0, s0 = land.eval(0.0), traj.eval(2.0)
    for k in ("x", "v", "a", "j"):
        assert getattr(r0, k) == pytest.approx(getattr(s0, k), abs=1e-9)
    end = land.eval(0.25)
    assert (end.v, end.a, end.j) == (0.0, 0.0, 0.0)
    assert end.x == pytest.approx(traj.eval(2.0).x)
    # derivatives are those of x (central differences)
    h = 1e-6
    for tau in np.linspace(0.01, 0.24, 7):
        r = land.eval(tau)
        xp, xm = land.eval(tau + h), land.eval(tau - h)
        assert r.v == pytest.approx((xp.x - xm.x) / (2 * h), rel=1e-4, abs=1e-6)
        assert r.a == pytest.approx((xp.v - xm.v) / (2 * h), rel=1e-4, abs=1e-4)
        assert r.j == pytest.approx((xp.a - xm.a) / (2 * h), rel=1e-4, abs=1e-2)


def _cycle() -> Cycle:
    rig = load_rig("bench")
    ctrl = make_controller("astsmc", rig, load_gains("bench", "astsmc"))
    return Cycle(SimBackend(rig, seed=0), ctrl, Safety(rig), rig.dt)


def test_run_end_and_stop_land_without_velocity_jump() -> None:
    c = _cycle()
    c.apply(SetTrajectory(trajectory=Sine(0.04, 5.0, duration=0.5)))
    r = c.apply(Start())
    assert not r.ok and r.code == "bad_state" and "only from ARMED" in r.message
    c.step()
    cycles.arm(c)
    cycles.start(c, Sine(0.04, 5.0, duration=0.8), fade_in=0.25)  # ends at x = 0 with v = 1.26 m/s
    rows = [c.step() for _ in range(1200)]
    xd = np.array([r[X_D] for r in rows])
    state = np.array([r[STATE] for r in rows])
    assert state[0] == Mode.RUNNING and state[-1] == Mode.ARMED
    v = np.diff(xd) / c.dt
    assert np.max(np.abs(np.diff(v))) * 1 / c.dt < 2 * 4 * np.pi**2 * 25 * 0.04 + 50  # no jump
    assert abs(v[-1]) < 1e-9  # at rest once landed
    y = np.array([r[Y] for r in rows])
    assert abs(y[-1] - xd[-1]) < 1e-3
    # stop mid-run lands too
    cycles.start(c, Sine(0.04, 5.0, duration=5.0), fade_in=0.25)
    for _ in range(330):
        c.step()
    cycles.stop(c)
    rows = [c.step() for _ in range(400)]
    xd = np.array([r[X_D] for r in rows])
    assert np.all(np.array([r[STATE] for r in rows]) == Mode.ARMED)
    assert np.max(np.abs(np.diff(xd))) / c.dt < 1.5  # m/s: bounded by the sine's 1.26 m/s
    assert abs(np.diff(xd)[-1]) < 1e-12


def test_progress_after_a_run_says_what_it_reached_until_the_next_load() -> None:
    """Status's trajectory progress (Cycle.progress): live while RUNNING, then what the run reached:
    1 for a run to its end, its fraction for one stopped, until a trajectory is loaded again."""
    c = _cycle()
    c.step()
    cycles.arm(c)
    assert c.progress() == 0.0
    cycles.start(c, Sine(0.01, 2.0, duration=0.5), fade_in=0.25)
    for _ in range(300):
        c.step()
    assert c.mode == Mode.RUNNING and 0.3 < c.progress() < 0.9
    for _ in range(800):
        c.step()
    assert c.mode == Mode.ARMED and c.progress() == 1.0
    cycles.start(c, Sine(0.01, 2.0, duration=4.0), fade_in=0.25)
    for _ in range(1000):
        c.step()
    cycles.stop(c)
    reached = c.progress()
    assert 0.15 < reached < 0.35  # 1 s of 4.25
    for _ in range(500):
        c.step()
    assert c.mode == Mode.ARMED and c.progress() == reached
    cycles.must(c, SetTrajectory(trajectory=Sine(0.01, 2.0, duration=1.0)))
    assert c.progress() == 0.0


@pytest.mark.parametrize("k0", [2, 20, 33, 40, 59, 100, 160])
def test_a_run_that_ends_lands_without_holding_the_reference_a_cycle(k0: int) -> None:
    """Whatever cycle the run starts at (so whatever float rounding its end check meets: with
    dt = 1 ms and 0.8 s, k0 = 33-59 and 160 put the last RUNNING cycle a rounding short of the
    duration), the landing continues the trajectory's motion: x_d never stands still for a cycle at
    the end of a sine that ends at full speed (before: one repeated x_d there)."""
    c = _cycle()
    c.step()
    cycles.arm(c)
    while c.k < k0:
        c.step()
    cycles.start(c, Sine(0.04, 5.0, duration=0.8), fade_in=0.2)  # ends at x = 0 with v = 1.26 m/s
    rows = [c.step() for _ in range(1100)]
    xd = np.array([r[X_D] for r in rows])
    state = np.array([r[STATE] for r in rows])
    end = int(np.argmax(state == Mode.ARMED))
    assert end > 0 and state[end - 1] == Mode.RUNNING
    v = np.diff(xd[end - 5:end + 5]) / c.dt
    assert np.all(np.abs(v) > 1.0), v  # m/s: still moving at ~1.26 m/s across the end


@pytest.mark.parametrize("n", [100, 20])
def test_missed_samples_do_not_kick_the_observer(n: int) -> None:
    """A lost sample makes the ESO predict (Measurement.fresh = False) instead of correcting with
    the held stale position; tracking stays close to the run without losses."""
    rig = load_rig("bench")
    traj = Sine(0.04, 5.0, duration=1.0)

    def run(hal) -> float:
        c = Cycle(hal, make_controller("astsmc", rig, load_gains("bench", "astsmc")), Safety(rig), rig.dt)
        c.step()
        cycles.arm(c)
        for _ in range(300):
            c.step()
        cycles.start(c, traj, fade_in=0.25)
        e = [c.step()[E] for _ in range(1000)]
        assert c.fault is None
        e = np.array(e[300:])
        lost = int(np.isnan(e).sum())  # a lost sample has no measured error
        assert lost == (len(e) // n if isinstance(hal, FaultyHAL) else 0), lost
        return float(np.nanmax(np.abs(e)))

    clean = run(SimBackend(rig, seed=0))
    lossy = run(FaultyHAL(SimBackend(rig, seed=0), drop_every=n))  # every n-th sample lost, plant runs on
    assert lossy < 3 * clean + 0.2e-3, (clean, lossy)


def test_command_delay_holds_the_last_command_until_it_lands() -> None:
    """valve.command_delay: the D/A takes a new command that long after the sample (sim backend)."""
    import dataclasses

    rig = load_rig("bench")
    ideal = dataclasses.replace(rig, valve=dataclasses.replace(rig.valve, spool_bandwidth_hz=0.0))
    moved = {}
    for d in (0.0, 0.4e-3):
        r = dataclasses.replace(ideal, valve=dataclasses.replace(ideal.valve, command_delay=d))
        hal = SimBackend(r, seed=0)
        y0 = hal.plant.y
        hal.write(5.0, 0.0)
        hal.advance(r.dt)
        moved[d] = hal.plant.v
        assert hal.plant.y != y0
    # the flow acts for 0.6 of the period instead of all of it: the piston has less speed
    assert 0.3 * moved[0.0] < moved[0.4e-3] < 0.8 * moved[0.0]


def test_reset_in_idle_is_a_no_op_armed_refuses_it() -> None:
    """``reset`` where there is nothing to reset (IDLE) succeeds and changes nothing; in ARMED it is
    refused (it would drop the closed loop), from FAULT it clears the fault."""
    from hsa_rig.target.commands import Arm, Disarm, Estop, Reset

    c = _cycle()
    for _ in range(20):
        c.step()
    r = c.apply(Reset())
    assert r.ok and r.fields["state"] == "IDLE" and "nothing to reset" in r.fields["message"]
    assert c.mode == Mode.IDLE and c.fault is None
    assert c.apply(Arm()).ok
    c.step()
    r = c.apply(Reset())
    assert not r.ok and r.code == "bad_state" and c.mode == Mode.ARMED
    assert c.apply(Disarm()).ok and c.apply(Estop()).ok
    c.step()
    r = c.apply(Reset())
    assert r.ok and c.mode == Mode.IDLE and "message" not in r.fields
