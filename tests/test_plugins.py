"""A separate distribution adds a backend and a controller through entry points alone.

tests/plugins/hsa-rig-loopback (a ``loopback`` first-order plant backend and a ``pd`` controller) and
hsa-rig itself are built as wheels and installed, not editable, into a fresh virtual environment
made here; nothing in hsa-rig names either plug-in. In that environment, from an unrelated
directory: the offline ``hsa-host sim`` and ``hsa-host tune`` run the plug-in controller, and a
script runs an offline experiment (host.sim.simulate) and a target cycle (target.cycle.Cycle) with
the plug-in controller on the plug-in backend, both built through the registries.

Speed: the environment borrows the third-party dependencies of this one (a .pth file naming a
folder of links to its site-packages, hsa-rig's own entries left out) instead of installing them,
and both wheels install with ``--no-deps --no-index``. The wheel builds take most of the time.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import time
from pathlib import Path

import pytest
from hsa_rig.drivers.config import ConfigError, load_toml, resolve_preset, rig_from_dict

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = Path(__file__).resolve().parent / "plugins" / "hsa-rig-loopback"
CORE_PARTS = ("protocol", "drivers", "target", "host", "configs", "pyproject.toml", "README.md")

PD_GAINS = "[pd]\nkp = 200.0\nkd = 0.05\ntf = 0.002\n"  # for the hydraulic bench rig (sim backend)

SCRIPT = textwrap.dedent('''
    import argparse, json, math, sys

    import hsa_rig.host.sim as host_sim
    from hsa_rig import protocol as P
    from hsa_rig.drivers.config import load_rig
    from hsa_rig.drivers.registry import (BACKENDS, add_backend_arguments, backend_names,
                                          backend_options_from, make_backend)
    from hsa_rig.protocol.fields import SIGNAL_FIELDS, TELEMETRY_FIELDS
    from hsa_rig.target.control import CONTROLLERS, controller_names, make_controller, telemetry_layout
    from hsa_rig.target.commands import Arm, SetTrajectory, Start
    from hsa_rig.target.control.trajectory import Sine
    from hsa_rig.target.cycle import Cycle
    from hsa_rig.target.safety import Safety

    rig = load_rig(sys.argv[1])  # has a [loopback] section: the plug-in owns it
    out = {"backends": backend_names(), "controllers": controller_names(),
           "providers": [BACKENDS.provider("loopback"), CONTROLLERS.provider("pd")]}
    ap = argparse.ArgumentParser()
    add_backend_arguments(ap)  # the plug-in's own option, --loopback-tau
    opts = backend_options_from(ap.parse_args(["--loopback-tau", "0.01"]), "loopback")
    gains = {"kp": 2000.0, "kd": 1.0, "tf": 0.002}

    # (1) an offline experiment: host.sim.simulate on the virtual clock, its backend by registry name
    r = host_sim.simulate(rig, "pd", gains, Sine(0.01, 1.0, duration=1.0), reference_name="sine-10mm-1hz",
                          backend="loopback", backend_options=opts)
    out["offline"] = {"fault": r.fault, "max_abs_error": r.indices["max_abs_error"],
                      "controller": r.controller, "y_true_max": float(abs(r.data["y_true"]).max())}

    # (2) a target cycle: backend and controller built through the registries, Cycle driven directly
    hal = make_backend("loopback", rig, opts, seed=0)
    out["plant"] = [hal.gain, hal.tau]
    ctrl = make_controller("pd", rig, gains)
    cycle = Cycle(hal, ctrl, Safety(rig), rig.dt)
    layout = telemetry_layout()
    to_block = layout.signal_row(type(ctrl))
    rows, full = [cycle.step()], []
    assert cycle.apply(Arm()).ok
    for _ in range(100):
        rows.append(cycle.step())
    assert cycle.apply(SetTrajectory(trajectory=Sine(0.01, 1.0, duration=0.5), info={"name": "sine"})).ok
    assert cycle.apply(Start()).ok
    n0 = len(rows)
    for _ in range(700):
        row = cycle.step()
        rows.append(row)
        # the cycle's row is in the registry's layout: base fields, the active controller's declared
        # signals placed by name (the plug-in's e_dot among them), the tail
        full.append(row)
    i = P.FIELD_INDEX
    run = [r for r in rows[n0 + 100:] if r[i["state"]] == 2]  # RUNNING, after 0.1 s
    li = layout.index
    out["cycle"] = {
        "states": sorted({int(r[i["state"]]) for r in rows}), "final": cycle.mode.name,
        "running": len(run), "max_abs_error": max(abs(r[i["e"]]) for r in run),
        "amplitude_seen": max(abs(r[i["y"]]) for r in run),
        "row_len": len(rows[-1]), "layout_len": len(layout.fields),
        "signals_placed": list(to_block(ctrl.signal_values())) == list(
            rows[-1][layout.signal_slice.start:layout.signal_slice.start + len(layout.nan_signals)]),
        "layout": list(layout.fields), "units": layout.units,
        # e_dot is the derivative of the e column (PD's filter: 2 ms, no noise on this plant)
        "e_dot_error": max(abs(f[li["e_dot"]] - (f[li["e"]] - g[li["e"]]) / rig.dt)
                           for g, f in zip(full[100:499], full[101:500])),
        "e_dot_max": max(abs(f[li["e_dot"]]) for f in full[100:500]),
        "alpha_nan": all(math.isnan(f[li["alpha"]]) for f in full),
    }
    # the extra column crosses the wire: encoded, accepted, decoded
    cols = {name: [f[k] for f in full[:10]] for k, name in enumerate(layout.fields)}
    for k in ("seq", "state", "gains_version"):
        cols[k] = [int(x) for x in cols[k]]
    b = P.decode_telemetry(P.encode_telemetry("rig1", cols))
    out["wire_e_dot"] = b.fields["e_dot"] == cols["e_dot"]
    print(json.dumps(out))
''')


def _run(cmd: list[str], cwd: Path, timeout: float = 120.0, env: dict | None = None) -> str:
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert p.returncode == 0, f"{' '.join(map(str, cmd))} -> {p.returncode}\n{p.stdout}\n{p.stderr}"
    return p.stdout


def _fresh_env(tmp: Path) -> Path:
    """A new venv with hsa-rig and the plug-in installed from wheels; returns its python."""
    src, wheels = tmp / "src", tmp / "wheels"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for part in CORE_PARTS:  # build from a copy: no build/ or egg-info in the checkout
        if (ROOT / part).is_dir():
            shutil.copytree(ROOT / part, src / part, ignore=ignore)
        else:
            shutil.copy2(ROOT / part, src / part)
    plugin = shutil.copytree(PLUGIN, tmp / "plugin", ignore=ignore)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    _run([*pip, "wheel", "-q", "--no-deps", "-w", str(wheels), str(src), str(plugin)], tmp, timeout=300)
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp)
    py = venv / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp).strip())
    deps = tmp / "deps"  # this environment's third-party packages, without hsa-rig's own entries
    deps.mkdir()
    here = Path(sysconfig.get_paths()["purelib"])
    for entry in here.iterdir():
        n = entry.name
        if n.startswith(("hsa_rig", "__editable__", "pip", "_distutils_hack")) or n.endswith(".pth") \
                or n == "__pycache__":
            continue
        (deps / n).symlink_to(entry)
    (site / "_hsa_test_deps.pth").write_text(f"{deps}\n")
    _run([*pip, "--python", str(py), "install", "-q", "--no-deps", "--no-index",
          *map(str, sorted(wheels.glob("*.whl")))], tmp)
    return py


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plugin-env")
    t0 = time.perf_counter()
    py = _fresh_env(tmp)
    work = tmp / "elsewhere"  # an unrelated working directory
    work.mkdir()
    return py, work, time.perf_counter() - t0


def test_the_plugin_is_unknown_to_the_core_alone() -> None:
    """Without the plug-in installed, its section and names do not exist (nothing in the core)."""
    raw = load_toml(resolve_preset("rig", "bench"))
    with pytest.raises(ConfigError, match=r"\[loopback\]: unknown section"):
        rig_from_dict({**raw, "loopback": {"tau": "10 ms"}}, "x.toml")
    for folder in ("protocol", "drivers", "target", "host", "configs"):
        for f in (ROOT / folder).rglob("*"):
            if f.is_file() and f.suffix in (".py", ".toml", ".json5"):
                text = f.read_text()
                for name in ("hsa_loopback", "LoopbackBackend", "[loopback]", '"loopback"', "'loopback'",
                             '"pd"', "'pd'", "[pd]"):
                    assert name not in text, (f, name)


def test_plugin_installed_beside_the_core(plugin_env) -> None:
    py, work, setup_s = plugin_env
    print(f"fresh environment with hsa-rig and the plug-in: {setup_s:.1f} s")
    bindir = py.parent
    where = _run([str(py), "-c", "import hsa_rig.target as t; print(t.__file__)"], work).strip()
    assert Path(where).is_relative_to(py.parent.parent), where  # the wheel's copy, not this checkout
    # the CLI offers the plug-in controller and runs an offline experiment with it (sim backend)
    help_text = _run([str(bindir / "hsa-host"), "sim", "--help"], work)
    assert "{astsmc,pid,pid_ff,smc,pd}" in help_text
    (work / "pd.toml").write_text(PD_GAINS)
    row = json.loads(_run([str(bindir / "hsa-host"), "sim", "--controller", "pd", "--gains", "pd.toml",
                           "--trajectory", "exp-40mm-5hz", "--json"], work))
    assert row["controller"] == "pd" and row["fault"] is None
    assert row["max_abs_error"] < 0.02, row  # a 40 mm sine: u = 0 would leave 40 mm
    # the tuner searches the gains the plug-in declares tunable (kp, kd), keeping tf
    tuned = json.loads(_run([str(bindir / "hsa-host"), "tune", "--controller", "pd", "--gains", "pd.toml",
                             "--trajectory", "train-sine", "--budget", "3", "--seeds", "1", "--json"], work))
    assert set(tuned["gains"]) == {"kp", "kd", "tf"} and tuned["gains"]["tf"] == 0.002
    assert tuned["cost"] <= tuned["start_cost"] < float("inf")


def test_plugin_backend_and_controller_in_an_experiment_and_a_target_cycle(plugin_env) -> None:
    py, work, _ = plugin_env
    rig_file = work / "loop-rig.toml"
    rig_file.write_text((ROOT / "configs" / "rig" / "bench.toml").read_text()
                        + '\n[loopback]\ngain = "5 mm"  # per volt\ntau = "50 ms"\n')
    (work / "script.py").write_text(SCRIPT)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = json.loads(_run([str(py), "script.py", str(rig_file)], work, env=env))
    assert out["backends"] == ["can", "sim", "loopback"]  # the core's first, then the plug-in's
    assert out["controllers"] == ["astsmc", "pid", "pid_ff", "smc", "pd"]
    assert out["providers"] == ["hsa-rig-loopback", "hsa-rig-loopback"]
    assert out["plant"] == [0.005, 0.01]  # gain from its [loopback] section, tau from --loopback-tau

    off = out["offline"]
    assert off["controller"] == "pd" and off["fault"] is None
    assert off["max_abs_error"] < 1.5e-3, off  # 10 mm sine; steady PD error ~ 10 mm / (1 + 0.005 * 2000)
    assert off["y_true_max"] > 8e-3  # the loopback plant moved (its truth() is in the telemetry)

    cyc = out["cycle"]
    assert cyc["states"] == [0, 1, 2] and cyc["final"] == "ARMED"  # IDLE, ARMED, RUNNING, back at the end
    assert cyc["running"] == 400 and cyc["max_abs_error"] < 1.5e-3 and cyc["amplitude_seen"] > 8e-3, cyc
    assert cyc["row_len"] == cyc["layout_len"] and cyc["signals_placed"], cyc
    from hsa_rig.protocol.fields import TAIL_FIELDS, TELEMETRY_FIELDS

    n_tail = len(TAIL_FIELDS)
    assert cyc["layout"] == [*TELEMETRY_FIELDS[:-n_tail], "e_dot", *TELEMETRY_FIELDS[-n_tail:]]
    assert cyc["units"]["e_dot"] == "m/s" and cyc["units"]["alpha"] == "m^0.5/s^2"
    assert cyc["e_dot_max"] > 1e-3 and cyc["e_dot_error"] < 0.1 * cyc["e_dot_max"], cyc
    assert cyc["alpha_nan"]
    assert out["wire_e_dot"]
