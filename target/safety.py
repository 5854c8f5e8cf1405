"""Per-cycle supervision: sensor checks and the limit/error detectors of a servo-hydraulic test
controller (the trip, the latch and the actions are target/cycle.py's).

Two kinds of checks:

- :meth:`Safety.check_reading`: the reading itself (stale, non-finite) and the supply pressure; a
  fault code or None. These always interlock (valve to null, FAULT latched until ``reset``).
- :meth:`Safety.detect_reading`, :meth:`Safety.detect_error`, :meth:`Safety.detect_command`: the
  detectors of drivers/config.py ``LimitParams`` (position, velocity, load pressure, tracking error,
  valve saturation, valve oscillation while holding still). Each returns the detectors that *fire*
  this cycle: a detector fires on the cycle its condition becomes true and not again until the
  condition has stayed clear for ``REARM_S`` (one action per excursion; an oscillation through a
  limit is one excursion). What a firing does (indicate, hold, stop, interlock) is the rig config's
  ``<detector>_action``, applied by the cycle in the same cycle.

The velocity is the backward difference of the measured position over ``VEL_CYCLES`` cycles (on the
bench rig's 2 um rms position noise: ~0.6 mm/s rms of estimate noise, 2.5 ms of lag).
"""

from __future__ import annotations

import math

from hsa_rig.drivers.config import DETECTORS, RigConfig
from hsa_rig.drivers.hal import Reading

# Fault codes, with the text an operator reads.
FAULTS: dict[str, str] = {
    "nonfinite_sensor": "a sensor value is not finite",
    "stale_sensor": "sensor readings missing or invalid for too many cycles in a row",
    "position_limit": "piston position beyond the safety limit",
    "velocity_limit": "piston velocity beyond the safety limit",
    "load_pressure_limit": "load pressure beyond the safety limit",
    "tracking_error": "|x_d - y| beyond the error limit (the loop lost the reference)",
    "valve_saturation": "valve command at its limit for too long (an unstable or overloaded loop)",
    "hold_oscillation": "valve command oscillating while the rig holds still (an unstable loop)",
    "supply_pressure_low": "supply pressure below the configured minimum",
    "nonfinite_command": "the controller produced a non-finite valve command",
    "overrun": "too many missed deadlines in the overrun window",
    "operator_lost": "the operator (host liveliness token) disappeared while running",
    "estop": "emergency stop commanded",
    "hal_error": "the I/O backend reported an error",
}

# detector -> the fault code its interlock latches
DETECTOR_FAULTS: dict[str, str] = {
    "position": "position_limit", "velocity": "velocity_limit", "load_pressure": "load_pressure_limit",
    "error": "tracking_error", "saturation": "valve_saturation", "oscillation": "hold_oscillation",
}
VEL_CYCLES = 5  # backward difference of y over this many cycles
SAT_FRACTION = 0.98  # |u| at or beyond this fraction of u_max counts as saturated
OSC_WINDOW_S = 0.2  # s: window of the oscillation monitor's rms
REARM_S = 0.5  # s a detector's condition must stay clear before it can fire again
POSITION_MARGIN = 2e-3  # m: a homing move from beyond the limit may be this much further out


class Safety:
    def __init__(self, rig: RigConfig) -> None:
        lim = rig.limits
        self.limits = lim
        self.position_limit = lim.position
        self.velocity_limit = lim.velocity
        self.load_pressure_limit = lim.load_pressure
        self.error_limit = lim.error
        self.min_supply = lim.min_supply_pressure
        self.u_sat = SAT_FRACTION * rig.valve.u_max
        self.sat_cycles = max(1, round(lim.saturation_time / rig.dt))
        self.osc_ms = lim.oscillation * lim.oscillation  # V^2: mean square of u at rest that fires
        self._u2 = [0.0] * max(1, round(OSC_WINDOW_S / rig.dt))
        self._u2i = 0
        self._u2n = 0
        self._u2sum = 0.0
        self.stale_max = int(rig.loop.stale_max)
        self.dt = rig.dt
        self.actions = {d: lim.action(d) for d in DETECTORS}
        self.bad_in_row = 0
        self.last_detail = ""
        self.sat_count = 0
        self.allowance = lim.position  # the position detector's bound (wider during a homing move)
        self.velocity = math.nan  # the last estimate, m/s
        self._yb = [math.nan] * (VEL_CYCLES + 1)
        self._yi = 0
        self._on: set[str] = set()  # detectors that fired and have not re-armed yet
        self._clear: dict[str, int] = {}  # cycles each has been clear since
        self.rearm_cycles = max(1, round(REARM_S / rig.dt))

    # --- sensor checks (always interlock) --------------------------------------------------------

    def check_reading(self, r: Reading, active: bool, valid: bool | None = None) -> str | None:
        """Check one A/D sample. ``active``: the valve is under closed-loop control (ARMED/RUNNING).
        ``valid``: ``r.ok and r.finite()`` when the caller has it already (the cycle does).

        A single invalid reading is tolerated (the controller keeps the last good one); ``stale_max``
        in a row is a fault while the loop is closed. In IDLE (valve at null) they are counted only:
        ``arm`` needs a valid reading anyway, and a latched fault from a bus's first cycles would
        only make the operator reset.
        """
        if valid is None:
            valid = r.ok and r.finite()
        if not valid:
            self.bad_in_row += 1
            self._push(math.nan)
            if active and self.bad_in_row >= self.stale_max:
                self.last_detail = f"{self.bad_in_row} bad readings in a row ({r.fault or 'non-finite'})"
                return "stale_sensor" if r.finite() or not r.ok else "nonfinite_sensor"
            return None
        self.bad_in_row = 0
        self._push(r.position)
        if active and r.p_supply < self.min_supply:
            self.last_detail = f"p_s = {r.p_supply / 1e6:.2f} MPa < {self.min_supply / 1e6:.2f} MPa"
            return "supply_pressure_low"
        return None

    def _push(self, y: float) -> None:
        b, i = self._yb, self._yi
        b[i] = y
        old = b[(i + 1) % len(b)]  # the value VEL_CYCLES cycles ago
        self._yi = (i + 1) % len(b)
        self.velocity = (y - old) / (VEL_CYCLES * self.dt)  # NaN while any of the two is missing

    # --- detectors ---------------------------------------------------------------------------------

    def _fires(self, name: str, on: bool) -> bool:
        """True on a rising edge; re-arm only once the condition has been clear for REARM_S (an
        oscillation through a limit is one excursion, not an event per period). The caller formats
        the detail only when it fires (an f-string per detector per cycle was a third of this
        module's cost). With ``on`` false and no detector latched (``_on`` empty, the usual cycle) it
        does nothing: the detectors skip the call then."""
        if on:
            self._clear[name] = 0
            if name not in self._on:
                self._on.add(name)
                return True
        elif name in self._on:
            n = self._clear.get(name, 0) + 1
            self._clear[name] = n
            if n >= self.rearm_cycles:
                self._on.discard(name)
        return False

    def detect_reading(self, r: Reading, valid: bool | None = None) -> list[tuple[str, str]]:
        """Position, velocity and load-pressure detectors on a valid reading: ``(detector, detail)``
        for each that fires this cycle. ``valid``: as :meth:`check_reading`."""
        out: list[tuple[str, str]] = []
        if not (r.ok and r.finite() if valid is None else valid):
            return out
        ay = abs(r.position)
        if self.allowance > self.position_limit:  # homing from beyond the limit: the bound follows it in
            self.allowance = max(self.position_limit, min(self.allowance, ay + POSITION_MARGIN))
        bound = self.allowance
        latched = self._on
        hit = ay > bound
        if (hit or latched) and self._fires("position", hit):
            out.append(("position", f"|y| = {ay * 1e3:.1f} mm > {bound * 1e3:.1f} mm"))
        v = self.velocity
        hit = v == v and abs(v) > self.velocity_limit
        if (hit or latched) and self._fires("velocity", hit):
            out.append(("velocity", f"|v| = {abs(v):.3f} m/s > {self.velocity_limit:.3f} m/s"))
        ap = abs(r.p_load)
        hit = ap > self.load_pressure_limit
        if (hit or latched) and self._fires("load_pressure", hit):
            out.append(("load_pressure",
                        f"|p_L| = {ap / 1e6:.2f} MPa > {self.load_pressure_limit / 1e6:.2f} MPa"))
        return out

    def detect_error(self, e: float) -> list[tuple[str, str]]:
        """The error detector on this cycle's |x_d - y| (NaN, a lost sample: no decision)."""
        out: list[tuple[str, str]] = []
        hit = abs(e) > self.error_limit
        if e == e and (hit or self._on) and self._fires("error", hit):
            out.append(("error", f"|x_d - y| = {abs(e) * 1e3:.2f} mm > {self.error_limit * 1e3:.2f} mm"))
        return out

    def detect_command(self, u: float, at_rest: bool = False) -> list[tuple[str, str]]:
        """The saturation monitor on this cycle's valve command: a leaky count (+1 saturated, -1
        otherwise) reaching ``saturation_time`` fires. ``at_rest`` (ARMED, the reference still): the
        oscillation monitor, the rms of u over the last OSC_WINDOW_S beyond ``limits.oscillation``."""
        out: list[tuple[str, str]] = []
        if at_rest:
            b, i = self._u2, self._u2i
            q = u * u
            self._u2sum += q - b[i]
            b[i] = q
            self._u2i = (i + 1) % len(b)
            if self._u2n < len(b):
                self._u2n += 1
            full = self._u2n == len(b)
            ms = self._u2sum / len(b)
            hit = full and ms > self.osc_ms
            if (hit or self._on) and self._fires("oscillation", hit):
                out.append(("oscillation", f"u rms {math.sqrt(max(ms, 0.0)):.2f} V over "
                                           f"{len(b) * self.dt:.2f} s holding still > "
                                           f"{math.sqrt(self.osc_ms):.2f} V"))
        elif self._u2n:
            self._u2n, self._u2sum, self._u2i = 0, 0.0, 0
            self._u2[:] = [0.0] * len(self._u2)
        if abs(u) >= self.u_sat:
            self.sat_count = min(self.sat_count + 1, self.sat_cycles)
        elif self.sat_count > 0:
            self.sat_count -= 1
        hit = self.sat_count >= self.sat_cycles
        if (hit or self._on) and self._fires("saturation", hit):
            out.append(("saturation",
                        f"|u| >= {self.u_sat:.2f} V for a net {self.sat_cycles * self.dt:.3f} s"))
        return out

    def clear_active(self) -> None:
        """Forget the loop's own detectors (error, saturation) when the loop opens or closes."""
        self.sat_count = 0
        self._u2n, self._u2sum, self._u2i = 0, 0.0, 0
        self._u2[:] = [0.0] * len(self._u2)
        for d in ("error", "saturation", "oscillation"):
            self._on.discard(d)

    def allow_homing(self, y: float) -> None:
        """A move under closed loop starts at ``y``: beyond the limit, the position detector's bound
        starts just outside |y| and follows the piston in (never out)."""
        self.allowance = max(self.position_limit, abs(y) + POSITION_MARGIN)

    def end_homing(self) -> None:
        self.allowance = self.position_limit

    @staticmethod
    def check_command(u: float) -> str | None:
        return None if math.isfinite(u) else "nonfinite_command"
