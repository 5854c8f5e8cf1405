"""``hsa-host demo``: the whole system in one command, on this machine.

Starts ``hsa-target`` (sim backend, the bench rig with a desktop's overrun policy: ``demo_rig``, a
free loopback port, a unique rig id) as a child process with
host/launch.py (as the tests do), waits until it is ready, runs one experiment from the host (ASTSMC
on ``exp-40mm-5hz``, gains from ``configs/gains/bench.toml``), records it to ``DIR/demo.mcap``,
prints the indices, writes the plots into ``DIR``, then stops the target with SIGTERM and checks
that it exited with status 0.
"""

from __future__ import annotations

import os
import sys
import uuid
from pathlib import Path
from typing import Any

from hsa_rig.host.client import RigClient, RigError
from hsa_rig.host.extras import require_plotting
from hsa_rig.host.launch import TargetProcess

DEMO_CONTROLLER = "astsmc"
DEMO_TRAJECTORY = "exp-40mm-5hz"
DEMO_GAINS = "bench"
# the demo's overrun policy: missed deadlines of the rig's overrun_window (1000 cycles) that trip
# overrun. The bench rig's 50 is a rig's: a desktop or VM stalls the loop ~50 ms now and then (this
# project's VM: in CI of one stop and a fresh clone of the next), 50 missed deadlines; the sim plant
# steps one period per cycle (drivers/sim/backend.py), so a stall moves nothing. Every missed
# deadline is still counted and reported.
DEMO_OVERRUN_MAX = 900


def demo_rig(rig_config: str, out: Path) -> Path:
    """``rig_config`` (a preset or file) copied to ``out`` with its ``[loop] overrun_max`` set to
    DEMO_OVERRUN_MAX; the rest unchanged."""
    import re

    from hsa_rig.drivers.config import resolve_preset

    text = resolve_preset("rig", rig_config).read_text()
    line = f"overrun_max = {DEMO_OVERRUN_MAX}  # hsa-host demo (host/demo.py DEMO_OVERRUN_MAX)"
    new, n = re.subn(r"(?m)^overrun_max\s*=\s*\d+.*$", line, text, count=1)
    if n == 0:
        new, n = re.subn(r"(?m)^\[loop\]\s*$", "[loop]\n" + line, text, count=1)
    if n == 0:
        new = text + "\n[loop]\n" + line + "\n"
    p = out / "demo-rig.toml"
    p.write_text(new)
    return p


def run_demo(out_dir: str | Path, progress=None, log=print, timeout: float = 3.0,
             rig_config: str = "bench") -> dict[str, Any]:
    """The demo; returns the run's result row plus ``target_exit``. Raises RigError on failure.
    ``rig_config``: the target's rig preset or file (``hsa-target --rig-config``), run with
    :func:`demo_rig`'s overrun policy."""
    from hsa_rig.host.analysis import format_table

    require_plotting("demo (it writes plots)")  # before the target starts
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig_file = demo_rig(rig_config, out)
    tp = TargetProcess(["--rig-config", str(rig_file)], rig=f"demo-{uuid.uuid4().hex[:8]}",
                       log_path=out / "target.log")
    log(f"starting hsa-target (sim backend) on {tp.endpoint}, rig id {tp.rig} (log: {tp.log_path})")
    log(f"rig {rig_config} with overrun_max {DEMO_OVERRUN_MAX} of 1000 cycles ({rig_file}): this "
        f"machine is not a real-time target; on a rig, hsa-target --rig-config {rig_config} keeps its own")
    tp.start()
    try:
        with RigClient(tp.endpoint, rig=tp.rig, timeout=timeout) as rig:
            log(f"running {DEMO_CONTROLLER} on {DEMO_TRAJECTORY} (gains: configs/gains/{DEMO_GAINS}.toml)")
            res = rig.run_experiment(DEMO_CONTROLLER, DEMO_GAINS, DEMO_TRAJECTORY, out / "demo.mcap",
                                     plot_dir=out, progress=progress, overwrite=True)
    finally:
        rc = tp.stop()
    res["target_exit"] = rc
    log(format_table([{**res, "rig": str(res.get("rig")), "reference": str(res.get("reference")),
                       "controller": str(res.get("controller"))}], with_paper=False))
    log(f"{res['samples']} samples recorded to {res['mcap']}, {res['lost']} lost; "
        f"indices over {res['evaluated']} RUNNING samples after the {res['skip_s']:g} s fade-in")
    for p in res["plots"]:
        log(f"plot: {p}")
    if rc != 0:
        raise RigError(f"hsa-target exited with status {rc} after SIGTERM (expected 0; see {tp.log_path})")
    log("hsa-target stopped (SIGTERM, exit status 0)")
    return res


if __name__ == "__main__":  # python -m hsa_rig.host.demo [DIR]
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    run_demo(sys.argv[1] if len(sys.argv) > 1 else "demo-out")
