"""Adaptive super-twisting sliding mode controller with ESO compensation, paper Eqs. 18-22.

Errors (Eq. 18) and surface (Eq. 19) as in :mod:`target.control.smc`: z1 = y - x_d,
z2 = x2_hat - x_d', z3 = x3_hat - x_d'', s = k1 z1 + k2 z2 + z3 (m/s^2).

Law, Eq. 21 CORRECTED (README.md, "The paper, and where this code departs from it"):

    u  = (1/f1) [ f2(x2_hat) + f3(x3_hat) + x_d''' - k1 z2 - k2 z3 - x4_hat
                  - alpha |s|^(1/2) sat(s/phi) + v ]
    v' = -beta sat(s/phi),   beta = 2 epsilon alpha

- Eq. 20 gives s' = k1 z2 + k2 z3 + z3', so the term is -k1 z2 (Eq. 21 prints -k1 z1);
- the feedforward is x_d''' (Eq. 21's overset symbol), the derivative of z3's reference;
- the ESO's estimate x4_hat of the lumped disturbance d(t) (Eq. 7) is subtracted to compensate it
  (the paper's core idea, missing from the printed Eq. 21);
- Eq. 21 prints the integral term as -int theta/2 sign(s); Eq. 22's super-twisting law is that of
  Shtessel, Taleb and Plestan, "A novel adaptive-gain supertwisting sliding mode controller",
  Automatica 48 (2012): v' = -beta sign(s) with beta = 2 epsilon alpha. The paper's "theta = 5" in its
  gain list is that epsilon;
- sign() is replaced by sat(s/phi), boundary layer width phi (a gain; Section 3 says saturation is
  used but gives no width).
With the nominal model and a perfect x4_hat: s' = -alpha |s|^(1/2) sat(s/phi) + v.

Adaptive gain, Eq. 22 as in Shtessel et al. 2012:

    alpha' = omega1 sqrt(gamma1 / 2) sign(|s| - mu)   while alpha > alpha_min
    alpha' = eta (> 0)                                 when alpha <= alpha_min

and alpha is clamped to [alpha_min, alpha_max]. NOT IN THE PAPER nor in Shtessel 2012 (gain
``alpha_leak`` = sigma, 1/s; 0 is the law above): a sigma-modification (Ioannou and Kokotovic's
leakage, as used for adaptive laws that must stay bounded under persistent disturbances),

    alpha' = omega1 sqrt(gamma1 / 2) sign(|s| - mu) - sigma (alpha - alpha_min)   while alpha > alpha_min.

Derivation of the bound: with r = omega1 sqrt(gamma1 / 2), alpha' <= r - sigma (alpha - alpha_min),
so alpha' < 0 whenever alpha > alpha_min + r / sigma: whatever |s| does, alpha never exceeds
max(alpha0, alpha_min + r / sigma) (the stated rule, README's departures table), and relaxes to it
with time constant 1 / sigma. Where |s| < mu holds (the rig at rest, or tracking well) the leak adds
to the decrease. Without it (sigma = 0) Shtessel's law assumes |s| enters the band mu in finite time;
on the bench rig's multi-sine the unmodelled spool lag keeps |s| above any useful mu for much of the
period, and alpha climbed without end (2173 -> 7077 over 10 s, issue 11) until the loop rang.
Forward Euler at the control period: alpha[k+1] = alpha[k] + r dt sign(.) - sigma dt (alpha[k] -
alpha_min), a contraction for sigma dt < 2. The paper prints the rate as gamma1 sqrt(omega/2)
(3.46 1/s with its gamma1 = 2, omega = 6): we use Shtessel's omega1 sqrt(gamma1/2) (6 1/s with the
same numbers), the law the paper cites. The paper's "v = 2" is mu (the band |s| < mu where alpha
decreases); its k3 = 2e2 appears nowhere in Eq. 21 and is read as the initial alpha (alpha0).

Discrete time: v and alpha are integrated by forward Euler at the control period. Anti-windup: when
the applied u was clamped (differs from the computed u by more than 1e-3 u_max), the v step that would
push u further into the limit is skipped, and alpha does not grow.

f1 depends on sign(u) (Eq. 4); f1 > 0, so sign(u) = sign of the bracket, which is what f1 uses.
States come from the controller's own ESO (Eq. 8, :mod:`target.control.eso`), z1 from the measured
y; ``half_step`` evaluates the law at t + dt/2 as described in :mod:`target.control.smc`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from hsa_rig.target.control.base import GainError, GainSpec, Measurement, Reference, Signal
from hsa_rig.target.control.model import NominalModel
from hsa_rig.target.control.smc import ESO_GAINS, ESO_SIGNALS, K1_MAX, K2_MAX, ESOController

_ALPHA_UNIT = "m^0.5/s^2"  # alpha |s|^(1/2) is m/s^3 with s in m/s^2


class ASTSMC(ESOController):
    name = "astsmc"
    # The tunable gains come first, in the order the tuner has always searched them: the seeded
    # search draws one number per tunable gain in this order, and configs/gains/bench.toml was made so.
    GAINS = {
        "k1": GainSpec(0.0, K1_MAX, "1/s^2", "surface gain on z1 (Eq. 19); paper k1 = 2e3", tunable=True),
        "k2": GainSpec(0.0, K2_MAX, "1/s", "surface gain on z2 (Eq. 19); paper k2 = 6e2", tunable=True),
        "w0": ESO_GAINS["w0"],
        "alpha0": GainSpec(0.0, 1e9, _ALPHA_UNIT, "initial alpha; paper k3 = 2e2 read as alpha0",
                           tunable=True),
        "epsilon": GainSpec(0.0, 1e6, "m^0.5/s^2", "beta = 2 epsilon alpha (Eq. 22); paper theta = 5",
                            tunable=True),
        "omega1": GainSpec(0.0, 1e9, _ALPHA_UNIT + "/s", "adaptation constant omega1 (Eq. 22); paper 6",
                           tunable=True),
        "mu": GainSpec(0.0, 1e9, "m/s^2", "adaptation band |s| < mu (Eq. 22); paper v = 2", tunable=True),
        "phi": GainSpec(1e-9, 1e9, "m/s^2", "boundary layer width of sat(s/phi) (not in the paper)",
                        tunable=True),
        "alpha_min": GainSpec(0.0, 1e9, _ALPHA_UNIT, "lower bound alpha_m, Shtessel 2012 (not in the paper)"),
        "alpha_max": GainSpec(0.0, 1e9, _ALPHA_UNIT, "upper clamp of alpha (not in the paper)"),
        "gamma1": GainSpec(0.0, 1e12, "", "adaptation constant gamma1 (Eq. 22); paper 2"),
        "eta": GainSpec(0.0, 1e12, _ALPHA_UNIT + "/s", "alpha rate when alpha <= alpha_min (Shtessel 2012)"),
        **{k: v for k, v in ESO_GAINS.items() if k != "w0"},
        "alpha_leak": GainSpec(0.0, 1e3, "1/s", "sigma-modification of alpha (not in the paper): alpha <= "
                                               "max(alpha0, alpha_min + omega1 sqrt(gamma1/2) / alpha_leak); "
                                               "0 (default when absent) = Eq. 22"),
    }
    SIGNALS = (*ESO_SIGNALS, Signal("alpha", _ALPHA_UNIT, "adaptive super-twisting gain (Eq. 22)"))

    __slots__ = ("k1", "k2", "alpha0", "alpha_min", "alpha_max", "rate", "two_eps_dt", "mu", "eta_dt",
                 "inv_phi", "alpha", "v", "_sat", "leak_dt")
    OPTIONAL = {**ESOController.OPTIONAL, "alpha_leak": 0.0}

    def __init__(self, model: NominalModel, gains: Mapping[str, float], dt: float, u_max: float,
                 delay: float = 0.0, spool_tau: float = 0.0) -> None:
        super().__init__(model, gains, dt, u_max, delay, spool_tau)
        self._s = 0.0
        self._sat = 0.0
        self.v = 0.0
        self._apply_gains(self.gains)
        self.alpha = self.alpha0

    @classmethod
    def validate_gains(cls, gains: Mapping[str, object], partial: bool = True,
                       base: Mapping[str, float] | None = None) -> dict[str, float]:
        out = super().validate_gains(gains, partial, base)
        if {"alpha_min", "alpha0", "alpha_max"} <= set(out):
            lo, a0, hi = out["alpha_min"], out["alpha0"], out["alpha_max"]
            if not lo <= hi:  # name the one this update sets (both, when it sets both or neither)
                if "alpha_min" in gains and "alpha_max" not in gains:
                    raise GainError(f"{cls.name}: gain 'alpha_min' = {lo:g} is above alpha_max = {hi:g}")
                raise GainError(f"{cls.name}: gain 'alpha_max' = {hi:g} is below alpha_min = {lo:g}")
            if not lo <= a0 <= hi:
                raise GainError(f"{cls.name}: gain 'alpha0' = {a0:g} is outside "
                                f"[alpha_min, alpha_max] = [{lo:g}, {hi:g}]")
        return out

    def _apply_gains(self, new: dict[str, float]) -> None:
        super()._apply_gains(new)
        dt = self.dt
        self.k1, self.k2 = new["k1"], new["k2"]
        self.alpha0, self.alpha_min, self.alpha_max = new["alpha0"], new["alpha_min"], new["alpha_max"]
        self.rate = new["omega1"] * math.sqrt(new["gamma1"] / 2.0) * dt  # Shtessel 2012, per period
        self.two_eps_dt = 2.0 * new["epsilon"] * dt  # beta dt = 2 epsilon alpha dt
        self.mu = new["mu"]
        self.eta_dt = new["eta"] * dt
        self.inv_phi = 1.0 / new["phi"]
        self.leak_dt = new["alpha_leak"] * dt  # <= 1e3 1/s: a contraction (sigma dt < 2) for dt < 2 ms
        if hasattr(self, "alpha"):  # bumpless: keep alpha, only inside the new bounds
            self.alpha = min(self.alpha_max, max(self.alpha_min, self.alpha))

    def reset(self, m: Measurement) -> None:
        self._reset_common(m)
        self._s = 0.0
        self._sat = 0.0
        self.v = 0.0
        self.alpha = self.alpha0

    def step(self, m: Measurement, r: Reference) -> float:
        x2, x3, z2, z3, s = self._surface(m, r)
        q = s * self.inv_phi
        sat = 1.0 if q > 1.0 else -1.0 if q < -1.0 else q
        self._sat = sat
        k1, k2 = self.k1, self.k2
        return self._command(m, self.a2 * x2 + self.a3 * x3 + r.j - k1 * z2 - k2 * z3 - self.eso.x4
                             - self.alpha * math.sqrt(abs(s)) * sat + self.v)  # Eq. 21 corrected

    def applied(self, u: float) -> None:
        self._observer_input(u)
        over = self._u_raw - u
        clamped = over > self._tol or over < -self._tol
        a = self.alpha
        dv = -self.two_eps_dt * a * self._sat  # v' = -beta sat(s/phi), beta = 2 epsilon alpha
        # v enters u with a + sign: skip a step that pushes u further into the limit it hit
        if not ((over > self._tol and dv > 0.0) or (over < -self._tol and dv < 0.0)):
            self.v += dv
        if a > self.alpha_min:  # Eq. 22 (Shtessel 2012), with the sigma-modification leak
            if abs(self._s) > self.mu:
                if not clamped:
                    a += self.rate
            else:
                a -= self.rate
            a -= self.leak_dt * (self.alpha - self.alpha_min)
        else:
            a += self.eta_dt
        lo, hi = self.alpha_min, self.alpha_max
        self.alpha = lo if a < lo else hi if a > hi else a

    def signal_values(self) -> tuple[float, ...]:
        e = self.eso
        return (e.x1, e.x2, e.x3, e.x4, self._s, self.alpha)
