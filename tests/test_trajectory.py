"""Trajectories: analytic derivatives vs finite differences, continuity, presets, invalid files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.drivers.config import ConfigError
from hsa_rig.target.control.trajectory import (
    MAX_POINTS,
    MultiSine,
    Points,
    RampHold,
    Sine,
    SmoothStep,
    fade_in,
    load_trajectory,
    read_points_csv,
    smoothstep7,
    trajectory_from_dict,
)
from hypothesis import given, settings
from hypothesis import strategies as st

PRESETS = ["paper-sine", "paper-multisine", "exp-40mm-5hz", "exp-40mm-7.5hz", "exp-80mm-7.5hz",
           "exp-multisine"]


def _fd_check(traj, t: float, h: float, rtol: float = 1e-5,
              scale: tuple[float, float, float] | None = None) -> None:
    """Central differences of x, v, a at t against v, a, j."""
    r = traj.eval(t)
    lo, hi = traj.eval(t - h), traj.eval(t + h)
    fd = ((hi.x - lo.x) / (2 * h), (hi.v - lo.v) / (2 * h), (hi.a - lo.a) / (2 * h))
    an = (r.v, r.a, r.j)
    sc = scale or (1.0, 1.0, 1.0)
    for name, f, a, s in zip(("v", "a", "j"), fd, an, sc, strict=True):
        assert f == pytest.approx(a, rel=rtol, abs=rtol * s), f"{name} at t={t}: fd {f} vs {a}"


def _scales(traj, t_end: float) -> tuple[float, float, float]:
    rs = [traj.eval(t) for t in np.linspace(0, t_end, 2001)]
    return (max(abs(r.v) for r in rs) + 1e-12, max(abs(r.a) for r in rs) + 1e-12,
            max(abs(r.j) for r in rs) + 1e-12)


MS = MultiSine([(0.05, 5.0, 0.0), (0.04, 12.5, 0.3), (0.02, 25.0, 1.0)], offset=0.01)
TRAJS = {
    "sine": Sine(0.06, 10.0, 0.4, 0.002),
    "multisine": MS,
    "smoothstep": SmoothStep(-0.01, 0.02, 0.05, start=0.1),
    "ramphold": RampHold([0.0, 0.1, 0.3, 0.5, 0.7], [0.0, 0.0, 0.05, 0.05, -0.02], corner=0.02),
    "points": Points(np.linspace(0.0, 1.0, 41), 0.03 * np.sin(2 * np.pi * 2 * np.linspace(0.0, 1.0, 41))),
    "fade(multisine)": fade_in(MS, 0.25, -0.004),
    "fade(sine)": fade_in(Sine(0.06, 10.0), 0.25, 0.0),
}
SCALES = {k: _scales(v, 1.0) for k, v in TRAJS.items()}
# where a piecewise trajectory's 4th derivative jumps: a central difference of a across such a knot
# misses j by ~h |jump of j'| / 2 (C3 only), so the check steps off them
KNOTS = {"smoothstep": [0.1, 0.15], "ramphold": [0.0, 0.1, 0.3, 0.5, 0.7], "fade(multisine)": [0.25],
         "fade(sine)": [0.25]}


@pytest.mark.parametrize("name", [k for k in TRAJS if k != "points"])
@settings(max_examples=60, deadline=None)
@given(t=st.floats(0.0, 1.0))
def test_derivatives_match_finite_differences(name: str, t: float) -> None:
    knots = np.array(KNOTS.get(name, [math.inf]))
    if name == "ramphold":  # the corners are blended over +-corner/2 around each waypoint
        knots = np.concatenate([knots - 0.01, knots + 0.01])
    if np.min(np.abs(knots - t)) < 1e-4:
        t += 2e-4
    _fd_check(TRAJS[name], t, 1e-6, rtol=2e-5, scale=SCALES[name])


@settings(max_examples=60, deadline=None)
@given(t=st.floats(0.0, 1.0))
def test_points_spline_derivatives(t: float) -> None:
    tr = TRAJS["points"]
    knots = tr.t
    if np.min(np.abs(knots - t)) < 1e-4:  # the third derivative jumps at knots: check away from them
        t += 2e-4
    _fd_check(tr, min(t, 0.9999), 1e-6, rtol=2e-5, scale=SCALES["points"])


def test_points_interpolate_and_are_c2_with_zero_end_velocity(tmp_path: Path) -> None:
    t = np.array([0.0, 0.1, 0.25, 0.3, 0.6, 1.0])
    x = np.array([0.0, 0.01, -0.005, 0.0, 0.02, 0.015])
    tr = Points(t, x)
    for ti, xi in zip(t, x, strict=True):
        assert tr.eval(ti + 1e-12 if ti == 0.0 else ti).x == pytest.approx(xi, abs=1e-12)
    for ti in t[1:-1]:  # x, v, a continuous across interior knots; j may jump
        lo, hi = tr.eval(ti - 1e-9), tr.eval(ti + 1e-9)
        assert hi.x == pytest.approx(lo.x, abs=1e-9)
        assert hi.v == pytest.approx(lo.v, abs=1e-6)
        assert hi.a == pytest.approx(lo.a, abs=1e-4)
    assert tr.eval(1e-9).v == pytest.approx(0.0, abs=1e-6)
    assert tr.eval(1.0 - 1e-9).v == pytest.approx(0.0, abs=1e-6)
    assert tr.eval(2.0).x == 0.015 and tr.eval(2.0).v == 0.0
    assert tr.duration == 1.0
    # the same from a CSV, with a header and a comment
    f = tmp_path / "pts.csv"
    f.write_text("t,x\n# a comment\n" + "".join(f"{a},{b}\n" for a, b in zip(t, x, strict=True)))
    tc = load_trajectory(str(f))
    for q in np.linspace(0, 1, 37):
        assert tc.eval(q).x == pytest.approx(tr.eval(q).x, abs=1e-15)
    # and, from a TOML preset with a file relative to it
    (tmp_path / "p.toml").write_text('type = "points"\nfile = "pts.csv"\nfade_in = "0.1 s"\n')
    tp = load_trajectory(str(tmp_path / "p.toml"))
    assert tp.fade_in == pytest.approx(0.1) and tp.eval(0.5).x == pytest.approx(tr.eval(0.5).x)


def test_points_cubic_data_reproduced_with_constant_jerk() -> None:
    # a cubic with zero end slopes is its own clamped spline: j = 6 d everywhere
    t = np.linspace(0.0, 1.0, 11)
    x = 3 * t ** 2 - 2 * t ** 3  # x'(0) = x'(1) = 0
    tr = Points(t, x)
    for q in np.linspace(0.01, 0.99, 23):
        assert tr.eval(q).x == pytest.approx(3 * q ** 2 - 2 * q ** 3, abs=1e-12)
        assert tr.eval(q).j == pytest.approx(-12.0, abs=1e-8)


def test_bad_points_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="increase"):
        Points([0.0, 0.2, 0.1], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        Points([0.0, 1.0], [0.0, math.nan])
    f = tmp_path / "bad.csv"
    f.write_text("t,x\n0,0\n0.1,zz\n")
    with pytest.raises(ConfigError, match="line 3"):
        load_trajectory(str(f))


def test_smoothstep7_is_c3() -> None:
    assert smoothstep7(0.0) == (0.0, 0.0, 0.0, 0.0) and smoothstep7(1.0) == (1.0, 0.0, 0.0, 0.0)
    for tau in (1e-7, 1 - 1e-7):
        assert all(abs(v) < 1e-9 for v in smoothstep7(tau)[1:3])
        assert abs(smoothstep7(tau)[3]) < 1e-3
    assert smoothstep7(0.5)[0] == pytest.approx(0.5)
    step = SmoothStep(0.0, 0.01, 0.05, start=0.1)
    assert step.eval(0.0).x == 0.0 and step.eval(0.2).x == 0.01 and step.duration == pytest.approx(0.15)


def test_ramphold_is_the_polyline_outside_corners() -> None:
    tr = TRAJS["ramphold"]
    # ramp 0.1..0.3 s at 0.25 m/s, hold at 50 mm, ramp down to -20 mm at 0.35 m/s
    assert tr.eval(0.2).x == pytest.approx(0.025, abs=1e-12) and tr.eval(0.2).v == pytest.approx(0.25)
    assert tr.eval(0.4).x == pytest.approx(0.05, abs=1e-12)
    assert tr.eval(0.4).v == pytest.approx(0.0, abs=1e-12)
    assert tr.eval(0.6).v == pytest.approx(-0.35)
    assert tr.eval(0.8).x == pytest.approx(-0.02, abs=1e-12) and tr.eval(0.8).j == 0.0
    assert tr.duration == pytest.approx(0.71)
    with pytest.raises(ValueError, match="corner"):
        RampHold([0.0, 0.1, 0.12], [0.0, 1.0, 1.0], corner=0.05)


def test_fade_in_starts_at_rest_and_joins_the_trajectory() -> None:
    inner = Sine(0.06, 10.0, phase=1.0)  # starts at 50 mm, moving
    tr = fade_in(inner, 0.25, 0.003)
    r0 = tr.eval(0.0)
    assert (r0.x, r0.v, r0.a, r0.j) == (0.003, 0.0, 0.0, 0.0)
    for t in (0.25, 0.3, 1.7):
        a, b = tr.eval(t), inner.eval(t)
        assert (a.x, a.v, a.a, a.j) == (b.x, b.v, b.a, b.j)
    assert fade_in(inner, 0.0, 0.0) is inner
    with pytest.raises(ValueError, match="fade_in"):
        fade_in(inner, -1.0, 0.0)


@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_the_papers(name: str) -> None:
    tr = load_trajectory(name)
    assert tr.duration == 2.0 and tr.fade_in == 0.25 and tr.name == name
    expect = {
        "paper-sine": [(0.06, 10.0)], "exp-40mm-5hz": [(0.04, 5.0)], "exp-40mm-7.5hz": [(0.04, 7.5)],
        "exp-80mm-7.5hz": [(0.08, 7.5)],
        "paper-multisine": [(0.05, 5.0), (0.04, 12.5), (0.02, 25.0)],
        "exp-multisine": [(0.05, 5.0), (0.02, 20.0)],
    }[name]
    for t in np.linspace(0.0, 2.0, 51):
        x = sum(a * math.sin(2 * math.pi * f * t) for a, f in expect)
        assert tr.eval(t).x == pytest.approx(x, abs=1e-12)


def test_training_and_example_presets_load_and_differ_from_evaluated() -> None:
    evaluated = {n: load_trajectory(n) for n in PRESETS}
    train = load_trajectory("train-multisine")
    ts = np.linspace(0.3, 2.0, 300)
    for tr in evaluated.values():
        assert max(abs(train.eval(t).x - tr.eval(t).x) for t in ts) > 0.01
    assert load_trajectory("step-10mm").eval(0.5).x == pytest.approx(0.01)
    assert load_trajectory("ramp-hold").eval(0.4).x == pytest.approx(0.05)


@pytest.mark.parametrize("raw,key", [
    ({"type": "sine", "frequency": "10 Hz"}, "amplitude"),
    ({"type": "sine", "amplitude": "60 mm", "frequency": "10 Hz", "colour": 1}, "colour"),
    ({"type": "sine", "amplitude": "60 kg", "frequency": "10 Hz"}, "amplitude"),
    ({"type": "sine", "amplitude": "60 mm", "frequency": "nan Hz"}, "frequency"),
    ({"type": "sine", "amplitude": "60 mm", "frequency": "10 Hz", "fade_in": "-1 s"}, "fade_in"),
    ({"type": "sine", "amplitude": "60 mm", "frequency": "10 Hz", "duration": "0 s"}, "duration"),
    ({"type": "sine", "amplitude": "60 mm", "frequency": "10 Hz", "phase": "90 deg"}, "phase"),
    ({"type": "wobble"}, "type"),
    ({"type": "multisine", "components": []}, "components"),
    ({"type": "multisine", "components": [{"amplitude": "1 mm", "frequency": "1 Hz", "gain": 2}]}, "gain"),
    ({"type": "multisine", "components": [{"amplitude": "1 mm"}]}, "components[0].frequency"),
    ({"type": "smoothstep", "to": "1 mm", "rise": "0 s"}, "rise"),
    ({"type": "ramphold", "t": [0, 1], "x": ["0 mm", "1 mm"], "corner": "2 s"}, "corner"),
    ({"type": "points", "t": [0, 1], "x": ["0 mm"]}, "Points"),
    ({"type": "points", "file": "nope.csv"}, "file"),
])
def test_invalid_trajectory_refused_naming_the_key(raw: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        trajectory_from_dict(raw, "x.toml")


@pytest.mark.parametrize("raw,where", [
    ({"type": "sine", "amplitude": 40, "frequency": 5.0}, "amplitude = 40"),
    ({"type": "sine", "amplitude": "40 mm", "frequency": 5.0, "offset": -10}, "offset = -10"),
    ({"type": "smoothstep", "to": 10, "rise": "1 s"}, "to = 10"),
    ({"type": "ramphold", "t": [0, 1], "x": [0, 25.0], "corner": "0.1 s"}, "x[1] = 25"),
    ({"type": "multisine", "components": [{"amplitude": 3, "frequency": 1.0}]},
     "components[0].amplitude = 3"),
])
def test_a_bare_length_beyond_any_stroke_gets_a_unit_hint(raw: dict, where: str) -> None:
    """A bare number is read in m: 40 is 40 m, which nobody meant; the error says so and suggests
    mm (as a rig config's bare numbers get, drivers/config.py). With a unit any value is taken."""
    with pytest.raises(ConfigError) as exc:
        trajectory_from_dict(raw, "x.toml")
    msg = str(exc.value)
    assert f"x.toml: {where}: a bare number is read in SI" in msg and "write the unit" in msg, msg
    assert " mm\")" in msg, msg
    assert trajectory_from_dict({"type": "sine", "amplitude": "40 m", "frequency": 5.0}).eval(0.05).x == \
        pytest.approx(40.0)
    assert trajectory_from_dict({"type": "sine", "amplitude": 0.04, "frequency": 5.0}).eval(0.05).x == \
        pytest.approx(0.04)


def test_unknown_preset_and_infinite_duration() -> None:
    with pytest.raises(ConfigError, match="no preset named"):
        load_trajectory("no-such-trajectory")
    tr = trajectory_from_dict({"type": "sine", "amplitude": 0.01, "frequency": 2.0, "duration": "inf"})
    assert tr.duration == math.inf and tr.eval(1e4).x == pytest.approx(0.0, abs=1e-9)


# --- the points file (read_points_csv): one reader for every command ------------------------------


def test_points_file_columns_in_any_order_and_header_units(tmp_path: Path) -> None:
    t = [0.0, 0.25, 0.5, 1.0]
    x = [0.0, 0.004, 0.010, 0.002]
    files = {
        "tx.csv": "t,x\n" + "".join(f"{a},{b}\n" for a, b in zip(t, x, strict=True)),
        "xt.csv": "x,t\n" + "".join(f"{b},{a}\n" for a, b in zip(t, x, strict=True)),
        "units.csv": "# exported by a person\n x_mm , t_ms \n"
                     + "".join(f"{b * 1e3:g},{a * 1e3:g}\n" for a, b in zip(t, x, strict=True)) + "\n\n",
        "bare.csv": "".join(f"{a},{b}\n" for a, b in zip(t, x, strict=True)),  # no header: t, x in SI
        "um_us.csv": "t_us,x_um\n" + "".join(f"{a * 1e6:g},{b * 1e6:g}\n" for a, b in zip(t, x, strict=True)),
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        tt, xx = read_points_csv(tmp_path / name)
        assert tt.tolist() == pytest.approx(t, abs=1e-15), name
        assert xx.tolist() == pytest.approx(x, abs=1e-15), name
        tr = load_trajectory(str(tmp_path / name))
        assert tr.duration == 1.0 and tr.eval(0.5).x == pytest.approx(0.010, abs=1e-15), name


@pytest.mark.parametrize("text,words", [
    ("t,x\n0,0\n\n1,0.001\n", "line 3: blank row"),
    ("t,x\n0,0\n ,  \n1,0.001\n", "line 3: blank row"),
    ("t,x\n0,0\n0.5,nan\n1,0\n", "line 3: x = 'nan' is not finite"),
    ("t,x\n0,0\ninf,0\n", "line 3: t = 'inf' is not finite"),
    ("t,x\n0,0\n# c\n0.5,zz\n", "line 4: x = 'zz' is not a number"),
    ("t,x\n0,0\n0.5,0\n0.5,0.001\n", "line 4: t = 0.5 s is not after 0.5 s (line 3)"),
    ("t,x\n0,0\n0.5,0\n0.4,0.001\n", "line 4: t = 0.4 s is not after 0.5 s (line 3)"),
    ("x_mm,t_ms\n0,0\n1,0\n", "line 3: t = 0 s is not after 0 s (line 2)"),
    ("t\n0\n1\n", "line 1: header t: missing column 'x'"),
    ("x_mm\n0\n1\n", "line 1: header x_mm: missing column 't'"),
    ("t,x,v\n0,0,0\n", "line 1: column 'v': unknown"),
    ("t,x_kg\n0,0\n", "line 1: column 'x_kg': 'kg' is not a length unit"),
    ("t,x,x_mm\n0,0,0\n", "line 1: header t,x,x_mm: column x appears twice"),
    ("0,zz\n1,0\n", "line 1: '0,zz' is neither a header"),
    ("t,x\n0,0\n1\n", "line 3: 1 value(s), expected 2 (t, x)"),
    ("t,x\n0,0\n1,2,3\n", "line 3: 3 value(s), expected 2 (t, x)"),
    ("t,x\n0,0\n", ": 1 point(s); a points trajectory needs at least 2"),
    ("# only a comment\n", ": 0 point(s)"),
    ("", ": 0 point(s)"),
])
def test_points_file_refusals_name_the_line(tmp_path: Path, text: str, words: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(text)
    for load in (read_points_csv, lambda p: load_trajectory(str(p))):
        with pytest.raises(ConfigError) as ei:
            load(f)
        assert str(ei.value).startswith(str(f)) and words in str(ei.value), str(ei.value)


def test_points_file_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import hsa_rig.target.control.trajectory as T
    from hsa_rig.protocol.messages import MAX_POINTS as WIRE

    assert MAX_POINTS == WIRE  # a file the wire can carry
    monkeypatch.setattr(T, "MAX_POINTS", 3)
    f = tmp_path / "long.csv"
    f.write_text("t,x\n" + "".join(f"{i},0\n" for i in range(3)))
    assert read_points_csv(f)[0].size == 3
    f.write_text("t,x\n" + "".join(f"{i},0\n" for i in range(4)))
    with pytest.raises(ConfigError, match="line 5: more than 3 points"):
        read_points_csv(f)


def test_points_file_in_a_toml_reads_the_same(tmp_path: Path) -> None:
    (tmp_path / "pts.csv").write_text("x_mm,t\n0,0\n10,0.5\n0,1\n")
    (tmp_path / "p.toml").write_text('type = "points"\nfile = "pts.csv"\n')
    tr = load_trajectory(str(tmp_path / "p.toml"))
    assert tr.duration == 1.0 and tr.eval(0.5).x == pytest.approx(0.010)


def test_host_sends_what_the_offline_commands_read(tmp_path: Path) -> None:
    """host.client.read_trajectory_file (trajectory set, run) uses the same reader: a .csv becomes
    SI points, a TOML's points file is read here and sent as t/x (the target cannot see this disk)."""
    from hsa_rig.host.client import read_trajectory_file

    (tmp_path / "pts.csv").write_text("x_mm,t_ms\n0,0\n10,500\n0,1000\n")
    assert read_trajectory_file(tmp_path / "pts.csv") == {"points": {"t": [0.0, 0.5, 1.0],
                                                                     "x": [0.0, 0.01, 0.0]}}
    (tmp_path / "p.toml").write_text('type = "points"\nfile = "pts.csv"\nfade_in = "0.1 s"\n')
    spec = read_trajectory_file(tmp_path / "p.toml")["spec"]
    assert spec == {"type": "points", "fade_in": "0.1 s", "t": [0.0, 0.5, 1.0], "x": [0.0, 0.01, 0.0]}
    tr = trajectory_from_dict(spec, "sent")  # what the target builds from it
    assert tr.eval(0.5).x == pytest.approx(load_trajectory(str(tmp_path / "p.toml")).eval(0.5).x)
    (tmp_path / "bad.csv").write_text("t,x\n0,0\n0,1\n")
    with pytest.raises(ConfigError, match="bad.csv: line 3"):
        read_trajectory_file(tmp_path / "bad.csv")
