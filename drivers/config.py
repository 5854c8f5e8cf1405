"""Rig configuration: TOML files in SI units, presets by name, strict validation.

A value is either a plain number in the SI unit of its key, or a string ``"<number> <unit>"`` in a
unit of the same dimension (``"21 MPa"``, ``"60 mm"``, ``"300 kg"``). A wrong dimension, a missing
key, an unknown key, a non-finite or out-of-range value is refused with :class:`ConfigError` naming
the file and the key, and nothing is loaded.

A bare number for a dimensional key is read in SI and must lie inside the key's physical range
(:attr:`Spec.phys`, e.g. ``plant.supply_pressure`` 1 bar .. 1000 bar): ``supply_pressure = 28`` (28 Pa,
meant as MPa) is refused, saying it was read in Pa and which range applies; a value written with
its unit (``"28 MPa"``) states the intent and is held only to the key's bounds.

Presets: ``resolve_preset("rig", "bench")`` finds ``configs/rig/bench.toml``; any argument that is an
existing file path (or ends in ``.toml``/``.csv``) is taken as a path instead.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

# The presets are package data (hsa_rig.configs), installed as plain files by an editable and a
# wheel install alike; HSA_CONFIG_DIR points at another tree of the same layout.
CONFIG_DIR = Path(os.environ.get("HSA_CONFIG_DIR") or str(resources.files("hsa_rig.configs")))


class ConfigError(ValueError):
    """A configuration value was refused. The message names the file and the key."""


# --- units ---------------------------------------------------------------------------------------

# dimension -> {unit: factor to SI}
UNITS: dict[str, dict[str, float]] = {
    "mass": {"kg": 1.0, "g": 1e-3, "t": 1e3},
    "length": {"m": 1.0, "mm": 1e-3, "um": 1e-6, "cm": 1e-2},
    "area": {"m^2": 1.0, "m2": 1.0, "mm^2": 1e-6, "mm2": 1e-6, "cm^2": 1e-4, "cm2": 1e-4},
    "volume": {"m^3": 1.0, "m3": 1.0, "L": 1e-3, "l": 1e-3, "cm^3": 1e-6, "cm3": 1e-6},
    "pressure": {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5, "GPa": 1e9},
    "density": {"kg/m^3": 1.0, "kg/m3": 1.0},
    "damping": {"N*s/m": 1.0, "N s/m": 1.0, "Ns/m": 1.0},
    "force": {"N": 1.0, "kN": 1e3},
    "leakage": {"m^3/(s*Pa)": 1.0, "L/(min*bar)": 1e-3 / 60.0 / 1e5},
    # Eq. 3 flow gain: Q [m^3/s] = k_t u [V] sqrt(dp [Pa])
    "flow_gain": {"m^3/(s*V*Pa^0.5)": 1.0},
    "voltage": {"V": 1.0, "mV": 1e-3},
    "frequency": {"Hz": 1.0, "kHz": 1e3},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6},
    "velocity": {"m/s": 1.0, "mm/s": 1e-3},
    "flow": {"m^3/s": 1.0, "L/min": 1e-3 / 60.0},
    "ratio": {"": 1.0},
    "count": {"": 1.0},
    "rate": {"1/s": 1.0},
}

_QTY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(\S*)\s*$")


def parse_quantity(value: Any, dimension: str, where: str) -> float:
    """Return ``value`` in SI. ``where`` is ``file: section.key`` for the error message."""
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected a number ({dimension}), got a boolean")
    if isinstance(value, int | float):
        x = float(value)
    elif isinstance(value, str):
        m = _QTY.match(value)
        if not m:
            raise ConfigError(f"{where}: cannot read {value!r} as '<number> <unit>'")
        unit = m.group(2)
        table = UNITS[dimension]
        if unit not in table:
            known = ", ".join(u for u in table if u) or "none (a plain number)"
            raise ConfigError(f"{where}: unit {unit!r} is not a {dimension} unit (use one of: {known})")
        x = float(m.group(1)) * table[unit]
    else:
        raise ConfigError(f"{where}: expected a number ({dimension}), got {type(value).__name__}")
    if not math.isfinite(x):
        raise ConfigError(f"{where}: value must be finite, got {value!r}")
    return x


def _check_bare(value: Any, x: float, spec: Spec, where: str) -> None:
    """Refuse a bare number outside the key's physical range (it was read in SI; the writer most
    likely meant another unit), naming the SI unit it was read in and the range."""
    if spec.phys is None or isinstance(value, str) or UNITS[spec.dimension].get("") is not None:
        return
    lo, hi = spec.phys
    if lo <= x <= hi:
        return
    unit = si_unit(spec.dimension)
    table = UNITS[spec.dimension]
    fits = [u for u, f in table.items() if u != unit and lo <= float(value) * f <= hi]
    hint = f'e.g. "{value!r} {fits[0]}"' if fits else f"units: {', '.join(table)}"
    raise ConfigError(f"{where} = {value!r}: a bare number is read in SI, {x:g} {unit}, outside the "
                      f"physical range of this key [{lo:g}, {hi:g}] {unit}; write the unit ({hint})")


@dataclass(frozen=True)
class Spec:
    """Schema of one key: dimension, bounds (inclusive), default (None = required)."""

    dimension: str
    lo: float = -math.inf
    hi: float = math.inf
    default: float | None = None
    positive: bool = False  # strictly > 0
    doc: str = ""
    phys: tuple[float, float] | None = None  # SI range a bare number must be in (None: not checked)


def si_unit(dimension: str) -> str:
    """The SI unit of a dimension as written in a config (the unit of factor 1)."""
    return next((u for u, f in UNITS[dimension].items() if f == 1.0), "")


def _load_section(raw: dict, schema: dict[str, Spec], where: str) -> dict[str, float]:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a table")
    unknown = sorted(set(raw) - set(schema))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(schema))})")
    out: dict[str, float] = {}
    for key, spec in schema.items():
        w = f"{where}.{key}"
        if key not in raw:
            if spec.default is None:
                raise ConfigError(f"{w}: missing required key ({spec.dimension})")
            out[key] = float(spec.default)
            continue
        x = parse_quantity(raw[key], spec.dimension, w)
        if spec.positive and not x > 0:
            raise ConfigError(f"{w}: must be > 0, got {x:g}")
        if not (spec.lo <= x <= spec.hi):
            raise ConfigError(f"{w}: {x:g} is outside [{spec.lo:g}, {spec.hi:g}]")
        if spec.dimension == "count" and x != int(x):
            raise ConfigError(f"{w}: must be a whole number, got {x:g}")
        _check_bare(raw[key], x, spec, w)
        out[key] = x
    return out


# --- rig schema ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlantParams:
    """Nominal plant parameters, paper Eqs. 1-3 and Table 1, SI. What the controllers know."""

    mass: float  # m, kg
    piston_area: float  # A, m^2
    total_volume: float  # V_t, m^3
    bulk_modulus: float  # beta_e, Pa
    viscous_friction: float  # B, N s/m
    leakage: float  # C_t, m^3/(s Pa)
    flow_gain: float  # k_t of Eq. 3, m^3/(s V sqrt(Pa))
    supply_pressure: float  # P_s, Pa (not in Table 1)
    fluid_density: float  # rho, kg/m^3 (Table 1; enters only through k_t, see rig files)
    half_stroke: float  # piston travel either side of centre, m


PLANT_SCHEMA = {
    "mass": Spec("mass", phys=(0.01, 100000.0), positive=True),
    "piston_area": Spec("area", phys=(1e-06, 1.0), positive=True),
    "total_volume": Spec("volume", phys=(1e-08, 1.0), positive=True),
    "bulk_modulus": Spec("pressure", phys=(10000000.0, 10000000000.0), positive=True),
    "viscous_friction": Spec("damping", phys=(0.0, 10000000.0), lo=0.0),
    "leakage": Spec("leakage", phys=(0.0, 1e-08), lo=0.0),
    "flow_gain": Spec("flow_gain", phys=(1e-12, 0.001), positive=True),
    "supply_pressure": Spec("pressure", phys=(100000.0, 100000000.0), positive=True),
    "fluid_density": Spec("density", phys=(500.0, 2000.0), positive=True),
    "half_stroke": Spec("length", phys=(0.001, 5.0), positive=True),
}


@dataclass(frozen=True)
class ValveParams:
    """Servo valve and its D/A: command range and (simulated) spool dynamics."""

    u_max: float  # V, D/A range is [-u_max, u_max]
    resolution: float  # V per LSB of the D/A
    spool_bandwidth_hz: float  # 0 = ideal valve (Eq. 3 as printed)
    spool_damping: float
    command_delay: float  # s from the cycle's A/D sample to the D/A applying its command (sim backend)


VALVE_SCHEMA = {
    "u_max": Spec("voltage", phys=(0.1, 100.0), positive=True),
    "resolution": Spec("voltage", phys=(0.0, 1.0), lo=0.0, default=0.0),
    "spool_bandwidth_hz": Spec("frequency", phys=(0.0, 100000.0), lo=0.0, default=0.0),
    "spool_damping": Spec("ratio", positive=True, default=0.7),
    "command_delay": Spec("time", phys=(0.0, 1.0), lo=0.0, default=0.0),
}


@dataclass(frozen=True)
class SensorParams:
    """A/D channels: range, resolution (quantisation), white noise (rms), transport delay."""

    position_range: float  # m, symmetric
    position_resolution: float  # m
    position_noise: float  # m rms
    pressure_range: float  # Pa, symmetric for p_L, [0, range] for p_s
    pressure_resolution: float  # Pa
    pressure_noise: float  # Pa rms
    delay_cycles: float  # whole cycles of transport delay


SENSOR_SCHEMA = {
    "position_range": Spec("length", phys=(0.001, 10.0), positive=True),
    "position_resolution": Spec("length", phys=(0.0, 0.01), lo=0.0, default=0.0),
    "position_noise": Spec("length", phys=(0.0, 0.01), lo=0.0, default=0.0),
    "pressure_range": Spec("pressure", phys=(100000.0, 1000000000.0), positive=True),
    "pressure_resolution": Spec("pressure", phys=(0.0, 10000000.0), lo=0.0, default=0.0),
    "pressure_noise": Spec("pressure", phys=(0.0, 10000000.0), lo=0.0, default=0.0),
    "delay_cycles": Spec("count", lo=0, hi=100, default=0),
}


@dataclass(frozen=True)
class SimParams:
    """The simulated plant's truth where it departs from the nominal model (the paper's "nonlinear
    features and modeling uncertainties"): unmodelled friction, external load f(t), flow disturbance
    q(t), parameter mismatch and drift. Zero everywhere gives the nominal Eqs. 1-3 exactly."""

    coulomb_friction: float  # N
    stribeck_friction: float  # N, extra breakaway force above Coulomb
    stribeck_velocity: float  # m/s
    load_force: float  # N, constant part of f(t)
    load_force_amplitude: float  # N
    load_force_frequency: float  # Hz
    flow_disturbance: float  # m^3/s, constant part of q(t)
    flow_disturbance_amplitude: float  # m^3/s
    flow_disturbance_frequency: float  # Hz
    mass_factor: float  # true/nominal
    bulk_modulus_factor: float
    flow_gain_factor: float
    viscous_factor: float
    leakage_factor: float
    bulk_modulus_drift: float  # relative amplitude of a slow sinusoidal drift of beta_e
    bulk_modulus_drift_period: float  # s


SIM_SCHEMA = {
    "coulomb_friction": Spec("force", phys=(0.0, 10000000.0), lo=0.0, default=0.0),
    "stribeck_friction": Spec("force", phys=(0.0, 10000000.0), lo=0.0, default=0.0),
    "stribeck_velocity": Spec("velocity", phys=(1e-06, 10.0), positive=True, default=0.01),
    "load_force": Spec("force", phys=(-100000000.0, 100000000.0), default=0.0),
    "load_force_amplitude": Spec("force", phys=(0.0, 100000000.0), lo=0.0, default=0.0),
    "load_force_frequency": Spec("frequency", phys=(0.0, 10000.0), lo=0.0, default=0.0),
    "flow_disturbance": Spec("flow", phys=(-1.0, 1.0), default=0.0),
    "flow_disturbance_amplitude": Spec("flow", phys=(0.0, 1.0), lo=0.0, default=0.0),
    "flow_disturbance_frequency": Spec("frequency", phys=(0.0, 10000.0), lo=0.0, default=0.0),
    "mass_factor": Spec("ratio", positive=True, default=1.0),
    "bulk_modulus_factor": Spec("ratio", positive=True, default=1.0),
    "flow_gain_factor": Spec("ratio", positive=True, default=1.0),
    "viscous_factor": Spec("ratio", lo=0.0, default=1.0),
    "leakage_factor": Spec("ratio", lo=0.0, default=1.0),
    "bulk_modulus_drift": Spec("ratio", lo=0.0, hi=0.9, default=0.0),
    "bulk_modulus_drift_period": Spec("time", phys=(0.001, 100000.0), positive=True, default=10.0),
}


# What a detector does when it fires (target/safety.py, target/cycle.py), as a servo-hydraulic test
# controller offers it: "indicate" = an event only; "hold" = ARMED, holding the position measured
# then; "stop" = a running trajectory lands smoothly (target/cycle.py Landing), then ARMED;
# "interlock" = valve to null, FAULT latched until reset.
DETECTOR_ACTIONS = ("indicate", "hold", "stop", "interlock")
DETECTORS = ("position", "velocity", "load_pressure", "error", "saturation", "oscillation")


@dataclass(frozen=True)
class LimitParams:
    """Safety limits checked every cycle (target/safety.py) and by the feasibility check.

    Detectors and their defaults (each acts in the cycle whose reading crosses it):

    - ``position``: |y| beyond it (required; inside the end stops);
    - ``velocity``: |dy/dt| (backward difference of the position over 5 cycles) beyond it,
      default 1 m/s;
    - ``load_pressure``: |p_L| beyond it, default 0.95 of ``plant.supply_pressure``;
    - ``error``: |x_d - y| beyond it while ARMED or RUNNING, default 5 mm;
    - ``saturation``: the valve command at +-u_max (within 2 %) for ``saturation_time`` net (a leaky
      count: +1 per saturated cycle, -1 per other cycle), default 0.1 s: the bang-bang of a
      destabilising gain set;
    - ``oscillation``: while ARMED with the reference still, the rms of the valve command over 0.2 s
      beyond it, default 3 V (a healthy hold needs well under 1 V: 0.02-0.16 V for the bench's SMC and
      ASTSMC, 0.7-0.9 V for its limit-cycling PID): a destabilising gain set that stays inside the
      error bound and off the valve's limits.

    ``<detector>_action`` says what each does (DETECTOR_ACTIONS); every default is ``interlock``. In IDLE
    (valve at null) no detector acts: a crossing is an ``info`` event, once per excursion.
    ``jog_speed`` bounds the ``jog``/``home`` move (default 20 mm/s).
    """

    position: float  # m, |y| beyond this trips a fault (inside the end stops)
    load_pressure_fraction: float  # |p_L| / p_s the feasibility check allows
    valve_fraction: float  # fraction of valve capacity the feasibility check allows
    min_supply_pressure: float  # Pa, below this the rig faults (pump off / lost)
    velocity: float = 1.0  # m/s
    load_pressure: float = math.inf  # Pa (rig_from_dict: default 0.95 plant.supply_pressure)
    error: float = 5e-3  # m
    saturation_time: float = 0.1  # s
    oscillation: float = 3.0  # V rms
    jog_speed: float = 0.02  # m/s
    position_action: str = "interlock"
    velocity_action: str = "interlock"
    load_pressure_action: str = "interlock"
    error_action: str = "interlock"
    saturation_action: str = "interlock"
    oscillation_action: str = "interlock"

    def action(self, detector: str) -> str:
        return getattr(self, f"{detector}_action")


LIMIT_SCHEMA = {
    "position": Spec("length", phys=(0.0001, 5.0), positive=True),
    "load_pressure_fraction": Spec("ratio", positive=True, hi=1.0, default=0.9),
    "valve_fraction": Spec("ratio", positive=True, hi=1.0, default=0.9),
    "min_supply_pressure": Spec("pressure", phys=(0.0, 100000000.0), lo=0.0, default=0.0),
    "velocity": Spec("velocity", phys=(0.0001, 100.0), positive=True, hi=100.0, default=1.0),
    "load_pressure": Spec("pressure", phys=(10000.0, 1000000000.0), positive=True, default=math.inf),
    "error": Spec("length", phys=(1e-06, 1.0), positive=True, default=5e-3),
    "saturation_time": Spec("time", phys=(0.001, 10.0), positive=True, hi=10.0, default=0.1),
    "jog_speed": Spec("velocity", phys=(1e-05, 1.0), positive=True, hi=1.0, default=0.02),
    "oscillation": Spec("voltage", phys=(0.001, 100.0), positive=True, default=3.0),
}
LOAD_PRESSURE_DEFAULT = 0.95  # of plant.supply_pressure


def _load_actions(raw: Any, where: str) -> tuple[dict, dict[str, str]]:
    """Split the ``<detector>_action`` keys (strings) off a [limits] table and check them."""
    if not isinstance(raw, dict):
        return raw, {}
    rest, acts = {}, {}
    for k, v in raw.items():
        if k.endswith("_action"):
            det = k[: -len("_action")]
            if det not in DETECTORS:
                raise ConfigError(f"{where}.{k}: unknown detector {det!r} "
                                  f"(detectors: {', '.join(DETECTORS)})")
            if v not in DETECTOR_ACTIONS:
                raise ConfigError(f"{where}.{k}: {v!r} is not an action "
                                  f"(one of: {', '.join(DETECTOR_ACTIONS)})")
            acts[k] = v
        else:
            rest[k] = v
    return rest, acts


@dataclass(frozen=True)
class LoopParams:
    rate_hz: float
    overrun_window: float  # cycles
    overrun_max: float  # missed deadlines inside the window that trip a fault
    stale_max: float  # consecutive bad sensor readings that trip a fault


LOOP_SCHEMA = {
    "rate_hz": Spec("frequency", phys=(10.0, 20000.0), lo=10.0, hi=20000.0, default=1000.0),
    "overrun_window": Spec("count", lo=1, default=1000),
    "overrun_max": Spec("count", lo=1, default=50),
    "stale_max": Spec("count", lo=1, default=5),
}


@dataclass(frozen=True)
class RigConfig:
    name: str
    description: str
    plant: PlantParams
    valve: ValveParams
    sensors: SensorParams
    sim: SimParams
    limits: LimitParams
    loop: LoopParams
    source: str = ""
    extra: dict = field(default_factory=dict)  # sections owned by other modules (e.g. [can])

    @property
    def dt(self) -> float:
        return 1.0 / self.loop.rate_hz


_SECTIONS: dict[str, tuple[type, dict[str, Spec], bool]] = {
    "plant": (PlantParams, PLANT_SCHEMA, True),
    "valve": (ValveParams, VALVE_SCHEMA, True),
    "sensors": (SensorParams, SENSOR_SCHEMA, True),
    "sim": (SimParams, SIM_SCHEMA, False),
    "limits": (LimitParams, LIMIT_SCHEMA, True),
    "loop": (LoopParams, LOOP_SCHEMA, False),
}
_FREE_SECTIONS = {"rig", "notes"}


def rig_from_dict(raw: dict, source: str = "<dict>") -> RigConfig:
    """Check and build a RigConfig. Sections named like a registered backend (``[can]``) are kept
    in ``extra`` for that backend to validate when it is built (drivers/registry.py)."""
    from hsa_rig.drivers.registry import backend_sections

    owned = set(backend_sections()) - set(_SECTIONS)
    unknown = sorted(set(raw) - set(_SECTIONS) - _FREE_SECTIONS - owned)
    if unknown:
        raise ConfigError(f"{source}: [{unknown[0]}]: unknown section (sections: "
                          f"{', '.join([*_SECTIONS, *sorted(_FREE_SECTIONS)])}; backends' own: "
                          f"{', '.join(sorted(owned)) or 'none'})")
    parts: dict[str, Any] = {}
    for sec, (cls, schema, required) in _SECTIONS.items():
        if sec not in raw and required:
            raise ConfigError(f"{source}: [{sec}]: missing section")
        table, acts = _load_actions(raw.get(sec, {}), f"{source}: {sec}") if sec == "limits" \
            else (raw.get(sec, {}), {})
        vals = _load_section(table, schema, f"{source}: {sec}")
        if sec == "limits" and "load_pressure" not in table:
            vals["load_pressure"] = LOAD_PRESSURE_DEFAULT * parts["plant"].supply_pressure
        parts[sec] = cls(**{f.name: vals[f.name] for f in fields(cls) if f.name in vals}, **acts)
    meta = raw.get("rig", {})
    p: PlantParams = parts["plant"]
    lim: LimitParams = parts["limits"]
    if lim.position >= p.half_stroke:
        raise ConfigError(f"{source}: limits.position: {lim.position:g} m must be inside plant.half_stroke "
                          f"{p.half_stroke:g} m")
    delay, period = parts["valve"].command_delay, 1.0 / parts["loop"].rate_hz
    if delay >= period:
        raise ConfigError(f"{source}: valve.command_delay: {delay:g} s must be shorter than one period "
                          f"({period:g} s)")
    return RigConfig(
        name=str(meta.get("name", Path(source).stem)),
        description=str(meta.get("description", "")),
        source=source,
        extra={k: raw[k] for k in sorted(owned | {"notes"}) if k in raw},
        **parts,
    )


def names_a_file(s: str) -> bool:
    """Whether a preset-or-file value names a file: a file suffix or a path separator."""
    # a name like "exp-40mm-7.5hz" has a dot but is a preset: only a file suffix or a slash means a path
    return Path(s).suffix.lower() in (".toml", ".csv", ".json") or os.sep in s


def reference_name(name_or_path: str | os.PathLike) -> str:
    """The name a run's rows carry for a preset-or-path argument: a preset name as given, a file's
    stem (the same rule as :func:`resolve_preset`)."""
    s = str(name_or_path)
    return Path(s).stem if Path(s).is_file() or names_a_file(s) else s


def resolve_preset(kind: str, name_or_path: str | os.PathLike, suffix: str = ".toml") -> Path:
    """Map a preset name (``configs/<kind>/<name><suffix>``) or a file path to an existing path."""
    s = str(name_or_path)
    p = Path(s)
    if p.is_file():
        return p
    if names_a_file(s):
        raise ConfigError(f"{kind}: file not found: {s}")
    cand = CONFIG_DIR / kind / f"{s}{suffix}"
    if cand.is_file():
        return cand
    names = sorted(x.stem for x in (CONFIG_DIR / kind).glob(f"*{suffix}"))
    raise ConfigError(f"{kind}: no preset named {s!r} (presets: {', '.join(names)})")


def load_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_rig(name_or_path: str | os.PathLike = "bench") -> RigConfig:
    """Load a rig config by preset name (``bench``, ``paper``) or path."""
    path = resolve_preset("rig", name_or_path)
    return rig_from_dict(load_toml(path), str(path))
