"""Controllers: PID on exact linear cases, SMC/ASTSMC law algebra on hand-computed inputs, closed-loop
tracking on an exact nominal plant (Eqs. 1-3, integrated here), gain changes and the factory."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hsa_rig.drivers.config import ConfigError, load_rig
from hsa_rig.target.control import CONTROLLERS, UnknownControllerError, make_controller
from hsa_rig.target.control.astsmc import ASTSMC
from hsa_rig.target.control.base import SIGNALS, GainError, Measurement, Reference
from hsa_rig.target.control.model import NominalModel
from hsa_rig.target.control.pid import PID
from hsa_rig.target.control.pidff import PIDFF
from hsa_rig.target.control.smc import SMC
from hsa_rig.target.control.trajectory import Sine, fade_in

RIG = load_rig("bench")
P = RIG.plant
MODEL = NominalModel(P)
DT = 1e-3
UMAX = 10.0
PS = P.supply_pressure

# Fixed gains for these tests (not the committed bench set, which the tuning may replace).
SMC_G = dict(k1=1.6e5, k2=800.0, k3=3.0e5, phi=100.0, w0=3000.0, eso_matched=1, half_step=1)
AST_G = dict(k1=1.6e5, k2=800.0, alpha0=2000.0, alpha_min=10.0, alpha_max=1e5, gamma1=2.0, omega1=1000.0,
             epsilon=5.0, mu=2.0, eta=10.0, phi=2.0, w0=3000.0, eso_matched=1, half_step=1)
PID_G = dict(kp=250.0, ki=200.0, kd=0.1, tf=0.002)
PIDFF_G = dict(PID_G, kv=0.7, ka=1e-3, ff_pc=0.0)


def meas(y: float = 0.0, p_L: float = 0.0, p_s: float = PS, t: float = 0.0) -> Measurement:
    return Measurement(t, y, p_L, p_s)


# --- the model (Eq. 6) ---------------------------------------------------------------------------


def test_model_coefficients_are_eq6() -> None:
    k = 4 * P.bulk_modulus / (P.mass * P.total_volume)
    c1 = k * P.piston_area * P.flow_gain
    assert MODEL.f1(2e6, PS, +1) == pytest.approx(c1 * math.sqrt(PS - 2e6), rel=1e-12)
    assert MODEL.f1(2e6, PS, -1) == pytest.approx(c1 * math.sqrt(PS + 2e6), rel=1e-12)
    assert MODEL.f2(0.3) == pytest.approx(k * (P.piston_area ** 2 + P.viscous_friction * P.leakage) * 0.3)
    assert MODEL.f3(7.0) == pytest.approx(
        k * (P.leakage * P.mass + P.viscous_friction * P.total_volume / (4 * P.bulk_modulus)) * 7.0)
    assert MODEL.f1(PS, PS, +1) > 0.0  # no pressure drop left: floored, 1/f1 stays finite
    assert MODEL.hydraulic_frequency == pytest.approx(778.0, rel=0.01)  # bench.toml's 124 Hz


# --- PID -----------------------------------------------------------------------------------------


def test_pid_proportional_is_exact() -> None:
    c = PID(None, dict(kp=120.0, ki=0.0, kd=0.0, tf=0.0), DT, UMAX)
    c.reset(meas())
    for _ in range(5):
        u = c.step(meas(y=0.004), Reference(0.014, 0.0, 0.0, 0.0))
        c.applied(u)
        assert u == 120.0 * 0.01


def test_pid_integral_accumulates_ki_e_dt() -> None:
    c = PID(None, dict(kp=100.0, ki=50.0, kd=0.0, tf=0.0), DT, UMAX)
    c.reset(meas())
    e = 0.002
    for n in range(20):
        u = c.step(meas(), Reference(e, 0.0, 0.0, 0.0))
        assert u == pytest.approx(100.0 * e + 50.0 * e * DT * n, rel=1e-12)
        c.applied(u)


@pytest.mark.parametrize("tf", [0.0, 0.005])
def test_pid_filtered_derivative_on_a_ramp(tf: float) -> None:
    c = PID(None, dict(kp=0.0, ki=0.0, kd=2.0, tf=tf), DT, UMAX)
    c.reset(meas())
    rate = 0.05  # m/s of error
    de = 0.0
    for k in range(200):
        u = c.step(meas(), Reference(rate * k * DT, 0.0, 0.0, 0.0))
        c.applied(u)
        if k > 0:  # backward Euler of tf de' + de = e'
            de = (tf * de + rate * DT) / (tf + DT)
        assert u == pytest.approx(2.0 * de, rel=1e-9, abs=1e-15)
    assert u == pytest.approx(2.0 * rate, rel=1e-6)


def test_pid_anti_windup_holds_integral_while_clamped() -> None:
    c = PID(None, dict(kp=1000.0, ki=1000.0, kd=0.0, tf=0.0), DT, UMAX)
    c.reset(meas())
    for _ in range(50):  # 1000 V/m * 0.05 m = 50 V: clamped to 10 V
        u = c.step(meas(), Reference(0.05, 0.0, 0.0, 0.0))
        c.applied(max(-UMAX, min(UMAX, u)))
    assert c.integ == 0.0
    u = c.step(meas(), Reference(-0.001, 0.0, 0.0, 0.0))  # error reversed, not clamped: integrates
    c.applied(u)
    assert c.integ == pytest.approx(-1000.0 * 0.001 * DT)
    # D/A quantisation (0.3 mV) is not a clamp
    u = c.step(meas(), Reference(0.001, 0.0, 0.0, 0.0))
    before = c.integ
    c.applied(u - 0.0003)
    assert c.integ == pytest.approx(before + 1000.0 * 0.001 * DT)


def test_pid_kp_change_is_bumpless() -> None:
    c = PID(None, dict(kp=120.0, ki=0.0, kd=0.0, tf=0.0), DT, UMAX)
    c.reset(meas())
    r = Reference(0.01, 0.0, 0.0, 0.0)
    u0 = c.step(meas(), r)
    c.applied(u0)
    c.set_gains({"kp": 300.0})
    u1 = c.step(meas(), r)
    assert u1 == pytest.approx(u0, rel=1e-12)
    assert c.gains["kp"] == 300.0


# --- PID with feedforward ------------------------------------------------------------------------


def test_pid_ff_model_kv_is_eq3_flow_for_a_v_d() -> None:
    kv = PIDFF.model_kv(MODEL)
    assert kv == pytest.approx(P.piston_area / (P.flow_gain * math.sqrt(PS)), rel=1e-12)
    assert kv == pytest.approx(0.712, abs=1e-3)  # the bench value in the pidff docstring
    # Eq. 3 at the nominal drop: the voltage kv v passes the flow A v
    assert P.flow_gain * (kv * 2.0) * math.sqrt(PS) == pytest.approx(P.piston_area * 2.0, rel=1e-12)


@pytest.mark.parametrize("pc", [0.0, 1.0])
def test_pid_ff_is_the_pid_plus_kv_v_plus_ka_a(pc: float) -> None:
    pid, ff = PID(MODEL, PID_G, DT, UMAX), PIDFF(MODEL, dict(PIDFF_G, ff_pc=pc), DT, UMAX)
    pid.reset(meas())
    ff.reset(meas())
    p_L = 6e6
    for k in range(30):
        m = meas(y=1e-4 * k, p_L=p_L)
        r = Reference(2e-4 * k, 0.5 + 0.01 * k, 30.0 - k, 0.0)
        up, uf = pid.step(m, r), ff.step(m, r)
        g = math.sqrt(PS / (PS - p_L)) if pc else 1.0  # v_d > 0: the drop p_s - p_L of Eq. 3
        assert uf == pytest.approx(up + (0.7 * r.v + 1e-3 * r.a) * g, rel=1e-12)
        pid.applied(up)
        ff.applied(uf)
    # at rest (v_d = a_d = 0) it is the PID
    assert ff.step(meas(), Reference(0.0, 0.0, 0.0, 0.0)) == pytest.approx(
        pid.step(meas(), Reference(0.0, 0.0, 0.0, 0.0)), rel=1e-12)


def test_pid_ff_pressure_factor_is_bounded_and_ff_pc_is_a_flag() -> None:
    c = PIDFF(MODEL, dict(PIDFF_G, ff_pc=1.0, ka=0.0), DT, UMAX)
    c.reset(meas())
    u = c.step(meas(p_L=PS), Reference(0.0, 1.0, 0.0, 0.0))  # no drop left: the factor stops at 2
    assert u == pytest.approx(2.0 * 0.7, rel=1e-12)
    with pytest.raises(GainError, match="'ff_pc' must be 0 or 1"):
        c.set_gains({"ff_pc": 0.5})
    with pytest.raises(ValueError, match="nominal model"):
        PIDFF(None, PIDFF_G, DT, UMAX)


def test_pid_ff_feedforward_change_is_bumpless() -> None:
    c = PIDFF(MODEL, PIDFF_G, DT, UMAX)
    c.reset(meas())
    r = Reference(0.01, 0.4, 20.0, 0.0)
    u0 = c.step(meas(p_L=3e6), r)
    c.applied(u0)
    c.set_gains({"kv": 1.3, "ka": 2e-3, "ff_pc": 1.0, "kp": 200.0})
    u1 = c.step(meas(p_L=3e6), r)
    assert u1 == pytest.approx(u0 + PID_G["ki"] * 0.01 * DT, rel=1e-9)


def test_pid_ff_beats_pid_on_paper_sine_on_nominal_plant() -> None:
    pid = _late(closed_loop(PID(MODEL, PID_G, DT, UMAX), PAPER_SINE, 1.5))
    ff = _late(closed_loop(PIDFF(MODEL, dict(PIDFF_G, kv=PIDFF.model_kv(MODEL)), DT, UMAX), PAPER_SINE, 1.5))
    assert np.max(np.abs(ff[:, 1])) < 0.5 * np.max(np.abs(pid[:, 1]))


# --- SMC / ASTSMC algebra ------------------------------------------------------------------------


def _hand_f1(p_L: float, p_s: float, n: float) -> float:
    k = 4 * P.bulk_modulus * P.piston_area * P.flow_gain / (P.mass * P.total_volume)
    return k * math.sqrt(p_s - p_L if n >= 0 else p_s + p_L)


def _hand_a2_a3() -> tuple[float, float]:
    k = 4 * P.bulk_modulus / (P.mass * P.total_volume)
    return (k * (P.piston_area ** 2 + P.viscous_friction * P.leakage),
            4 * P.bulk_modulus * P.leakage / P.total_volume + P.viscous_friction / P.mass)


def _hand_surface(g: dict, m: Measurement, r: Reference, x2: float, x3: float,
                  half: int) -> tuple[float, float, float, float]:
    """(x2 at the half step, z2, z3, s): the errors and the sliding variable (Eq. 19) the SMC and
    ASTSMC laws use, everything predicted half a cycle ahead when ``half``."""
    h = DT / 2 if half else 0.0
    x2m = x2 + h * x3
    z1 = (m.y + h * x2) - (r.x + h * r.v)
    z2 = x2m - (r.v + h * r.a)
    z3 = x3 - (r.a + h * r.j)
    return x2m, z2, z3, g["k1"] * z1 + g["k2"] * z2 + z3


def _sat(q: float) -> float:
    return max(-1.0, min(1.0, q))


@pytest.mark.parametrize("half", [0, 1])
@pytest.mark.parametrize("sign", [+1.0, -1.0])
def test_smc_law_eq37_corrected(half: int, sign: float) -> None:
    g = dict(SMC_G, half_step=half, phi=50.0)
    c = SMC(MODEL, g, DT, UMAX)
    c.reset(meas(0.0))
    m = meas(y=0.001 * sign, p_L=3e6)
    r = Reference(0.004 * sign, 0.2 * sign, 30.0 * sign, 900.0 * sign)
    u = c.step(m, r)
    x2, x3 = c.eso.x2, c.eso.x3  # the estimates the law used (after this cycle's ESO update)
    x2m, z2, z3, s = _hand_surface(g, m, r, x2, x3, half)
    a2, a3 = _hand_a2_a3()
    n = a2 * x2m + a3 * x3 + r.j - g["k1"] * z2 - g["k2"] * z3 - g["k3"] * _sat(s / g["phi"])
    assert u == pytest.approx(n / _hand_f1(m.p_L, m.p_s, n), rel=1e-9)
    assert c.signals()[4] == pytest.approx(s, rel=1e-12)
    assert math.isnan(c.signals()[5])


@pytest.mark.parametrize("half", [0, 1])
def test_astsmc_law_eq21_corrected_and_adaptation(half: int) -> None:
    g = dict(AST_G, half_step=half, phi=40.0, mu=5.0)
    c = ASTSMC(MODEL, g, DT, UMAX)
    c.reset(meas(0.0))
    c.v = 1500.0  # a super-twisting integral state to see it in the law
    m = meas(y=-0.0005, p_L=-1e6)
    r = Reference(0.001, 0.1, 12.0, 400.0)
    u = c.step(m, r)
    x2, x3, x4 = c.eso.x2, c.eso.x3, c.eso.x4
    x2m, z2, z3, s = _hand_surface(g, m, r, x2, x3, half)
    sat = _sat(s / g["phi"])
    a2, a3 = _hand_a2_a3()
    alpha = g["alpha0"]
    n = (a2 * x2m + a3 * x3 + r.j - g["k1"] * z2 - g["k2"] * z3 - x4
         - alpha * math.sqrt(abs(s)) * sat + 1500.0)
    assert u == pytest.approx(n / _hand_f1(m.p_L, m.p_s, n), rel=1e-9)
    assert c.signals()[4] == pytest.approx(s) and c.signals()[5] == alpha
    assert abs(s) > g["mu"]
    c.applied(u)  # not clamped: v' = -2 epsilon alpha sat, alpha' = omega1 sqrt(gamma1/2) (|s| > mu)
    assert c.v == pytest.approx(1500.0 - 2 * g["epsilon"] * alpha * sat * DT, rel=1e-12)
    assert c.alpha == pytest.approx(alpha + g["omega1"] * math.sqrt(g["gamma1"] / 2) * DT, rel=1e-12)


def test_astsmc_alpha_decreases_inside_band_and_respects_bounds() -> None:
    g = dict(AST_G, mu=1e6, alpha0=20.0, alpha_min=10.0, omega1=4000.0, eta=100.0)  # |s| < mu always
    c = ASTSMC(MODEL, g, DT, UMAX)
    c.reset(meas())
    rate = g["omega1"] * math.sqrt(g["gamma1"] / 2) * DT  # 4 per step
    seen = []
    for _ in range(8):
        u = c.step(meas(), Reference(0.0, 0.0, 0.0, 0.0))
        c.applied(u)
        seen.append(c.alpha)
    assert seen[0] == pytest.approx(20.0 - rate) and seen[1] == pytest.approx(20.0 - 2 * rate)
    assert min(seen) == 10.0  # clamped at alpha_min, then pushed up by eta (Shtessel 2012)
    assert all(10.0 <= a <= 20.0 for a in seen)
    assert any(a == pytest.approx(10.0 + 100.0 * DT) for a in seen)


def test_astsmc_anti_windup_on_v_and_alpha() -> None:
    c = ASTSMC(MODEL, dict(AST_G, phi=1.0, alpha0=2e5, alpha_max=1e6), DT, UMAX)
    c.reset(meas())
    r = Reference(0.05, 0.0, 0.0, 0.0)  # 50 mm below the reference: s < 0, u wants > +10 V
    u = c.step(meas(), r)
    assert u > UMAX and c.signals()[4] < -c.gains["mu"]
    v0, a0 = c.v, c.alpha
    c.applied(UMAX)  # clamped high: the v step (+) would push further, alpha would grow
    assert c.v == v0 and c.alpha == a0
    c.step(meas(), r)
    s2 = c.signals()[4]
    c.applied(c._u_raw)  # not clamped: both integrate
    assert c.v == pytest.approx(v0 - 2 * 5.0 * 2e5 * _sat(s2 / 1.0) * DT)
    assert c.alpha > a0 and abs(s2) > c.gains["mu"]


# --- closed loop on an exact nominal plant -------------------------------------------------------


def closed_loop(ctrl, traj, t_end: float, d: float = 0.0, sub: int = 10):
    """Eqs. 1-3 with the nominal parameters (the controllers' own model), plus a constant lumped
    disturbance d (m/s^3) on Eq. 6's x3' (entered as an equivalent flow q = d m V_t / (4 beta A)).
    RK2, ``sub`` substeps per period, u held (ZOH). Returns t, error, u, signals per cycle."""
    m, A, B, Vt, be, ct, kt = (P.mass, P.piston_area, P.viscous_friction, P.total_volume, P.bulk_modulus,
                               P.leakage, P.flow_gain)
    q = d * m * Vt / (4 * be * A)
    y = v = pl = 0.0
    ctrl.reset(meas())
    h = DT / sub
    out = []

    def der(y_, v_, p_, u_):
        drop = max(PS - p_ if u_ >= 0 else PS + p_, 0.0)
        return v_, (p_ * A - B * v_) / m, 4 * be / Vt * (kt * u_ * math.sqrt(drop) - A * v_ - ct * p_ + q)

    for k in range(int(round(t_end / DT))):
        t = k * DT
        r = traj.eval(t)
        u = ctrl.step(meas(y, pl, PS, t), r)
        assert math.isfinite(u)
        uw = max(-UMAX, min(UMAX, u))
        ctrl.applied(uw)
        out.append((t, r.x - y, uw, *ctrl.signals()))
        for _ in range(sub):
            a1 = der(y, v, pl, uw)
            a2 = der(y + h / 2 * a1[0], v + h / 2 * a1[1], pl + h / 2 * a1[2], uw)
            y, v, pl = y + h * a2[0], v + h * a2[1], pl + h * a2[2]
    return np.array(out)


PAPER_SINE = fade_in(Sine(0.06, 10.0, duration=2.0), 0.25, 0.0)


def _late(res: np.ndarray, t0: float = 0.5) -> np.ndarray:
    return res[res[:, 0] >= t0]


def test_smc_tracks_paper_sine_on_nominal_plant() -> None:
    res = _late(closed_loop(SMC(MODEL, SMC_G, DT, UMAX), PAPER_SINE, 1.5))
    assert np.max(np.abs(res[:, 1])) < 3e-3  # measured 1.8 mm (60 mm, 10 Hz; PID: 11 mm)


def test_astsmc_tracks_paper_sine_on_nominal_plant() -> None:
    res = _late(closed_loop(ASTSMC(MODEL, AST_G, DT, UMAX), PAPER_SINE, 1.5))
    assert np.max(np.abs(res[:, 1])) < 0.5e-3  # measured 0.22 mm
    assert np.all(np.abs(res[:, 2]) < UMAX)  # never saturated


def test_pid_closed_loop_is_stable_on_nominal_plant() -> None:
    res = _late(closed_loop(PID(MODEL, PID_G, DT, UMAX), PAPER_SINE, 1.5))
    e = np.abs(res[:, 1])
    assert np.max(e) < 20e-3  # measured 11 mm
    assert np.max(e[-200:]) < 1.2 * np.max(e[:200])  # not growing


def test_astsmc_compensates_constant_disturbance_with_x4_hat() -> None:
    d = 5e4  # m/s^3 (a 1.5 L/min flow offset on the bench rig)
    res = _late(closed_loop(ASTSMC(MODEL, AST_G, DT, UMAX), PAPER_SINE, 1.5, d=d))
    assert np.max(np.abs(res[:, 1])) < 0.5e-3
    x4 = res[:, 3 + 3]
    assert abs(np.mean(x4) - d) < 0.01 * d  # x4_hat estimates d (mean over whole periods; measured 0.1 %)
    smc = _late(closed_loop(SMC(MODEL, SMC_G, DT, UMAX), PAPER_SINE, 1.5, d=d))
    assert np.max(np.abs(res[:, 1])) < np.max(np.abs(smc[:, 1]))


# --- gains, signals, factory ---------------------------------------------------------------------


def _state(c) -> dict:
    """Every attribute (dict and slots) plus the ESO's, NaN replaced so that == compares."""
    out = dict(c.__dict__)
    for cl in type(c).__mro__:
        for k in getattr(cl, "__slots__", ()):
            if hasattr(c, k):
                out[k] = getattr(c, k)
    if "eso" in out:
        out["eso"] = (out["eso"].x_hat, out["eso"]._c, out["eso"].w0)
    out["gains"] = dict(out["gains"])
    out["signals"] = tuple("nan" if math.isnan(x) else x for x in c.signals())
    return out


@pytest.mark.parametrize("cls,g", [(PID, PID_G), (PIDFF, PIDFF_G), (SMC, SMC_G), (ASTSMC, AST_G)])
def test_bad_set_gains_changes_nothing(cls, g) -> None:
    c = cls(MODEL, g, DT, UMAX)
    c.reset(meas())
    for _ in range(3):
        c.applied(c.step(meas(0.001), Reference(0.002, 0.01, 0.1, 1.0)))
    before = _state(c)
    first = next(iter(cls.GAINS))
    for bad, what in [({first: math.nan}, "finite"), ({first: -1.0}, "outside"), ({"nope": 1.0}, "unknown"),
                      ({first: "1"}, "number"), ({first: True}, "number")]:
        with pytest.raises(GainError, match=what) as ei:
            c.set_gains(bad)
        assert repr(next(iter(bad))) in str(ei.value)
        assert _state(c) == before


def test_astsmc_cross_checks_alpha_bounds_and_flags() -> None:
    with pytest.raises(GainError, match="alpha0"):
        ASTSMC(MODEL, dict(AST_G, alpha0=2e5), DT, UMAX)
    with pytest.raises(GainError, match="alpha_max"):
        ASTSMC(MODEL, dict(AST_G, alpha_min=50.0, alpha_max=20.0, alpha0=30.0), DT, UMAX)
    c = ASTSMC(MODEL, AST_G, DT, UMAX)
    with pytest.raises(GainError, match=r"'alpha_min' = 1e\+06 is above alpha_max = 100000"):
        c.set_gains({"alpha_min": 1e6})  # the refusal names the gain the update sets
    with pytest.raises(GainError, match=r"'alpha_max' = 5 is below alpha_min = 10"):
        c.set_gains({"alpha_max": 5.0})
    with pytest.raises(GainError, match="eso_matched"):
        SMC(MODEL, dict(SMC_G, eso_matched=0.5), DT, UMAX)
    with pytest.raises(GainError, match="missing gain 'half_step'"):
        SMC(MODEL, {k: v for k, v in SMC_G.items() if k != "half_step"}, DT, UMAX)


def test_eso_controller_gain_change_is_bumpless() -> None:
    c = ASTSMC(MODEL, AST_G, DT, UMAX)
    c.reset(meas())
    for k in range(20):
        c.applied(c.step(meas(0.0001 * k), Reference(0.002, 0.01, 0.1, 1.0)))
    x_hat, v, alpha = c.eso.x_hat, c.v, c.alpha
    c.set_gains({"w0": 2000.0, "k1": 1e5, "alpha_max": 1e4})
    assert c.eso.x_hat == x_hat and c.v == v and c.alpha == min(alpha, 1e4) and c.eso.w0 == 2000.0
    kept = c.alpha
    c.set_gains({"alpha_min": 5000.0, "alpha0": 6000.0})  # alpha0 only matters at reset
    assert c.alpha == max(5000.0, kept)
    c.reset(meas())
    assert c.alpha == 6000.0 and c.v == 0.0 and c.eso.x_hat == (0.0, 0.0, 0.0, 0.0)


def test_signals_follow_base_order() -> None:
    """Each value of ``signals()`` sits under its own name of SIGNALS (the telemetry columns): the
    ESO states and alpha are compared by name with the controller's own, and the values differ
    pairwise, so any permutation of the tuple (s included) fails."""
    for name in CONTROLLERS:
        c = make_controller(name, RIG, "bench")
        c.reset(meas(0.001))
        for k in range(50):  # a moving measurement: every state leaves its rest value
            y = 0.001 + 0.002 * math.sin(2 * math.pi * 5.0 * k * DT)
            c.applied(c.step(meas(y, p_L=1e6 * y / 0.003, t=k * DT), Reference(0.003, 0.01, 0.2, 5.0)))
        sig = dict(zip(SIGNALS, c.signals(), strict=True))
        if name in ("pid", "pid_ff"):
            assert all(math.isnan(x) for x in sig.values())
            continue
        assert [sig[f"x{i}_hat"] for i in (1, 2, 3, 4)] == list(c.eso.x_hat), name
        assert math.isfinite(sig["s"]), name
        if name == "astsmc":
            assert sig["alpha"] == c.alpha
        else:
            assert math.isnan(sig["alpha"])
        finite = [v for v in sig.values() if math.isfinite(v)]
        assert len(set(finite)) == len(finite), f"{name}: equal signals would hide a swap: {sig}"


def test_signal_values_are_the_declared_ones() -> None:
    """signal_values() follows SIGNALS by name (each value is the state it names: reversing a
    controller's tuple fails here), and signals() places them in the contract's block."""
    for name in CONTROLLERS:
        c = make_controller(name, RIG, "bench")
        c.reset(meas())
        for k in range(5):
            c.applied(c.step(meas(1e-5 * k), Reference(0.001, 0.01 * k, 0.0, 0.0)))
        values = dict(zip(c.signal_names(), c.signal_values(), strict=True))
        if name in ("pid", "pid_ff"):
            assert values == {}
        else:
            e = c.eso
            want = {"x1_hat": e.x1, "x2_hat": e.x2, "x3_hat": e.x3, "x4_hat": e.x4, "s": c._s}
            if name == "astsmc":
                want["alpha"] = c.alpha
            assert values == want
            assert len(set(want.values())) == len(want)  # distinct: an order mix-up cannot hide
        sig = c.signals()
        assert len(sig) == len(SIGNALS)
        for i, n in enumerate(SIGNALS):
            assert sig[i] == values[n] if n in values else math.isnan(sig[i])


def test_make_controller() -> None:
    c = make_controller("astsmc", RIG, "paper")
    assert isinstance(c, ASTSMC) and c.dt == RIG.dt and c.u_max == RIG.valve.u_max
    assert make_controller("pid", RIG, PID_G, dt=5e-4).dt == 5e-4
    assert isinstance(make_controller("smc", RIG), SMC)  # gains named like the rig: bench.toml
    with pytest.raises(UnknownControllerError, match=r"'lqr' \(controllers: astsmc, pid, pid_ff, smc\)"):
        make_controller("lqr", RIG, PID_G)
    with pytest.raises(ConfigError, match="no gain set named like rig 'elsewhere'"):
        make_controller("pid", dataclasses.replace(RIG, name="elsewhere"))


def test_astsmc_alpha_leak_bounds_alpha_by_the_stated_rule() -> None:
    """Sigma-modification (astsmc.py): with |s| above mu on every cycle Eq. 22 alone climbs to
    alpha_max; with alpha_leak = sigma alpha settles at alpha_min + omega1 sqrt(gamma1/2) / sigma."""
    base = dict(AST_G, mu=0.0, alpha0=20.0, alpha_min=10.0, alpha_max=1e6, omega1=1000.0, gamma1=2.0)
    ref = Reference(1e-6, 0.0, 0.0, 0.0)  # 1 um off: |s| > mu = 0, u far from its limits
    out = {}
    for leak in (0.0, 1.0):
        c = ASTSMC(MODEL, dict(base, alpha_leak=leak), DT, UMAX)
        c.reset(meas())
        peak = 0.0
        for _ in range(20000):  # 20 s
            c.applied(c.step(meas(), ref))
            peak = max(peak, c.alpha)
        out[leak] = (c.alpha, peak)
    bound = 10.0 + 1000.0 / 1.0
    assert out[0.0][0] > 1.5e4  # unbounded but for alpha_max: 1000 per s for 20 s
    assert out[1.0][1] <= bound * (1 + 1e-9)
    assert out[1.0][0] == pytest.approx(bound, rel=1e-3)  # relaxed to the bound (time constant 1 s)


def test_astsmc_without_alpha_leak_is_eq22() -> None:
    """A gain file without alpha_leak (or eso_spool, spool_comp) loads with the paper's 0."""
    g = {k: v for k, v in AST_G.items() if k not in ("alpha_leak", "eso_spool", "spool_comp")}
    c = ASTSMC(MODEL, g, DT, UMAX)
    assert c.gains["alpha_leak"] == 0.0 and c.gains["eso_spool"] == 0.0 and c.gains["spool_comp"] == 0.0


@pytest.mark.parametrize("cls,g", [(SMC, SMC_G), (ASTSMC, AST_G)])
def test_a_repeated_sample_while_moving_is_taken_as_lost(cls, g) -> None:
    """smc.py STALE_DY: a reading equal to the last one to the bit while the observer and the
    reference move the piston by more than 20 um per period is predicted over as a lost (held) one;
    with the reference at rest a repeated reading (common with a 1 um LSB) is a measurement."""
    def run(v_ref: float, last: Measurement) -> tuple:
        c = cls(MODEL, g, DT, UMAX)
        c.reset(meas())
        for k in range(200):  # the piston on a ramp at 0.5 m/s: x2_hat converges to it
            m = meas(y=0.5 * k * DT, t=k * DT)
            c.applied(c.step(m, Reference(v_ref * k * DT, v_ref, 0.0, 0.0)))
        c.applied(c.step(last, Reference(v_ref * 200 * DT, v_ref, 0.0, 0.0)))
        return c.eso.x_hat

    y_prev = 0.5 * 199 * DT
    for v_ref, stale_is_lost in ((0.5, True), (0.0, False)):
        repeated = run(v_ref, Measurement(200 * DT, y_prev, 0.0, PS))
        held = run(v_ref, Measurement(200 * DT, y_prev, 0.0, PS, fresh=False))
        assert (repeated == held) is stale_is_lost, v_ref
