"""The shared memory between the communication process and the real-time process.

One file under ``/dev/shm`` (``hsa-<rig>-<pid>``), mapped by both processes, holds:

- a header of int64 words (:class:`W`): who is alive (heartbeats both ways), the real-time state
  read every cycle (mode, seq), the urgent channels (``estop`` request/acknowledge, ``shutdown``);
- the telemetry ring: float64 rows in ``TELEMETRY_FIELDS`` order plus one last column, the
  CLOCK_MONOTONIC time at which the sample's cycle started; the real-time process writes it, the
  publisher reads it; it is also the black box (the last ``capacity`` cycles, 16 s at 1 kHz);
- the lateness and TET windows (float64, one slot per cycle, mod ``STATS_WINDOW``) whose
  percentiles the communication process computes for the status;
- two single-producer / single-consumer byte rings: the *inbox* (commands, comms -> real-time) and
  the *outbox* (results, events, status snapshots, real-time -> comms), length-prefixed pickles.

Why a plain ``mmap`` of a ``/dev/shm`` file and not ``multiprocessing.shared_memory``: in Python
3.11 every process that attaches a SharedMemory registers it with a resource tracker that unlinks
it when that process exits (and warns of a "leak"); opting out (``track=False``) exists only from
3.13. A file we create, map and unlink ourselves has none of that, and ``ls /dev/shm`` shows it.

Lock-free SPSC protocol: each ring has a ``head`` (bytes written, only the producer stores it) and a
``tail`` (bytes read, only the consumer stores it), both ever-increasing int64 words. The producer
copies a record in, then stores ``head``; the consumer reads ``head``, copies the record out, then
stores ``tail``. Aligned int64 stores are atomic on x86-64 and aarch64, and x86-64 keeps stores in
order (TSO), so a consumer never sees a head before the bytes under it. CPython issues no fences:
on a weakly ordered CPU (aarch64) a record could in principle be seen early; the telemetry reader
checks each row's own ``seq`` column for that reason. Producers within one process serialise with a
lock (:class:`ByteRing` ``lock``); the real-time process has one thread.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import pickle
import struct
import threading
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = 0x4853415249473031  # "HSARIG01"
STATS_WINDOW = 4096  # cycles in the lateness/TET percentile window (~4 s at 1 kHz)
RING_ROWS = 1 << 14  # telemetry ring: 16.4 s at 1 kHz
INBOX_BYTES = 16 << 20  # commands; a trajectory command is at most protocol's payload limit
OUTBOX_BYTES = 4 << 20
REASON_BYTES = 256
HEADER_WORDS = 64
_LEN = struct.Struct("<q")


class W(IntEnum):
    """Header word indices (int64 each)."""

    MAGIC = 0
    RT_PID = 1
    READY = 2  # 1 once the real-time process runs its loop, -1 if it failed to start
    RT_BEAT = 3  # cycles run by the real-time process (its heartbeat)
    COMMS_BEAT = 4  # incremented by the communication process while it serves the outbox
    MODE = 5  # target.cycle.Mode of the last cycle
    SEQ = 6  # seq of the last completed cycle
    ESTOP_REQ = 7  # incremented by comms (reason in the reason area before it)
    ESTOP_ACK = 8  # = ESTOP_REQ once the real-time process has tripped for it
    ESTOP_SEQ = 9  # seq of the cycle that tripped it
    SHUTDOWN = 10  # comms sets 1: the real-time process disarms, nulls the valve and exits
    TEL_HEAD = 11  # telemetry rows written
    IN_HEAD = 12
    IN_TAIL = 13
    OUT_HEAD = 14
    OUT_TAIL = 15
    OVERRUNS = 16
    MISSED = 17
    MAX_LATE_NS = 18
    MAX_TET_NS = 19
    EXIT_CODE = 20  # set by the real-time process just before it exits
    ESTOP_NS = 21  # CLOCK_MONOTONIC ns at which the cycle tripped for ESTOP_ACK (set before it)


class Layout:
    """Byte offsets of the regions, from the sizes (both processes compute the same)."""

    def __init__(self, ring_rows: int = RING_ROWS, inbox: int = INBOX_BYTES, outbox: int = OUTBOX_BYTES,
                 ncols: int | None = None) -> None:
        if ncols is None:  # the registered controllers' telemetry layout, plus t_mono
            from hsa_rig.target.control.registry import telemetry_layout

            ncols = len(telemetry_layout().fields) + 1
        self.ring_rows, self.inbox, self.outbox, self.ncols = ring_rows, inbox, outbox, ncols
        off = HEADER_WORDS * 8
        self.reason = off
        off += REASON_BYTES
        self.ring = off
        off += ring_rows * ncols * 8
        self.lat = off
        off += STATS_WINDOW * 8
        self.tet = off
        off += STATS_WINDOW * 8
        self.in_off = off
        off += inbox
        self.out_off = off
        off += outbox
        self.size = off


class ByteRing:
    """SPSC ring of length-prefixed records in ``buf`` (see the module docstring for the protocol)."""

    def __init__(self, buf: memoryview, words: np.ndarray, head: int, tail: int) -> None:
        self.buf = buf
        self.cap = len(buf)
        self.w = words
        self.h, self.t = int(head), int(tail)
        self.lock = threading.Lock()  # producers within one process

    def _copy_in(self, pos: int, data: bytes | memoryview) -> None:
        i = pos % self.cap
        n = len(data)
        first = min(n, self.cap - i)
        self.buf[i:i + first] = data[:first]
        if first < n:
            self.buf[0:n - first] = data[first:]

    def _copy_out(self, pos: int, n: int) -> bytes:
        i = pos % self.cap
        first = min(n, self.cap - i)
        if first == n:
            return bytes(self.buf[i:i + n])
        return bytes(self.buf[i:i + first]) + bytes(self.buf[0:n - first])

    def free(self) -> int:
        return self.cap - (int(self.w[self.h]) - int(self.w[self.t]))

    def put(self, data: bytes) -> bool:
        """Append one record; False (nothing written) if it does not fit now."""
        need = _LEN.size + len(data)
        if need > self.cap:
            raise ValueError(f"record of {len(data)} bytes exceeds the ring ({self.cap} bytes)")
        with self.lock:
            head = int(self.w[self.h])
            if self.cap - (head - int(self.w[self.t])) < need:
                return False
            self._copy_in(head, _LEN.pack(len(data)))
            self._copy_in(head + _LEN.size, data)
            self.w[self.h] = head + need  # publish after the bytes
        return True

    def get(self) -> bytes | None:
        """The oldest record, or None if there is none (consumer side, one thread)."""
        tail = int(self.w[self.t])
        if int(self.w[self.h]) == tail:
            return None
        (n,) = _LEN.unpack(self._copy_out(tail, _LEN.size))
        data = self._copy_out(tail + _LEN.size, n)
        self.w[self.t] = tail + _LEN.size + n
        return data

    def pending(self) -> bool:
        return int(self.w[self.h]) != int(self.w[self.t])

    def next_len(self) -> int:
        """Bytes of the oldest record (-1 if none), without taking it."""
        tail = int(self.w[self.t])
        if int(self.w[self.h]) == tail:
            return -1
        return _LEN.unpack(self._copy_out(tail, _LEN.size))[0]

    def put_obj(self, obj: Any) -> bool:
        return self.put(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))

    def get_obj(self) -> Any:
        b = self.get()
        return None if b is None else pickle.loads(b)


class Shm:
    """The mapped region. :meth:`create` (communication process) or :meth:`attach` (real-time)."""

    def __init__(self, path: Path, mm: mmap.mmap, layout: Layout, owner: bool) -> None:
        self.path, self.mm, self.layout, self.owner = path, mm, layout, owner
        L = layout
        self.words = np.frombuffer(mm, dtype=np.int64, count=HEADER_WORDS, offset=0)
        self.ring = np.frombuffer(mm, dtype=np.float64, count=L.ring_rows * L.ncols,
                                  offset=L.ring).reshape(L.ring_rows, L.ncols)
        self.lateness_us = np.frombuffer(mm, dtype=np.float64, count=STATS_WINDOW, offset=L.lat)
        self.tet_us = np.frombuffer(mm, dtype=np.float64, count=STATS_WINDOW, offset=L.tet)
        view = memoryview(mm)
        self._reason = view[L.reason:L.reason + REASON_BYTES]
        self.inbox = ByteRing(view[L.in_off:L.in_off + L.inbox], self.words, W.IN_HEAD, W.IN_TAIL)
        self.outbox = ByteRing(view[L.out_off:L.out_off + L.outbox], self.words, W.OUT_HEAD, W.OUT_TAIL)

    @classmethod
    def create(cls, name: str, layout: Layout | None = None) -> Shm:
        layout = layout or Layout()
        path = shm_dir() / name
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, layout.size)
            mm = mmap.mmap(fd, layout.size)
        finally:
            os.close(fd)
        shm = cls(path, mm, layout, owner=True)
        shm.words[W.MAGIC] = MAGIC
        return shm

    @classmethod
    def attach(cls, path: str | os.PathLike, layout: Layout | None = None) -> Shm:
        layout = layout or Layout()
        fd = os.open(path, os.O_RDWR)
        try:
            if os.fstat(fd).st_size != layout.size:
                raise ValueError(f"{path}: size {os.fstat(fd).st_size} is not the layout's {layout.size}")
            mm = mmap.mmap(fd, layout.size)
        finally:
            os.close(fd)
        shm = cls(Path(path), mm, layout, owner=False)
        if int(shm.words[W.MAGIC]) != MAGIC:
            raise ValueError(f"{path}: not an hsa-rig shared-memory region")
        return shm

    # --- the urgent channel ----------------------------------------------------------------------

    def set_reason(self, text: str) -> None:
        b = text.encode("utf-8", "replace")[:REASON_BYTES - 1]
        self._reason[:len(b)] = b
        self._reason[len(b):len(b) + 1] = b"\0"

    def reason(self) -> str:
        raw = bytes(self._reason)
        return raw.split(b"\0", 1)[0].decode("utf-8", "replace")

    # --- telemetry ring (the reader side) --------------------------------------------------------

    def read_rows(self, tail: int, max_rows: int | None = None) -> tuple[np.ndarray, int, int]:
        """Rows ``tail .. head-1`` (at most ``max_rows``) as a copy -> (block, new_tail, lost).

        ``lost`` rows were overwritten before the reader got to them (the seq gap shows it too)."""
        cap = self.layout.ring_rows
        head = int(self.words[W.TEL_HEAD])
        lost = 0
        if head - tail > cap - 64:  # keep a margin: the writer may be inside buf[head]
            new_tail = head - (cap - 64)
            lost, tail = new_tail - tail, new_tail
        if max_rows is not None:
            head = min(head, tail + max_rows)
        if head <= tail:
            return self.ring[:0].copy(), tail, lost
        idx = np.arange(tail, head) % cap
        return self.ring[idx], head, lost  # fancy indexing copies

    def last_rows(self, n: int) -> np.ndarray:
        """The last ``n`` rows written (at most the ring less a margin), oldest first: the black box."""
        head = int(self.words[W.TEL_HEAD])
        n = min(n, head, self.layout.ring_rows - 64)
        return self.read_rows(head - n)[0]

    def close(self) -> None:
        for a in ("words", "ring", "lateness_us", "tet_us"):
            setattr(self, a, None)
        self._reason.release()
        self.inbox.buf.release()
        self.outbox.buf.release()
        with contextlib.suppress(BufferError):  # a view still alive: the mapping goes with the process
            self.mm.close()
        if self.owner:
            self.unlink()

    def unlink(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)


def shm_dir() -> Path:
    """Where the regions live: ``/dev/shm``, or ``$TMPDIR`` (``/tmp``) without one."""
    return Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(os.environ.get("TMPDIR", "/tmp"))


def remove_stale(rig_id: str) -> list[Path]:
    """Unlink the regions ``hsa-<rig_id>-<pid>`` whose comms process is gone -> the paths removed.

    A target removes its region when it ends, but when both of its processes are SIGKILLed at once
    nobody does, and every such crash would leave 20 MB in RAM-backed ``/dev/shm``. Only regions of
    this rig with our magic word and a pid that no longer exists are touched (a live pid, even a
    reused one, keeps its file)."""
    removed = []
    prefix = f"hsa-{rig_id}-"
    for path in shm_dir().glob(f"{prefix}*"):
        pid = path.name[len(prefix):]
        if not pid.isdigit():
            continue  # another rig whose id extends this one (rig-1 vs rig-1-b)
        try:
            os.kill(int(pid), 0)
            continue  # alive (or not ours to signal): keep
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        try:
            with open(path, "rb") as f:
                magic = f.read(8)
        except OSError:
            continue
        if len(magic) == 8 and struct.unpack("=q", magic)[0] == MAGIC:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            removed.append(path)
    return removed
