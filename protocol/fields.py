"""Telemetry columns: one value per 1 kHz sample, in this order, SI units.

The wire format (protocol/messages.py) sends these as a columnar batch; the cycle
(target/cycle.py) produces a row of these values each period. The contract is
:data:`TELEMETRY_FIELDS` = :data:`BASE_FIELDS` + :data:`SIGNAL_FIELDS` + :data:`TAIL_FIELDS`, always
all present. The signal block is what the built-in controllers declare (their ``SIGNALS``; the
target derives its layout from the registered controllers, target/control/registry.py, and a test
holds it equal to this tuple for the built-ins). A plug-in controller's own signals are extra float
columns of the same batch, named by the controller's declaration (:func:`is_extra_field`).
"""

from __future__ import annotations

import re

BASE_FIELDS: tuple[str, ...] = (
    "seq",  # sample counter since target start, contiguous
    "t",  # s, target cycle clock
    "state",  # 0 IDLE, 1 ARMED, 2 RUNNING, 3 FAULT (target.cycle.Mode)
    "x_d",  # m, reference position
    "y",  # m, measured position
    "e",  # m, tracking error x_d - y (measured); NaN where the A/D sample was lost or invalid
    "u",  # V, valve command actually written
    "p_L",  # Pa, measured load pressure
    "p_s",  # Pa, measured supply pressure
)
SIGNAL_FIELDS: tuple[str, ...] = (  # controller signals, NaN where the active controller has none
    "x1_hat",  # m, ESO position estimate
    "x2_hat",  # m/s
    "x3_hat",  # m/s^2
    "x4_hat",  # m/s^3, lumped disturbance estimate (Eq. 7)
    "s",  # sliding variable (Eq. 19), m/s^2
    "alpha",  # adaptive super-twisting gain (Eq. 22), m^0.5/s^2
)
TAIL_FIELDS: tuple[str, ...] = (
    "y_true",  # m, simulated plant truth (NaN on hardware)
    "v_true",  # m/s
    "a_true",  # m/s^2
    "d_true",  # m/s^3, true lumped disturbance of Eq. 6 (NaN on hardware)
    "gains_version",  # increments at the cycle a gain/controller change took effect
    "lateness_us",  # us, how late this cycle started versus its absolute deadline
    "tet_us",  # us, task execution time of the previous cycle
)
TELEMETRY_FIELDS: tuple[str, ...] = BASE_FIELDS + SIGNAL_FIELDS + TAIL_FIELDS

FIELD_INDEX = {name: i for i, name in enumerate(TELEMETRY_FIELDS)}

STATE_NAMES = ("IDLE", "ARMED", "RUNNING", "FAULT")

_SIGNAL_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")


def is_extra_field(name: object) -> bool:
    """A well-formed name for a plug-in controller's signal column (a float column beyond the
    contract): letters, digits, '_', starting with a letter, not a contract column."""
    return isinstance(name, str) and bool(_SIGNAL_NAME.match(name)) and name not in FIELD_INDEX
