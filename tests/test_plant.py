"""The simulated plant (drivers/sim/plant.py): paper Eqs. 1-3, conservation, stops, accuracy, d_true."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hsa_rig.drivers.config import SIM_SCHEMA, SimParams, load_rig
from hsa_rig.drivers.sim.plant import Plant
from hypothesis import given, settings
from hypothesis import strategies as st

DT = 1e-3
BENCH = load_rig("bench")
PAPER = load_rig("paper")
NO_SIM = SimParams(**{k: float(s.default) for k, s in SIM_SCHEMA.items()})  # every effect off, factors 1


def nominal(rig, spool: bool = False, **sim):
    """The rig with the nominal plant as truth (factors 1, no friction/disturbance/drift) plus ``sim``."""
    valve = rig.valve if spool else dataclasses.replace(rig.valve, spool_bandwidth_hz=0.0)
    return dataclasses.replace(rig, sim=dataclasses.replace(NO_SIM, **sim), valve=valve)


def true_params(rig):
    p, s = rig.plant, rig.sim
    return dict(m=p.mass * s.mass_factor, A=p.piston_area, V=p.total_volume,
                beta=p.bulk_modulus * s.bulk_modulus_factor, B=p.viscous_friction * s.viscous_factor,
                Ct=p.leakage * s.leakage_factor, kt=p.flow_gain * s.flow_gain_factor, Ps=p.supply_pressure)


def disturbances(s, t):
    """f(t), f'(t), q(t) as stated in drivers/config.py SimParams (zero phase)."""
    wf, wq = 2 * math.pi * s.load_force_frequency, 2 * math.pi * s.flow_disturbance_frequency
    return (s.load_force + s.load_force_amplitude * math.sin(wf * t),
            s.load_force_amplitude * wf * math.cos(wf * t),
            s.flow_disturbance + s.flow_disturbance_amplitude * math.sin(wq * t))


# --- rest, conservation, stops ---------------------------------------------------------------------


def test_zero_command_nominal_plant_stays_at_rest():
    pl = Plant(nominal(BENCH))
    pl.reset(0.01)
    for _ in range(2000):
        pl.step(0.0, DT)
    assert (pl.y, pl.v, pl.p_L) == (0.01, 0.0, 0.0)
    assert pl.truth() == (0.01, 0.0, 0.0, 0.0)
    assert pl.t == pytest.approx(2.0)


def test_reset_balances_static_load():
    rig = nominal(BENCH, load_force=400.0)
    pl = Plant(rig)
    pl.reset(-0.05)
    assert pl.p_L == pytest.approx(400.0 / rig.plant.piston_area)
    assert pl.a == pytest.approx(0.0, abs=1e-9)
    assert pl.v == 0.0 and pl.y == -0.05


@settings(max_examples=40, deadline=None)
@given(rig_name=st.sampled_from(["bench", "paper"]),
       cmds=st.lists(st.tuples(st.one_of(st.sampled_from([-1.0, 1.0, 0.0]), st.floats(-1.0, 1.0)),
                               st.integers(1, 60)), min_size=1, max_size=25),
       seed=st.integers(0, 3))
def test_pressure_never_beyond_supply_and_stroke_respected(rig_name, cmds, seed):
    """Bang-bang and random commands, held for random times: |p_L| <= p_s, |y| <= half stroke."""
    rig = BENCH if rig_name == "bench" else PAPER
    pl = Plant(rig, seed=seed)
    umax, hs = rig.valve.u_max, rig.plant.half_stroke
    for frac, n in cmds:
        for _ in range(n):
            pl.step(frac * umax, DT)
            assert abs(pl.p_L) <= pl.p_s
            assert abs(pl.y) <= hs
            assert math.isfinite(pl.v)
        assert all(math.isfinite(x) for x in pl.truth())


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_end_stop_is_inelastic_and_holds(direction):
    rig = BENCH
    hs = rig.plant.half_stroke
    pl = Plant(rig)
    u = 3.0 * direction
    hit = None
    for k in range(1500):
        pl.step(u, DT)
        assert abs(pl.y) <= hs
        if hit is None and abs(pl.y) == hs:
            hit = k
    assert hit is not None, "never reached the stop"
    # pressed into the stop: no motion through it, v = 0, a = 0, pressure built up to near p_s
    for _ in range(300):
        pl.step(u, DT)
        assert pl.y == direction * hs
        assert pl.v == 0.0
        y, v, a, _ = pl.truth()
        assert a == 0.0
    # at a blocked piston the valve flow only feeds the leakage: k_t u sqrt(p_s - |p_L|) = C_t |p_L| - q
    P = true_params(rig)
    assert pl.p_s - 0.2e6 < direction * pl.p_L <= pl.p_s
    leak = P["Ct"] * abs(pl.p_L) - direction * pl.flow_disturbance_at(pl.t)
    assert P["kt"] * abs(u) * math.sqrt(pl.p_s - abs(pl.p_L)) == pytest.approx(leak, rel=0.05)
    # reversing the valve leaves the stop
    for _ in range(50):
        pl.step(-u, DT)
    assert abs(pl.y) < hs and direction * pl.v < 0.0


def test_pressure_rises_to_supply_monotonically_at_a_blocked_piston():
    """The stiff corner (p_L -> p_s, sqrt' -> inf): implicit pressure step, no overshoot or ringing."""
    rig = nominal(BENCH)
    pl = Plant(rig)
    pl.reset(rig.plant.half_stroke)
    prev = pl.p_L
    for _ in range(200):
        pl.step(10.0, DT)
        assert prev - 1e-3 <= pl.p_L <= pl.p_s  # monotone up to rounding
        prev = pl.p_L
    # equilibrium: valve flow = leakage, k_t u sqrt(p_s - p) = C_t p
    P = true_params(rig)
    lo, hi = 0.0, P["Ps"]
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if P["kt"] * 10.0 * math.sqrt(P["Ps"] - mid) > P["Ct"] * mid else (lo, mid)
    assert pl.p_L == pytest.approx(lo, abs=1.0)
    assert P["Ps"] - pl.p_L > 100.0  # it is the balance, not the clamp, that holds p_L below p_s


def test_overload_is_relieved_at_supply_pressure():
    """A load force far above p_s A (20 kN vs 8.8 kN) drives the piston back: the oil it compresses is
    relieved at p_s (the clamp), never beyond, and the piston ends on the lower stop."""
    rig = nominal(BENCH, load_force=20e3)
    pl = Plant(rig)
    assert pl.p_L == pl.p_s  # reset: the static balance is beyond supply, clamped
    hit_relief = False
    for _ in range(300):
        pl.step(0.0, DT)
        assert abs(pl.p_L) <= pl.p_s
        hit_relief |= pl.p_L == pl.p_s and pl.v < 0.0
    assert hit_relief
    assert pl.y == -rig.plant.half_stroke and pl.v == 0.0


def test_supply_loss_drains_load_pressure():
    pl = Plant(nominal(BENCH, load_force=300.0))
    pl.p_s = 0.0
    pl.step(1.0, DT)
    assert pl.p_L == 0.0


# --- physics ---------------------------------------------------------------------------------------


def test_steady_velocity_matches_eq1_to_eq3_balance():
    """Constant u, constant load, Coulomb friction, true (mismatched) parameters: at steady state
    a = 0 and p_L' = 0, i.e. A p = B v + F_c + F_0 (Eq. 1) and k_t u sqrt(P_s - p) = A v + C_t p
    (Eqs. 2-3). Solved here by bisection on v."""
    base = dataclasses.replace(BENCH.sim, stribeck_friction=0.0, load_force_amplitude=0.0,
                               flow_disturbance_amplitude=0.0, bulk_modulus_drift=0.0)
    rig = dataclasses.replace(BENCH, sim=base)
    P = true_params(rig)
    u, Fc, F0 = 0.1, base.coulomb_friction, base.load_force

    def residual(v):
        p = (P["B"] * v + Fc + F0) / P["A"]
        return P["kt"] * u * math.sqrt(P["Ps"] - p) - P["A"] * v - P["Ct"] * p

    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if residual(mid) > 0 else (lo, mid)
    v_ss = 0.5 * (lo + hi)
    pl = Plant(rig)
    pl.reset(-0.14)
    for _ in range(800):
        pl.step(u, DT)
    assert pl.y < 0.1
    assert pl.v == pytest.approx(v_ss, rel=2e-3)
    assert pl.p_L == pytest.approx((P["B"] * v_ss + Fc + F0) / P["A"], rel=2e-3)


def test_hydraulic_oscillation_at_natural_frequency():
    """Valve closed, initial pressure step: the mass on the oil spring rings at the damped frequency
    of the linearised Eqs. 1-2 (undamped sqrt(4 beta A^2 / (V_t m))), true parameters of the bench rig."""
    sim = dataclasses.replace(BENCH.sim, coulomb_friction=0.0, stribeck_friction=0.0, load_force=0.0,
                              load_force_amplitude=0.0, flow_disturbance_amplitude=0.0,
                              bulk_modulus_drift=0.0)
    rig = dataclasses.replace(BENCH, sim=sim)
    P = true_params(rig)
    wn = math.sqrt(4 * P["beta"] * P["A"] ** 2 / (P["V"] * P["m"]))
    M = np.array([[-P["B"] / P["m"], P["A"] / P["m"]],
                  [-4 * P["beta"] * P["A"] / P["V"], -4 * P["beta"] * P["Ct"] / P["V"]]])
    wd = float(np.max(np.abs(np.linalg.eigvals(M).imag)))
    assert wd == pytest.approx(wn, rel=0.02)  # lightly damped
    pl = Plant(rig)
    pl.p_L = 2e6
    dt = 1e-4
    vs, ts = [], []
    for _ in range(1000):  # 0.1 s, ~11 periods
        pl.step(0.0, dt)
        vs.append(pl.v)
        ts.append(pl.t)
    # upward zero crossings of v, linearly interpolated
    zc = [ts[i] - vs[i] * (ts[i + 1] - ts[i]) / (vs[i + 1] - vs[i])
          for i in range(len(vs) - 1) if vs[i] < 0.0 <= vs[i + 1]]
    assert len(zc) >= 8
    period = (zc[-1] - zc[0]) / (len(zc) - 1)
    assert 2 * math.pi / period == pytest.approx(wd, rel=3e-3)
    # and the oscillation neither grows nor vanishes artificially: its peaks decay at the damped rate
    lam = float(np.max(np.linalg.eigvals(M).real))
    peaks = [(ts[i], abs(vs[i])) for i in range(1, len(vs) - 1)
             if abs(vs[i]) >= abs(vs[i - 1]) and abs(vs[i]) > abs(vs[i + 1])]
    tp = np.array([t for t, _ in peaks])
    slope = np.polyfit(tp, np.log([a for _, a in peaks]), 1)[0]
    assert slope == pytest.approx(lam, rel=0.03)


def test_spool_second_order_step_response():
    rig = BENCH
    w, z = 2 * math.pi * rig.valve.spool_bandwidth_hz, rig.valve.spool_damping
    wd = w * math.sqrt(1 - z * z)
    pl = Plant(rig)
    for k in range(1, 11):
        pl.step(1.0, 1e-4)
        t = k * 1e-4
        expect = 1 - math.exp(-z * w * t) * (math.cos(wd * t) + z / math.sqrt(1 - z * z) * math.sin(wd * t))
        assert pl.u_applied == pytest.approx(expect, abs=1e-9)
    for _ in range(100):
        pl.step(1.0, DT)
    assert pl.u_applied == pytest.approx(1.0, abs=1e-9)


# --- accuracy against an independent reference -----------------------------------------------------


def rk4_reference(rig, us, dt, h, band):
    """Independent classical RK4 of the same Eqs. 1-3 (+ spool, friction, f, q, drift), step h."""
    s, vl = rig.sim, rig.valve
    P = true_params(rig)
    m, A, V, B, Ct, kt, Ps = P["m"], P["A"], P["V"], P["B"], P["Ct"], P["kt"], P["Ps"]
    w, z = 2 * math.pi * vl.spool_bandwidth_hz, vl.spool_damping
    wb = 2 * math.pi / s.bulk_modulus_drift_period

    def deriv(t, x, u):
        y, v, pl, xv, xd = x
        if w == 0.0:  # ideal valve: the spool is the command
            xv = u
        f, _, q = disturbances(s, t)
        beta = P["beta"] * (1 + s.bulk_modulus_drift * math.sin(wb * t))
        fr = (s.coulomb_friction + s.stribeck_friction * math.exp(-((v / s.stribeck_velocity) ** 2)))
        fr *= math.tanh(v / band)
        Q = kt * xv * math.sqrt(max(Ps - math.copysign(1.0, xv) * pl if xv != 0 else Ps - pl, 0.0))
        return (v, (A * pl - B * v - fr - f) / m, 4 * beta / V * (Q - A * v - Ct * pl + q),
                xd, w * w * (u - xv) - 2 * z * w * xd)

    x = [0.0, 0.0, s.load_force / A, 0.0, 0.0]
    t = 0.0
    n = round(dt / h)
    out = []
    for u in us:
        for _ in range(n):
            k1 = deriv(t, x, u)
            k2 = deriv(t + 0.5 * h, [a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], u)
            k3 = deriv(t + 0.5 * h, [a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], u)
            k4 = deriv(t + h, [a + h * b for a, b in zip(x, k3, strict=True)], u)
            x = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                 for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
            t += h
        out.append((x[0], x[1], x[2]))
    return out


TWO_TONE = [0.8 * math.sin(2 * math.pi * 5 * k * DT) + 0.5 * math.sin(2 * math.pi * 17 * k * DT)
            for k in range(1000)]


def max_errors(rig, us, ref, **kw):
    pl = Plant(rig, **kw)
    ey = ev = ep = 0.0
    for u, (yr, vr, pr) in zip(us, ref, strict=True):
        pl.step(u, DT)
        ey, ev, ep = max(ey, abs(pl.y - yr)), max(ev, abs(pl.v - vr)), max(ep, abs(pl.p_L - pr))
    return ey, ev, ep


def test_integrator_matches_rk4_at_20x_finer_step():
    """Bench rig with every effect on (mismatch, friction, f, q, drift, 250 Hz spool), 1 s of a two-tone
    u up to 1.3 V (peaks ~110 mm, ~2.3 m/s): the plant's default 0.2 ms substep vs RK4 at 10 us.
    Stated tolerance: position 12 um, velocity 8 mm/s, load pressure 90 kPa (0.3 % of p_s); measured
    when written: 5.7 um, 3.6 mm/s, 42 kPa, dominated by the friction reversals (plant docstring)."""
    pl = Plant(BENCH)
    ref = rk4_reference(BENCH, TWO_TONE, DT, pl.max_substep / 20, pl.friction_band)
    assert max(abs(r[0]) for r in ref) > 0.05  # a real excursion, not a rest test
    ey, ev, ep = max_errors(BENCH, TWO_TONE, ref)
    assert ey < 12e-6, f"position error {ey * 1e6:.2f} um"
    assert ev < 8e-3, f"velocity error {ev * 1e3:.2f} mm/s"
    assert ep < 90e3, f"pressure error {ep / 1e3:.2f} kPa"


def test_integrator_is_second_order_without_friction():
    """Same run with friction off: 0.2 ms within 1.5 um / 1 mm/s / 10 kPa of RK4 at 10 us, and halving
    the substep cuts the errors by > 3x (second order; measured 0.67 um, 0.44 mm/s, 4.6 kPa and 4x)."""
    sim = dataclasses.replace(BENCH.sim, coulomb_friction=0.0, stribeck_friction=0.0)
    rig = dataclasses.replace(BENCH, sim=sim)
    ref = rk4_reference(rig, TWO_TONE, DT, 1e-5, 1e-3)
    e1 = max_errors(rig, TWO_TONE, ref, max_substep=2e-4)
    e2 = max_errors(rig, TWO_TONE, ref, max_substep=1e-4)
    assert e1[0] < 1.5e-6 and e1[1] < 1e-3 and e1[2] < 10e3, e1
    assert all(a > 3 * b for a, b in zip(e1, e2, strict=True)), (e1, e2)


def test_small_steps_agree_with_substeps():
    """The CAN emulator steps the plant in short steps (e.g. 0.1 ms); that must be the same physics as
    one 1 ms step split into 0.1 ms substeps (differences only from where friction is linearised)."""
    a = Plant(BENCH, max_substep=1e-4)
    b = Plant(BENCH)
    for u in TWO_TONE[:500]:
        a.step(u, DT)
        for _ in range(10):
            b.step(u, DT / 10)
    assert b.t == pytest.approx(a.t)
    assert abs(a.y - b.y) < 1e-6 and abs(a.v - b.v) < 1e-4 and abs(a.p_L - b.p_L) < 1e3  # 0.09 um, 2 Pa
    assert a.u_applied == pytest.approx(b.u_applied, abs=1e-9)


# --- d_true (Eqs. 6-7) -----------------------------------------------------------------------------


def test_d_true_equals_eq6_disturbance_with_only_f_and_q():
    """Nominal parameters, ideal valve, no friction: d_true must equal Eq. 6's
    d(t) = 4 beta A q / (m V_t) - 4 beta C_t f / (m V_t) - f' / m, under an arbitrary command."""
    rig = nominal(BENCH, load_force=150.0, load_force_amplitude=400.0, load_force_frequency=3.0,
                  flow_disturbance=2e-6, flow_disturbance_amplitude=5e-6, flow_disturbance_frequency=7.0)
    p, s = rig.plant, rig.sim
    g = 4 * p.bulk_modulus / (p.mass * p.total_volume)
    pl = Plant(rig)
    for k in range(600):
        u = 0.7 * math.sin(2 * math.pi * 4 * k * DT)
        pl.step(u, DT)
        f, fd, q = disturbances(s, pl.t)
        d = g * p.piston_area * q - g * p.leakage * f - fd / p.mass
        scale = abs(g * p.piston_area * q) + abs(fd / p.mass)
        assert pl.d_true == pytest.approx(d, rel=1e-6, abs=1e-6 * scale)


def test_d_true_is_zero_for_the_nominal_plant():
    pl = Plant(nominal(BENCH))
    scale = pl.n_f1 * math.sqrt(pl.p_s)  # size of the model's f1 u term per volt
    for k in range(300):
        pl.step(1.5 * math.sin(2 * math.pi * 6 * k * DT), DT)
        assert abs(pl.d_true) < 1e-9 * scale


def test_jerk_matches_finite_difference_of_acceleration_full_model():
    """d_true = x3' - nominal(...): check the x3' it uses against the plant's own trajectory."""
    pl = Plant(BENCH, max_substep=1e-5)
    dt = 1e-5
    worst = 0.0
    scale = 0.0
    prev = None
    for k in range(3000):
        pl.step(0.6 * math.sin(2 * math.pi * 5 * k * dt), dt)
        a, j = pl.derivatives()
        if prev is not None:
            fd = (a - prev[0]) / dt
            mid = 0.5 * (j + prev[1])
            worst = max(worst, abs(fd - mid))
            scale = max(scale, abs(mid))
        prev = (a, j)
    assert scale > 1e3
    assert worst < 0.02 * scale


# --- API and bad input -----------------------------------------------------------------------------


def test_bad_input_is_refused_and_changes_nothing():
    pl = Plant(BENCH)
    pl.step(0.5, DT)
    before = (pl.t, pl.y, pl.v, pl.p_L)
    for u, dt in [(math.nan, DT), (math.inf, DT), (0.1, 0.0), (0.1, -1e-3), (0.1, math.nan)]:
        with pytest.raises(ValueError):
            pl.step(u, dt)
    with pytest.raises(ValueError, match="stroke"):
        pl.reset(1.0)
    with pytest.raises(ValueError, match="max_substep"):
        Plant(BENCH, max_substep=0.0)
    with pytest.raises(ValueError, match="supply pressure"):
        pl.p_s = -1.0
    with pytest.raises(ValueError, match="supply pressure"):
        pl.p_s = math.nan
    assert (pl.t, pl.y, pl.v, pl.p_L) == before


def test_seed_zero_is_the_stated_disturbance_and_other_seeds_reproducible():
    a, b, c = Plant(BENCH, seed=0), Plant(BENCH, seed=5), Plant(BENCH, seed=5)
    s = BENCH.sim
    assert a.load_force_at(0.0) == s.load_force
    assert b.load_force_at(0.1) == c.load_force_at(0.1) != a.load_force_at(0.1)
    for _ in range(50):
        for pl in (a, b, c):
            pl.step(0.2, DT)
    assert (b.y, b.p_L) == (c.y, c.p_L) != (a.y, a.p_L)


@pytest.mark.parametrize("rig", [BENCH, PAPER], ids=["bench", "paper"])
def test_step_delayed_is_two_steps_bit_for_bit(rig) -> None:
    """``step_delayed(u_old, d, u, dt)`` (one call, drivers/sim/backend.py) gives exactly the numbers of
    ``step(u_old, d)`` then ``step(u, dt - d)``, through end stops and pressure saturation too."""
    a, b = Plant(rig, seed=3), Plant(rig, seed=3)
    dt, d = 1e-3, 0.4e-3
    u_old = 0.0
    at_stop = 0
    for k in range(3000):
        u = 3.0 * math.sin(2 * math.pi * 7 * k * dt) + (9.0 if 1000 <= k < 1400 else 0.0)
        a.step(u_old, d)
        a.step(u, dt - d)
        b.step_delayed(u_old, d, u, dt)
        u_old = u
        sa = (a.t, a.y, a.v, a.p_L, a.u_applied, a.xv_rate, a.u_cmd)
        assert sa == (b.t, b.y, b.v, b.p_L, b.u_applied, b.xv_rate, b.u_cmd), k
        assert a.truth() == b.truth(), k
        at_stop += abs(a.y) == a.hs
    assert at_stop > 10  # the 9 V push drove the piston into its end stop


def test_step_delayed_refuses_bad_input() -> None:
    p = Plant(BENCH)
    for args in ((math.nan, 0.4e-3, 0.0, 1e-3), (0.0, 0.4e-3, math.inf, 1e-3), (0.0, 0.0, 0.0, 1e-3),
                 (0.0, 1e-3, 0.0, 1e-3), (0.0, 2e-3, 0.0, 1e-3)):
        with pytest.raises(ValueError, match="Plant.step"):
            p.step_delayed(*args)
    assert (p.t, p.y, p.v) == (0.0, 0.0, 0.0)
