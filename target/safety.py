"""Per-cycle safety checks: safe by default, faults latch (README.md, Architecture, "One cycle, three
clocks"; the trip and the latch are target/cycle.py's).

Each check returns a fault code (a short snake_case string) or None. The cycle trips on the first
fault: valve to null in the same cycle, state FAULT until ``reset``.
"""

from __future__ import annotations

import math

from hsa_rig.drivers.config import RigConfig
from hsa_rig.drivers.hal import Reading

# Fault codes, with the text an operator reads.
FAULTS: dict[str, str] = {
    "nonfinite_sensor": "a sensor value is not finite",
    "stale_sensor": "sensor readings missing or invalid for too many cycles in a row",
    "position_limit": "piston position beyond the safety limit",
    "supply_pressure_low": "supply pressure below the configured minimum",
    "nonfinite_command": "the controller produced a non-finite valve command",
    "overrun": "too many missed deadlines in the overrun window",
    "operator_lost": "the operator (host liveliness token) disappeared while running",
    "estop": "emergency stop commanded",
    "hal_error": "the I/O backend reported an error",
}


class Safety:
    def __init__(self, rig: RigConfig) -> None:
        self.position_limit = rig.limits.position
        self.min_supply = rig.limits.min_supply_pressure
        self.stale_max = int(rig.loop.stale_max)
        self.bad_in_row = 0
        self.last_detail = ""

    def check_reading(self, r: Reading, active: bool) -> str | None:
        """Check one A/D sample. ``active``: the valve is under closed-loop control (ARMED/RUNNING).

        A single invalid reading is tolerated (the controller keeps the last good one); ``stale_max``
        in a row is a fault while the loop is closed. In IDLE (valve at null) they are counted only:
        ``arm`` needs a valid reading anyway, and a latched fault from a bus's first cycles would
        only make the operator reset.
        """
        if not r.ok or not r.finite():
            self.bad_in_row += 1
            if active and self.bad_in_row >= self.stale_max:
                self.last_detail = f"{self.bad_in_row} bad readings in a row ({r.fault or 'non-finite'})"
                return "stale_sensor" if r.finite() or not r.ok else "nonfinite_sensor"
            return None
        self.bad_in_row = 0
        if abs(r.position) > self.position_limit:
            self.last_detail = f"|y| = {abs(r.position) * 1e3:.1f} mm > {self.position_limit * 1e3:.1f} mm"
            return "position_limit"
        if active and r.p_supply < self.min_supply:
            self.last_detail = f"p_s = {r.p_supply / 1e6:.2f} MPa < {self.min_supply / 1e6:.2f} MPa"
            return "supply_pressure_low"
        return None

    @staticmethod
    def check_command(u: float) -> str | None:
        return None if math.isfinite(u) else "nonfinite_command"
