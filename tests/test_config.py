"""Rig configs load, and invalid ones are refused with the key named (issue 2, item 5)."""

from __future__ import annotations

import copy
import math

import pytest
from hsa_rig.drivers.config import (
    CONFIG_DIR,
    ConfigError,
    load_rig,
    load_toml,
    parse_quantity,
    resolve_preset,
    rig_from_dict,
)


@pytest.fixture(scope="module")
def bench_raw() -> dict:
    return load_toml(CONFIG_DIR / "rig" / "bench.toml")


def test_presets_load_in_si() -> None:
    bench = load_rig("bench")
    paper = load_rig("paper")
    assert paper.plant.mass == 300.0
    assert paper.plant.piston_area == pytest.approx(3.14e-4)
    assert paper.plant.bulk_modulus == pytest.approx(6.9e8)
    # Table 1's Ct = 4e-3 read as L/(min bar)
    assert paper.plant.leakage == pytest.approx(4e-3 * 1e-3 / 60 / 1e5)
    # Table 1's kt = 7.2e-7 with rho = 900 folded in: 7.2e-7 / sqrt(900)
    assert paper.plant.flow_gain == pytest.approx(7.2e-7 / math.sqrt(900.0))
    assert bench.plant.supply_pressure == pytest.approx(28e6)
    assert bench.dt == pytest.approx(1e-3)


def test_path_and_preset_resolve_to_same(tmp_path) -> None:
    p = resolve_preset("rig", "bench")
    assert load_rig(str(p)).plant == load_rig("bench").plant
    with pytest.raises(ConfigError, match="no preset named 'nope'.*bench"):
        resolve_preset("rig", "nope")
    with pytest.raises(ConfigError, match="file not found"):
        load_rig(str(tmp_path / "missing.toml"))


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("plant", "mass", None, r"plant\.mass: missing required key"),
        ("plant", "mass", -5.0, r"plant\.mass: must be > 0"),
        ("plant", "mass", "300 mm", r"plant\.mass: unit 'mm' is not a mass unit"),
        ("plant", "supply_pressure", "28 kg", r"plant\.supply_pressure: unit 'kg' is not a pressure unit"),
        ("plant", "bulk_modulus", math.nan, r"plant\.bulk_modulus: value must be finite"),
        ("plant", "piston_area", math.inf, r"plant\.piston_area: value must be finite"),
        ("plant", "piston_area", "big", r"plant\.piston_area: cannot read 'big'"),
        ("plant", "mass", True, r"plant\.mass: expected a number"),
        ("plant", "colour", 3.0, r"plant\.colour: unknown key"),
        ("sim", "bulk_modulus_drift", 2.0, r"sim\.bulk_modulus_drift: 2 is outside"),
        ("loop", "overrun_max", 2.5, r"loop\.overrun_max: must be a whole number"),
        ("limits", "position", "0.2 m", r"limits\.position: 0\.2 m must be inside plant\.half_stroke"),
        ("valve", "command_delay", "1 ms", r"valve\.command_delay: 0\.001 s must be shorter than one period"),
        ("valve", "command_delay", "-1 ms", r"valve\.command_delay: -0\.001 is outside"),
    ],
)
def test_invalid_configs_name_the_key(bench_raw, section, key, value, match) -> None:
    raw = copy.deepcopy(bench_raw)
    if value is None:
        del raw[section][key]
    else:
        raw[section][key] = value
    with pytest.raises(ConfigError, match=match):
        rig_from_dict(raw, "bench.toml")


def test_missing_section_and_unknown_section(bench_raw) -> None:
    raw = copy.deepcopy(bench_raw)
    del raw["valve"]
    with pytest.raises(ConfigError, match=r"\[valve\]: missing section"):
        rig_from_dict(raw, "x.toml")
    raw = copy.deepcopy(bench_raw)
    raw["pump"] = {}
    with pytest.raises(ConfigError, match=r"\[pump\]: unknown section"):
        rig_from_dict(raw, "x.toml")


def test_reference_name_keeps_dotted_presets(tmp_path) -> None:
    from hsa_rig.drivers.config import reference_name

    assert reference_name("exp-40mm-7.5hz") == "exp-40mm-7.5hz"  # a preset, not a file ".5hz"
    assert reference_name("configs/trajectories/paper-sine.toml") == "paper-sine"
    assert reference_name(tmp_path / "pts.csv") == "pts"
    assert resolve_preset("trajectories", "exp-40mm-7.5hz").stem == "exp-40mm-7.5hz"


def test_units_convert() -> None:
    assert parse_quantity("21 MPa", "pressure", "k") == 21e6
    assert parse_quantity("210 bar", "pressure", "k") == pytest.approx(21e6)
    assert parse_quantity("60 mm", "length", "k") == pytest.approx(0.06)
    assert parse_quantity("63 L/min", "flow", "k") == pytest.approx(1.05e-3)
    assert parse_quantity(5, "mass", "k") == 5.0


def test_invalid_toml_is_a_config_error(tmp_path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[plant\nmass = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_rig(str(p))


@pytest.mark.parametrize(("section", "key", "bare", "unit", "si"), [
    ("plant", "supply_pressure", 28, "Pa", "28 MPa"),  # issue 9: meant as MPa, was taken as 28 Pa
    ("plant", "half_stroke", 150, "m", "150 mm"),
    ("plant", "bulk_modulus", 690, "Pa", "690 MPa"),
    ("plant", "mass", 1e9, "kg", None),  # no unit brings 1e9 into [0.01, 1e5] kg
    ("limits", "velocity", 1e-6, "m/s", None),
    ("sensors", "position_noise", 2, "m", "2 mm"),
])
def test_a_bare_number_outside_the_keys_physical_range_is_refused(bench_raw, section, key, bare, unit, si):
    raw = copy.deepcopy(bench_raw)
    raw[section][key] = bare
    with pytest.raises(ConfigError) as ei:
        rig_from_dict(raw, "bench.toml")
    msg = str(ei.value)
    assert msg.startswith(f"bench.toml: {section}.{key} = {bare!r}: a bare number is read in SI")
    assert f" {unit}, outside the physical range of this key [" in msg
    assert (f'e.g. "{bare!r} ' in msg) if si else "units:" in msg
    if si:  # written with the unit it is taken
        raw[section][key] = si
        rig_from_dict(raw, "bench.toml")


def test_a_bare_number_in_si_inside_the_range_is_taken(bench_raw) -> None:
    raw = copy.deepcopy(bench_raw)
    raw["plant"]["supply_pressure"] = 28e6
    raw["plant"]["half_stroke"] = 0.15
    raw["valve"]["spool_bandwidth_hz"] = 0  # a range that includes 0 (no spool dynamics)
    raw["plant"]["mass"] = 5  # an int is a number too
    rig = rig_from_dict(raw, "bench.toml")
    assert rig.plant.supply_pressure == 28e6 and rig.plant.half_stroke == 0.15 and rig.plant.mass == 5.0
    raw["sim"]["mass_factor"] = 1.1  # dimensionless keys take bare numbers as always
    rig_from_dict(raw, "bench.toml")


def test_the_target_refuses_a_bare_supply_pressure_in_one_line(tmp_path) -> None:
    import subprocess
    import sys
    from pathlib import Path

    src = (Path(CONFIG_DIR) / "rig" / "bench.toml").read_text()
    assert 'supply_pressure = "28 MPa"' in src
    p = tmp_path / "bare.toml"
    p.write_text(src.replace('supply_pressure = "28 MPa"', "supply_pressure = 28"))
    r = subprocess.run([str(Path(sys.executable).parent / "hsa-target"), "--rig-config", str(p),
                        "--listen", "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert "plant.supply_pressure = 28: a bare number is read in SI, 28 Pa" in lines[0], lines
