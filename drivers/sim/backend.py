"""The ``sim`` HAL backend: the true plant (drivers/sim/plant.py) in-process, seen through the sensor
model (drivers/sim/sensors.py) and a D/A with the valve's range and resolution.

Per cycle (drivers/hal.py contract): ``read(t)`` samples the plant's current state through the
sensors; ``write(u, t)`` holds the command (HALBase in drivers/hal.py has applied ``safe_command``:
non-finite -> 0 V, out of range -> clamp, counted, and quantised it to the D/A LSB); ``advance(dt)``
steps the plant by ``dt`` with the last written command held (ZOH). ``truth()`` gives the
simulation's ground truth for telemetry. The plant keeps the cycle's time, so the clock given to
``configure`` is not used; the lifecycle needs no hooks (``null``, ``deactivate`` and ``close`` put
the D/A at 0 V through ``_null``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hsa_rig.drivers.config import RigConfig
from hsa_rig.drivers.hal import ChannelSpec, HALBase, Reading
from hsa_rig.drivers.sim.plant import Plant
from hsa_rig.drivers.sim.sensors import SensorModel


class SimBackend(HALBase):
    """In-process simulated rig implementing :class:`drivers.hal.HAL` (lifecycle hooks: none needed).

    ``seed`` seeds the sensor noise and the plant's disturbance phases (see Plant); ``y0`` is the
    initial piston position (m), at rest.
    """

    # registry declaration (drivers/registry.py): the plant truth is the core [sim] section
    name = "sim"
    SECTION = None
    OPTIONS = ()

    @classmethod
    def from_config(cls, rig: RigConfig, section: Mapping[str, Any], options: Mapping[str, Any],
                    seed: int) -> SimBackend:
        return cls(rig, seed=seed)

    kind = "sim"  # in HALBase messages

    def __init__(self, rig: RigConfig, seed: int = 0, y0: float = 0.0) -> None:
        super().__init__()
        self.rig = rig
        self.plant = Plant(rig, seed)
        self.plant.reset(y0)
        self.sensors = SensorModel(rig, seed)
        v, s = rig.valve, rig.sensors
        self.valve = ChannelSpec("valve", "V", -v.u_max, v.u_max, v.resolution)
        self.position = ChannelSpec("position", "m", -s.position_range, s.position_range,
                                    s.position_resolution)
        self.p_load = ChannelSpec("p_load", "Pa", -s.pressure_range, s.pressure_range, s.pressure_resolution)
        self.p_supply = ChannelSpec("p_supply", "Pa", 0.0, s.pressure_range, s.pressure_resolution)
        self._u = 0.0
        self._u_prev = 0.0  # the command still applied during the first command_delay of a period
        self._delay = rig.valve.command_delay

    @property
    def u(self) -> float:
        """The command currently held on the D/A, V."""
        return self._u

    def _read(self, t: float) -> Reading:
        pl = self.plant
        y, p_L, p_s = pl.y, pl.p_L, pl.p_s
        ym, plm, psm = self.sensors.measure(y, p_L, p_s)
        # A true value beyond a converter's range is a saturated, untrustworthy sample.
        if abs(y) > self.position.hi:
            return Reading(t, ym, plm, psm, ok=False, fault="position beyond sensor range")
        if abs(p_L) > self.p_load.hi or p_s > self.p_supply.hi:
            return Reading(t, ym, plm, psm, ok=False, fault="pressure beyond sensor range")
        return Reading(t, ym, plm, psm)

    def _write(self, u: float, t: float) -> float:
        self._u = u
        return u

    def _advance(self, dt: float) -> None:
        d = self._delay
        if 0.0 < d < dt:
            # the D/A takes the new command command_delay after the sample (computation + transport,
            # as on a rig's I/O bus): the last period's command holds until then
            self.plant.step_delayed(self._u_prev, d, self._u, dt)
        else:
            self.plant.step(self._u, dt)
        self._u_prev = self._u

    def _null(self) -> None:
        self._u = 0.0

    def truth(self) -> tuple[float, float, float, float]:
        """(y [m], v [m/s], a [m/s^2], d_true [m/s^3]) of the true plant now."""
        return self.plant.truth()
