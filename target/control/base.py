"""The one small interface every controller implements, and its gain validation.

A controller sees only what a rig measures (:class:`Measurement`: position, load and supply
pressure) plus the reference and its derivatives (:class:`Reference`); anything else (velocity,
acceleration, lumped disturbance) it must estimate. It returns the servo-valve voltage.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar


@dataclass(slots=True)
class Measurement:
    t: float  # s, cycle clock
    y: float  # m, piston position
    p_L: float  # Pa, load pressure
    p_s: float  # Pa, supply pressure
    # False when this cycle's A/D sample was missing or invalid and the values are the last good
    # ones held: an observer then predicts instead of correcting with a stale sample
    fresh: bool = True


@dataclass(slots=True)
class Reference:
    """x_d and its first three time derivatives (Eq. 21 needs the third)."""

    x: float  # m
    v: float  # m/s
    a: float  # m/s^2
    j: float  # m/s^3


@dataclass(frozen=True)
class GainSpec:
    """A gain's admissible range (inclusive) and unit, for validation and docs."""

    lo: float
    hi: float
    unit: str
    doc: str = ""


class GainError(ValueError):
    """A gain set was refused; the message names the gain. Nothing was changed."""


# Controller-internal signals published in telemetry; NaN where a controller has no such signal.
SIGNALS: tuple[str, ...] = ("x1_hat", "x2_hat", "x3_hat", "x4_hat", "s", "alpha")


class Controller(ABC):
    """Base class. Subclasses set ``name`` and ``GAINS`` and implement ``step``."""

    name: ClassVar[str]
    GAINS: ClassVar[dict[str, GainSpec]]

    def __init__(self, gains: Mapping[str, float], dt: float, u_max: float) -> None:
        self.dt = float(dt)
        self.u_max = float(u_max)
        self.gains: dict[str, float] = self.validate_gains(gains, partial=False)

    @classmethod
    def validate_gains(cls, gains: Mapping[str, object], partial: bool = True,
                       base: Mapping[str, float] | None = None) -> dict[str, float]:
        """Check names, types, finiteness and ranges. Returns the full merged set.

        ``partial=True`` allows a subset (merged over ``base``); ``partial=False`` needs every gain.
        Raises :class:`GainError` naming the first bad gain; never changes anything itself.
        """
        if not isinstance(gains, Mapping):
            raise GainError(f"{cls.name}: gains must be a mapping of name -> number")
        unknown = sorted(set(gains) - set(cls.GAINS))
        if unknown:
            raise GainError(f"{cls.name}: unknown gain {unknown[0]!r} (gains: {', '.join(cls.GAINS)})")
        out = dict(base or {})
        for k, spec in cls.GAINS.items():
            if k not in gains:
                if not partial and k not in out:
                    raise GainError(f"{cls.name}: missing gain {k!r}")
                continue
            v = gains[k]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise GainError(f"{cls.name}: gain {k!r} must be a number, got {type(v).__name__}")
            v = float(v)
            if not math.isfinite(v):
                raise GainError(f"{cls.name}: gain {k!r} must be finite, got {v}")
            if not (spec.lo <= v <= spec.hi):
                raise GainError(f"{cls.name}: gain {k!r} = {v:g} is outside "
                                f"[{spec.lo:g}, {spec.hi:g}] {spec.unit}")
            out[k] = v
        return out

    def set_gains(self, gains: Mapping[str, float]) -> dict[str, float]:
        """Validate and apply (possibly partial) gains between two cycles, bumplessly.

        Subclasses that cache derived quantities override ``_apply_gains``.
        """
        new = self.validate_gains(gains, partial=True, base=self.gains)
        self._apply_gains(new)
        return dict(self.gains)

    def _apply_gains(self, new: dict[str, float]) -> None:
        self.gains = new

    @abstractmethod
    def reset(self, m: Measurement) -> None:
        """Initialise internal states at the current measurement (observer at rest at y)."""

    @abstractmethod
    def step(self, m: Measurement, r: Reference) -> float:
        """One control period: return the valve voltage (the caller clamps to the D/A range)."""

    def applied(self, u: float) -> None:
        """Told the voltage actually written (after clamping / safety), for observers and anti-windup."""
        return None  # noqa: B027 - optional hook, default does nothing

    def signals(self) -> tuple[float, ...]:
        """Values of :data:`SIGNALS` for telemetry, NaN where not applicable."""
        return (math.nan,) * len(SIGNALS)
