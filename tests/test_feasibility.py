"""Feasibility check: the paper's references are infeasible on Table 1's rig, feasible on the bench."""

from __future__ import annotations

import math

import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.target.control.feasibility import InfeasibleTrajectory, check
from hsa_rig.target.control.trajectory import Sine, load_trajectory

PAPER = load_rig("paper")
BENCH = load_rig("bench")
REFS = ["paper-sine", "paper-multisine", "exp-40mm-5hz", "exp-40mm-7.5hz", "exp-80mm-7.5hz", "exp-multisine"]


def test_paper_sine_on_paper_rig_needs_227_MPa() -> None:
    rep = check(load_trajectory("paper-sine"), PAPER, fade=0.0)
    p = PAPER.plant
    w = 20 * math.pi
    # F = m a + B v of 60 sin(w t) mm: amplitude 0.06 w sqrt((m w)^2 + B^2)
    f_motion = 0.06 * w * math.hypot(p.mass * w, p.viscous_friction)
    assert rep.peak_motion_pressure == pytest.approx(f_motion / p.piston_area, rel=1e-3)
    assert rep.peak_motion_pressure == pytest.approx(226.8e6, rel=2e-3)
    assert rep.peak_acceleration == pytest.approx(0.06 * w * w, rel=1e-4)  # 236.9 m/s^2
    # plus the stated load (500 + 1000 N) and Coulomb friction (200 N)
    assert rep.peak_load_pressure == pytest.approx((f_motion + 1700.0) / p.piston_area, rel=2e-3)
    assert not rep.ok
    assert math.isinf(rep.peak_valve_fraction)  # p_L beyond p_s: no pressure drop left
    msg = rep.message()
    assert "INFEASIBLE" in msg and "MPa" in msg and "L/min" in msg and "mm" in msg
    assert f"{rep.peak_load_pressure / 1e6:.1f} MPa" in msg and "18.9 MPa" in msg
    with pytest.raises(InfeasibleTrajectory, match="load pressure") as ei:
        rep.raise_if_infeasible()
    assert isinstance(ei.value, ValueError)


@pytest.mark.parametrize("name", REFS)
def test_paper_references_infeasible_on_paper_rig(name: str) -> None:
    rep = check(load_trajectory(name), PAPER)
    assert not rep.ok and rep.peak_load_pressure > PAPER.plant.supply_pressure


@pytest.mark.parametrize("name", REFS + ["train-multisine", "step-10mm", "ramp-hold"])
def test_references_feasible_on_bench(name: str) -> None:
    rep = check(load_trajectory(name), BENCH)
    assert rep.ok, rep.message()
    assert rep.raise_if_infeasible() is rep
    assert "feasible" in rep.message()


def test_paper_multisine_bench_numbers() -> None:
    rep = check(load_trajectory("paper-multisine"), BENCH, fade=0.0)
    assert rep.peak_velocity == pytest.approx(7.854, rel=1e-3)  # 2 pi (0.25 + 0.5 + 0.5) m/s
    assert rep.peak_acceleration == pytest.approx(724.4, rel=2e-3)
    assert rep.peak_position == pytest.approx(0.1017, rel=2e-3)
    # flow ~ A v at peak velocity; valve fraction below the 90 % limit
    assert rep.peak_flow == pytest.approx(BENCH.plant.piston_area * 7.854, rel=0.02)
    assert 0.3 < rep.peak_valve_fraction < BENCH.limits.valve_fraction


def test_stroke_and_valve_limits_reported() -> None:
    rep = check(Sine(0.2, 0.5, duration=4.0), BENCH)
    assert not rep.ok and rep.position_margin < 0 and rep.pressure_margin > 0
    assert "stroke 200.0 mm > limit 140.0 mm" in rep.message()
    fast = check(Sine(0.05, 40.0, duration=0.5), BENCH, fade=0.0)  # 12.6 m/s: beyond the valve
    assert fast.valve_margin < 0 and "valve flow" in fast.message()


def test_fade_in_included_and_sampling_rate() -> None:
    tr = load_trajectory("paper-sine")
    with_fade = check(tr, BENCH)
    no_fade = check(tr, BENCH, fade=0.0)
    assert with_fade.peak_acceleration > no_fade.peak_acceleration  # the blend adds a little
    assert with_fade.samples >= 2 * 1000  # >= 1 kHz over 2 s
    with pytest.raises(ValueError, match="1000 Hz"):
        check(tr, BENCH, rate=500.0)
    endless = check(Sine(0.01, 1.0), BENCH, horizon=3.0)
    assert endless.duration == 3.0 and endless.ok


def test_points_samples_beyond_the_limit_and_a_swinging_spline_are_named_offline_too():
    """The check itself (hsa-host check, sim and the target alike): a sample beyond the position limit
    is refused though a fade-in would keep the run from it; a refusal from rest whose peak lies
    beyond every sample says the spline made it."""
    from hsa_rig.target.control.trajectory import Points

    rig = load_rig("bench")
    far = check(Points([0.0, 0.002], [0.0, 0.5]), rig, fade=0.2)
    assert not far.ok and far.problems()[0] == ("a point lies beyond the position limit: x = 500.0 mm at "
                                                "t = 0.002 s > 140 mm")
    swing = check(Points([0.0, 0.1, 0.2, 1.0], [0.0, 0.1, 0.0, 0.0]), rig)
    assert not swing.ok and "cubic spline" in swing.message() and swing.point_peak == 0.1
    assert "cubic spline" not in check(Points([0.0, 0.1, 0.2, 1.0], [0.0, 0.1, 0.0, 0.0]), rig,
                                       x0=0.05).message()  # from elsewhere the start explains it
    assert check(Points([0.0, 0.5, 1.0], [0.0, 0.005, 0.0]), rig).ok
