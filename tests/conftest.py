"""Shared test helpers (small on purpose).

- :func:`free_port`: a TCP port on 127.0.0.1 that was free a moment ago (bind to port 0).
- :func:`zenoh_session`: a raw zenoh session that connects to a loopback endpoint, scouting off.
- fixture ``start_target`` (``start_target_module`` for one per test module): a factory;
  ``start_target(*args)`` launches the real ``hsa-target`` on a free loopback port with a unique rig
  id, waits for its ``ready`` line, and returns a :class:`TargetProc` (``.endpoint``, ``.rig``,
  ``.proc``, ``.log_path``, ``.stop() -> exit code``). Every process it started is killed at teardown.
- fixture ``zenoh_connect``: a factory of raw sessions (:func:`zenoh_session`), closed at teardown.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
HSA_TARGET = [sys.executable, "-m", "hsa_rig.target.daemon"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_session(endpoint: str):
    """A peer session connected to ``endpoint`` (loopback), multicast scouting and gossip off."""
    import zenoh

    conf = zenoh.Config.from_file(str(REPO / "configs" / "zenoh" / "host.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


class TargetProc:
    def __init__(self, args: list[str], log_path: Path) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.rig = f"t{uuid.uuid4().hex[:10]}"
        self.log_path = log_path
        self.cmd = [*HSA_TARGET, "--listen", self.endpoint, "--rig", self.rig, *args]
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, cwd=REPO)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout: float = 20.0) -> TargetProc:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if "hsa-target ready" in self.log():
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"hsa-target exited {self.proc.returncode}:\n{self.log()[-3000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"hsa-target not ready within {timeout} s:\n{self.log()[-3000:]}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Send ``sig`` and wait; returns the exit code (kills it if it does not exit)."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode


def _starter(directory: Path):
    started: list[TargetProc] = []

    def start(*args: str, ready: bool = True) -> TargetProc:
        t = TargetProc(list(args), directory / f"target-{len(started)}-{uuid.uuid4().hex[:6]}.log")
        started.append(t)
        return t.wait_ready() if ready else t

    def cleanup() -> None:
        for t in started:
            if t.proc.poll() is None:
                t.proc.kill()
                t.proc.wait(5)
            if not t._log.closed:
                t._log.close()

    return start, cleanup


@pytest.fixture
def start_target(tmp_path):
    start, cleanup = _starter(tmp_path)
    yield start
    cleanup()


@pytest.fixture(scope="module")
def start_target_module(tmp_path_factory):
    """As ``start_target``, for a target shared by the tests of one module."""
    start, cleanup = _starter(tmp_path_factory.mktemp("target"))
    yield start
    cleanup()


@pytest.fixture
def zenoh_connect():
    """Factory: ``zenoh_connect(endpoint)`` -> session (see :func:`zenoh_session`), closed at teardown."""
    sessions = []

    def connect(endpoint: str):
        s = zenoh_session(endpoint)
        sessions.append(s)
        return s

    yield connect
    for s in sessions:
        if not s.is_closed():
            s.close()
