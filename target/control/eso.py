"""Extended state observer, paper Eq. 8, with the corrected gains of Eq. 11.

Extended model (Eq. 7): x1' = x2, x2' = x3, x3' = f1 u - f2(x2) - f3(x3) + x4, x4' = d'(t), where x4
is the lumped disturbance d(t) of Eq. 6 (plus, in practice, every model error f~ of Eq. 9).

Observer (Eq. 8), with e1 = y - x1_hat (y measured):

    x1_hat' = x2_hat + beta1 e1
    x2_hat' = x3_hat + beta2 e1
    x3_hat' = f1(p_L, p_s, sign u) u - f2(x2_hat) - f3(x3_hat) + x4_hat + beta3 e1
    x4_hat' = beta4 e1

Gains, Eq. 11 CORRECTED: beta1 = 4 w0, beta2 = 6 w0^2, beta3 = 4 w0^3, beta4 = w0^4, the coefficients
of (s + w0)^4 (Eq. 10), so that A - L C (A the chain of integrators of Eq. 9) has all four poles at
-w0. The paper prints beta2 = -6 w0^2 and beta4 = -4 w0^4: typos (a negative beta2 or beta4 makes
A - L C unstable; 4 w0^4 is not a coefficient of (s + w0)^4).

Not in the paper (option ``matched=True``): with the model's own terms f2 = a2 x2_hat and
f3 = a3 x3_hat inside the observer, its error dynamics are A_m - L C, where A_m has -a2, -a3 in row 3
(Eq. 9 assumes the chain of integrators A). Their characteristic polynomial is

    s^4 + (b1 + a3) s^3 + (b2 + a3 b1 + a2) s^2 + (b3 + a3 b2 + a2 b1) s + b4,

so Eq. 11's gains put the poles off -w0: a quadruple root is sensitive, and on the bench rig
(a2 = 6.1e5 1/s^2) at w0 = 2000 rad/s they land at -3830, -1792 +- 1831j and -636 rad/s. With
``matched=True`` the gains are chosen so that this polynomial is exactly (s + w0)^4:
b1 = 4 w0 - a3, b2 = 6 w0^2 - a2 - a3 b1, b3 = 4 w0^3 - a3 b2 - a2 b1, b4 = w0^4 (Eq. 11 when
a2 = a3 = 0). ``matched=False`` is Eq. 11 (corrected) as the paper means it.

Discretisation (not in the paper, which is continuous-time). f2 and f3 are linear in the estimates,
so Eq. 7 is a linear system in x driven by w = f1(p_L, p_s, sign u) u, and the D/A holds u over the
period. The continuous observer cannot be discretised exactly from samples of y: its high-gain
injection (beta4 = w0^4 = 1.6e13 at w0 = 2000 rad/s) multiplies whatever shape one assumes for y
between samples; at 1 kHz, with y linear between samples, that alone gave x4_hat errors of 2e4 m/s^3
on an exact linear plant driven by 2 V at 10 Hz (this form: 0.5 m/s^3, see tests). So the
MODEL is discretised exactly (zero-order hold on w: Phi = exp(A_m dt), Gamma = int exp(A_m t) dt B,
matrix exponential computed once with numpy at init and on a w0 change) and the observer is its
discrete "current" form, which uses the sample y[k] in the estimate of the same cycle:

    predict  x_bar[k] = Phi x_hat[k-1] + Gamma w[k-1]
    correct  x_hat[k] = x_bar[k] + L (y[k] - x_bar1[k])

with L placed (Ackermann) so that the error matrix (I - L C) Phi has the poles z = exp(-w0 dt), four
times: the exact image of Eq. 10's (s + w0)^4. Stable for any w0 * dt; exact (error -> 0) for the
sampled linear plant with constant d. For dt -> 0, L / dt -> the continuous gains (beta1..beta4)
(tested). With ``matched=False`` L is placed for the paper's chain of integrators A (the discrete
counterpart of Eq. 11's gains; poles then move as described above), with ``matched=True`` for A_m
(poles exactly at exp(-w0 dt)). The per-step update is scalar Python float arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
from hsa_rig.target.control.model import NominalModel


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small, well-scaled matrices).

    Accurate to a few ulps for ||m|| up to hundreds; callers balance their matrices first.
    """
    m = np.asarray(m, dtype=float)
    norm = float(np.max(np.sum(np.abs(m), axis=1)))
    k = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    a = m / (2.0 ** k)
    n = a.shape[0]
    out = np.eye(n)
    term = np.eye(n)
    for i in range(1, 30):
        term = term @ a / i
        out = out + term
        if float(np.max(np.abs(term))) < 1e-18 * max(1.0, float(np.max(np.abs(out)))):
            break
    for _ in range(k):
        out = out @ out
    return out


def eso_gains(w0: float) -> tuple[float, float, float, float]:
    """Eq. 11 corrected: the coefficients of (s + w0)^4 = s^4 + 4 w0 s^3 + 6 w0^2 s^2 + 4 w0^3 s + w0^4."""
    return 4.0 * w0, 6.0 * w0 ** 2, 4.0 * w0 ** 3, w0 ** 4


def matched_gains(model: NominalModel, w0: float) -> tuple[float, float, float, float]:
    """Gains putting the poles of A_m - L C (the observer with f2, f3 of the model) at (s + w0)^4."""
    a2, a3 = model.a2, model.a3
    b1 = 4.0 * w0 - a3
    b2 = 6.0 * w0 ** 2 - a2 - a3 * b1
    b3 = 4.0 * w0 ** 3 - a3 * b2 - a2 * b1
    return b1, b2, b3, w0 ** 4


def observer_matrices(model: NominalModel, w0: float, matched: bool = False
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous observer x_hat' = F x_hat + g_w w + g_y y (Eq. 8 with f2, f3 linear)."""
    b1, b2, b3, b4 = matched_gains(model, w0) if matched else eso_gains(w0)
    f = np.array([[-b1, 1.0, 0.0, 0.0],
                  [-b2, 0.0, 1.0, 0.0],
                  [-b3, -model.a2, -model.a3, 1.0],
                  [-b4, 0.0, 0.0, 0.0]])
    g_w = np.array([0.0, 0.0, 1.0, 0.0])
    g_y = np.array([b1, b2, b3, b4])
    return f, g_w, g_y


def model_matrices(model: NominalModel) -> tuple[np.ndarray, np.ndarray]:
    """Extended model Eq. 7 with f2, f3 linear: x' = A_m x + B w, x = (x1, x2, x3, x4), w = f1 u."""
    a_m = np.array([[0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                    [0.0, -model.a2, -model.a3, 1.0],
                    [0.0, 0.0, 0.0, 0.0]])
    return a_m, np.array([0.0, 0.0, 1.0, 0.0])


def _zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation, computed in balanced coordinates x = D xi, D = diag(1, c, c^2, c^3),
    c = 1/dt, where every entry of the scaled matrix is O(1) (a2 dt^2 = 0.6 on the bench rig)."""
    c = 1.0 / dt
    d = np.array([1.0, c, c * c, c ** 3])
    m = np.zeros((5, 5))
    m[:4, :4] = a * d[None, :] / d[:, None] * dt
    m[:4, 4] = b / d * dt
    e = expm(m)
    return e[:4, :4] * d[:, None] / d[None, :], e[:4, 4] * d


def discrete_gain(model: NominalModel, w0: float, dt: float, matched: bool = False, periods: int = 1
                  ) -> np.ndarray:
    """Current-estimator gain L: eigenvalues of (I - L C) Phi_g all at exp(-w0 dt) (Ackermann on the
    pair (Phi_g, C Phi_g)); Phi_g from A_m (matched) or from the chain of integrators (Eq. 9's A).

    ``periods = n > 1``: the gain for a sample that follows n - 1 lost ones, placed on the n-period
    map Phi_g^n (eigenvalues of (I - L_n C) Phi_g^n at exp(-w0 n dt), the same continuous poles).
    Not in the paper: see :meth:`ESO.update_after_loss`."""
    a_m, b = model_matrices(model)
    if not matched:
        a_m = a_m.copy()
        a_m[2, 1] = a_m[2, 2] = 0.0
    h = dt * periods
    phi, _ = _zoh(a_m, b, h)
    # balanced: xi = D^-1 x with D = diag(1, c, c^2, c^3), c = 1/h
    c = 1.0 / h
    return _current_gain(phi, np.array([1.0, c, c * c, c ** 3]), [math.exp(-w0 * h)] * 4)


def _current_gain(phi: np.ndarray, d: np.ndarray, poles: list[float]) -> np.ndarray:
    """Current-estimator gain L with the eigenvalues of (I - L C) phi at ``poles`` (C = e1):
    Ackermann on the pair (phi, C phi), in the coordinates balanced by diag(d)."""
    n = len(d)
    ph = phi * d[None, :] / d[:, None]
    cc = ph[0, :]  # C Phi in balanced coordinates
    obs = np.vstack([cc @ np.linalg.matrix_power(ph, i) for i in range(n)])
    coef = np.poly(poles)
    p_of = sum(coef[i] * np.linalg.matrix_power(ph, n - i) for i in range(n + 1))
    return (p_of @ np.linalg.solve(obs, np.eye(n)[n - 1])) * d


def delayed_inputs(model: NominalModel, dt: float, delay: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One period of Eq. 7 whose input switches from the previous command to the new one ``delay``
    s into the period (the rig's I/O delay): x[k] = Phi x[k-1] + G_new w[k-1] + G_old w[k-2].

    With delay 0 this is the plain ZOH (G_old = 0). Exact: x(dt) = e^{A (dt - d)} (e^{A d} x +
    Gamma_d w_old) + Gamma_{dt - d} w_new.
    """
    a_m, b = model_matrices(model)
    phi, gam = _zoh(a_m, b, dt)
    if delay <= 0.0:
        return phi, gam, np.zeros(4)
    if not delay < dt:
        raise ValueError(f"ESO: command delay {delay:g} s must be shorter than the period {dt:g} s")
    phi_rest, g_rest = _zoh(a_m, b, dt - delay)
    _, g_first = _zoh(a_m, b, delay)
    return phi, g_rest, phi_rest @ g_first


def discretise(model: NominalModel, w0: float, dt: float, matched: bool = False, delay: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x_hat[k] = M x_hat[k-1] + N w[k-1] + N_old w[k-2] + L y[k], M = (I - L C) Phi,
    N = (I - L C) G_new, N_old = (I - L C) G_old (:func:`delayed_inputs`; N_old = 0 without delay)."""
    phi, g_new, g_old = delayed_inputs(model, dt, delay)
    lg = discrete_gain(model, w0, dt, matched)
    ilc = np.eye(4)
    ilc[:, 0] -= lg
    return ilc @ phi, ilc @ g_new, ilc @ g_old, lg


class ESO:
    """The observer of Eq. 8 (gains Eq. 11 corrected), exactly discretised, one step per cycle.

    Use: ``reset(y)`` at rest, then each cycle ``update(y, w_prev)`` with ``w_prev = f1 * u`` of the
    command applied over the last period (:meth:`input_of`; the controllers compute it inline in
    ``applied``). Inputs are thus the measured y, p_L, p_s and the applied u. ``x_hat`` is (x1..x4) in
    m, m/s, m/s^2, m/s^3.
    """

    __slots__ = ("model", "dt", "delay", "w0", "matched", "x1", "x2", "x3", "x4", "_c", "_p", "_wold", "_l2")

    def __init__(self, model: NominalModel, w0: float, dt: float, matched: bool = False,
                 delay: float = 0.0) -> None:
        self.model = model
        self.dt = float(dt)
        self.delay = float(delay)  # s: the rig's command delay (valve.command_delay), known to the model
        self.matched = bool(matched)
        self.w0 = 0.0
        self.x1 = self.x2 = self.x3 = self.x4 = 0.0
        self._wold = 0.0  # w of the command before the last: still acting for `delay` into a period
        self._c: tuple[float, ...] = ()
        phi, g_new, g_old = delayed_inputs(model, self.dt, self.delay)
        self._p = tuple(float(v) for v in (*phi.ravel(), *g_new, *g_old))  # model step, no correction
        self.set_bandwidth(w0)

    def set_bandwidth(self, w0: float, matched: bool | None = None) -> None:
        """Recompute the discrete matrices for bandwidth ``w0`` (rad/s); the estimates are kept."""
        w0 = float(w0)
        if not (math.isfinite(w0) and w0 > 0.0):
            raise ValueError(f"ESO bandwidth w0 must be finite and > 0, got {w0!r}")
        matched = self.matched if matched is None else bool(matched)
        mm, nn, no, ll = discretise(self.model, w0, self.dt, matched, self.delay)
        c = tuple(float(v) for v in (*mm.ravel(), *nn, *no, *ll))
        # the gain after a lost sample is placed on the model's own two-period map whatever
        # `matched` says: predict() steps that model, and on the bench rig (a2 (2 dt)^2 = 2.4) the
        # chain of integrators' placement left the alternating-loss error map unstable (1.4)
        l2 = tuple(float(v) for v in discrete_gain(self.model, w0, self.dt, True, periods=2))
        if not all(math.isfinite(v) for v in (*c, *l2)):
            raise ValueError(f"ESO: discretisation at w0 = {w0:g} rad/s, dt = {self.dt:g} s is not finite")
        self._c, self._l2 = c, l2
        self.w0 = w0
        self.matched = matched

    def reset(self, y: float) -> None:
        """At rest at position y: x_hat = (y, 0, 0, 0)."""
        self.x1, self.x2, self.x3, self.x4 = float(y), 0.0, 0.0, 0.0
        self._wold = 0.0

    @property
    def x_hat(self) -> tuple[float, float, float, float]:
        return (self.x1, self.x2, self.x3, self.x4)

    def input_of(self, p_L: float, p_s: float, u: float) -> float:
        """w = f1(p_L, p_s, sign u) u (m/s^3), the observer input for a command u applied at p_L, p_s."""
        return self.model.f1(p_L, p_s, 1.0 if u >= 0.0 else -1.0) * u

    def predict(self, w: float) -> None:
        """Advance one period on the model alone (Eq. 7, ZOH), without a measurement: for a cycle whose
        sample is missing or invalid, so that a held stale y is not taken for a fresh one."""
        (p11, p12, p13, p14, p21, p22, p23, p24, p31, p32, p33, p34, p41, p42, p43, p44,
         g1, g2, g3, g4, o1, o2, o3, o4) = self._p
        x1, x2, x3, x4 = self.x1, self.x2, self.x3, self.x4
        wo = self._wold
        self.x1 = p11 * x1 + p12 * x2 + p13 * x3 + p14 * x4 + g1 * w + o1 * wo
        self.x2 = p21 * x1 + p22 * x2 + p23 * x3 + p24 * x4 + g2 * w + o2 * wo
        self.x3 = p31 * x1 + p32 * x2 + p33 * x3 + p34 * x4 + g3 * w + o3 * wo
        self.x4 = p41 * x1 + p42 * x2 + p43 * x3 + p44 * x4 + g4 * w + o4 * wo
        self._wold = w

    def update_after_loss(self, y: float, w: float) -> None:
        """Advance one period to the sample y that follows exactly one lost one (whose period was
        :meth:`predict`-ed), correcting with the gain placed for the two-period map.

        Not in the paper (it samples without loss). The one-period gain L after a period without a
        correction makes the error map (I - L C) Phi^2, which is unstable: spectral radius 4.5 at the
        bench ASTSMC's w0 = 6941 rad/s, 2.0 at its SMC's 1347 rad/s, so readings missing every other
        cycle grow the error 2.1x per cycle (over CAN: x4_hat at 2e8 in 20 ms, ``hold_oscillation``).
        With L_2 (:func:`discrete_gain`, ``periods=2``, always on the model with its a2, a3, which
        predict() steps) the poles of that map are exp(-2 w0 dt), the image of the same
        (s + w0)^4 (tests/test_eso.py)."""
        self.predict(w)
        l1, l2, l3, l4 = self._l2
        e = y - self.x1
        self.x1 += l1 * e
        self.x2 += l2 * e
        self.x3 += l3 * e
        self.x4 += l4 * e

    def update(self, y: float, w: float) -> None:
        """Advance one period to the current sample y. ``w = f1 u`` of the last command (m/s^3); with
        a command delay d, the command before it still acted for the first d of the period."""
        (p11, p12, p13, p14, p21, p22, p23, p24, p31, p32, p33, p34, p41, p42, p43, p44,
         w1, w2, w3, w4, o1, o2, o3, o4, l1, l2, l3, l4) = self._c
        x1, x2, x3, x4 = self.x1, self.x2, self.x3, self.x4
        wo = self._wold
        self.x1 = p11 * x1 + p12 * x2 + p13 * x3 + p14 * x4 + w1 * w + o1 * wo + l1 * y
        self.x2 = p21 * x1 + p22 * x2 + p23 * x3 + p24 * x4 + w2 * w + o2 * wo + l2 * y
        self.x3 = p31 * x1 + p32 * x2 + p33 * x3 + p34 * x4 + w3 * w + o3 * wo + l3 * y
        self.x4 = p41 * x1 + p42 * x2 + p43 * x3 + p44 * x4 + w4 * w + o4 * wo + l4 * y
        self._wold = w


# --- beyond the paper: the servo valve's spool in the observer's model ----------------------------


def spool_time_constant(bandwidth_hz: float, damping: float) -> float:
    """First-order equivalent of the rig config's 2nd-order spool (valve.spool_bandwidth_hz, .spool_damping):
    tau = 2 zeta / w_n, which matches 1 / (s^2 / w_n^2 + 2 zeta s / w_n + 1) in its low-frequency phase
    lag (2 zeta w / w_n = w tau to first order in w) and gain; 0 for an ideal valve (bandwidth 0).
    At the bench rig's 250 Hz and zeta = 0.8: tau = 1.02 ms, a phase lag of 3.7 degrees at 10 Hz and
    of 9.2 degrees at 25 Hz, which the paper's 4-state model leaves to x4_hat."""
    if bandwidth_hz <= 0.0:
        return 0.0
    return 2.0 * damping / (2.0 * math.pi * bandwidth_hz)


def spool_model_matrices(model: NominalModel, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Extended model with the spool as a first-order lag, x = (x1, x2, x3, x4, q):

        x3' = q - a2 x2 - a3 x3 + x4,   q' = (w - q) / tau,   w = f1 u (the command's flow term)

    q is f1 times the spool's effective opening (m/s^3): what Eq. 6's f1 u becomes once the valve is
    not ideal. tau -> 0 gives back Eq. 7 (q = w)."""
    if not tau > 0.0:
        raise ValueError(f"spool ESO: time constant must be > 0 s, got {tau!r}")
    a = np.zeros((5, 5))
    a[0, 1] = a[1, 2] = 1.0
    a[2, 1], a[2, 2], a[2, 3], a[2, 4] = -model.a2, -model.a3, 1.0, 1.0
    a[4, 4] = -1.0 / tau
    b = np.zeros(5)
    b[4] = 1.0 / tau
    return a, b


def _zoh_n(a: np.ndarray, b: np.ndarray, dt: float, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of x' = a x + b w over dt, in balanced coordinates x = diag(d) xi."""
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a * d[None, :] / d[:, None] * dt
    m[:n, n] = b / d * dt
    e = expm(m)
    return e[:n, :n] * d[:, None] / d[None, :], e[:n, n] * d


def spool_discretise(model: NominalModel, tau: float, w0: float, dt: float, delay: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 5-state current estimator of :class:`SpoolESO`: (Phi, G_new, G_old, L, M) with
    x_hat[k] = M x_hat[k-1] + (I - L C)(G_new w[k-1] + G_old w[k-2]) + L y[k], M = (I - L C) Phi.

    Poles of M: four at exp(-w0 dt) (the image of Eq. 10's (s + w0)^4, as :class:`ESO`) and the fifth
    at the spool's own exp(-dt / tau): q is predicted from the known command, y need not speed it up.
    Ackermann on (Phi, C Phi) as :func:`discrete_gain`; the command delay splits the period as in
    :func:`delayed_inputs`."""
    a, b = spool_model_matrices(model, tau)
    c = 1.0 / dt
    d = np.array([1.0, c, c * c, c ** 3, c ** 3])
    phi, g = _zoh_n(a, b, dt, d)
    if delay > 0.0:
        if not delay < dt:
            raise ValueError(f"ESO: command delay {delay:g} s must be shorter than the period {dt:g} s")
        phi_rest, g_rest = _zoh_n(a, b, dt - delay, d)
        _, g_first = _zoh_n(a, b, delay, d)
        g_new, g_old = g_rest, phi_rest @ g_first
    else:
        g_new, g_old = g, np.zeros(5)
    lg = _spool_gain(phi, d, math.exp(-w0 * dt), math.exp(-dt / tau))
    ilc = np.eye(5)
    ilc[:, 0] -= lg
    return phi, g_new, g_old, lg, ilc @ phi


def _spool_gain(phi: np.ndarray, d: np.ndarray, z_eso: float, z_spool: float) -> np.ndarray:
    """The gain for the 5-state map phi (balanced by diag(d)): four poles at z_eso, the fifth at
    z_spool."""
    return _current_gain(phi, d, [z_eso] * 4 + [z_spool])


def spool_gain_after_loss(model: NominalModel, tau: float, w0: float, dt: float) -> np.ndarray:
    """:class:`SpoolESO`'s gain for a sample after one lost one: poles of (I - L_2 C) Phi^2 at
    exp(-2 w0 dt) (four) and exp(-2 dt / tau) (as :meth:`ESO.update_after_loss`)."""
    a, b = spool_model_matrices(model, tau)
    h = 2.0 * dt
    c = 1.0 / h
    d = np.array([1.0, c, c * c, c ** 3, c ** 3])
    phi, _ = _zoh_n(a, b, h, d)
    return _spool_gain(phi, d, math.exp(-w0 * h), math.exp(-h / tau))


class SpoolESO:
    """Beyond the paper: the ESO of Eq. 8 with the spool as a fifth, first-order state q
    (:func:`spool_model_matrices`), exactly discretised like :class:`ESO` (:func:`spool_discretise`).
    The same interface as :class:`ESO` (reset, update, predict, set_bandwidth, x1..x4) plus ``q``
    (m/s^3), the flow term the valve delivers now; x4_hat no longer has to absorb the spool's lag."""

    __slots__ = ("model", "dt", "delay", "tau", "w0", "matched", "x1", "x2", "x3", "x4", "q", "_cu", "_cp",
                 "_wold", "_l2")

    def __init__(self, model: NominalModel, w0: float, dt: float, tau: float, delay: float = 0.0) -> None:
        self.model, self.dt, self.delay, self.tau = model, float(dt), float(delay), float(tau)
        self.matched = True  # the gains are placed on the model with its a2, a3 (and the spool)
        self.w0 = 0.0
        self.x1 = self.x2 = self.x3 = self.x4 = self.q = 0.0
        self._wold = 0.0
        self.set_bandwidth(w0)

    def set_bandwidth(self, w0: float, matched: bool | None = None) -> None:
        """Recompute for bandwidth ``w0`` (rad/s); ``matched`` is accepted for :class:`ESO`'s interface
        (the 5-state gains are always placed on the full model). Estimates kept."""
        w0 = float(w0)
        if not (math.isfinite(w0) and w0 > 0.0):
            raise ValueError(f"ESO bandwidth w0 must be finite and > 0, got {w0!r}")
        phi, g_new, g_old, lg, mm = spool_discretise(self.model, self.tau, w0, self.dt, self.delay)
        ilc = np.eye(5)
        ilc[:, 0] -= lg
        l2 = spool_gain_after_loss(self.model, self.tau, w0, self.dt)
        parts = (mm, ilc @ g_new, ilc @ g_old, lg, phi, g_new, g_old, l2)
        if not all(np.isfinite(x).all() for x in parts):
            raise ValueError(f"ESO: discretisation at w0 = {w0:g} rad/s, dt = {self.dt:g} s is not finite")
        flat = [float(v) for v in mm.ravel()] + [float(v) for x in parts[1:4] for v in x]
        self._cu = tuple(flat)  # corrected step: M, (I - L C) G_new, (I - L C) G_old, L
        self._cp = tuple([float(v) for v in phi.ravel()] + [float(v) for x in (g_new, g_old) for v in x]
                         + [0.0] * 5)  # model step alone: Phi, G_new, G_old, no L
        self._l2 = tuple(float(v) for v in l2)
        self.w0 = w0

    def reset(self, y: float) -> None:
        self.x1, self.x2, self.x3, self.x4, self.q = float(y), 0.0, 0.0, 0.0, 0.0
        self._wold = 0.0

    @property
    def x_hat(self) -> tuple[float, float, float, float]:
        return (self.x1, self.x2, self.x3, self.x4)

    def _step(self, c: tuple[float, ...], w: float, y: float) -> None:
        """x <- M x + G w + G_old w_old (+ L y): 25 + 15 scalar products, unrolled (every cycle)."""
        (m00, m01, m02, m03, m04, m10, m11, m12, m13, m14, m20, m21, m22, m23, m24,
         m30, m31, m32, m33, m34, m40, m41, m42, m43, m44,
         g0, g1, g2, g3, g4, o0, o1, o2, o3, o4, l0, l1, l2, l3, l4) = c
        x0, x1, x2, x3, x4 = self.x1, self.x2, self.x3, self.x4, self.q
        wo = self._wold
        self.x1 = (m00 * x0 + m01 * x1 + m02 * x2 + m03 * x3 + m04 * x4 + g0 * w + o0 * wo + l0 * y)
        self.x2 = (m10 * x0 + m11 * x1 + m12 * x2 + m13 * x3 + m14 * x4 + g1 * w + o1 * wo + l1 * y)
        self.x3 = (m20 * x0 + m21 * x1 + m22 * x2 + m23 * x3 + m24 * x4 + g2 * w + o2 * wo + l2 * y)
        self.x4 = (m30 * x0 + m31 * x1 + m32 * x2 + m33 * x3 + m34 * x4 + g3 * w + o3 * wo + l3 * y)
        self.q = (m40 * x0 + m41 * x1 + m42 * x2 + m43 * x3 + m44 * x4 + g4 * w + o4 * wo + l4 * y)
        self._wold = w

    def predict(self, w: float) -> None:
        """One period on the model alone (a missing or invalid sample), as :meth:`ESO.predict`."""
        self._step(self._cp, w, 0.0)

    def update_after_loss(self, y: float, w: float) -> None:
        """One period to the sample after one lost one, as :meth:`ESO.update_after_loss`."""
        self._step(self._cp, w, 0.0)
        l0, l1, l2, l3, l4 = self._l2
        e = y - self.x1
        self.x1 += l0 * e
        self.x2 += l1 * e
        self.x3 += l2 * e
        self.x4 += l3 * e
        self.q += l4 * e

    def update(self, y: float, w: float) -> None:
        """One period to the current sample y, ``w = f1 u`` of the last command (m/s^3)."""
        self._step(self._cu, w, y)
