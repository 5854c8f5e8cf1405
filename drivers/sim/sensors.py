"""A/D sensor model of the simulated rig: noise, quantisation, range, transport delay.

Per channel, in this order: additive white Gaussian noise of ``rig.sensors.*_noise`` rms, quantisation
to the channel's LSB (``*_resolution``; round to nearest, 0 = none), clamp to the converter range
(position +-position_range, p_L +-pressure_range, p_s [0, pressure_range]), then a transport delay of
``rig.sensors.delay_cycles`` whole samples (a ring buffer: :meth:`measure` returns what was sampled
that many calls earlier; until the buffer has filled, the first sample is returned).

Noise is reproducible: standard normals come from ``numpy.random.default_rng(seed)`` in blocks of
4096, converted to a Python list and consumed in order (position, p_L, p_s per call), so one call costs
a few list lookups, not a generator call.
"""

from __future__ import annotations

import numpy as np
from hsa_rig.drivers.config import RigConfig

_BLOCK = 4096


class SensorModel:
    """Position / load pressure / supply pressure sensors of a simulated rig."""

    __slots__ = ("rig", "seed", "sy", "sp", "ry", "rp", "ymax", "pmax", "delay",
                 "_rng", "_z", "_i", "_buf", "_k")

    def __init__(self, rig: RigConfig, seed: int = 0) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"SensorModel: seed must be a non-negative int, got {seed!r}")
        s = rig.sensors
        self.rig = rig
        self.seed = seed
        self.sy, self.sp = s.position_noise, s.pressure_noise
        self.ry, self.rp = s.position_resolution, s.pressure_resolution
        self.ymax, self.pmax = s.position_range, s.pressure_range
        self.delay = int(s.delay_cycles)
        self._rng = np.random.default_rng(seed)
        self._z: list[float] = []
        self._i = 0
        self._buf: list[tuple[float, float, float] | None] = [None] * max(self.delay, 1)
        self._k = 0

    def _refill(self) -> None:
        self._z = self._rng.standard_normal(_BLOCK).tolist()
        self._i = 0

    def measure(self, y: float, p_L: float, p_s: float) -> tuple[float, float, float]:
        """Sample the true (y [m], p_L [Pa], p_s [Pa]); return the delayed measured triple."""
        if not (-1e300 < y < 1e300 and -1e300 < p_L < 1e300 and -1e300 < p_s < 1e300):
            raise ValueError(f"SensorModel.measure: true values must be finite, got y={y!r}, "
                             f"p_L={p_L!r}, p_s={p_s!r}")
        i = self._i
        if i + 3 > _BLOCK or not self._z:
            self._refill()
            i = 0
        z = self._z
        self._i = i + 3
        ym = y + self.sy * z[i]
        pl = p_L + self.sp * z[i + 1]
        pm = p_s + self.sp * z[i + 2]
        ry, rp = self.ry, self.rp
        if ry > 0.0:
            ym = round(ym / ry) * ry
        if rp > 0.0:
            pl = round(pl / rp) * rp
            pm = round(pm / rp) * rp
        ymax, pmax = self.ymax, self.pmax
        ym = -ymax if ym < -ymax else ymax if ym > ymax else ym
        pl = -pmax if pl < -pmax else pmax if pl > pmax else pl
        pm = 0.0 if pm < 0.0 else pmax if pm > pmax else pm
        sample = (ym, pl, pm)
        d = self.delay
        if d == 0:
            return sample
        buf = self._buf
        k = self._k
        if buf[0] is None:  # first call: fill the line with the first sample
            for j in range(d):
                buf[j] = sample
        out = buf[k]  # written d calls ago
        buf[k] = sample
        self._k = (k + 1) % d
        return out
