"""The one small interface every controller implements, and its gain validation.

A controller sees only what a rig measures (:class:`Measurement`: position, load and supply
pressure) plus the reference and its derivatives (:class:`Reference`); anything else (velocity,
acceleration, lumped disturbance) it must estimate. It returns the servo-valve voltage.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from operator import itemgetter
from typing import TYPE_CHECKING, ClassVar

from hsa_rig.protocol.fields import SIGNAL_FIELDS

if TYPE_CHECKING:
    from hsa_rig.drivers.config import RigConfig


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
    """A gain's admissible range (inclusive) and unit, for validation and docs; ``tunable``: the
    tuner (host/tune.py) searches it, in the order of the controller's ``GAINS``."""

    lo: float
    hi: float
    unit: str
    doc: str = ""
    tunable: bool = False


@dataclass(frozen=True)
class Signal:
    """A controller-internal signal published in telemetry: column name, SI unit, meaning."""

    name: str
    unit: str
    doc: str = ""


class GainError(ValueError):
    """A gain set was refused; the message names the gain. Nothing was changed."""


# The telemetry block of controller signals the wire contract names (protocol/fields.py); the
# layout of the registered controllers (target/control/registry.py) equals it for the built-ins.
SIGNALS: tuple[str, ...] = SIGNAL_FIELDS

_NAN1 = (math.nan,)


def scatter(source: Sequence[str], target: Sequence[str]) -> Callable[[tuple[float, ...]], tuple[float, ...]]:
    """``f(values in source order) -> values in target order``, NaN for a target name not in source
    (one C-level itemgetter: cheap enough for every cycle). ``values`` must be a tuple."""
    src, dst = list(source), list(target)
    if src == dst[: len(src)]:  # the common cases (no signals, a prefix, all of them): no reordering
        pad = (math.nan,) * (len(dst) - len(src))
        if not src:
            return lambda v: pad
        return (lambda v: v + pad) if pad else (lambda v: v)
    idx = [src.index(n) if n in src else len(src) for n in dst]
    get = itemgetter(*idx)
    if len(idx) == 1:
        return lambda v: (get(v + _NAN1),)
    return lambda v: get(v + _NAN1)


class Controller(ABC):
    """Base class. A subclass declares, in one place: ``name`` (its registered name), ``GAINS``
    (name -> :class:`GainSpec`: unit, range, tunable, meaning) and ``SIGNALS`` (the
    :class:`Signal` columns it publishes, in the order :meth:`signal_values` returns them); it
    implements ``step``. Registered through entry point group ``hsa_rig.controllers``
    (target/control/registry.py); the CLI choices, the wire check, the tuner and the telemetry
    columns follow from these declarations."""

    name: ClassVar[str]
    GAINS: ClassVar[dict[str, GainSpec]]
    SIGNALS: ClassVar[tuple[Signal, ...]] = ()

    @classmethod
    def from_rig(cls, rig: RigConfig, gains: Mapping[str, float], dt: float) -> Controller:
        """Build for ``rig`` (target.control.make_controller): nominal model from rig.plant, u_max
        from rig.valve. Subclasses whose constructor takes more override this."""
        from hsa_rig.target.control.model import NominalModel

        return cls(NominalModel(rig.plant), gains, dt, rig.valve.u_max)  # type: ignore[call-arg]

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

    @classmethod
    def signal_names(cls) -> tuple[str, ...]:
        return tuple(s.name for s in cls.SIGNALS)

    @classmethod
    def tunable_gains(cls) -> tuple[str, ...]:
        """The gains the tuner searches, in declaration order (the seeded search draws in it)."""
        return tuple(k for k, spec in cls.GAINS.items() if spec.tunable)

    def signal_values(self) -> tuple[float, ...]:
        """This cycle's values of the declared ``SIGNALS``, in their order (a tuple)."""
        return ()

    def signals(self) -> tuple[float, ...]:
        """The declared signals placed in the contract's block :data:`SIGNALS`, NaN elsewhere (what
        target/cycle.py puts in its row until it builds rows from the registry's layout; signals
        outside the block are left out here)."""
        f = _CORE_SCATTER.get(type(self))
        if f is None:
            f = _CORE_SCATTER[type(self)] = scatter(self.signal_names(), SIGNALS)
        return f(self.signal_values())


_CORE_SCATTER: dict[type, Callable[[tuple[float, ...]], tuple[float, ...]]] = {}
