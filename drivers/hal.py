"""Hardware abstraction layer: what the control cycle sees of the rig.

The loop talks to one D/A channel (servo-valve command, volts) and three A/D channels (piston
position in metres, load pressure p_L = p_A - p_B and supply pressure p_s in pascals). Every
backend (in-process simulated plant, CAN I/O nodes) implements :class:`HAL`, most simply by
subclassing :class:`HALBase`; the cycle code is the same for all of them (target/cycle.py;
README.md, Architecture, "One cycle, three clocks").

Timing contract of one cycle at time ``t`` (seconds, the cycle's own clock):

1. ``read(t)``  -> :class:`Reading`, the A/D sample the controller uses for this cycle.
2. the controller computes ``u``.
3. ``write(u, t)`` sends the D/A command (clamped to the valve's range and quantised to its LSB; a
   non-finite value is never sent: null goes out instead, counted).
4. ``advance(dt)`` lets a simulated backend step its plant by one period with ``u`` held (zero-order
   hold, as a D/A does). Hardware backends do nothing here: real time passes on its own.

Time a backend measures itself (a frame deadline, a heartbeat timeout) comes from the :class:`Clock`
given to ``configure``, never from ``time`` directly: the target gives a :class:`MonotonicClock`, a
test gives a :class:`VirtualClock` it advances, and the same backend code is then deterministic.

Lifecycle (:class:`HALBase`), the way a real I/O card needs it::

    construct --> INACTIVE --activate--> ACTIVE --deactivate--> INACTIVE --close--> CLOSED
                  (configure(clock) while INACTIVE: the clock the backend times itself with)

A new backend starts INACTIVE on a :class:`MonotonicClock`, reading its sensors (the cycle reads in
IDLE too). ``activate`` enables the output stage (a drive enabled, a fieldbus slave put into OP);
``deactivate`` nulls the valve and disables it; ``close`` nulls, deactivates and releases the
interface, once. ``null`` and ``deactivate`` never raise (they are what a fault trip calls, also for
the fault of a bus that is gone); after ``close``, ``read``, ``write``, ``advance``, ``configure``
and ``activate`` raise :class:`HALError`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum
from math import isfinite as _isfinite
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
    or late frame, out of range, stale, not finite); ``fault`` then names why. The safety layer
    decides what a bad reading means for the valve.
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
    """A backend failure the loop must treat as a fault (bus off, interface gone, closed, ...)."""


# --- clocks ---------------------------------------------------------------------------------------


@runtime_checkable
class Clock(Protocol):
    """A source of time in seconds. Only differences matter; it never goes backwards."""

    def now(self) -> float: ...


class MonotonicClock:
    """The machine's monotonic clock (``time.perf_counter``: CLOCK_MONOTONIC on Linux, ns resolution)."""

    __slots__ = ()

    def now(self) -> float:
        return time.perf_counter()

    def __repr__(self) -> str:
        return "MonotonicClock()"


class VirtualClock:
    """A clock its owner moves (:meth:`advance`, :meth:`set`); it stands still otherwise.

    A backend waiting for frames on a virtual clock reaches its deadline only when the owner moves
    the clock past it; what has not arrived by the time the bus goes quiet counts as missing."""

    __slots__ = ("t",)

    def __init__(self, t0: float = 0.0) -> None:
        if not math.isfinite(t0):
            raise ValueError(f"VirtualClock: start time must be finite, got {t0!r}")
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> float:
        """Move the clock on by ``dt`` >= 0 s; return the new time."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"VirtualClock.advance: dt must be a finite time >= 0 s, got {dt!r}")
        self.t += dt
        return self.t

    def set(self, t: float) -> None:
        """Move the clock to ``t`` (s), not backwards."""
        if not (math.isfinite(t) and t >= self.t):
            raise ValueError(f"VirtualClock.set: {t!r} s is not finite or before now ({self.t!r} s)")
        self.t = float(t)

    def __repr__(self) -> str:
        return f"VirtualClock({self.t!r})"


# --- the interface --------------------------------------------------------------------------------


class State(Enum):
    INACTIVE = "inactive"
    ACTIVE = "active"
    CLOSED = "closed"


@runtime_checkable
class HAL(Protocol):
    """Interface every backend implements. See the module docstring for the per-cycle contract
    and the lifecycle; :class:`HALBase` implements the shared part."""

    valve: ChannelSpec
    position: ChannelSpec
    p_load: ChannelSpec
    p_supply: ChannelSpec
    stats: HALStats
    clock: Clock

    def read(self, t: float) -> Reading: ...

    def write(self, u: float, t: float) -> float:
        """Send the valve command; return the value actually written (clamped, or 0.0 if invalid)."""
        ...

    def advance(self, dt: float) -> None: ...

    def null(self) -> None:
        """Drive the valve to null (0 V) now, whatever state the caller is in. Never raises."""
        ...

    def configure(self, clock: Clock) -> None: ...

    def activate(self) -> None: ...

    def deactivate(self) -> None: ...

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


class HALBase:
    """The shared half of every backend (template methods, as python-can's ``BusABC``).

    The public methods keep the rules every backend must follow, so a backend cannot get them wrong:
    a closed backend raises :class:`HALError` from ``read``/``write``/``advance``; a reading with a
    non-finite value is marked not ok; a command goes through :func:`safe_command` and is quantised
    to ``valve.resolution`` before the backend sees it; ``null``/``deactivate`` never raise (a
    failure is counted in ``stats.extra``: ``null_failed``, ``last_error``); ``close`` is idempotent.

    A subclass sets ``valve``, ``position``, ``p_load``, ``p_supply`` (and ``stats`` if it keeps
    more counters) and implements ``_read(t) -> Reading`` and ``_write(u, t) -> float`` (``u``
    already safe; return what went out). The other hooks default to nothing: ``_advance(dt)``,
    ``_null()``, ``_configure(clock)``, ``_activate()`` (raise HALError to refuse), ``_deactivate()``
    (after ``_null``), ``_close()`` (after null and deactivate).
    """

    kind = "backend"  # used in messages: "<kind> backend is closed"

    valve: ChannelSpec
    position: ChannelSpec
    p_load: ChannelSpec
    p_supply: ChannelSpec

    def __init__(self, stats: HALStats | None = None) -> None:
        self.stats = stats if stats is not None else HALStats()
        self.clock: Clock = MonotonicClock()
        self.state = State.INACTIVE
        self._closed = False  # state is CLOSED (a plain bool: checked twice per cycle)

    # --- per cycle -------------------------------------------------------------------------------

    def _closed_error(self, what: str) -> HALError:
        return HALError(f"{self.kind} backend is closed ({what} refused)")

    def read(self, t: float) -> Reading:
        if self._closed:
            raise self._closed_error("read")
        st = self.stats
        st.reads += 1
        r = self._read(t)
        if r.ok:
            if _isfinite(r.position) and _isfinite(r.p_load) and _isfinite(r.p_supply):
                return r
            r.ok = False
            r.fault = "a reading is not finite"
        st.bad_reads += 1
        return r

    def write(self, u: float, t: float) -> float:
        if self._closed:
            raise self._closed_error("write")
        # safe_command and ChannelSpec.clamp written out (called every cycle): the same rule
        spec, st = self.valve, self.stats
        lo, hi = spec.lo, spec.hi
        if not _isfinite(u):
            st.nonfinite_writes += 1
            c = 0.0
        else:
            c = lo if u < lo else hi if u > hi else u
            if c != u:
                st.clamped_writes += 1
        res = spec.resolution
        if res > 0.0:
            c = round(c / res) * res
            c = lo if c < lo else hi if c > hi else c
        st.writes += 1
        return self._write(c, t)

    def advance(self, dt: float) -> None:
        if self._closed:
            raise self._closed_error("advance")
        self._advance(dt)

    def null(self) -> None:
        if self.state is State.CLOSED:
            return  # close nulled the valve; the interface is gone
        try:
            self._null()
        except Exception as exc:  # noqa: BLE001 - null is what a fault trip calls: it must not raise
            self._failed("null_failed", exc)

    def _failed(self, counter: str, exc: BaseException) -> None:
        x = self.stats.extra
        x[counter] = x.get(counter, 0) + 1
        x["last_error"] = f"{type(exc).__name__}: {exc}" if not isinstance(exc, HALError) else str(exc)

    # --- lifecycle -------------------------------------------------------------------------------

    def configure(self, clock: Clock) -> None:
        """Use ``clock`` for every time the backend measures itself. Only while INACTIVE."""
        if self.state is State.CLOSED:
            raise self._closed_error("configure")
        if self.state is State.ACTIVE:
            raise HALError(f"{self.kind} backend: configure while active (deactivate first)")
        if not callable(getattr(clock, "now", None)):
            raise TypeError(f"configure: clock must have a now() method returning seconds, got {clock!r}")
        self._configure(clock)
        self.clock = clock

    def activate(self) -> None:
        """Enable the output stage (on arm). Idempotent. HALError if the backend refuses (valve nulled,
        still INACTIVE) or is closed."""
        if self.state is State.CLOSED:
            raise self._closed_error("activate")
        if self.state is State.ACTIVE:
            return
        try:
            self._activate()
        except BaseException:
            self.null()  # a refused activate leaves the valve at null, the backend INACTIVE
            raise
        self.state = State.ACTIVE

    def deactivate(self) -> None:
        """Valve to null, output stage disabled (on disarm and trip). Never raises; idempotent."""
        if self.state is State.CLOSED:
            return
        was_active = self.state is State.ACTIVE
        self.state = State.INACTIVE
        self.null()
        if was_active:
            try:
                self._deactivate()
            except Exception as exc:  # noqa: BLE001 - called while tripping a fault: must not raise
                self._failed("deactivate_failed", exc)

    def close(self) -> None:
        """Null, deactivate and release the interface (on shutdown). Idempotent, never raises HALError."""
        if self.state is State.CLOSED:
            return
        self.deactivate()
        self.state = State.CLOSED
        self._closed = True
        try:
            self._close()
        except HALError as exc:
            self._failed("close_failed", exc)

    @property
    def closed(self) -> bool:
        return self.state is State.CLOSED

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- hooks -----------------------------------------------------------------------------------

    def _read(self, t: float) -> Reading:
        raise NotImplementedError

    def _write(self, u: float, t: float) -> float:
        raise NotImplementedError

    def _advance(self, dt: float) -> None:
        return None

    def _null(self) -> None:
        return None

    def _configure(self, clock: Clock) -> None:
        return None

    def _activate(self) -> None:
        return None

    def _deactivate(self) -> None:
        return None

    def _close(self) -> None:
        return None
