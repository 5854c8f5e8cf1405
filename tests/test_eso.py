"""ESO (Eq. 8, gains Eq. 11 corrected): poles, exact discretisation, convergence on the plant."""

from __future__ import annotations

import math
from math import comb

import numpy as np
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.target.control.eso import (
    ESO,
    discrete_gain,
    discretise,
    eso_gains,
    expm,
    matched_gains,
    model_matrices,
    observer_matrices,
)
from hsa_rig.target.control.model import NominalModel

RIG = load_rig("bench")
MODEL = NominalModel(RIG.plant)
CHAIN = np.diag([1.0, 1.0, 1.0], k=1)  # Eq. 9's A: chain of integrators
C = np.array([[1.0, 0.0, 0.0, 0.0]])


def _binomial(w0: float) -> np.ndarray:
    return np.array([comb(4, k) * w0 ** k for k in range(5)])  # (s + w0)^4


@pytest.mark.parametrize("w0", [50.0, 800.0, 3000.0])
def test_eq11_gains_give_s_plus_w0_to_the_fourth(w0: float) -> None:
    lg = np.array(eso_gains(w0))
    assert np.allclose(lg, [4 * w0, 6 * w0 ** 2, 4 * w0 ** 3, w0 ** 4])  # all positive (Eq. 11 fixed)
    f = CHAIN - lg[:, None] @ C
    assert np.allclose(np.poly(f), _binomial(w0), rtol=1e-9)
    # a defective quadruple root: eigenvalues are computed to ~eps^(1/4)
    assert np.allclose(np.linalg.eigvals(f), -w0, rtol=1e-3)


def test_printed_eq11_signs_would_be_unstable() -> None:
    w0 = 1000.0
    printed = np.array([4 * w0, -6 * w0 ** 2, 4 * w0 ** 3, -4 * w0 ** 4])
    f = CHAIN - printed[:, None] @ C
    assert np.max(np.linalg.eigvals(f).real) > 0.0


@pytest.mark.parametrize("w0", [1000.0, 3000.0])
def test_matched_gains_place_model_observer_poles(w0: float) -> None:
    a_m, _ = model_matrices(MODEL)
    lg = np.array(matched_gains(MODEL, w0))
    assert np.allclose(np.poly(a_m - lg[:, None] @ C), _binomial(w0), rtol=1e-9)
    f, g_w, g_y = observer_matrices(MODEL, w0, matched=True)  # the continuous Eq. 8 as written
    assert np.allclose(np.poly(f), _binomial(w0), rtol=1e-9)
    assert np.allclose(g_y, lg) and np.allclose(g_w, [0, 0, 1, 0])
    # with Eq. 11's gains the model observer's poles move (as the docstring says)
    lp = np.array(eso_gains(2000.0))
    ev = np.linalg.eigvals(a_m - lp[:, None] @ C)
    assert np.max(ev.real) > -0.5 * 2000.0


def test_expm_matches_eigendecomposition() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = rng.normal(size=(5, 5)) * rng.uniform(0.1, 6.0)
        w, v = np.linalg.eig(m)
        ref = (v @ np.diag(np.exp(w)) @ np.linalg.inv(v)).real
        assert np.allclose(expm(m), ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))


@pytest.mark.parametrize("matched", [False, True])
@pytest.mark.parametrize("w0", [300.0, 3000.0, 30000.0])
def test_discrete_poles_are_exp_of_minus_w0_dt(matched: bool, w0: float) -> None:
    dt = 1e-3
    z0 = math.exp(-w0 * dt)
    lg = discrete_gain(MODEL, w0, dt, matched)
    a_m, b = model_matrices(MODEL)
    a_g = a_m if matched else CHAIN
    phi = expm(np.block([[a_g * dt, np.zeros((4, 1))], [np.zeros((1, 5))]]))[:4, :4]
    err = (np.eye(4) - lg[:, None] @ C) @ phi
    coef = np.poly(err)
    assert np.allclose(coef, np.poly([z0] * 4), atol=1e-9)
    m, _, _, _ = discretise(MODEL, w0, dt, matched)
    assert np.max(np.abs(np.linalg.eigvals(m))) < 1.0  # stable for any w0 dt (w0 dt = 30 here)


def test_discrete_gain_tends_to_eq11_as_dt_goes_to_zero() -> None:
    w0, dt = 2000.0, 1e-6
    ratio = discrete_gain(MODEL, w0, dt, False) / dt / np.array(eso_gains(w0))
    assert np.allclose(ratio, 1.0, atol=0.01)


def _plant_run(d: float, u_of_t, dt: float, t_end: float, nonlinear_f1: bool, w0: float = 2000.0):
    """Integrate Eq. 6/7 with a constant lumped disturbance d (RK4, 20 substeps); feed the ESO."""
    p = RIG.plant
    ps = p.supply_pressure
    m_ = MODEL
    eso = ESO(m_, w0, dt, matched=True)
    eso.reset(0.0)
    x = [0.0, 0.0, 0.0]
    w = 0.0
    sub = 20
    h = dt / sub
    out = []

    def p_load(x2: float, x3: float) -> float:  # Eq. 1 with f = 0
        return (p.mass * x3 + p.viscous_friction * x2) / p.piston_area

    for k in range(int(round(t_end / dt))):
        t = k * dt
        eso.update(x[0], w)
        out.append((t, x[0], x[1], x[2], *eso.x_hat))
        u = u_of_t(t)
        sg = 1.0 if u >= 0.0 else -1.0
        pl = p_load(x[1], x[2]) if nonlinear_f1 else 0.0
        w = eso.input_of(pl, ps, u)  # the ESO's input: f1 at the sample, held
        assert w == m_.f1(pl, ps, sg) * u

        def f(s, u=u, sg=sg):
            f1 = m_.f1(p_load(s[1], s[2]), ps, sg) if nonlinear_f1 else m_.f1(0.0, ps, sg)
            return [s[1], s[2], f1 * u - m_.f2(s[1]) - m_.f3(s[2]) + d]

        for _ in range(sub):
            k1 = f(x)
            k2 = f([x[i] + h / 2 * k1[i] for i in range(3)])
            k3 = f([x[i] + h / 2 * k2[i] for i in range(3)])
            k4 = f([x[i] + h * k3[i] for i in range(3)])
            x = [x[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(3)]
    return np.array(out)


def test_eso_is_exact_for_the_sampled_linear_plant() -> None:
    # f1 frozen (p_L = 0 in plant and observer): the plant is linear with u held, so the exact
    # discretisation must reproduce it to integration accuracy after the observer transient.
    d = 3.0e4
    r = _plant_run(d, lambda t: 1.5 * math.sin(2 * math.pi * 7 * t), 1e-3, 0.4, nonlinear_f1=False)
    late = r[r[:, 0] > 0.05]
    assert np.max(np.abs(late[:, 7] - d)) < 1e-6 * d  # measured 1.8e-8
    assert np.max(np.abs(late[:, 5] - late[:, 2])) < 1e-8 * np.max(np.abs(late[:, 2]))
    assert np.max(np.abs(late[:, 6] - late[:, 3])) < 1e-6 * np.max(np.abs(late[:, 3]))


def test_eso_converges_with_constant_disturbance_on_the_nonlinear_plant() -> None:
    # Eq. 6 with f1 = f1(p_L) and a constant d = 3e4 m/s^3 (about 150 N of load rate on 5 kg, or a
    # 0.9 L/min flow offset). Tolerance: x4_hat within 1 % of d after 0.1 s (measured 0.37 %). What
    # remains is f1's change with p_L inside a period, which the held input cannot see.
    d = 3.0e4
    r = _plant_run(d, lambda t: 0.5 * math.sin(2 * math.pi * 5 * t), 1e-3, 0.5, nonlinear_f1=True)
    late = r[r[:, 0] > 0.1]
    assert np.max(np.abs(late[:, 7] - d)) < 0.01 * d
    assert np.max(np.abs(late[:, 4] - late[:, 1])) < 1e-6  # m


def test_set_bandwidth_keeps_estimates_and_refuses_bad_w0() -> None:
    eso = ESO(MODEL, 2000.0, 1e-3)
    eso.reset(0.01)
    eso.update(0.011, 1e4)
    before = eso.x_hat
    eso.set_bandwidth(2500.0)
    assert eso.x_hat == before and eso.w0 == 2500.0
    c = eso._c
    for bad in (0.0, -5.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="w0"):
            eso.set_bandwidth(bad)
        assert eso._c == c and eso.w0 == 2500.0


def test_delayed_input_model_is_exact_and_estimates_converge() -> None:
    """With a command delay d, each period's input switches from the previous command to the new one
    d into it (delayed_inputs): exact against a fine integration of the linear Eq. 7 model, and the
    ESO that knows d estimates a constant disturbance of the delayed plant."""
    from hsa_rig.target.control.eso import delayed_inputs, model_matrices

    dt, d = 1e-3, 0.4e-3
    phi, g_new, g_old = delayed_inputs(MODEL, dt, d)
    a_m, b = model_matrices(MODEL)
    x0 = np.array([1e-3, 0.05, 2.0, 30.0])
    w_old, w_new = 2.0e3, -1.0e3
    n = 4000
    x = x0.copy()
    for i in range(n):  # RK4 on x' = A x + B w(t), w switching at d
        h = dt / n
        t = i * h
        w = w_old if t < d - 1e-15 else w_new
        f = lambda s, w=w: a_m @ s + b * w  # noqa: E731
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    exact = phi @ x0 + g_new * w_new + g_old * w_old
    assert np.allclose(x, exact, rtol=1e-6, atol=1e-9 * np.abs(exact).max())
    with pytest.raises(ValueError, match="shorter than the period"):
        delayed_inputs(MODEL, dt, dt)

    # closed on the sampled linear model with the delay and a constant disturbance
    dist = 5.0e3
    eso = ESO(MODEL, 2000.0, dt, matched=True, delay=d)
    eso.reset(0.0)
    xs = np.zeros(4)
    xs[3] = dist
    w_prev = 0.0
    for k in range(3000):
        w = 1.0e3 * np.sin(2 * np.pi * 3 * k * dt)
        eso.update(xs[0], w_prev)  # the sample, then the command of this cycle
        xs = phi @ xs + g_new * w + g_old * w_prev
        w_prev = w
    assert eso.x4 == pytest.approx(dist, rel=1e-6)


def test_spool_eso_is_exact_on_its_sampled_model_with_delay() -> None:
    """The 5-state ESO (spool as a first-order lag, eso.py SpoolESO) recovers every state, the spool's
    q and a constant x4 included, of the plant it models (its own exact discretisation with the
    command delay) driven by an arbitrary command; its poles are four at exp(-w0 dt) and the spool's."""
    from hsa_rig.target.control.eso import SpoolESO, spool_discretise, spool_time_constant

    dt, delay, w0 = 1e-3, 4e-4, 1500.0
    tau = spool_time_constant(RIG.valve.spool_bandwidth_hz, RIG.valve.spool_damping)
    assert tau == pytest.approx(2 * 0.8 / (2 * math.pi * 250.0))
    phi, g_new, g_old, _, mm = spool_discretise(MODEL, tau, w0, dt, delay)
    eig = np.sort(np.abs(np.linalg.eigvals(mm)))
    assert eig[:4] == pytest.approx([math.exp(-w0 * dt)] * 4, rel=1e-3)
    assert eig[4] == pytest.approx(math.exp(-dt / tau), rel=1e-6)
    rng = np.random.default_rng(7)
    x = np.array([0.0, 0.0, 0.0, 3.0e4, 0.0])  # x4 = 3e4 m/s^3, constant
    eso = SpoolESO(MODEL, w0, dt, tau, delay=delay)
    eso.reset(0.0)
    w_prev = w_prev2 = 0.0
    for _ in range(400):
        x = phi @ x + g_new * w_prev + g_old * w_prev2
        eso.update(float(x[0]), w_prev)
        w_prev2, w_prev = w_prev, float(rng.normal(0.0, 2e5))
    est = np.array([eso.x1, eso.x2, eso.x3, eso.x4, eso.q])
    scale = np.array([1e-3, 1e-1, 1e2, 1e4, 1e5])
    assert np.all(np.abs(est - x) / scale < 1e-6), (est, x)


@pytest.mark.parametrize("spool,matched,w0", [(False, True, 6940.6), (False, False, 2000.0),
                                             (True, True, 6940.6)])
def test_alternate_lost_samples_converge_with_the_two_period_gain(spool: bool, matched: bool,
                                                                  w0: float) -> None:
    """Every other sample lost (predict, then the next sample): with ``update_after_loss`` (the gain
    placed on the model's two-period map) the estimates converge on the exact sampled model; with
    the one-period ``update`` they diverge (the error map's spectral radius is 4.5 at bench ASTSMC's
    w0 = 6941 rad/s). ``matched=False`` (the one-period gain on the chain of integrators) too: the
    gain after a loss is placed on the model that predict() steps."""
    from hsa_rig.target.control.eso import SpoolESO, delayed_inputs, spool_discretise, spool_time_constant

    dt, delay = 1e-3, 4e-4
    tau = spool_time_constant(RIG.valve.spool_bandwidth_hz, RIG.valve.spool_damping)
    if spool:
        phi, g_new, g_old, _, _ = spool_discretise(MODEL, tau, w0, dt, delay)
        make = lambda: SpoolESO(MODEL, w0, dt, tau, delay=delay)  # noqa: E731
        n = 5
    else:
        phi, g_new, g_old = delayed_inputs(MODEL, dt, delay)
        make = lambda: ESO(MODEL, w0, dt, matched=matched, delay=delay)  # noqa: E731
        n = 4

    def run(after_loss: bool) -> float:
        rng = np.random.default_rng(3)
        x = np.zeros(n)
        x[3] = 3.0e4
        eso = make()
        eso.reset(1e-4)  # 0.1 mm off: the initial error the observer has to remove
        w_prev = w_prev2 = 0.0
        for k in range(200):
            x = phi @ x + g_new * w_prev + g_old * w_prev2
            if k % 2:
                eso.predict(w_prev)
            elif k and after_loss:
                eso.update_after_loss(float(x[0]), w_prev)
            else:
                eso.update(float(x[0]), w_prev)
            w_prev2, w_prev = w_prev, float(rng.normal(0.0, 2e5))
        return abs(eso.x4 - x[3]) / 3.0e4

    assert run(True) < 1e-6
    assert run(False) > 1e3


@pytest.mark.parametrize("spool", [False, True])
def test_two_period_gain_places_the_poles_of_the_two_period_map(spool: bool) -> None:
    """Poles of (I - L_2 C) Phi^2 at exp(-2 w0 dt) (and the spool's exp(-2 dt / tau)), Phi the
    model's own (with a2, a3) for both settings of ``matched``; at w0 = 1347 rad/s (bench SMC) the
    poles (0.068) are large enough for the coefficients to test them."""
    from hsa_rig.target.control.eso import SpoolESO, delayed_inputs, spool_discretise, spool_time_constant

    dt, w0 = 1e-3, 1347.0
    tau = spool_time_constant(RIG.valve.spool_bandwidth_hz, RIG.valve.spool_damping)
    if spool:
        phi = spool_discretise(MODEL, tau, w0, dt)[0]
        observers = [SpoolESO(MODEL, w0, dt, tau)]
        poles = [math.exp(-2 * w0 * dt)] * 4 + [math.exp(-2 * dt / tau)]
    else:
        phi = delayed_inputs(MODEL, dt, 0.0)[0]
        observers = [ESO(MODEL, w0, dt, matched=m) for m in (False, True)]
        poles = [math.exp(-2 * w0 * dt)] * 4
    n = len(poles)
    for eso in observers:
        err = (np.eye(n) - np.outer(np.array(eso._l2), np.eye(n)[0])) @ phi @ phi
        assert np.allclose(np.poly(err), np.poly(poles), rtol=1e-6, atol=1e-9)
