#!/usr/bin/env python3
"""Project tasks that need nothing but python3: set up the venv, run the demo, the tests, benchmarks.

    python3 dev.py demo     # venv + install, then the demo experiment (target on the simulated plant)
    python3 dev.py test     # venv + install, then ruff and the whole pytest suite
    python3 dev.py bench    # the benchmarks under bench/ (long: loop timing runs 60 s each)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / "bin"


def run(*cmd: str | os.PathLike) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    r = subprocess.run([str(c) for c in cmd], cwd=ROOT)
    if r.returncode != 0:
        sys.exit(r.returncode)


def setup() -> None:
    stamp = VENV / ".installed"
    newest = max((ROOT / "pyproject.toml").stat().st_mtime, (ROOT / "dev.py").stat().st_mtime)
    if stamp.exists() and stamp.stat().st_mtime >= newest and (BIN / "hsa-host").exists():
        return
    if not (BIN / "python").exists():
        run(sys.executable, "-m", "venv", VENV)
    run(BIN / "python", "-m", "pip", "install", "-q", "--upgrade", "pip")
    run(BIN / "python", "-m", "pip", "install", "-q", "-e", ".[dev]")  # dev includes host: demo plots
    stamp.touch()


def main(argv: list[str]) -> None:
    task = argv[0] if argv else "help"
    rest = argv[1:]
    if task == "setup":
        setup()
    elif task == "demo":
        setup()
        run(BIN / "hsa-host", "demo", "--out", "out/demo", *rest)
    elif task == "test":
        setup()
        run(BIN / "ruff", "check", ".")
        run(BIN / "pytest", "-q", *rest)
    elif task == "bench":
        setup()
        for b in sorted((ROOT / "bench").glob("bench_*.py")):
            run(BIN / "python", b, *rest)
    else:
        print(__doc__)
        sys.exit(0 if task == "help" else 2)


if __name__ == "__main__":
    main(sys.argv[1:])
