"""The wheel, as a user gets it: built with ``pip wheel``, installed NON-editable into a fresh venv
with the core dependencies only (no ``host`` extra: no matplotlib, no rich; host/extras.py), and run
from an unrelated directory whose own ``protocol.py`` and ``target/`` come first on ``sys.path``.

Fast and offline: the fresh venv gets no pip and downloads nothing. Its site-packages holds links to
the distributions of this venv that the wheel's core ``Requires-Dist`` needs (the transitive closure,
each distribution's files as its RECORD lists them), so it sees exactly what ``pip install hsa-rig``
would install, minus the download; hsa-rig itself is installed by ``pip --python NEW install`` from
the built wheel. Only the wheel build may reach a package index (setuptools>=77 for build isolation).
"""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import shutil
import subprocess
import sys
import time
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest
from hsa_rig.host.launch import TargetProcess
from packaging.requirements import Requirement

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
# what the build reads; generated or heavy folders stay out (a stale build/ would leak into the wheel)
IGNORE = shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info", "__pycache__", ".*_cache",
                                ".hypothesis", "out", "tests", "bench", "*.mcap")
# a user's own files, named like the project's folders; importing one of them is the bug
SHADOW = 'raise RuntimeError("imported the user\'s {} instead of hsa_rig\'s")\n'


def _core_closure(requires: list[str]) -> list[md.Distribution]:
    """The installed distributions that ``requires`` (Requires-Dist lines, no extra asked) pulls in."""
    seen: dict[str, md.Distribution] = {}
    todo = list(requires)
    while todo:
        req = Requirement(todo.pop())
        if req.marker is not None and not req.marker.evaluate({"extra": ""}):
            continue
        dist = md.distribution(req.name)  # PackageNotFoundError: this venv lacks a core dependency
        key = dist.metadata["Name"].lower().replace("_", "-")
        if key in seen:
            continue
        assert dist.version in req.specifier or not req.specifier, f"{req}: installed {dist.version}"
        seen[key] = dist
        todo.extend(dist.requires or [])
    return list(seen.values())


def _link_distributions(dists: list[md.Distribution], site: Path) -> None:
    """Symlink each distribution's top-level entries (packages, modules, .libs, .dist-info) into
    ``site``: its RECORD says which they are."""
    for dist in dists:
        assert dist.files is not None, f"{dist.metadata['Name']}: no RECORD"
        tops = {f.parts[0] for f in dist.files if f.parts[0] not in ("..", "__pycache__")}
        for top in tops:
            src = Path(dist.locate_file(top))
            if src.exists() and not (site / top).exists():
                (site / top).symlink_to(src)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv directory, wheel path, seconds each step took)."""
    tmp = tmp_path_factory.mktemp("wheel")
    times: dict[str, float] = {}
    t0 = time.monotonic()
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=IGNORE, symlinks=True)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"),
                        str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = (tmp / "dist").glob("hsa_rig-*.whl")
    times["build"] = time.monotonic() - t0

    t0 = time.monotonic()
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip())
    with zipfile.ZipFile(wheel) as z:
        meta_name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        meta = Parser().parsestr(z.read(meta_name).decode())
    _link_distributions(_core_closure(meta.get_all("Requires-Dist") or []), site)
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                        "--no-index", str(wheel)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    times["venv+install"] = time.monotonic() - t0
    return venv, wheel, times


@pytest.fixture
def user_dir(tmp_path, installed):
    """An unrelated directory with a ``protocol.py`` and a ``target/`` package of the user's, first on
    ``sys.path`` of every process started with :func:`env` (as the script directory of their own
    script would be)."""
    work = tmp_path / "work"
    (work / "target").mkdir(parents=True)
    (work / "protocol.py").write_text(SHADOW.format("protocol.py"))
    (work / "target" / "__init__.py").write_text(SHADOW.format("target/"))
    (work / "target" / "cycle.py").write_text(SHADOW.format("target/cycle.py"))
    return work


def env(venv: Path, work: Path) -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    return e | {"PATH": f"{venv / 'bin'}{os.pathsep}{e.get('PATH', '')}", "PYTHONPATH": str(work)}


def run(venv: Path, work: Path, *cmd: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(venv / "bin" / cmd[0]), *cmd[1:]], cwd=work, env=env(venv, work),
                          capture_output=True, text=True, timeout=timeout)


def test_wheel_has_one_top_level_name_and_the_configs(installed):
    _, wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"hsa_rig", f"{wheel.name.split('-py3')[0]}.dist-info"}, tops  # hsa_rig-<version>
    configs = {n.removeprefix("hsa_rig/configs/") for n in names if n.startswith("hsa_rig/configs/")}
    assert {"rig/bench.toml", "gains/bench.toml", "trajectories/paper-sine.toml", "rig.dbc",
            "zenoh/target.json5", "zenoh/host.json5"} <= configs
    repo_configs = {p.relative_to(REPO / "configs").as_posix() for p in (REPO / "configs").rglob("*")
                    if p.is_file() and p.suffix in (".toml", ".dbc", ".json5", ".csv")}
    assert repo_configs <= configs, f"left out of the wheel: {sorted(repo_configs - configs)}"


def test_installed_not_editable_core_only(installed, user_dir):
    venv, _, _ = installed
    code = ("import importlib.util as u, importlib.resources as res, json, hsa_rig.target.cycle as c\n"
            "print(json.dumps({'shadow': [u.find_spec(m).origin for m in ('protocol', 'target')],\n"
            "  'cycle': c.__file__, 'configs': str(res.files('hsa_rig.configs')),\n"
            "  'host_extra': [m for m in ('matplotlib', 'rich') if u.find_spec(m)]}))")
    # the user's protocol.py would break this, so it runs after every import of hsa_rig is done
    r = run(venv, user_dir, "python", "-c", code)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["shadow"] == [str(user_dir / "protocol.py"), str(user_dir / "target" / "__init__.py")]
    site = venv / "lib"
    assert Path(got["cycle"]).is_relative_to(site) and not Path(got["cycle"]).is_symlink()
    assert Path(got["configs"]).is_relative_to(site)
    assert got["host_extra"] == []  # what a rig PC has: no plotting, no rich


def test_check_sim_and_the_host_extra_from_an_unrelated_directory(installed, user_dir):
    venv, _, _ = installed
    r = run(venv, user_dir, "hsa-host", "check", "--rig", "bench", "--trajectory", "paper-sine", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["ok"] is True
    r = run(venv, user_dir, "hsa-host", "sim", "--rig", "bench", "--controller", "astsmc", "--trajectory",
            "paper-sine", "--duration", "0.5", "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    assert row["controller"] == "astsmc" and row["reference"] == "paper-sine" and row["fault"] is None
    assert row["samples"] >= 500 and 0 < row["max_abs_error"] < 1e-2  # 0.5 s at 1 kHz or faster; m
    # plotting is the host extra's: one clear line naming it, before any work, nothing written
    r = run(venv, user_dir, "hsa-host", "sim", "--rig", "bench", "--controller", "astsmc", "--trajectory",
            "paper-sine", "--duration", "0.5", "--plot", str(user_dir / "plots"))
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "matplotlib" in r.stderr
    assert "pip install 'hsa-rig[host]'" in r.stderr
    assert not (user_dir / "plots").exists()
    r = run(venv, user_dir, "hsa-host", "monitor", "--duration", "0.1")  # the live view is rich's
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "rich" in r.stderr
    assert "pip install 'hsa-rig[host]'" in r.stderr


def test_target_and_status_from_an_unrelated_directory(installed, user_dir):
    venv, _, _ = installed
    tp = TargetProcess(command=[str(venv / "bin" / "hsa-target")], rig=f"w{os.getpid()}", cwd=user_dir,
                       env=env(venv, user_dir), log_path=user_dir / "target.log")
    with tp.start():  # host/launch.py: ready line, or the end of its output
        r = run(venv, user_dir, "hsa-host", "--connect", tp.endpoint, "--rig", tp.rig, "status", "--json")
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)
        assert st["rig"] == tp.rig and st["state"] == "IDLE"
        r = run(venv, user_dir, "hsa-host", "--connect", tp.endpoint, "--rig", tp.rig, "status")
        assert r.returncode == 0 and f"rig {tp.rig}: IDLE" in r.stdout, r.stderr
        rc = tp.stop()
    assert rc == 0, tp.log()[-3000:]
    assert "Traceback" not in tp.log()
