"""Telemetry columns: one value per 1 kHz sample, in this order, SI units.

The wire format (protocol/messages.py) sends these as a columnar batch; the cycle
(target/cycle.py) produces a row of exactly these values each period.
"""

from __future__ import annotations

TELEMETRY_FIELDS: tuple[str, ...] = (
    "seq",  # sample counter since target start, contiguous
    "t",  # s, target cycle clock
    "state",  # 0 IDLE, 1 ARMED, 2 RUNNING, 3 FAULT (target.cycle.Mode)
    "x_d",  # m, reference position
    "y",  # m, measured position
    "e",  # m, tracking error x_d - y (measured); NaN where the A/D sample was lost or invalid
    "u",  # V, valve command actually written
    "p_L",  # Pa, measured load pressure
    "p_s",  # Pa, measured supply pressure
    "x1_hat",  # m, ESO position estimate (NaN if the controller has no ESO)
    "x2_hat",  # m/s
    "x3_hat",  # m/s^2
    "x4_hat",  # m/s^3, lumped disturbance estimate (Eq. 7)
    "s",  # sliding variable (Eq. 19), m/s^2
    "alpha",  # adaptive super-twisting gain (Eq. 22)
    "y_true",  # m, simulated plant truth (NaN on hardware)
    "v_true",  # m/s
    "a_true",  # m/s^2
    "d_true",  # m/s^3, true lumped disturbance of Eq. 6 (NaN on hardware)
    "gains_version",  # increments at the cycle a gain/controller change took effect
    "lateness_us",  # us, how late this cycle started versus its absolute deadline
    "tet_us",  # us, task execution time of the previous cycle
)

FIELD_INDEX = {name: i for i, name in enumerate(TELEMETRY_FIELDS)}

STATE_NAMES = ("IDLE", "ARMED", "RUNNING", "FAULT")
