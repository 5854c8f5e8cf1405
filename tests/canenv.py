"""CAN transports for the tests and benchmarks: a private network namespace per transport.

* ``udp_multicast``: python-can's UDP multicast bus inside a fresh network namespace whose only
  interface is ``lo`` (up, multicast on, route 224.0.0.0/4 via lo, hop limit 0), so no datagram can
  leave the namespace and concurrent runs cannot hear each other. Needs root (ip netns).
* ``socketcan``: a ``vcan0`` created inside such a namespace (``ip link add vcan0 type vcan``), when
  the kernel has the vcan module. This machine has none: that parametrisation is skipped.

Every process of a test (emulator, target, host) runs with :meth:`Transport.wrap` (``ip netns exec``);
the test process itself opens buses inside the namespace with :meth:`Transport.inside`, which moves
only the calling thread into it (setns(2)) for the duration of the ``with`` block. A socket keeps
the namespace it was created in, so the bus stays usable from any thread afterwards.

``HSA_REQUIRE_CAN=1`` (set by .ci/run) turns "udp_multicast unavailable" into a test failure instead
of a skip; vcan stays optional (the kernel may simply not have it).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent
UDP_GROUP = "239.74.163.2"
CLONE_NEWNET = 0x40000000
_counter = itertools.count()
_libc = ctypes.CDLL(None, use_errno=True)


class Unavailable(RuntimeError):
    """The transport cannot be set up here; the message says why."""


def require_can() -> bool:
    return os.environ.get("HSA_REQUIRE_CAN", "") not in ("", "0")


def _run(argv: list[str], check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(argv, capture_output=True, text=True, timeout=20)
    if check and p.returncode != 0:
        raise Unavailable(f"{' '.join(argv)}: exit {p.returncode}: {p.stderr.strip() or p.stdout.strip()}")
    return p


def _setns(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        if _libc.setns(fd, CLONE_NEWNET) != 0:
            e = ctypes.get_errno()
            raise OSError(e, f"setns({path}): {os.strerror(e)}")
    finally:
        os.close(fd)


def _pump(p: subprocess.Popen) -> None:
    for line in p.stdout:
        p.lines.append(line)


class Transport:
    """One CAN transport in its own network namespace. Use as a context manager (or call close)."""

    kind = ""

    def __init__(self) -> None:
        if os.geteuid() != 0:
            raise Unavailable("network namespaces need root")
        self.ns = f"hsa-{os.getpid()}-{next(_counter)}"
        self.procs: list[subprocess.Popen] = []
        self._closed = False
        _run(["ip", "netns", "add", self.ns])
        atexit.register(self.close)  # a script that dies early still leaves nothing behind
        try:
            self._ns_cmd("ip", "link", "set", "lo", "up")
            self._setup()
        except BaseException:
            self.close()
            raise

    def _ns_cmd(self, *argv: str) -> None:
        _run(["ip", "netns", "exec", self.ns, *argv])

    def _setup(self) -> None:
        raise NotImplementedError

    # --- what the code under test gets -----------------------------------------------------------

    interface = ""
    channel = ""
    options: dict = {}

    def can_cfg(self) -> dict:
        """A raw ``[can]`` table for CanBackend / parse_can_config."""
        return {"interface": self.interface, "channel": self.channel, "options": dict(self.options)}

    def cli(self) -> list[str]:
        return ["--can-interface", self.interface, "--can-channel", self.channel]

    def toml(self) -> str:
        """The ``[can]`` section as TOML text (for a rig config or ``--config`` file)."""
        lines = ["[can]", f'interface = "{self.interface}"', f'channel = "{self.channel}"']
        if self.options:
            lines.append("[can.options]")
            lines += [f"{k} = {v!r}" if not isinstance(v, bool) else f"{k} = {str(v).lower()}"
                      for k, v in self.options.items()]
        return "\n".join(lines) + "\n"

    def write_config(self, path: str | os.PathLike | None = None) -> str:
        """Write :meth:`toml` to ``path`` (default: a file in the namespace's temp dir); return it."""
        if path is None:
            self._tmp = getattr(self, "_tmp", None) or tempfile.mkdtemp(prefix=f"{self.ns}-")
            path = Path(self._tmp) / "can.toml"
        Path(path).write_text(self.toml())
        return str(path)

    def rig_config(self, base: str = "bench", path: str | os.PathLike | None = None) -> str:
        """A rig config file: preset ``base`` plus this transport's [can] section; return its path."""
        from hsa_rig.drivers.config import resolve_preset

        if path is None:
            self._tmp = getattr(self, "_tmp", None) or tempfile.mkdtemp(prefix=f"{self.ns}-")
            path = Path(self._tmp) / f"{base}-{self.kind}.toml"
        text = resolve_preset("rig", base).read_text()
        if "\n[can]" in "\n" + text:
            raise ValueError(f"rig preset {base} already has a [can] section")
        Path(path).write_text(text + "\n" + self.toml())
        return str(path)

    # --- processes -------------------------------------------------------------------------------

    def wrap(self, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns, *argv]

    def popen(self, argv: list[str], **kw) -> subprocess.Popen:
        """Start ``argv`` inside the namespace; it is killed at :meth:`close` if still running."""
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.STDOUT)
        kw.setdefault("text", True)
        kw.setdefault("cwd", str(REPO))
        p = subprocess.Popen(self.wrap(argv), **kw)
        p.lines = []  # every output line, appended by a reader thread (the pipe never fills)
        p.reader = threading.Thread(target=_pump, args=(p,), daemon=True)
        p.reader.start()
        self.procs.append(p)
        return p

    def run(self, argv: list[str], timeout: float = 60.0, **kw) -> subprocess.CompletedProcess:
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        kw.setdefault("cwd", str(REPO))
        return subprocess.run(self.wrap(argv), timeout=timeout, **kw)

    @contextlib.contextmanager
    def inside(self) -> Iterator[None]:
        """Move the calling thread into the namespace for the block (sockets made here stay there)."""
        own = f"/proc/self/task/{threading.get_native_id()}/ns/net"
        back = os.open(own, os.O_RDONLY)
        try:
            _setns(f"/run/netns/{self.ns}")
            try:
                yield
            finally:
                if _libc.setns(back, CLONE_NEWNET) != 0:
                    raise OSError(ctypes.get_errno(), "setns back to the original namespace failed")
        finally:
            os.close(back)

    def stop(self, p: subprocess.Popen, timeout: float = 10.0) -> str:
        """SIGTERM ``p``, wait, SIGKILL if needed; return its whole output."""
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
        reader = getattr(p, "reader", None)
        if reader is not None:
            reader.join(5)
        return "".join(getattr(p, "lines", []))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(Exception):
                    self.stop(p, timeout=5)
        self.procs.clear()
        _run(["ip", "netns", "del", self.ns], check=False)
        tmp = getattr(self, "_tmp", None)
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{self.kind} in netns {self.ns}>"


class UdpNetns(Transport):
    kind = "udp_multicast"
    interface = "udp_multicast"
    channel = UDP_GROUP
    options = {"hop_limit": 0}

    def _setup(self) -> None:
        self._ns_cmd("ip", "link", "set", "lo", "multicast", "on")
        self._ns_cmd("ip", "route", "add", "224.0.0.0/4", "dev", "lo")


class VcanNetns(Transport):
    kind = "socketcan"
    interface = "socketcan"
    channel = "vcan0"
    options: dict = {}

    def _setup(self) -> None:
        self._ns_cmd("ip", "link", "add", "dev", "vcan0", "type", "vcan")
        self._ns_cmd("ip", "link", "set", "vcan0", "up")


KINDS = {"udp_multicast": UdpNetns, "socketcan": VcanNetns}


def make(kind: str) -> Transport:
    """Create the transport or raise Unavailable."""
    return KINDS[kind]()


def pytest_transport(kind: str):
    """For a pytest fixture: the transport, or pytest.skip / pytest.fail (HSA_REQUIRE_CAN) with why."""
    import pytest

    try:
        return make(kind)
    except Unavailable as exc:
        if kind == "udp_multicast" and require_can():
            pytest.fail(f"HSA_REQUIRE_CAN=1 but the udp_multicast namespace is unavailable: {exc}")
        pytest.skip(f"{kind} unavailable: {exc}")


def wait_for_line(p: subprocess.Popen, needle: str, timeout: float, start: int = 0) -> str:
    """Wait until a line containing ``needle`` appears in ``p.lines`` (from index ``start``) of a
    process started with :meth:`Transport.popen`; return it. TimeoutError shows the output so far."""
    end = time.monotonic() + timeout
    i = start
    while True:
        lines = p.lines
        while i < len(lines):
            if needle in lines[i]:
                return lines[i]
            i += 1
        if p.poll() is not None and not p.reader.is_alive():
            break
        if time.monotonic() > end:
            break
        time.sleep(0.02)
    raise TimeoutError(f"no line with {needle!r} within {timeout:g} s (exit {p.poll()}); "
                       f"output so far: {''.join(p.lines)[-3000:]}")
