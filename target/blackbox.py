"""The black box: the last seconds of cycles before a fault, written to disk when it latches.

The rows come from the shared telemetry ring (target/shm.py), which holds the last 16 s of cycles
whatever happens to the host. The communication process writes a file when it sees a fault event;
the real-time process writes one itself only when it ends with a fault and the communication process
is gone. One CSV file per fault, ``<dir>/blackbox-<rig>-<UTC time>-<fault>.csv``: a comment header
(rig, fault, detail, rows), then one row per cycle in ``TELEMETRY_FIELDS`` order plus ``t_mono``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from hsa_rig.target.control.registry import telemetry_layout


def write(directory: str | os.PathLike, rig_id: str, rows: np.ndarray, fault: str, detail: str) -> Path:
    """Write ``rows`` (n x (fields + 1)) to a new file in ``directory``; return its path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path = d / f"blackbox-{rig_id}-{stamp}-{fault}.csv"
    i = 1
    while path.exists():
        i += 1
        path = d / f"blackbox-{rig_id}-{stamp}-{fault}-{i}.csv"
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        f.write(f"# hsa-rig black box: rig {rig_id}, fault {fault}: {detail}\n")
        f.write(f"# {len(rows)} cycles, SI units (protocol/fields.py), t_mono = CLOCK_MONOTONIC s\n")
        f.write(",".join((*telemetry_layout().fields, "t_mono")) + "\n")
        # t_mono to the microsecond: at %.9g it kept 1 ms once the clock passed 1e5 s (28 h of uptime)
        np.savetxt(f, rows, delimiter=",", fmt=["%.9g"] * (rows.shape[1] - 1) + ["%.6f"])
    os.replace(tmp, path)
    return path


def read(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of a black-box file by name."""
    with open(path) as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    names = lines[0].strip().split(",")
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2) if len(lines) > 1 else np.zeros((0, len(names)))
    return {n: data[:, i] for i, n in enumerate(names)}
