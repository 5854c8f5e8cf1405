"""Gain-set files: the presets load; unknown, missing, non-finite, out-of-range gains refused by name."""

from __future__ import annotations

from pathlib import Path

import pytest
from hsa_rig.drivers.config import ConfigError
from hsa_rig.target.control import CONTROLLERS, default_gains_for, load_gains
from hsa_rig.target.control.base import GainError

PAPER_PRINTED = {
    "pid": {"kp": 120.0, "ki": 10.0, "kd": 0.1},
    "pid_ff": {"kp": 120.0, "ki": 10.0, "kd": 0.1},  # not in the paper: its PID plus feedforward
    "smc": {"k1": 4e3, "k2": 2e3, "k3": 2e2},
    "astsmc": {"k1": 2e3, "k2": 6e2, "alpha0": 2e2, "gamma1": 2.0, "omega1": 6.0, "epsilon": 5.0, "mu": 2.0},
}


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_presets_load_complete(name: str) -> None:
    for preset in ("paper", "bench"):
        g = load_gains(preset, name)
        assert set(g) == set(CONTROLLERS[name].GAINS)
        assert all(isinstance(v, float) for v in g.values())


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_paper_set_is_the_printed_gains(name: str) -> None:
    g = load_gains("paper", name)
    for k, v in PAPER_PRINTED[name].items():
        assert g[k] == v, k


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "g.toml"
    p.write_text(text)
    return p


PID_OK = "kp = 100.0\nki = 1.0\nkd = 0.0\ntf = 0.001\n"


@pytest.mark.parametrize("body,match", [
    (PID_OK + "kx = 1.0\n", "unknown gain 'kx'"),
    ("kp = 100.0\nki = 1.0\nkd = 0.0\n", "missing gain 'tf'"),
    (PID_OK.replace("kp = 100.0", "kp = nan"), "'kp' must be finite"),
    (PID_OK.replace("kp = 100.0", "kp = inf"), "'kp' must be finite"),
    (PID_OK.replace("kp = 100.0", "kp = -3.0"), "'kp' = -3 is outside"),
    (PID_OK.replace("tf = 0.001", "tf = 5.0"), "'tf' = 5 is outside"),
    (PID_OK.replace("kp = 100.0", 'kp = "100 V/m"'), "'kp' must be a number"),
    (PID_OK.replace("kp = 100.0", "kp = true"), "'kp' must be a number"),
])
def test_bad_pid_gains_refused_naming_gain_and_file(tmp_path: Path, body: str, match: str) -> None:
    p = _write(tmp_path, "[pid]\n" + body)
    with pytest.raises(GainError, match=match) as ei:
        load_gains(str(p), "pid")
    assert str(p) in str(ei.value) and "[pid]" in str(ei.value)


def test_file_structure_refused(tmp_path: Path) -> None:
    with pytest.raises(GainError, match="unknown key or table 'lqr'"):
        load_gains(str(_write(tmp_path, "[pid]\n" + PID_OK + "[lqr]\nq = 1\n")), "pid")
    with pytest.raises(GainError, match=r"no \[smc\] table"):
        load_gains(str(_write(tmp_path, "[pid]\n" + PID_OK)), "smc")
    with pytest.raises(GainError, match="must be a table"):
        load_gains(str(_write(tmp_path, "pid = 3\n")), "pid")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_gains(str(_write(tmp_path, "[pid\n")), "pid")
    with pytest.raises(ConfigError, match="no preset named 'nope'"):
        load_gains("nope", "pid")
    with pytest.raises(ValueError, match="unknown controller 'mpc'"):
        load_gains("paper", "mpc")


def test_cross_checks_in_files(tmp_path: Path) -> None:
    g = load_gains("paper", "astsmc")
    g.update(alpha0=5.0, alpha_min=10.0)
    text = "[astsmc]\n" + "".join(f"{k} = {v!r}\n" for k, v in g.items())
    with pytest.raises(GainError, match="'alpha0' = 5 is outside"):
        load_gains(str(_write(tmp_path, text)), "astsmc")


def test_default_gains_for() -> None:
    assert default_gains_for("bench") == "bench"
    assert default_gains_for("paper") == "paper"
    assert default_gains_for("no-such-rig") is None
