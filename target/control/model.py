"""The controllers' nominal model of the actuator: paper Eq. 6 with precomputed coefficients.

Eq. 6 (states x1 = y, x2 = y', x3 = y''):

    x3' = f1(u, p_L) u - f2(x2) - f3(x3) + d(t)
    f1  = 4 beta A k_t / (m V_t) * sqrt(p_s - sign(u) p_L)
    f2  = 4 beta / (m V_t) * (A^2 + B C_t) * x2
    f3  = 4 beta / (m V_t) * (C_t m + B V_t / (4 beta)) * x3  =  (4 beta C_t / V_t + B / m) * x3

f1 depends on sign(u) (Eq. 4), so a control law ``u = N / f1`` is implicit in u. Because f1 > 0,
sign(u) = sign(N): every controller here evaluates f1 with ``sgn`` = the sign of the numerator N of
its law (Eq. 21, Eq. 37), which makes the law explicit and exact.
"""

from __future__ import annotations

import math

from hsa_rig.drivers.config import PlantParams

# Lower bound on the valve pressure drop p_s - sign(u) p_L inside f1 (Pa). The drop can reach 0 at
# |p_L| = p_s (the valve then passes no flow); 1 % of a bar keeps 1/f1 finite without mattering
# anywhere the rig operates.
MIN_DROP = 1e3


class NominalModel:
    """f1, f2, f3 of Eq. 6 for one :class:`PlantParams` (SI). Coefficients are computed once."""

    __slots__ = ("plant", "c1", "a2", "a3", "b_q", "min_drop")

    def __init__(self, plant: PlantParams, min_drop: float = MIN_DROP) -> None:
        p = plant
        self.plant = p
        k = 4.0 * p.bulk_modulus / (p.mass * p.total_volume)
        self.c1 = k * p.piston_area * p.flow_gain  # f1 = c1 sqrt(drop), 1/(s^3 V) m / sqrt(Pa)
        self.a2 = k * (p.piston_area ** 2 + p.viscous_friction * p.leakage)  # 1/s^2
        self.a3 = k * (p.leakage * p.mass
                       + p.viscous_friction * p.total_volume / (4.0 * p.bulk_modulus))  # 1/s
        self.b_q = k * p.piston_area  # d(t) per unit flow disturbance q, Eq. 6
        self.min_drop = float(min_drop)

    def f1(self, p_L: float, p_s: float, sgn: float) -> float:
        """Eq. 6 f1 (m/s^3 per V), with sign(u) given as ``sgn`` (+1 for u >= 0, Eq. 4, else -1)."""
        drop = p_s - p_L if sgn >= 0.0 else p_s + p_L
        return self.c1 * math.sqrt(drop if drop > self.min_drop else self.min_drop)

    def f2(self, x2: float) -> float:
        """Eq. 6 f2 (m/s^3): stiffness of the oil column plus leakage-friction coupling."""
        return self.a2 * x2

    def f3(self, x3: float) -> float:
        """Eq. 6 f3 (m/s^3): damping from leakage and viscous friction."""
        return self.a3 * x3

    @property
    def hydraulic_frequency(self) -> float:
        """sqrt(a2) in rad/s: the oil column's natural frequency (A^2 term dominates)."""
        return math.sqrt(self.a2)
