"""Sliding mode controller of the paper's comparison, Eq. 37 (corrected as Eq. 21), on ESO states.

Errors (Eq. 18) z1 = y - x_d, z2 = x2_hat - x_d', z3 = x3_hat - x_d''; surface (Eq. 19)
s = k1 z1 + k2 z2 + z3 (m/s^2). Only y is measured, so x2, x3 come from this controller's own ESO
(Eq. 8, :mod:`target.control.eso`); z1 uses the measured y.

Law (Eq. 37 as printed: u = (1/f1)[f2 + f3 + x_d'' - k1 z1 - k2 z3 - k3 sign(s)]), CORRECTED:

    u = (1/f1) [ f2(x2_hat) + f3(x3_hat) + x_d''' - k1 z2 - k2 z3 - k3 sat(s/phi) ]

- by Eq. 20, s' = k1 z2 + k2 z3 + z3', so the term is -k1 z2 (the printed -k1 z1 is a slip) and the
  feedforward is the third derivative x_d''' (z3' = x3' - x_d'''), not the second;
- sign(s) is replaced by sat(s/phi), boundary layer of width phi (a gain, m/s^2), so u is continuous;
- no x4_hat compensation: that is the ASTSMC's addition (Eq. 21); the ESO's x4_hat is still
  published in telemetry.
With the nominal model, s' = -k3 sat(s/phi) + d: inside the layer s decays at the rate k3/phi, and
on s = 0 the error obeys z1'' + k2 z1' + k1 z1 = 0.

f1 depends on sign(u) (Eq. 4); f1 > 0, so sign(u) = sign of the bracket, which is what f1 uses.

Discrete time (not in the paper; gain ``half_step``, shared with the ASTSMC). The D/A holds u for a
period, so a law computed from the states at t acts, on average, on the states at t + dt/2. On the
bench rig the model term f2 = a2 x2 alone moves by a2 x3 dt/2 ~ 7e4 m/s^3 in half a period at
paper-sine, which the sampled continuous law leaves as a tracking error (10 mm at 1 kHz on the exact
nominal plant with lambda = 300 rad/s, w0 = 2000 rad/s; 0.3 mm with the shift). With
``half_step = 1`` the law is evaluated at t + dt/2 by a first-order prediction: y + x2_hat h,
x2_hat + x3_hat h (x3_hat kept), and the reference x_d + v h, v + a h, a + j h, j (h = dt/2).
``half_step = 0`` is the continuous law sampled at t. (Advancing x3_hat by j h as well was tried:
better on the exact nominal plant with the bench gains, worse on the bench plant with its stated
disturbances and 250 Hz valve, e.g. ASTSMC mean error on paper-multisine 3.5 mm against 2.6 mm.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

from hsa_rig.target.control.base import Controller, GainError, GainSpec, Measurement, Reference, Signal
from hsa_rig.target.control.eso import ESO, SpoolESO, spool_time_constant
from hsa_rig.target.control.model import NominalModel

if TYPE_CHECKING:
    from hsa_rig.drivers.config import RigConfig

# Surface gains (Eq. 19): the error dynamics z'' + k2 z' + k1 z = 0 have natural frequency sqrt(k1)
# and a fast pole near k2. K1_MAX = 4e6 1/s^2 (sqrt 2000 rad/s = 320 Hz) and K2_MAX = 5e3 1/s (800 Hz)
# are already far beyond what the oil column (bench: 124 Hz) and the spool (250 Hz) can follow, and
# beyond the loop's Nyquist frequency (500 Hz); inside them, sets that still destabilise the rig are
# the supervision's (target/safety.py: saturation and oscillation monitors, error detector).
K1_MAX = 4e6
K2_MAX = 5e3

# A sample whose y repeats the last one to the bit while the ESO's x2_hat and the reference's v both
# move the piston the same way by more than this in a period is stale (ESOController._surface).
# 50 um: a stale sample below it has an innovation within the ESO's normal ones (p99.9 45-110 um on
# paper-sine with the bench sets), so it needs no exception; and a moving piston (0.05 m/s) reads the
# same value twice only with an 18-sigma noise draw on the bench rig (2 um rms, 1 um LSB). Genuine
# repeats do occur where the piston sticks at a reversal (Stribeck friction) while x2_hat lags: there
# x2_hat and v_d had opposite signs, or |x2_hat| under 0.03 m/s, in every case found over seeds 1-10.
STALE_DY = 50e-6
# A sample after one lost one takes the ESO's two-period gain when the run of lost samples before
# it began at most this many cycles after the previous run began (losses recurring): with the
# one-period gain, a loss every 2, 3 or 4 cycles grows the observer's error by 2.1, 1.5 and 0.98
# per period at bench ASTSMC's w0 = 6941 rad/s (with the two-period gain 0.001, 0.92, 0.76).
RECUR_CYCLES = 4

ESO_GAINS = {
    "w0": GainSpec(1.0, 1e5, "rad/s", "ESO bandwidth, poles at -w0 (Eq. 10)", tunable=True),
    "eso_matched": GainSpec(0.0, 1.0, "", "0: Eq. 11 gains (corrected); 1: gains placing the poles of the "
                                         "observer with the model's f2, f3 at (s + w0)^4 (see eso.py)"),
    "half_step": GainSpec(0.0, 1.0, "", "1: evaluate the law at t + dt/2 (first-order prediction), "
                                       "compensating the zero-order hold's half-period lag; 0: at t"),
    "eso_spool": GainSpec(0.0, 1.0, "", "NOT IN THE PAPER: 1 = 5-state ESO with the valve's spool as a "
                                       "first-order lag (tau from the rig config, see eso.py SpoolESO); "
                                       "0 (default when absent) = the paper's 4-state ESO"),
    "spool_comp": GainSpec(0.0, 1.0, "", "NOT IN THE PAPER, with eso_spool = 1: fraction of the one-period "
                                        "inversion of the spool lag in the law (see smc.py); 0 = none"),
}
_FLAGS = ("eso_matched", "half_step", "eso_spool")
# the ESO's state estimates and the sliding variable, published by SMC and ASTSMC
ESO_SIGNALS = (
    Signal("x1_hat", "m", "ESO position estimate"),
    Signal("x2_hat", "m/s", "ESO velocity estimate"),
    Signal("x3_hat", "m/s^2", "ESO acceleration estimate"),
    Signal("x4_hat", "m/s^3", "ESO estimate of the lumped disturbance (Eq. 7)"),
    Signal("s", "m/s^2", "sliding variable (Eq. 19)"),
)


class ESOController(Controller):
    """Common part of the model-based controllers: own ESO, f1 of the applied command as its input.

    Beyond the paper (gain ``eso_spool = 1``; README, departures): the observer is
    :class:`target.control.eso.SpoolESO`, whose model carries the servo valve's spool as a first-order
    lag q' = (f1 u - q) / tau, tau = 2 zeta / w_n from the rig config (eso.py ``spool_time_constant``).
    The law's bracket N (Eq. 21 / 37) is then the flow term q* the piston should get, and the command
    w = f1 u is chosen so that q reaches q* within one period: the spool's exact discrete step
    q[k+1] = a q[k] + (1 - a) w, a = exp(-dt / tau), solved for q[k+1] = q* gives
    w = q* + a / (1 - a) (q* - q_hat). ``spool_comp`` in [0, 1] scales the second term (0: the ESO
    alone, 1: the full one-period inversion; a / (1 - a) = 0.60 on the bench rig).
    """

    __slots__ = ("model", "eso", "delay", "c1", "a2", "a3", "min_drop", "h", "_w", "_gap", "_pL", "_ps",
                 "_u_raw", "_tol", "_s", "spool_tau", "_comp", "_spool", "_y_prev", "_since",
                 "_spacing")
    # gains added after gain files existed: absent from a file, they take these (paper) values
    OPTIONAL: dict[str, float] = {"eso_spool": 0.0, "spool_comp": 0.0}

    def __init__(self, model: NominalModel, gains: Mapping[str, float], dt: float, u_max: float,
                 delay: float = 0.0, spool_tau: float = 0.0) -> None:
        self.delay = float(delay)  # the rig's command delay (valve.command_delay), s
        self.spool_tau = float(spool_tau)  # s, first-order equivalent of the rig's spool; 0 = ideal
        super().__init__(gains, dt, u_max)
        self.model = model
        self.c1, self.a2, self.a3, self.min_drop = model.c1, model.a2, model.a3, model.min_drop
        self._spool = self.gains["eso_spool"] >= 0.5 and self.spool_tau > 0.0
        if self._spool:
            self.eso = SpoolESO(model, self.gains["w0"], self.dt, self.spool_tau, delay=self.delay)
        else:
            self.eso = ESO(model, self.gains["w0"], self.dt, matched=self.gains["eso_matched"] >= 0.5,
                           delay=self.delay)
        self._w = 0.0  # f1 u of the command applied over the last period (ESO input, m/s^3)
        self._gap = 0
        self._since = self._spacing = RECUR_CYCLES + 1
        self._pL = 0.0
        self._ps = 0.0
        self._u_raw = 0.0
        self._tol = 1e-3 * self.u_max  # a written u further than this from the computed one was clamped

    @classmethod
    def from_rig(cls, rig: RigConfig, gains: Mapping[str, float], dt: float) -> ESOController:
        # the observer's model knows the rig's command delay (and, with eso_spool, its spool)
        tau = spool_time_constant(rig.valve.spool_bandwidth_hz, rig.valve.spool_damping)
        return cls(NominalModel(rig.plant), gains, dt, rig.valve.u_max, delay=rig.valve.command_delay,
                   spool_tau=tau)

    @classmethod
    def validate_gains(cls, gains: Mapping[str, object], partial: bool = True,
                       base: Mapping[str, float] | None = None) -> dict[str, float]:
        if not partial and isinstance(gains, Mapping):
            have = set(gains) | set(base or {})
            gains = {**{k: v for k, v in cls.OPTIONAL.items() if k not in have}, **gains}
        out = super().validate_gains(gains, partial, base)
        for k in _FLAGS:
            if out.get(k, 0.0) not in (0.0, 1.0):
                raise GainError(f"{cls.name}: gain {k!r} must be 0 or 1, got {out[k]:g}")
        return out

    def _apply_gains(self, new: dict[str, float]) -> None:
        old = self.gains
        if hasattr(self, "eso") and new["eso_spool"] != old["eso_spool"]:
            raise GainError(f"{self.name}: gain 'eso_spool' changes the observer's order: set it before arm "
                            f"(a new controller), not between two cycles")
        if hasattr(self, "eso") and (new["w0"] != old["w0"] or new["eso_matched"] != old["eso_matched"]):
            self.eso.set_bandwidth(new["w0"], new["eso_matched"] >= 0.5)  # estimates kept: bumpless
        self.gains = dict(new)
        a = math.exp(-self.dt / self.spool_tau) if self.spool_tau > 0.0 else 0.0
        self._comp = new["spool_comp"] * a / (1.0 - a) if new["eso_spool"] >= 0.5 else 0.0
        # the command acts over [t + d, t + d + dt]: evaluate the law at its middle
        self.h = self.delay + 0.5 * self.dt if new["half_step"] >= 0.5 else 0.0

    def _reset_common(self, m: Measurement) -> None:
        self.eso.reset(m.y)
        self._gap = 0  # consecutive lost samples just before this one
        # cycles since the last run of lost samples began; cycles between the starts of the last two
        self._since = self._spacing = RECUR_CYCLES + 1
        self._y_prev = math.nan  # the last sample's y (for the stale-sample check of _surface)
        self._w = 0.0
        self._pL, self._ps = m.p_L, m.p_s
        self._u_raw = 0.0

    def _surface(self, m: Measurement, r: Reference) -> tuple[float, float, float, float, float]:
        """ESO update, tracking errors (Eq. 18) and sliding variable (Eq. 19) of this period.

        Returns (x2, x3, z2, z3, s) with the states and the reference taken at t + h (h = dt/2 with
        half_step, else 0; first-order prediction). Sets ``_s`` for the telemetry.
        """
        eso = self.eso
        fresh = m.fresh
        if (fresh and self._gap < 2 and m.y == self._y_prev and eso.x2 * r.v > 0.0
                and min(abs(eso.x2), abs(r.v)) * self.dt > STALE_DY):
            # a repeated reading while the observer and the reference both have the piston moving the
            # same way by more than STALE_DY in the period: a stale sample (a frame repeated by the
            # I/O), not a measurement (x2_hat alone is not enough: its noise at rest crosses it). Beyond
            # the paper: predict as for a lost one. (Taken as fresh, the innovation -x2 dt, 3.8 mm
            # at paper-sine's 3.8 m/s, went through the near-deadbeat gains into x2_hat..x4_hat and
            # drove ASTSMC into the hold_oscillation fault; README, departures.) At most two in a
            # row: a third is taken, through the re-seed below (a frozen sensor is not predicted
            # over for ever).
            fresh = False
        self._y_prev = m.y
        if fresh and self._gap == 0:
            eso.update(m.y, self._w)
            y = m.y
        elif fresh and self._gap == 1:
            # after one lost sample: the one-period gain after an isolated loss (as without the
            # loss, one bounded transient), the two-period gain once losses recur within
            # RECUR_CYCLES, where the one-period gain's error map is unstable (ESO.update_after_loss)
            if self._spacing <= RECUR_CYCLES:
                eso.update_after_loss(m.y, self._w)
            else:
                eso.update(m.y, self._w)
            y = m.y
        elif fresh:
            # the first sample after two or more lost ones: the prediction has drifted open loop
            # for that long, and the near-deadbeat correction would turn the whole drift into one
            # velocity and disturbance kick (measured over CAN: a 7 mm innovation after 3 lost
            # samples drove x2 to 13 m/s and the valve to +-10 V). Beyond the paper: re-seed the
            # position on the measurement and let the following samples correct the rest.
            eso.predict(self._w)
            eso.x1 = y = m.y
        else:  # held sample: predict, and take the position from the prediction too
            eso.predict(self._w)
            y = eso.x1
        if not fresh and self._gap == 0:
            self._spacing = self._since
            self._since = 0
        self._since += 1
        self._gap = 0 if fresh else self._gap + 1
        x2, x3 = eso.x2, eso.x3
        self._pL, self._ps = m.p_L, m.p_s
        h = self.h
        z1 = y - r.x + h * (x2 - r.v)
        x2 += h * x3
        z2 = x2 - r.v - h * r.a
        z3 = x3 - r.a - h * r.j
        s = self.k1 * z1 + self.k2 * z2 + z3  # Eq. 19
        self._s = s
        return x2, x3, z2, z3, s

    def _command(self, m: Measurement, n: float) -> float:
        """u = n / f1(p_L, p_s, sign u) (Eqs. 21, 37); sign(u) = sign(n) since f1 > 0. With the spool
        compensator (class docstring) n is first the target q* and becomes q* + c (q* - q_hat)."""
        if self._comp:
            n += self._comp * (n - self.eso.q)
        drop = m.p_s - m.p_L if n >= 0.0 else m.p_s + m.p_L
        md = self.min_drop
        u = n / (self.c1 * math.sqrt(drop if drop > md else md))
        self._u_raw = u
        return u

    def _observer_input(self, u: float) -> None:
        """ESO input of the next period: f1(p_L, p_s, sign u) u with the applied u (Eq. 8)."""
        drop = self._ps - self._pL if u >= 0.0 else self._ps + self._pL
        md = self.min_drop
        self._w = self.c1 * math.sqrt(drop if drop > md else md) * u


class SMC(ESOController):
    name = "smc"
    GAINS = {
        "k1": GainSpec(0.0, K1_MAX, "1/s^2", "surface gain on z1 (Eq. 19); paper k1 = 4e3", tunable=True),
        "k2": GainSpec(0.0, K2_MAX, "1/s", "surface gain on z2 (Eq. 19); paper k2 = 2e3", tunable=True),
        "k3": GainSpec(0.0, 1e7, "m/s^3", "switching gain (Eq. 37); paper k3 = 2e2; at most 1e7, beyond the "
                                            "whole valve authority f1 u_max (8.5e6 on the bench rig)",
                        tunable=True),
        "phi": GainSpec(1e-9, 1e9, "m/s^2", "boundary layer width of sat(s/phi) (not in the paper)",
                        tunable=True),
        **ESO_GAINS,
    }
    SIGNALS = ESO_SIGNALS

    __slots__ = ("k1", "k2", "k3", "inv_phi")

    def __init__(self, model: NominalModel, gains: Mapping[str, float], dt: float, u_max: float,
                 delay: float = 0.0, spool_tau: float = 0.0) -> None:
        super().__init__(model, gains, dt, u_max, delay, spool_tau)
        self._s = 0.0
        self._apply_gains(self.gains)

    def _apply_gains(self, new: dict[str, float]) -> None:
        super()._apply_gains(new)
        self.k1, self.k2, self.k3 = new["k1"], new["k2"], new["k3"]
        self.inv_phi = 1.0 / new["phi"]

    def reset(self, m: Measurement) -> None:
        self._reset_common(m)
        self._s = 0.0

    def step(self, m: Measurement, r: Reference) -> float:
        x2, x3, z2, z3, s = self._surface(m, r)
        q = s * self.inv_phi
        sat = 1.0 if q > 1.0 else -1.0 if q < -1.0 else q
        k1, k2 = self.k1, self.k2
        return self._command(m, self.a2 * x2 + self.a3 * x3 + r.j - k1 * z2 - k2 * z3
                             - self.k3 * sat)  # Eq. 37 corrected

    def applied(self, u: float) -> None:
        self._observer_input(u)

    def signal_values(self) -> tuple[float, ...]:
        e = self.eso
        return (e.x1, e.x2, e.x3, e.x4, self._s)
