"""Simulated hydraulic servo actuator: the *true* plant of paper Eqs. 1-3, SI units.

Model (paper Eqs. 1-3 with the rig's ``[sim]`` section made real)::

    m y''            = p_L A - B y' - F_fr(y') - f(t) + F_stop                       (Eq. 1)
    V_t/(4 beta) p_L' = Q_L - A y' - C_t p_L + q(t)                                  (Eq. 2)
    Q_L              = k_t x_v sqrt(P_s - sign(x_v) p_L)                            (Eq. 3)

* True parameters = nominal ``rig.plant`` times the ``rig.sim`` mismatch factors (mass, bulk modulus,
  flow gain, viscous, leakage). The controllers only know the nominal ones.
* beta(t) = beta_true (1 + drift sin(2 pi t / T_drift + phi_b)): slow bulk modulus drift.
* f(t) = F0 + F1 sin(2 pi f_f t + phi_f), q(t) = Q0 + Q1 sin(2 pi f_q t + phi_q) (Eqs. 1-2).
  With ``seed == 0`` all phases are 0 (the formulas stated in the rig files); another seed draws the
  three phases uniformly from [0, 2 pi) with ``random.Random(seed)``: a different, reproducible
  disturbance realisation per seed. Nothing else in the plant is random.
* F_fr(v) = (F_c + F_s exp(-(v/v_s)^2)) tanh(v / v_band): Coulomb + Stribeck friction, smoothed by
  tanh over a velocity band ``friction_band`` (default 1 mm/s) so the model has no chattering
  discontinuity at v = 0. Below the band the friction acts as a stiff viscous term (stick is
  approximated by a very slow creep, not an exact stick).
* x_v is the valve spool, normalised so its steady state equals the command u (volts). With
  ``rig.valve.spool_bandwidth_hz == 0`` x_v = u (ideal valve, Eq. 3 as printed); otherwise
  x_v'' = w_s^2 (u - x_v) - 2 zeta w_s x_v' with w_s = 2 pi spool_bandwidth_hz.
* sign(0) = +1 as Eq. 4. The square root's argument is clamped at 0 and |p_L| <= p_s is enforced after
  every substep (physically: relief / cavitation; the valve itself can never push p_L past p_s).
* End stops at +-half_stroke are inelastic: the position is clamped, the velocity into the stop is
  zeroed, and while the net force pushes into the stop a stop force F_stop balances it (a = 0).

Integration (the pressure equation is stiff: 4 beta / V_t ~ 3e13 Pa/m^3 times dQ_L/dp_L, which grows
without bound as p_L -> p_s; the friction band adds a stiff velocity term): each call of
:meth:`step` splits ``dt`` into ``n = ceil(dt / max_substep)`` equal substeps (default max_substep =
0.2 ms, 5 substeps per 1 ms cycle) of a velocity-Verlet (kick-drift-kick, leapfrog) scheme for the
hydraulic oscillator, with the stiff self-terms made implicit just where they are stiff:

1. kick: v over h/2 at the ends of dt and over h between substeps (fused half kicks), with the viscous
   + friction slope J = B + (F_c + F_s e^..)(1 - tanh^2) / v_band handled by a linearised theta-method
   (theta = 1/2, i.e. trapezoidal and second order, while z = h J / m <= 2; theta = 1 - 1/z beyond,
   so the amplification factor never goes negative: no ringing however narrow the band).
2. drift: y over h with the mid-substep velocity, then the end-stop rule.
3. spool: exact discretisation (2x2 matrix exponential, precomputed per substep length) with u held;
   the flow uses the spool's mean over the substep (Simpson).
4. pressure: theta-method in p_L over h with the mid-substep velocity (theta = 1/2 while the local
   stiffness z_p = c (k_t |x_v| / (2 sqrt(P_s - s p_L)) + C_t) <= 2, then theta = 1 - 1/z_p -> 1:
   implicit Euler, L-stable, at the square-root singularity), solved in closed form: with
   w = sqrt(P_s - s p), s = sign(x_v), the update is the quadratic a w^2 + b w + c0 = 0, root taken in
   the cancellation-free form w = -2 c0 / (b + sqrt(b^2 - 4 a c0)) >= 0. So p_L never passes p_s
   through the valve, and a blocked piston pressurises its chamber monotonically.

Accuracy (tests/test_plant.py, against an independent RK4 at a 20x finer step, bench rig, two-tone u
of 1.3 V peak, ~110 mm and ~2.3 m/s peaks): without friction the scheme is second order (0.7 um,
0.4 mm/s, 5 kPa at 0.2 ms; 4x smaller per halving). With friction the error is dominated by velocity
reversals: the tanh band is crossed in ~20 us, which a fixed substep does not resolve, giving a
velocity error up to about (F_c + F_s) h / m per reversal (~2 mm/s on the bench rig; ~6 um, ~40 kPa
overall). ``max_substep=1e-4`` halves that at twice the cost.

Cost: scalar ``math`` only, locals in the loop, no numpy and no containers in :meth:`step`;
bench/bench_plant.py prints the microseconds per 1 ms step.
"""

from __future__ import annotations

import math
import random

from hsa_rig.drivers.config import RigConfig

_TWO_PI = 2.0 * math.pi


def _expm2(m00: float, m01: float, m10: float, m11: float) -> tuple[float, float, float, float]:
    """exp of a 2x2 matrix by scaling and squaring with a 16-term Taylor series (used at init only)."""
    norm = max(abs(m00) + abs(m01), abs(m10) + abs(m11))
    k = 0
    while norm > 0.5:
        norm *= 0.5
        k += 1
    s = 0.5**k
    a00, a01, a10, a11 = m00 * s, m01 * s, m10 * s, m11 * s
    # Taylor: E = I + A + A^2/2! + ...
    e00, e01, e10, e11 = 1.0, 0.0, 0.0, 1.0
    t00, t01, t10, t11 = 1.0, 0.0, 0.0, 1.0
    for n in range(1, 17):
        t00, t01, t10, t11 = ((t00 * a00 + t01 * a10) / n, (t00 * a01 + t01 * a11) / n,
                              (t10 * a00 + t11 * a10) / n, (t10 * a01 + t11 * a11) / n)
        e00 += t00
        e01 += t01
        e10 += t10
        e11 += t11
    for _ in range(k):
        e00, e01, e10, e11 = (e00 * e00 + e01 * e10, e00 * e01 + e01 * e11,
                              e10 * e00 + e11 * e10, e10 * e01 + e11 * e11)
    return e00, e01, e10, e11


class Plant:
    """The true hydraulic servo actuator (see the module docstring for model and integrator).

    State attributes (SI): ``t`` (s), ``y`` (m), ``v`` (m/s), ``p_L`` (Pa), ``p_s`` (Pa; writable, e.g.
    set to 0 to simulate a pump loss), ``u_applied`` (spool position, V). ``a`` (m/s^2) and
    ``d_true`` (m/s^3) are computed from the state on access.
    """

    __slots__ = (
        "rig", "seed", "max_substep", "friction_band",
        "t", "y", "v", "p_L", "_ps", "u_applied", "u_cmd", "xv_rate",
        # true parameters
        "m", "A", "Vt", "beta", "B", "Ct", "kt", "hs",
        "Fc", "Fs", "inv_vs", "inv_band",
        "F0", "F1", "wf", "phf", "Q0", "Q1", "wq", "phq", "drift", "wb", "phb",
        "spool_w", "spool_z",
        # nominal parameters (for d_true)
        "n_f1", "n_f2", "n_f3",
        "_caches",
    )

    def __init__(self, rig: RigConfig, seed: int = 0, *, max_substep: float = 2e-4,
                 friction_band: float = 1e-3) -> None:
        if not (math.isfinite(max_substep) and max_substep > 0):
            raise ValueError(f"Plant: max_substep must be a positive finite time (s), got {max_substep!r}")
        if not (math.isfinite(friction_band) and friction_band > 0):
            raise ValueError(f"Plant: friction_band must be a positive speed (m/s), got {friction_band!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"Plant: seed must be an int, got {seed!r}")
        self.rig = rig
        self.seed = seed
        self.max_substep = float(max_substep)
        self.friction_band = float(friction_band)
        p, s, vl = rig.plant, rig.sim, rig.valve
        # true plant = nominal x mismatch factor
        self.m = p.mass * s.mass_factor
        self.A = p.piston_area
        self.Vt = p.total_volume
        self.beta = p.bulk_modulus * s.bulk_modulus_factor
        self.B = p.viscous_friction * s.viscous_factor
        self.Ct = p.leakage * s.leakage_factor
        self.kt = p.flow_gain * s.flow_gain_factor
        self.hs = p.half_stroke
        self.Fc = s.coulomb_friction
        self.Fs = s.stribeck_friction
        self.inv_vs = 1.0 / s.stribeck_velocity
        self.inv_band = 1.0 / self.friction_band
        if seed == 0:
            phf = phq = phb = 0.0
        else:
            r = random.Random(seed)
            phf, phq, phb = (r.uniform(0.0, _TWO_PI) for _ in range(3))
        self.F0, self.F1 = s.load_force, s.load_force_amplitude
        self.wf, self.phf = _TWO_PI * s.load_force_frequency, phf
        self.Q0, self.Q1 = s.flow_disturbance, s.flow_disturbance_amplitude
        self.wq, self.phq = _TWO_PI * s.flow_disturbance_frequency, phq
        self.drift = s.bulk_modulus_drift
        self.wb, self.phb = _TWO_PI / s.bulk_modulus_drift_period, phb
        self.spool_w = _TWO_PI * vl.spool_bandwidth_hz
        self.spool_z = vl.spool_damping
        # nominal Eq. 6 coefficients: f1 = n_f1 sqrt(.), f2 = n_f2 x2, f3 = n_f3 x3
        g = 4.0 * p.bulk_modulus / (p.mass * p.total_volume)
        self.n_f1 = g * p.piston_area * p.flow_gain
        self.n_f2 = g * (p.piston_area**2 + p.viscous_friction * p.leakage)
        self.n_f3 = g * (p.leakage * p.mass + p.viscous_friction * p.total_volume / (4.0 * p.bulk_modulus))
        self._caches: dict[float, tuple] = {}
        self.reset(0.0)

    # --- state ----------------------------------------------------------------------------------

    @property
    def p_s(self) -> float:
        """Supply pressure, Pa. Writable (e.g. 0 to simulate a pump loss); must be finite and >= 0."""
        return self._ps

    @p_s.setter
    def p_s(self, value: float) -> None:
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"Plant.p_s: supply pressure must be finite and >= 0 Pa, got {value!r}")
        self._ps = float(value)

    def load_force_at(self, t: float) -> float:
        """f(t) of Eq. 1, N."""
        return self.F0 + self.F1 * math.sin(self.wf * t + self.phf)

    def flow_disturbance_at(self, t: float) -> float:
        """q(t) of Eq. 2, m^3/s."""
        return self.Q0 + self.Q1 * math.sin(self.wq * t + self.phq)

    def bulk_modulus_at(self, t: float) -> float:
        """True beta_e(t), Pa (mismatch factor and drift)."""
        return self.beta * (1.0 + self.drift * math.sin(self.wb * t + self.phb))

    def friction(self, v: float) -> float:
        """F_fr(v): smoothed Coulomb + Stribeck friction, N."""
        x = v * self.inv_vs
        return (self.Fc + self.Fs * math.exp(-x * x)) * math.tanh(v * self.inv_band)

    def reset(self, y0: float = 0.0) -> None:
        """At rest at ``y0`` at t = 0: v = 0, valve null, p_L = f(0) / A (balancing the static load,
        clamped to +-p_s), p_s = nominal supply pressure."""
        if not (math.isfinite(y0) and abs(y0) <= self.hs):
            raise ValueError(f"Plant.reset: y0 = {y0!r} m is not within the stroke +-{self.hs:g} m")
        self.t = 0.0
        self.y = float(y0)
        self.v = 0.0
        self.p_s = self.rig.plant.supply_pressure
        p = self.load_force_at(0.0) / self.A
        self.p_L = max(-self.p_s, min(self.p_s, p))
        self.u_applied = 0.0
        self.u_cmd = 0.0
        self.xv_rate = 0.0

    def _constants(self, dt: float) -> tuple:
        """Per-dt constants (substep count, spool transition matrix), cached per dt (a few kept)."""
        hit = self._caches.get(dt)
        if hit is not None:
            return hit
        n = max(1, math.ceil(dt / self.max_substep - 1e-9))
        h = dt / n
        w, z = self.spool_w, self.spool_z
        if w > 0.0:
            # state (e, e') with e = x_v - u:  d/dt [e, e'] = [[0, 1], [-w^2, -2 z w]] [e, e']
            e00, e01, e10, e11 = _expm2(0.0, h, -w * w * h, -2.0 * z * w * h)
            # mean of e over the substep: (1/h) int_0^h exp(M s) ds [e0, e0'], by the same series on
            # the augmented 3x3 would be exact; Simpson on the 2x2 flow is accurate to O((w h)^4).
            m00, m01, m10, m11 = _expm2(0.0, 0.5 * h, -w * w * 0.5 * h, -z * w * h)
            g0 = (1.0 + 4.0 * m00 + e00) / 6.0
            g1 = (4.0 * m01 + e01) / 6.0
            spool = (e00, e01, e10, e11, g0, g1)
        else:
            spool = None
        if len(self._caches) >= 16:
            self._caches.clear()
        const = self._caches[dt] = (n, h, spool)
        return const

    def step(self, u: float, dt: float) -> None:
        """Advance by ``dt`` seconds with the valve command ``u`` (V) held (zero-order hold)."""
        if not -1e300 < u < 1e300:
            raise ValueError(f"Plant.step: valve command u must be finite, got {u!r}")
        if not 0.0 < dt <= 1.0:
            raise ValueError(f"Plant.step: dt must be in (0, 1] s, got {dt!r}")
        self._integrate(u, dt, u, 0.0)

    def step_delayed(self, u_old: float, d: float, u: float, dt: float) -> None:
        """Advance by ``dt`` seconds with ``u_old`` (V) held for the first ``d`` s, then ``u``: the same
        numbers as ``step(u_old, d)`` followed by ``step(u, dt - d)`` (a D/A taking the new command
        ``d`` after the sample, drivers/sim/backend.py), in one call (the per-call setup once)."""
        for v in (u_old, u):
            if not -1e300 < v < 1e300:
                raise ValueError(f"Plant.step: valve command u must be finite, got {v!r}")
        rest = dt - d
        for h in (d, rest):
            if not 0.0 < h <= 1.0:
                raise ValueError(f"Plant.step: dt must be in (0, 1] s, got {h!r}")
        self._integrate(u_old, d, u, rest)

    def _integrate(self, u: float, dt: float, u2: float, dt2: float) -> None:
        """``u`` over ``dt``, then (if ``dt2`` > 0) ``u2`` over ``dt2``: each segment exactly what one
        :meth:`step` call does (its own substeps, opening and closing half kicks, beta at its own
        midpoint), with the parameters loaded into locals once for both."""
        t, y, v, p = self.t, self.y, self.v, self.p_L
        ps = self._ps
        m, A, B, Ct, kt, hs = self.m, self.A, self.B, self.Ct, self.kt, self.hs
        Fc, Fs, inv_vs, inv_band = self.Fc, self.Fs, self.inv_vs, self.inv_band
        F0, F1, wf, phf = self.F0, self.F1, self.wf, self.phf
        Q0, Q1, wq, phq = self.Q0, self.Q1, self.wq, self.phq
        beta0, drift, wb, phb, Vt = self.beta, self.drift, self.wb, self.phb, self.Vt
        sin, tanh, exp, sqrt = math.sin, math.tanh, math.exp, math.sqrt
        fric = Fc > 0.0 or Fs > 0.0
        inv_m = 1.0 / m
        nhs = -hs
        u_applied, xv_rate = self.u_applied, self.xv_rate
        caches = self._caches
        while True:
            # per-dt constants: one dict lookup (the backend's two segments alternate between two dt)
            hit = caches.get(dt)
            n, h, spool = hit if hit is not None else self._constants(dt)
            # slow drift: beta at the step midpoint
            beta = beta0 * (1.0 + drift * sin(wb * (t + 0.5 * dt) + phb))
            c = h * 4.0 * beta / Vt
            xv = u
            if spool is not None:
                e00, e01, e10, e11, g0, g1 = spool
                e, ed = u_applied - u, xv_rate
            # kick length hk: half at the ends of dt, full in between (fused half kicks); km = hk / m
            # and hh are hoisted with the same rounding as written inline ((hk * inv_m) * ...)
            hh = 0.5 * h
            km_half = hh * inv_m
            km_full = h * inv_m
            km = km_half
            tk = t
            for k in range(n):
                # --- kick: v over hk at time tk, theta-linearised in viscous + friction slope (Eq. 1)
                f = F0 + F1 * sin(wf * tk + phf)
                if fric:
                    x = v * inv_vs
                    st = Fc + Fs * exp(-x * x)
                    th = tanh(v * inv_band)
                    z = km * (B + st * (1.0 - th * th) * inv_band)
                    dv = km * (A * p - B * v - st * th - f)
                else:
                    z = km * B
                    dv = km * (A * p - B * v - f)
                v += dv / (1.0 + (0.5 if z <= 2.0 else 1.0 - 1.0 / z) * z)
                if (y >= hs and v > 0.0) or (y <= nhs and v < 0.0):
                    v = 0.0  # pressed into a stop: the stop force balances
                # --- drift: position over h with the mid-substep velocity
                y += h * v
                if y > hs:
                    y = hs
                    if v > 0.0:
                        v = 0.0
                elif y < nhs:
                    y = nhs
                    if v < 0.0:
                        v = 0.0
                # --- spool (exact) and load pressure over h (Eqs. 2-3), theta-method in p_L
                if spool is not None:
                    xv = u + g0 * e + g1 * ed  # mean spool position over the substep
                    e, ed = e00 * e + e01 * ed, e10 * e + e11 * ed
                q = Q0 + Q1 * sin(wq * (tk + hh) + phq)
                r = p + c * (q - A * v)
                if xv == 0.0:
                    cl = c * Ct
                    th_p = 0.5 if cl <= 2.0 else 1.0 - 1.0 / cl
                    p = (r - (1.0 - th_p) * cl * p) / (1.0 + th_p * cl)
                else:
                    if xv > 0.0:
                        sg, ax, dp0 = 1.0, xv, ps - p
                    else:
                        sg, ax, dp0 = -1.0, -xv, ps + p
                    if dp0 > 0.0:
                        w0 = sqrt(dp0)
                        z = c * (kt * ax * 0.5 / w0 + Ct)  # local stiffness of the self terms
                        th_p = 0.5 if z <= 2.0 else 1.0 - 1.0 / z
                        r += (1.0 - th_p) * c * (kt * xv * w0 - Ct * p)
                    else:
                        th_p = 1.0
                    ct = c * th_p
                    ca = 1.0 + ct * Ct
                    c0 = sg * r - ca * ps
                    if c0 < 0.0:
                        b = ct * kt * ax
                        w = -2.0 * c0 / (b + sqrt(b * b - 4.0 * ca * c0))
                        p = sg * (ps - w * w)
                    else:
                        p = r / ca
                if p > ps:
                    p = ps
                elif p < -ps:
                    p = -ps
                tk = t + (k + 1) * h
                km = km_full
            # --- closing half kick at t + dt: v synchronised with y and p_L again
            f = F0 + F1 * sin(wf * tk + phf)
            if fric:
                x = v * inv_vs
                st = Fc + Fs * exp(-x * x)
                th = tanh(v * inv_band)
                z = km_half * (B + st * (1.0 - th * th) * inv_band)
                dv = km_half * (A * p - B * v - st * th - f)
            else:
                z = km_half * B
                dv = km_half * (A * p - B * v - f)
            v += dv / (1.0 + (0.5 if z <= 2.0 else 1.0 - 1.0 / z) * z)
            if (y >= hs and v > 0.0) or (y <= nhs and v < 0.0):
                v = 0.0
            if spool is not None:
                u_applied = u + e
                xv_rate = ed
            else:
                u_applied = u
            t = t + dt
            if dt2 <= 0.0:
                break
            u, dt, dt2 = u2, dt2, 0.0  # the second segment (step_delayed)
        self.u_applied, self.xv_rate = u_applied, xv_rate
        self.u_cmd = u
        self.t = t
        self.y, self.v, self.p_L = y, v, p

    # --- derived quantities (computed on access) -------------------------------------------------

    def derivatives(self) -> tuple[float, float]:
        """(a, jerk): true acceleration y'' (Eq. 1) and its derivative at the current state.

        At an end stop with the net force pushing into it, the stop force balances it: a = jerk = 0.
        (Called every cycle through :meth:`truth`: f(t), beta(t) and q(t) are written out here, the
        same expressions as :meth:`load_force_at`, :meth:`bulk_modulus_at` and
        :meth:`flow_disturbance_at`, on locals.)
        """
        t, y, v, p = self.t, self.y, self.v, self.p_L
        ps = self._ps
        F1, wf, phf, A, m, hs, inv_vs = self.F1, self.wf, self.phf, self.A, self.m, self.hs, self.inv_vs
        f = self.F0 + F1 * math.sin(wf * t + phf)
        fd = F1 * wf * math.cos(wf * t + phf)
        xr = v * inv_vs
        ex = math.exp(-xr * xr)
        Fs = self.Fs
        st = self.Fc + Fs * ex
        inv_band = self.inv_band
        th = math.tanh(v * inv_band)
        fr = st * th
        B = self.B
        net = A * p - B * v - fr - f
        if (y >= hs and net >= 0.0 and v >= 0.0) or (y <= -hs and net <= 0.0 and v <= 0.0):
            return 0.0, 0.0
        a = net / m
        xv = self.u_applied
        arg = ps - p if xv >= 0.0 else ps + p
        Q = self.kt * xv * math.sqrt(arg) if arg > 0.0 else 0.0
        beta = self.beta * (1.0 + self.drift * math.sin(self.wb * t + self.phb))
        q = self.Q0 + self.Q1 * math.sin(self.wq * t + self.phq)
        pd = 4.0 * beta / self.Vt * (Q - A * v - self.Ct * p + q)
        dfr = st * (1.0 - th * th) * inv_band - 2.0 * Fs * ex * xr * inv_vs * th
        jerk = (A * pd - (B + dfr) * a - fd) / m
        return a, jerk

    @property
    def a(self) -> float:
        """True acceleration, m/s^2."""
        return self.derivatives()[0]

    def nominal_model(self, u: float, v: float, a: float) -> float:
        """f1(u, p_L) u - f2(x2) - f3(x3) of Eq. 6 with the NOMINAL parameters (rig.plant) on the
        current p_L, p_s; m/s^3."""
        arg = self.p_s - self.p_L if u >= 0.0 else self.p_s + self.p_L
        f1 = self.n_f1 * math.sqrt(arg) if arg > 0.0 else 0.0
        return f1 * u - self.n_f2 * v - self.n_f3 * a

    def truth(self) -> tuple[float, float, float, float]:
        """(y, v, a, d_true) of the current state, SI (:meth:`nominal_model` written out: every cycle)."""
        a, jerk = self.derivatives()
        v, u = self.v, self.u_cmd
        ps, p = self._ps, self.p_L
        arg = ps - p if u >= 0.0 else ps + p
        f1 = self.n_f1 * math.sqrt(arg) if arg > 0.0 else 0.0
        return self.y, v, a, jerk - (f1 * u - self.n_f2 * v - self.n_f3 * a)

    @property
    def d_true(self) -> float:
        """True lumped disturbance x4 of Eq. 7, m/s^3: the true x3' minus the nominal
        f1(u, p_L) u - f2(x2) - f3(x3) of Eq. 6 on the true state. ``u`` is the command held over the
        last step (what the controllers' model sees), so spool lag, friction, f(t), q(t), parameter
        mismatch and drift all land in d_true."""
        return self.truth()[3]
