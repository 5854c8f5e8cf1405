"""The one way to start an ``hsa-target`` child process: for ``hsa-host demo`` and every test.

>>> with start_target(["--rig-config", "bench"]) as tp:          # doctest: +SKIP
...     with RigClient(tp.endpoint, rig=tp.rig) as rig:
...         rig.status()["state"]

:class:`TargetProcess` runs this installation's ``hsa-target`` (:func:`target_command`) on a free
loopback port with a unique rig id, output (stdout and stderr) to a log file, and waits for the
daemon's ready line (:data:`READY`, printed by target/daemon.py once the session, the queryable,
the ``alive`` token and the loop exist). If the process exits or the line does not come in time,
:class:`TargetStartError` carries the command and the end of the log. :meth:`TargetProcess.stop`
sends SIGTERM and, if the process has not exited within the timeout, SIGKILL.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path

from hsa_rig.host.client import RigError

READY = "hsa-target ready"  # the daemon's line on stdout when it serves (target/daemon.py)
START_TIMEOUT_S = 20.0  # a cold start on the loaded 2-core dev VM takes up to ~5 s
_PORT_TRIES = 3  # a free port can be taken between our check and the daemon's bind


class TargetStartError(RigError):
    """hsa-target did not come up: it exited, or its ready line did not appear in time."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def target_command() -> list[str]:
    """This installation's hsa-target: the console script beside this interpreter, else ``python -m``."""
    exe = Path(sys.executable).parent / "hsa-target"
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "hsa_rig.target.daemon"]


class TargetProcess:
    """One ``hsa-target`` child: ``args`` are its options beyond ``--listen`` and ``--rig``.

    ``rig``: rig id (default a unique one); ``port``: loopback port (default a free one, retried if
    taken); ``log_path``: where its output goes (default ``target.log`` in a new temporary
    directory); ``blackbox_dir``: its ``--blackbox-dir``, default ``blackbox/`` beside the log, so a
    test's or the demo's black boxes stay with its other output instead of filling the user's
    ~/.local/state (not added when ``args`` name one); ``prefix``: a command to run it under
    (``ip netns exec NS``); ``command``: the hsa-target to run (default :func:`target_command`;
    another installation's, say); ``env``, ``cwd``: as for subprocess; ``proto``: the listening
    endpoint's protocol (``tls`` for a secured target, whose ``--security``/``--identity`` are in
    ``args``).
    """

    def __init__(self, args: Sequence[str] = (), *, rig: str | None = None, port: int | None = None,
                 log_path: str | Path | None = None, blackbox_dir: str | Path | None = None,
                 prefix: Sequence[str] = (),
                 command: Sequence[str] | None = None, env: Mapping[str, str] | None = None,
                 cwd: str | Path | None = None, proto: str = "tcp") -> None:
        self.args = list(args)
        self.rig = rig or f"t{uuid.uuid4().hex[:10]}"
        self._fixed_port = port is not None
        self.port = port or free_port()
        self.prefix = list(prefix)
        self.command = list(command) if command is not None else target_command()
        self.env = dict(env) if env is not None else None
        self.cwd = cwd
        self.proto = proto
        if log_path is None:  # a directory of its own: the log and the black boxes
            log_path = Path(tempfile.mkdtemp(prefix="hsa-target-")) / "target.log"
        self.log_path = Path(log_path)
        if not any(a == "--blackbox-dir" or a.startswith("--blackbox-dir=") for a in self.args):
            bb = Path(blackbox_dir) if blackbox_dir is not None else self.log_path.parent / "blackbox"
            self.args += ["--blackbox-dir", str(bb.resolve())]
        self.proc: subprocess.Popen | None = None
        self._log = None

    @property
    def endpoint(self) -> str:
        return f"{self.proto}/127.0.0.1:{self.port}"

    @property
    def cmd(self) -> list[str]:
        return [*self.prefix, *self.command, "--listen", self.endpoint, "--rig", self.rig, *self.args]

    def launch(self) -> TargetProcess:
        """Start the process without waiting (see :meth:`wait_ready`)."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=self.env,
                                     cwd=self.cwd)
        return self

    def start(self, timeout: float = START_TIMEOUT_S) -> TargetProcess:
        """Start it and wait for its ready line; TargetStartError (with the log's end) if it does not
        come. A port taken meanwhile by someone else is replaced by another free one."""
        for attempt in range(_PORT_TRIES):
            self.launch()
            try:
                return self.wait_ready(timeout)
            except TargetStartError:
                taken = self.proc.poll() is not None and "cannot listen" in self.log()
                if self._fixed_port or not taken or attempt == _PORT_TRIES - 1:
                    raise
                self._close_log()
                self.port = free_port()
        raise AssertionError("not reached")

    def log(self) -> str:
        """Everything the process has written so far."""
        if self._log is not None and not self._log.closed:
            self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def _tail(self, lines: int = 15) -> str:
        tail = self.log().strip().splitlines()[-lines:]
        return ("; its output ends:\n" + "\n".join(tail)) if tail else "; it wrote nothing"

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> TargetProcess:
        """Wait for the ready line. TargetStartError if the process exits first or the line does not
        appear within ``timeout`` s (then it is killed); the message has the end of its output."""
        if self.proc is None:
            raise TargetStartError("hsa-target was not started (call start() or launch())")
        deadline = time.monotonic() + timeout
        while True:
            if READY in self.log():
                return self
            if self.proc.poll() is not None:
                raise TargetStartError(f"hsa-target exited with status {self.proc.returncode} before it was "
                                       f"ready ({' '.join(self.cmd)}; log {self.log_path}){self._tail()}")
            if time.monotonic() > deadline:
                self.kill()
                raise TargetStartError(f"hsa-target on {self.endpoint} (rig {self.rig}) not ready within "
                                       f"{timeout:g} s, killed (log {self.log_path}){self._tail()}")
            time.sleep(0.05)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """Send ``sig`` (SIGTERM: the daemon puts the valve at null and exits 0), wait ``timeout`` s,
        then SIGKILL. Returns the exit status (negative: killed by that signal)."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._close_log()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL (what a crash looks like to the host)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self._close_log()

    def _close_log(self) -> None:
        if self._log is not None and not self._log.closed:
            self._log.close()

    def __enter__(self) -> TargetProcess:
        return self if self.proc is not None else self.start()

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.stop()
        self._close_log()


def start_target(args: Sequence[str] = (), *, timeout: float = START_TIMEOUT_S, **kw) -> TargetProcess:
    """Start an hsa-target (:class:`TargetProcess` keywords) and return it once it is ready."""
    return TargetProcess(args, **kw).start(timeout)
