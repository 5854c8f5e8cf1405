"""Hardware abstraction layer: what the control cycle sees of the rig.

The loop talks to one D/A channel (servo-valve command, volts) and three A/D channels (piston
position in metres, load pressure p_L = p_A - p_B and supply pressure p_s in pascals). Every
backend (in-process simulated plant, CAN I/O nodes) implements :class:`HAL`; the cycle code is the
same for all of them (target/cycle.py; README.md, Architecture, "One cycle, three clocks").

Timing contract of one cycle at time ``t`` (seconds, the cycle's own clock):

1. ``read(t)``  -> :class:`Reading`, the A/D sample the controller uses for this cycle.
2. the controller computes ``u``.
3. ``write(u, t)`` sends the D/A command (the backend clamps to its range; a non-finite value is
   never sent: the backend writes null instead and reports it).
4. ``advance(dt)`` lets a simulated backend step its plant by one period with ``u`` held (zero-order
   hold, as a D/A does). Hardware backends do nothing here: real time passes on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """Static description of one I/O channel: name, SI unit and the range the converter covers."""

    name: str
    unit: str
    lo: float
    hi: float
    resolution: float  # one LSB in the channel's unit

    def clamp(self, value: float) -> float:
        return self.lo if value < self.lo else self.hi if value > self.hi else value


@dataclass(slots=True)
class Reading:
    """One A/D sample set. Values in SI units; ``t`` is the acquisition time on the cycle clock.

    ``ok`` is False when the backend could not deliver a fresh, valid sample for this cycle (missing
    or late frame, out of range, stale); ``fault`` then names why. The safety layer decides what a
    bad reading means for the valve.
    """

    t: float
    position: float  # m
    p_load: float  # Pa, p_L = p_A - p_B
    p_supply: float  # Pa
    ok: bool = True
    fault: str | None = None

    def finite(self) -> bool:
        return math.isfinite(self.position) and math.isfinite(self.p_load) and math.isfinite(self.p_supply)


@dataclass(slots=True)
class HALStats:
    """Counters a backend keeps; reported in the target's status."""

    reads: int = 0
    writes: int = 0
    bad_reads: int = 0
    clamped_writes: int = 0
    nonfinite_writes: int = 0
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {
            "reads": self.reads,
            "writes": self.writes,
            "bad_reads": self.bad_reads,
            "clamped_writes": self.clamped_writes,
            "nonfinite_writes": self.nonfinite_writes,
        }
        d.update(self.extra)
        return d


class HALError(RuntimeError):
    """A backend failure the loop must treat as a fault (bus off, interface gone, ...)."""


@runtime_checkable
class HAL(Protocol):
    """Interface every backend implements. See the module docstring for the per-cycle contract."""

    valve: ChannelSpec
    position: ChannelSpec
    p_load: ChannelSpec
    p_supply: ChannelSpec
    stats: HALStats

    def read(self, t: float) -> Reading: ...

    def write(self, u: float, t: float) -> float:
        """Send the valve command; return the value actually written (clamped, or 0.0 if invalid)."""
        ...

    def advance(self, dt: float) -> None: ...

    def null(self) -> None:
        """Drive the valve to null (0 V) now, whatever state the caller is in."""
        ...

    def close(self) -> None: ...


def safe_command(u: float, spec: ChannelSpec, stats: HALStats) -> float:
    """The D/A rule shared by all backends: non-finite -> null, out of range -> clamp. Counted."""
    if not math.isfinite(u):
        stats.nonfinite_writes += 1
        return 0.0
    c = spec.clamp(u)
    if c != u:
        stats.clamped_writes += 1
    return c
