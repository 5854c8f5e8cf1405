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
from typing import Any

# (name, unit, description): one row per column, in wire order. The unit is SI ("" for counters and
# enumerations); the recordings' and the Foxglove bridge's JSON schemas (host/record.py) say both.
_BASE: tuple[tuple[str, str, str], ...] = (
    ("seq", "", "sample counter since the target started, contiguous"),
    ("t", "s", "target cycle clock"),
    ("state", "", "0 IDLE, 1 ARMED, 2 RUNNING, 3 FAULT (target.cycle.Mode)"),
    ("x_d", "m", "reference position"),
    ("y", "m", "measured position"),
    ("e", "m", "tracking error x_d - y (measured); NaN where the A/D sample was lost or invalid"),
    ("u", "V", "valve command actually written"),
    ("p_L", "Pa", "measured load pressure"),
    ("p_s", "Pa", "measured supply pressure"),
)
_SIGNALS: tuple[tuple[str, str, str], ...] = (  # controller signals (units as the built-ins declare
    # them: target/control/smc.py, astsmc.py), NaN where the active controller has none
    ("x1_hat", "m", "ESO position estimate"),
    ("x2_hat", "m/s", "ESO velocity estimate"),
    ("x3_hat", "m/s^2", "ESO acceleration estimate"),
    ("x4_hat", "m/s^3", "ESO estimate of the lumped disturbance (Eq. 7)"),
    ("s", "m/s^2", "sliding variable (Eq. 19)"),
    ("alpha", "m^0.5/s^2", "adaptive super-twisting gain (Eq. 22)"),
)
_TAIL: tuple[tuple[str, str, str], ...] = (
    ("y_true", "m", "simulated plant position (NaN on hardware)"),
    ("v_true", "m/s", "simulated plant velocity (NaN on hardware)"),
    ("a_true", "m/s^2", "simulated plant acceleration (NaN on hardware)"),
    ("d_true", "m/s^3", "true lumped disturbance of Eq. 6 (NaN on hardware)"),
    ("gains_version", "", "increments at the cycle a gain/controller change took effect"),
    ("lateness_us", "us", "how late this cycle started versus its absolute deadline"),
    ("tet_us", "us", "task execution time of the previous cycle"),
)
BASE_FIELDS: tuple[str, ...] = tuple(name for name, _, _ in _BASE)
SIGNAL_FIELDS: tuple[str, ...] = tuple(name for name, _, _ in _SIGNALS)
TAIL_FIELDS: tuple[str, ...] = tuple(name for name, _, _ in _TAIL)
FIELD_UNITS: dict[str, str] = {name: unit for name, unit, _ in (*_BASE, *_SIGNALS, *_TAIL)}
FIELD_DESCRIPTIONS: dict[str, str] = {name: text for name, _, text in (*_BASE, *_SIGNALS, *_TAIL)}
TELEMETRY_FIELDS: tuple[str, ...] = BASE_FIELDS + SIGNAL_FIELDS + TAIL_FIELDS

FIELD_INDEX = {name: i for i, name in enumerate(TELEMETRY_FIELDS)}

STATE_NAMES = ("IDLE", "ARMED", "RUNNING", "FAULT")


def state_name(v: Any) -> str:
    """The name of a telemetry ``state`` value (a number; an unknown one as given)."""
    i = int(v)
    return STATE_NAMES[i] if 0 <= i < len(STATE_NAMES) else str(v)

_SIGNAL_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")


def describe_field(name: str) -> str:
    """One line for a person (a schema's ``description``): what the column is and its unit, e.g.
    ``"measured position [m]"``. KeyError for a name outside the contract."""
    unit = FIELD_UNITS[name]
    return f"{FIELD_DESCRIPTIONS[name]} [{unit}]" if unit else FIELD_DESCRIPTIONS[name]


def is_extra_field(name: object) -> bool:
    """A well-formed name for a plug-in controller's signal column (a float column beyond the
    contract): letters, digits, '_', starting with a letter, not a contract column."""
    return isinstance(name, str) and bool(_SIGNAL_NAME.match(name)) and name not in FIELD_INDEX
