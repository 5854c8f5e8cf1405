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
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent
UDP_GROUP = "239.74.163.2"
CLONE_NEWNET = 0x40000000
_counter = itertools.count()
_libc = ctypes.CDLL(None, use_errno=True)


# Evidence that this VM stalled a process under control (ARMED or RUNNING), independent of the
# readings a test checks:
STALL_US = 2000.0  # a target cycle this late: the VM took the loop's CPU for 2 periods (2.47 ms threw ASTSMC)
# and the emulator's own account (:func:`emulator_stalls`): SYNCs it took later than the read deadline
# after their arrival, and SYNCs it skipped (it was behind).
# For a miss of tracking (not of readings), also the loop's jitter or a hole in the readings:
JITTER_US = 500.0  # tracking miss: the loop's lateness p99 above this (cyclictest's, idle VM: 80-430 us)
CONTROL_FAULTS = frozenset({"tracking_error", "hold_oscillation", "valve_saturation"})  # the control's
# own detectors (target/safety.py): a trip of one is a miss of tracking, judged by tracking_stall
TRACK_CYCLES = 200  # tracking miss: its evidence lies in these cycles up to the largest error (0.2 s
# at 1 kHz, several periods of the slowest transient these loops ring down with)
HOLE_CYCLES = 3  # this many readings missing in a row: the VM took the emulator's CPU (a 5-cycle hole threw
# ASTSMC to Me 12 mm in a soak round, its loop never more than 1.3 ms late); real I/O nodes answer in µs

_EMU_STATUS = re.compile(r"SYNC taken .* after arrival \(late (\d+)\), .* skipped (\d+),")


def emulator_stalls(lines: list[str]) -> tuple[int, int] | None:
    """(index of the emulator's latest status line in ``lines``, its count of stall marks: SYNCs
    taken later than the deadline after their arrival + SYNCs skipped), or None before its first
    status line."""
    for i in range(len(lines) - 1, -1, -1):
        m = _EMU_STATUS.search(lines[i])
        if m:
            return i, sum(int(g) for g in m.groups())
    return None


def emulator_marks(bad: int) -> int:
    """How many of the emulator's stall marks make the evidence for ``bad`` bad readings: enough to
    account for half of them, and at least HOLE_CYCLES (a few late SYNCs happen in any run here)."""
    return max(HOLE_CYCLES, (bad + 1) // 2)


def emulator_marks_since(p: subprocess.Popen, mark: tuple[int, int] | None, timeout: float = 3.0) -> int:
    """The emulator's stall marks (``p``, started with ``--status-period``) since ``mark``
    (:func:`emulator_stalls` taken earlier; None: since it started), up to now: it waits for a
    status line written after this call. The count so covers from the last status line before the
    mark (up to a status period earlier) to the first after the call. 0 if no such line comes."""
    n0 = len(p.lines)
    end = time.monotonic() + timeout
    while True:
        now = emulator_stalls(p.lines)
        if now is not None and now[0] >= n0:
            return now[1] - (mark[1] if mark is not None else 0)
        if time.monotonic() > end:
            return 0
        time.sleep(0.05)


def emulator_stalled_since(p: subprocess.Popen, mark: tuple[int, int] | None, bad: int = 0) -> bool:
    """Whether the emulator reports emulator_marks(bad) stall marks since ``mark``
    (:func:`emulator_marks_since`)."""
    return emulator_marks_since(p, mark) >= emulator_marks(bad)


def longest_hole(valid) -> int:
    """The longest run of cycles without a valid reading (False in ``valid``)."""
    best = cur = 0
    for v in valid:
        cur = 0 if v else cur + 1
        best = max(best, cur)
    return best


def stall_evidence(lateness_us, valid=None) -> str | None:
    """What in these cycles shows a VM stall, or None: a cycle more than STALL_US late; with
    ``valid`` (reading valid per cycle; only for a miss of tracking), HOLE_CYCLES readings missing in
    a row, or the loop's lateness p99 above JITTER_US (its timing is the plant's physics where the
    emulator's plant runs on wall time)."""
    late = np.asarray(lateness_us, dtype=float)
    worst = float(late.max()) if late.size else 0.0
    p99 = float(np.percentile(late, 99)) if late.size and valid is not None else 0.0
    hole = longest_hole(valid) if valid is not None else 0
    if worst <= STALL_US and hole < HOLE_CYCLES and p99 <= JITTER_US:
        return None
    return (f"worst cycle lateness {worst:.0f} us, p99 {p99:.0f} us, longest run of missing readings "
            f"{hole} cycles")


def tracking_stall(lateness_us, valid, err, tripped: bool = False) -> str | None:
    """The evidence of a stall behind a miss of tracking, or None. It must lie in the TRACK_CYCLES
    cycles up to the largest error (``err``: |e| per cycle, NaN where the reading was lost), and for
    an attempt that ended in a fault of the control's detectors (``tripped``: tracking_error,
    hold_oscillation, valve_saturation) also in those up to the trip, its last cycle: a cycle more
    than STALL_US late there, or HOLE_CYCLES readings missing in a row; or, over the whole attempt,
    the loop's lateness p99 above JITTER_US. Scattered losses are no evidence (this VM's bus loses
    1-4 % of the readings: a window of 200 cycles nearly always has a few), nor are the emulator's
    stall marks anywhere in the attempt: beside CPU-bound work they come more than 10 times a
    second, so nearly every attempt of a second or more had some, and a real regression of
    tracking would have passed on a retry."""
    late = np.asarray(lateness_us, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    err = np.asarray(err, dtype=float)
    if not (late.size == valid.size == err.size):
        raise ValueError(f"lateness, valid and err differ in length: {late.size}, {valid.size}, {err.size}")
    p99 = float(np.percentile(late, 99)) if late.size else 0.0
    if p99 > JITTER_US:
        return f"the loop's lateness p99 {p99:.0f} us over the attempt"
    if not np.any(np.isfinite(err)):
        return stall_evidence(late, valid)  # no error value at all: judged on the whole attempt
    ends = {"the largest error": int(np.nanargmax(err))}
    if tripped:
        ends["the trip"] = late.size - 1
    for what, k in ends.items():
        w = slice(max(0, k - TRACK_CYCLES + 1), k + 1)
        worst, hole = float(late[w].max()), longest_hole(valid[w])
        if worst > STALL_US or hole >= HOLE_CYCLES:
            return (f"in the {w.stop - w.start} cycles up to {what}: worst lateness {worst:.0f} us, "
                    f"{hole} readings missing in a row")
    return None


def stall_found(lateness_us, valid, marks: int, bad: int, err=None, tripped: bool = False) -> str | None:
    """The evidence of a stall in an attempt, or None. For a miss of the readings (``valid`` None):
    :func:`stall_evidence` in the loop's cycles, else the emulator's ``marks`` since the attempt
    began when they account for ``bad`` bad readings (:func:`emulator_marks`). For a miss of
    tracking (``valid`` and ``err`` given): :func:`tracking_stall`, local to the largest error."""
    if valid is not None:
        if err is None:
            raise ValueError("a tracking miss needs err (|e| per cycle) beside valid")
        return tracking_stall(lateness_us, valid, err, tripped)
    why = stall_evidence(lateness_us, None)
    if why is None and marks >= emulator_marks(bad):
        why = f"the emulator took or skipped {marks} SYNCs late ({bad} readings bad)"
    return why


# How long a CAN test goes on retrying an attempt that this VM spoiled (each test states the evidence
# it takes for a stall): the VM has phases of tens of seconds to minutes in which its vCPUs stall for
# 5-10 ms several times a second (cyclictest sees them), and a count of tries alone was used up
# inside one such phase. One budget per test: nested retries share its deadline.
STALL_RETRY_S = 150.0
RETRY_MARK = "CAN-RETRY:"  # starts the line Retries.more prints for each attempt it allows


class Retries:
    """Attempts of one test step: iterate for attempt numbers 0, 1, ...; the body breaks (or
    returns) when an attempt succeeds, and after one that failed asks :meth:`more`, which allows
    another only with evidence of a stall: ``min_tries`` attempts in all, and more after those
    until ``deadline`` (monotonic time; default STALL_RETRY_S after the first attempt began)."""

    def __init__(self, min_tries: int, deadline: float | None = None) -> None:
        self.min_tries = min_tries
        self.deadline = deadline
        self.n = 0
        self.t0: float | None = None

    def __iter__(self) -> Iterator[int]:
        self.t0 = time.monotonic()
        if self.deadline is None:
            self.deadline = self.t0 + STALL_RETRY_S
        while True:
            yield self.n
            self.n += 1

    def more(self, stalled: bool) -> bool:
        """Whether another attempt may follow the current, failed one; ``stalled``: it has the
        evidence of a stall (the caller's rule), without which none may. Each attempt allowed is
        printed as a RETRY_MARK line (bench/can_soak.py counts them in the captured output)."""
        assert self.t0 is not None and self.deadline is not None
        again = stalled and (self.n + 1 < self.min_tries or time.monotonic() < self.deadline)
        if again:
            print(f"{RETRY_MARK} attempt {self.n + 1} failed, another follows ({self})", flush=True)
        return again

    def within_count(self) -> bool:
        """Whether the current attempt is one of the first ``min_tries - 1``: where a test took a
        count of tries without evidence before these budgets existed, it keeps that count."""
        return self.n + 1 < self.min_tries

    def __str__(self) -> str:
        return f"{self.n + 1} attempts in {time.monotonic() - (self.t0 or time.monotonic()):.0f} s"


# A driver (a host-side script run with Transport.popen) that takes attempts of one test step leaves
# the decision to take another to the test, which holds the evidence (the emulator's output): it says
# ATTEMPT_LINE as each attempt begins, FAILED_LINE + a JSON reason after one failed, then reads
# "again" or "stop" from stdin; its result is its last line, a JSON object. DRIVER_ASK is the
# driver's side, to paste into its source.
ATTEMPT_LINE = "ATTEMPT"
FAILED_LINE = "FAILED "
DRIVER_ASK = f"""
def attempt_begins():
    print({ATTEMPT_LINE!r}, flush=True)


def again(why):  # the test answers "again" only on evidence of a stall (tests/canenv.py drive)
    print({FAILED_LINE!r} + json.dumps(why), flush=True)
    return sys.stdin.readline().strip() == "again"
"""


def drive(tr: Transport, argv: list[str], emu: subprocess.Popen, tries: Retries, bad: int,
          slack: float = 60.0) -> tuple[dict, list]:
    """Run a driver (see DRIVER_ASK) in ``tr``'s namespace and answer it: after a failed attempt
    another is allowed by ``tries`` (Retries: its first ``min_tries`` on the count, as the drivers
    took before there were budgets; beyond them only with the emulator's stall marks in the failed
    attempt, :func:`emulator_stalled_since` with ``bad`` readings). The emulator must write status
    lines (``--status-period``). -> (the driver's result, the reasons of the failed attempts, each
    with the evidence found). AssertionError if it ends without a result, or is still running
    ``slack`` s after the budget's deadline."""
    p = tr.popen(argv, stdin=subprocess.PIPE)  # (stderr into p.lines too: a pipe nobody reads fills)
    failed: list = []
    it = iter(tries)
    mark = None
    i = 0
    start = time.monotonic()  # (the budget's deadline is set at the first attempt: a driver may hang before)
    try:
        while True:
            end = (tries.deadline if tries.deadline is not None else start + STALL_RETRY_S) + slack
            assert time.monotonic() < end, \
                f"the driver still runs {slack:g} s after the retry budget: {failed}"
            lines = p.lines
            if i >= len(lines):
                if p.poll() is not None and not p.reader.is_alive():
                    break
                time.sleep(0.02)
                continue
            line = lines[i].rstrip("\n")
            i += 1
            if line == ATTEMPT_LINE:
                next(it)
                mark = emulator_stalls(emu.lines)
            elif line.startswith(FAILED_LINE):
                counted = tries.within_count()
                stalled = counted or emulator_stalled_since(emu, mark, bad)
                why = "counted try" if counted else ("emulator stall marks" if stalled else "no stall")
                failed.append((json.loads(line[len(FAILED_LINE):]), why))
                go = tries.more(stalled)
                with contextlib.suppress(BrokenPipeError):  # (a driver that died: its exit says why)
                    p.stdin.write("again\n" if go else "stop\n")
                    p.stdin.flush()
        p.wait(10)
    finally:
        if p.poll() is None:
            tr.stop(p)
        with contextlib.suppress(OSError):
            p.stdin.close()
    out = "".join(p.lines)
    assert p.returncode == 0, f"driver exit {p.returncode}: {out[-2000:]}"
    results = [ln for ln in p.lines if ln.startswith("{")]
    assert results, f"the driver printed no result: {out[-2000:]}"
    return json.loads(results[-1]), failed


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


def transport_fixture(*kinds: str, name: str = "transport"):
    """A module-scoped pytest fixture ``name`` giving a transport of each of ``kinds`` in turn
    (parametrised when there are several), through :func:`pytest_transport`; closed after the module."""
    import pytest

    def fixture(request):
        tr = pytest_transport(request.param if len(kinds) > 1 else kinds[0])
        yield tr
        tr.close()

    params = list(kinds) if len(kinds) > 1 else None
    return pytest.fixture(scope="module", params=params, name=name)(fixture)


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
