"""Controllers (PID, SMC, ESO + ASTSMC and plug-ins), gain sets and the factory the cycle and the
host use. Controllers are found by name in the registry (target/control/registry.py, entry points
``hsa_rig.controllers``).

Gain sets are TOML files ``configs/gains/<set>.toml`` with one table per controller (``[pid]``,
``[smc]``, ``[astsmc]``), plain numbers in SI (units in each controller's ``GAINS``). A preset name or a
file path is accepted (drivers.config.resolve_preset("gains", ...)).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hsa_rig.drivers.config import CONFIG_DIR, ConfigError, RigConfig, load_toml, resolve_preset
from hsa_rig.target.control.base import Controller, GainError
from hsa_rig.target.control.model import NominalModel
from hsa_rig.target.control.registry import (
    CONTROLLERS,
    UnknownControllerError,
    controller_class,
    controller_names,
    telemetry_layout,
)

# keys a gain file may carry besides the controller tables (free text)
_META_KEYS = {"description", "notes", "rig", "source"}

_BUILTIN = {"PID": "pid", "SMC": "smc", "ASTSMC": "astsmc"}


def __getattr__(attr: str) -> Any:  # PID, SMC, ASTSMC as before, imported only when asked for
    if attr in _BUILTIN:
        return controller_class(_BUILTIN[attr])
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")


def load_gains(name_or_path: str | os.PathLike, controller: str) -> dict[str, float]:
    """The validated, complete gain set of ``controller`` from a gain-set preset name or TOML path.

    Raises GainError naming the gain and the file (unknown, missing, non-number, non-finite, out of
    range), UnknownControllerError (a ConfigError) for an unknown controller, ConfigError for a
    missing or unreadable file. Tables are named like the registered controllers.
    """
    cls = controller_class(controller)
    path = resolve_preset("gains", name_or_path)
    raw = load_toml(path)
    for key, val in raw.items():
        if key in CONTROLLERS:
            if not isinstance(val, dict):
                raise GainError(f"{path}: [{key}] must be a table of gains")
        elif key not in _META_KEYS:
            raise GainError(f"{path}: unknown key or table {key!r} (tables: {', '.join(CONTROLLERS)}; "
                            f"free text: {', '.join(sorted(_META_KEYS))})")
    if controller not in raw:
        has = ", ".join(k for k in raw if k in CONTROLLERS) or "none"
        raise GainError(f"{path}: no [{controller}] table (has: {has})")
    try:
        return cls.validate_gains(raw[controller], partial=False)
    except GainError as exc:
        raise GainError(f"{path}: [{controller}] {exc}") from None


def default_gains_for(rig_name: str) -> str | None:
    """The gain set named like the rig (``configs/gains/<rig>.toml``) if there is one, else None."""
    cand = CONFIG_DIR / "gains" / f"{rig_name}.toml"
    return rig_name if cand.is_file() else None


def make_controller(name: str, rig: RigConfig, gains: Mapping[str, float] | str | os.PathLike | None = None,
                    dt: float | None = None) -> Controller:
    """Build controller ``name`` for ``rig``: nominal model from rig.plant, u_max from rig.valve,
    dt from rig.loop unless given. ``gains``: a mapping (complete set), a gain-set name/path, or None
    for the set named like the rig (ConfigError if there is none). An unknown name is
    UnknownControllerError (a ConfigError) listing the registered names."""
    cls = controller_class(name)
    if gains is None:
        preset = default_gains_for(rig.name)
        if preset is None:
            raise ConfigError(f"gains: no gain set named like rig {rig.name!r} in {CONFIG_DIR / 'gains'}; "
                              f"pass one")
        gains = load_gains(preset, name)
    elif isinstance(gains, str | Path | os.PathLike):
        gains = load_gains(gains, name)
    return cls.from_rig(rig, gains, rig.dt if dt is None else float(dt))


__all__ = ["CONTROLLERS", "Controller", "GainError", "NominalModel", "UnknownControllerError",
           "controller_class", "controller_names", "default_gains_for", "load_gains", "make_controller",
           "telemetry_layout"]
