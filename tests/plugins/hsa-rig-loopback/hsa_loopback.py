"""Example plug-in for hsa-rig: a ``loopback`` backend and a ``pd`` controller.

``loopback`` is a first-order plant, tau y' + y = gain u (y in m, u in V), read back without noise:
the smallest rig a loop can close on. It owns the rig file's ``[loopback]`` section (``gain`` in m/V,
``tau`` in s) and takes ``--loopback-tau`` on the command line. ``pd`` is u = kp e + kd e' with a
first-order filter on e' and publishes that derivative as its own telemetry signal ``e_dot``.
Nothing in hsa-rig names either: both come from this distribution's entry points.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from hsa_rig.drivers.config import ConfigError, RigConfig, parse_quantity
from hsa_rig.drivers.hal import ChannelSpec, HALBase, Reading
from hsa_rig.drivers.registry import BackendOption
from hsa_rig.target.control.base import Controller, GainSpec, Measurement, Reference, Signal


class LoopbackBackend(HALBase):
    """HAL over a first-order plant: ``advance(dt)`` integrates exactly with u held. HALBase keeps
    the shared rules (closed, clamp, non-finite, lifecycle); this class fills in its hooks."""

    name = "loopback"
    kind = "loopback"
    SECTION = "loopback"
    OPTIONS = (BackendOption("tau", "time constant of the loopback plant, s", type=float, metavar="S"),)
    _KEYS = {"gain": "length", "tau": "time"}  # [loopback] key -> dimension (gain: m per V)

    @classmethod
    def from_config(cls, rig: RigConfig, section: Mapping[str, Any], options: Mapping[str, Any],
                    seed: int) -> LoopbackBackend:
        where = f"{rig.source or rig.name}: loopback"
        unknown = sorted(set(section) - set(cls._KEYS))
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(cls._KEYS))})")
        vals = {k: parse_quantity(section[k], dim, f"{where}.{k}")
                for k, dim in cls._KEYS.items() if k in section}
        vals.update(options)
        return cls(rig, gain=vals.get("gain", 0.01), tau=vals.get("tau", 0.02))

    def __init__(self, rig: RigConfig, gain: float = 0.01, tau: float = 0.02) -> None:
        if not (gain > 0 and tau > 0):
            raise ConfigError(f"loopback: gain and tau must be > 0, got gain={gain!r} m/V, tau={tau!r} s")
        super().__init__()
        self.gain, self.tau = float(gain), float(tau)
        s, v = rig.sensors, rig.valve
        self.valve = ChannelSpec("valve", "V", -v.u_max, v.u_max, 0.0)
        self.position = ChannelSpec("position", "m", -s.position_range, s.position_range, 0.0)
        self.p_load = ChannelSpec("p_load", "Pa", -s.pressure_range, s.pressure_range, 0.0)
        self.p_supply = ChannelSpec("p_supply", "Pa", 0.0, s.pressure_range, 0.0)
        self.p_s = rig.plant.supply_pressure
        self.y = 0.0
        self.v = 0.0
        self.u = 0.0

    def _read(self, t: float) -> Reading:
        return Reading(t, self.y, 0.0, self.p_s)

    def _write(self, u: float, t: float) -> float:
        self.u = u
        return u

    def _advance(self, dt: float) -> None:
        target = self.gain * self.u
        y = target + (self.y - target) * math.exp(-dt / self.tau)
        self.v = (y - self.y) / dt
        self.y = y

    def truth(self) -> tuple[float, float, float, float]:
        return (self.y, self.v, math.nan, math.nan)

    def _null(self) -> None:
        self.u = 0.0


class PD(Controller):
    """u = kp e + kd e_dot, e = x_d - y, e_dot filtered by tf (backward Euler, no kick at reset)."""

    name = "pd"
    GAINS = {
        "kp": GainSpec(0.0, 1e6, "V/m", "proportional gain", tunable=True),
        "kd": GainSpec(0.0, 1e4, "V*s/m", "derivative gain", tunable=True),
        "tf": GainSpec(0.0, 1.0, "s", "derivative filter time constant"),
    }
    SIGNALS = (Signal("e_dot", "m/s", "filtered tracking-error derivative"),)

    def __init__(self, model: object, gains: Mapping[str, float], dt: float, u_max: float) -> None:
        super().__init__(gains, dt, u_max)
        self.e_prev: float | None = None
        self.e_dot = 0.0

    def reset(self, m: Measurement) -> None:
        self.e_prev = None
        self.e_dot = 0.0

    def step(self, m: Measurement, r: Reference) -> float:
        e = r.x - m.y
        g = self.gains
        if self.e_prev is not None:
            tf, dt = g["tf"], self.dt
            self.e_dot = (tf * self.e_dot + (e - self.e_prev)) / (tf + dt)
        self.e_prev = e
        return g["kp"] * e + g["kd"] * self.e_dot

    def signal_values(self) -> tuple[float, ...]:
        return (self.e_dot,)
