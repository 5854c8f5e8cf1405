"""PID with feedforward from the reference's derivatives: the baseline a practitioner would use
(issue 11 point 5). Not in the paper, whose PID (Section 3, "1) PID"; target/control/pid.py) has
none.

    u = kp e + ki int(e) dt + kd d/dt(e) filtered  +  u_ff,    e = x_d - y   (m)
    u_ff = (kv v_d + ka a_d) g,   g = sqrt(p_s0 / (p_s - sign(v_d) p_L))  if ff_pc = 1, else g = 1

Velocity feedforward from the flow equation (paper Eq. 3) and the load-flow equation (Eq. 2): to
move the piston at v_d the valve must pass Q_L ~ A v_d (the compressibility and leakage terms of
Eq. 2 aside), and Eq. 3 gives the voltage that passes it: u = A v_d / (k_t sqrt(p_s - sign(u) p_L)).
So ``kv`` is read as volts per m/s at the nominal drop p_s0 (the rig's stated supply pressure); its
model value is A / (k_t sqrt(p_s0)) (bench rig: 3.14e-4 / (8.33e-8 sqrt(28 MPa)) = 0.71 V s/m).
With ``ff_pc = 1`` the feedforward is load-pressure compensated by the measured p_L and p_s (the
drop of Eq. 3 with sign(u) = sign(v_d), the factor bounded by G_MAX = 2), as valve amplifiers with
p_L feedback do; ``ff_pc = 0`` is the plain linear feedforward.

Acceleration feedforward: ``ka`` (V s^2/m). ka / kv is a time lead: the command of a cycle reaches
the flow after the I/O delay and the spool's lag (bench rig: 0.4 ms + 2 zeta / omega_n = 1.0 ms), so
u_ff(t) ~ kv v_d(t + T) = kv (v_d + T a_d) with T = ka / kv; the compressibility flow of Eq. 2 adds a
little more.

Everything else (derivative filter ``tf``, conditional-integration anti-windup against the applied
command, the integral kept in volts, bumpless gain changes) is :class:`target.control.pid.PID`'s. A
change of kv, ka or ff_pc between two cycles is absorbed by the integral too (u continuous at the
last reference, within the integral's +-u_max bound).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from hsa_rig.target.control.base import GainError, GainSpec, Measurement, Reference
from hsa_rig.target.control.model import NominalModel
from hsa_rig.target.control.pid import PID

# The pressure factor's bound: sqrt(p_s0 / drop) is taken at a drop of at least p_s0 / G_MAX^2. Near
# a zero drop the valve passes no flow whatever u is (Eq. 3), and the unbounded factor would only
# saturate the valve on a pressure spike.
G_MAX = 2.0


class PIDFF(PID):
    name = "pid_ff"
    GAINS = {
        **PID.GAINS,
        "kv": GainSpec(0.0, 10.0, "V*s/m", "velocity feedforward: volts per m/s of v_d at the nominal "
                       "supply pressure (model value A / (k_t sqrt(p_s0)), Eq. 3)", tunable=True),
        "ka": GainSpec(0.0, 0.1, "V*s^2/m", "acceleration feedforward: volts per m/s^2 of a_d (ka / kv is "
                       "a time lead over the valve's delay and lag)", tunable=True),
        "ff_pc": GainSpec(0.0, 1.0, "", "1: feedforward load-pressure compensated by sqrt(p_s0 / drop) "
                          "with the measured p_L, p_s (Eq. 3); 0: linear"),
    }
    SIGNALS = ()

    __slots__ = ("kv", "ka", "ff_pc", "p_s0", "_last_va", "_g_pc")

    def __init__(self, model: NominalModel | None, gains: Mapping[str, float], dt: float,
                 u_max: float) -> None:
        if model is None:
            raise ValueError("pid_ff: needs the nominal model (its supply pressure scales kv)")
        self.p_s0 = float(model.plant.supply_pressure)
        self._last_va = (0.0, 0.0)  # v_d, a_d of the last cycle
        self._g_pc = 1.0  # its pressure factor sqrt(p_s0 / drop), bounded by G_MAX
        super().__init__(model, gains, dt, u_max)

    @classmethod
    def validate_gains(cls, gains: Mapping[str, object], partial: bool = True,
                       base: Mapping[str, float] | None = None) -> dict[str, float]:
        out = super().validate_gains(gains, partial, base)
        if out.get("ff_pc", 0.0) not in (0.0, 1.0):
            raise GainError(f"{cls.name}: gain 'ff_pc' must be 0 or 1, got {out['ff_pc']:g}")
        return out

    @staticmethod
    def model_kv(model: NominalModel) -> float:
        """kv's model value A / (k_t sqrt(p_s0)) in V s/m (module docstring, Eq. 3)."""
        p = model.plant
        return p.piston_area / (p.flow_gain * math.sqrt(p.supply_pressure))

    def _ff(self, kv: float, ka: float, pc: float) -> float:
        """The last cycle's feedforward (V) under kv, ka, ff_pc (the same v_d, a_d and pressures)."""
        v, a = self._last_va
        return (kv * v + ka * a) * (self._g_pc if pc >= 0.5 else 1.0)

    def _apply_gains(self, new: dict[str, float], bump: bool = True) -> None:
        if bump and hasattr(self, "kv"):
            # the feedforward's step at the last reference, absorbed by the integral (PID's rule)
            step = self._ff(self.kv, self.ka, self.ff_pc) - self._ff(new["kv"], new["ka"], new["ff_pc"])
            self.integ = min(self.u_max, max(-self.u_max, self.integ + step))
        super()._apply_gains(new, bump)
        self.kv, self.ka, self.ff_pc = new["kv"], new["ka"], new["ff_pc"]

    def reset(self, m: Measurement) -> None:
        super().reset(m)
        self._last_va = (0.0, 0.0)
        self._g_pc = 1.0

    def step(self, m: Measurement, r: Reference) -> float:
        u = super().step(m, r)
        # sign(u) of Eq. 3 taken as the sign of the flow asked for (v_d; a_d when v_d = 0)
        sgn = r.v if r.v != 0.0 else r.a
        drop = m.p_s - m.p_L if sgn >= 0.0 else m.p_s + m.p_L
        g = math.sqrt(self.p_s0 / drop) if drop > self.p_s0 / (G_MAX * G_MAX) else G_MAX
        self._last_va, self._g_pc = (r.v, r.a), g
        ff = self.kv * r.v + self.ka * r.a
        u += ff * g if self.ff_pc >= 0.5 else ff
        self._u_raw = u
        return u
