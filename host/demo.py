"""``hsa-host demo``: the whole system in one command, on this machine.

Starts ``hsa-target`` (sim backend, a free loopback port, a unique rig id) as a child process,
waits for its liveliness token, runs one experiment from the host (ASTSMC on ``exp-40mm-5hz``, gains
from ``configs/gains/bench.toml``), records it to ``DIR/demo.mcap``, prints the indices, writes the
plots into ``DIR``, then stops the target with SIGTERM and checks that it exited with status 0.

:class:`TargetProcess` is also what the integration tests use to start targets.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hsa_rig.host.client import RigClient, RigError, RigUnreachable
from hsa_rig.host.extras import require_plotting

DEMO_CONTROLLER = "astsmc"
DEMO_TRAJECTORY = "exp-40mm-5hz"
DEMO_GAINS = "bench"


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def target_command() -> list[str]:
    """How to run hsa-target: the console script beside this interpreter, else ``-m`` the daemon."""
    exe = Path(sys.executable).parent / "hsa-target"
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("hsa-target")
    return [found] if found else [sys.executable, "-m", "hsa_rig.target.daemon"]


class TargetProcess:
    """An ``hsa-target`` child process on a free loopback port with a unique rig id."""

    def __init__(self, rig: str | None = None, port: int | None = None, args: Sequence[str] = (),
                 log_path: str | Path | None = None) -> None:
        self.rig = rig or f"demo-{uuid.uuid4().hex[:8]}"
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.cmd = [*target_command(), "--listen", self.endpoint, "--rig", self.rig, *args]
        self.log_path = Path(log_path) if log_path else None
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self, timeout: float = 15.0) -> TargetProcess:
        """Start it and wait until its ``alive`` token is visible (RigUnreachable if not in time)."""
        out = subprocess.DEVNULL
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
            out = self._log
        self.proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RigError(f"hsa-target exited with status {self.proc.returncode} before it was up "
                               f"({' '.join(self.cmd)}){self._tail()}")
            try:
                # client mode: fails at once while nothing listens yet (a peer would retry)
                with RigClient(self.endpoint, rig=self.rig, timeout=1.0, operator=False, mode="client") as c:
                    if c.wait_alive(timeout=0.5):
                        return self
            except RigUnreachable:
                pass
            if time.monotonic() > deadline:
                self.kill()
                raise RigUnreachable(f"hsa-target on {self.endpoint} (rig {self.rig}) not alive within "
                                     f"{timeout:g} s{self._tail()}")
            time.sleep(0.1)

    def _tail(self) -> str:
        if self.log_path is None or not self.log_path.is_file():
            return ""
        if self._log is not None:
            self._log.flush()
        lines = self.log_path.read_text(errors="replace").strip().splitlines()[-5:]
        return (": " + " | ".join(lines)) if lines else ""

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait; SIGKILL if it does not exit in ``timeout``. Returns the exit status."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL (what a crash looks like to the host)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(5)

    def __enter__(self) -> TargetProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.stop()
        if self._log is not None:
            self._log.close()


def run_demo(out_dir: str | Path, progress=None, log=print, timeout: float = 3.0) -> dict[str, Any]:
    """The demo; returns the run's result row plus ``target_exit``. Raises RigError on failure."""
    from hsa_rig.host.analysis import format_table

    require_plotting("demo (it writes plots)")  # before the target starts
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tp = TargetProcess(log_path=out / "target.log")
    log(f"starting hsa-target (sim backend) on {tp.endpoint}, rig id {tp.rig} (log: {tp.log_path})")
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


if __name__ == "__main__":  # python -m host.demo [DIR]
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    run_demo(sys.argv[1] if len(sys.argv) > 1 else "demo-out")
