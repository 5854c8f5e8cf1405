"""A lean receive and send path for python-can's ``udp_multicast`` bus, on python-can's own socket.

python-can opens the bus (socket, group membership, kernel receive stamps, its options), and a
frame on the wire stays python-can's: a msgpack map of the message's fields, so that python-can's
own peers (``can.Bus(interface="udp_multicast")``, ``can.viewer``, loggers) interoperate
(tests/test_can_leanudp.py checks both directions). What this module leaves out is python-can's
per-frame machinery: a received frame is one ``select`` (skipped when not waiting), ``recvmsg``
with its kernel stamp and ``msgpack.unpackb`` into a small :class:`Frame`, not a validated
``can.Message`` through ``BusABC.recv``; a sent frame is one ``msgpack.packb`` of the same map and
``sendto``. bench/bench_can_io.py measures both paths; on this project's 2-vCPU VM, in a quiet
spell, one receive took 13 us against python-can's 22 us, one send 14 us against 17 us (medians
of 20 rounds; a probe in a noisy spell saw python-can's receive at 46-51 us, this one's at 15). On
udp_multicast every member of the group receives every frame, its own too, so a node pays a
receive for each of its own sends as well: the CAN backend three in each read's 500 us window
(its SYNC's echo, then the two A/D frames), the emulator one for the SYNC it answers.

Used by drivers/can/bus.py ``open_bus`` for ``[can] io = "auto"`` (the default) on udp_multicast;
``io = "python-can"`` keeps python-can's path. Frames python-can would refuse (undecodable, a CAN
FD frame on a bus without FD) raise ``can.CanOperationError`` / are skipped as there.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import struct
import time
from typing import Any

import can
import msgpack

SO_TIMESTAMPNS = 35  # (linux/asm-generic/socket.h; python-can asks for it the same way)
_TIMESPEC = struct.Struct("@ll")


class Frame:
    """A received frame: the fields the CAN backend and the emulator read (a ``can.Message`` has
    them too, so code written for either takes both)."""

    __slots__ = ("arbitration_id", "data", "timestamp", "is_error_frame", "is_extended_id",
                 "is_remote_frame", "dlc")

    def __init__(self, arbitration_id: int, data: bytes, timestamp: float, is_error_frame: bool,
                 is_extended_id: bool, is_remote_frame: bool, dlc: int) -> None:
        self.arbitration_id = arbitration_id
        self.data = data
        self.timestamp = timestamp
        self.is_error_frame = is_error_frame
        self.is_extended_id = is_extended_id
        self.is_remote_frame = is_remote_frame
        self.dlc = dlc

    def __repr__(self) -> str:
        return f"Frame(0x{self.arbitration_id:X}, {bytes(self.data).hex()}, t={self.timestamp:.6f})"


class LeanUdpMulticast:
    """``recv``/``send``/``shutdown`` of a python-can ``UdpMulticastBus`` (``bus``), taken off its
    socket directly; anything else is the wrapped bus's."""

    def __init__(self, bus: can.BusABC) -> None:
        mc = getattr(bus, "_multicast", None)
        sock = getattr(mc, "_socket", None)
        dest = getattr(mc, "_send_destination", None)
        if not isinstance(sock, socket.socket) or dest is None:
            raise TypeError(f"not a python-can udp_multicast bus with the expected internals: {bus!r}")
        if not getattr(mc, "timestamp_nanosecond", False):  # (python-can's receive stamps another way)
            raise TypeError("python-can's udp_multicast socket has no SO_TIMESTAMPNS receive stamps")
        self._bus = bus
        self._sock = sock
        self._dest = dest
        self._max = int(getattr(mc, "max_buffer", 4096))
        self._anc = socket.CMSG_SPACE(_TIMESPEC.size)
        self._fd_ok = getattr(bus, "protocol", None) is can.CanProtocol.CAN_FD
        # receives go through a second socket object on a dup of the descriptor: python-can gives
        # its own a timeout for sends, and CPython then polls before every receive on it; on this
        # one (no timeout) a receive that must not wait is one recvmsg(MSG_DONTWAIT)
        self._rsock = socket.socket(fileno=os.dup(sock.fileno()))
        self.channel_info = getattr(bus, "channel_info", "udp_multicast (lean)")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def fileno(self) -> int:
        return self._sock.fileno()

    def recv(self, timeout: float | None = None) -> Frame | None:
        """The next frame, or None after ``timeout`` s (0: do not wait; None: wait for one). A
        datagram that is skipped (a CAN FD frame on a bus without FD) does not end the wait."""
        if timeout == 0:
            return self._take()
        end = None if timeout is None else time.perf_counter() + timeout
        while True:
            left = None if end is None else max(0.0, end - time.perf_counter())
            try:
                ready = select.select([self._rsock], [], [], left)[0]
            except OSError as exc:
                raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
            if ready:
                f = self._take()
                if f is not None:
                    return f
            if end is not None and time.perf_counter() >= end:
                return None

    def _take(self) -> Frame | None:
        try:
            raw, anc, flags, _addr = self._rsock.recvmsg(self._max, self._anc, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise can.CanOperationError(f"failed to receive via socket: {exc}") from exc
        if flags & socket.MSG_TRUNC:
            raise can.CanOperationError(f"received datagram longer than {self._max} bytes (truncated)")
        ts = 0.0
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                sec, ns = _TIMESPEC.unpack(cdata[:_TIMESPEC.size])
                ts = sec + ns * 1e-9
        if not ts:  # (no kernel stamp: python-can asks for it; as its fallback, the time taken)
            ts = time.time()
        try:
            d = msgpack.unpackb(raw, raw=False)
            if d.get("is_fd") and not self._fd_ok:
                return None
            data = bytes(d.get("data") or b"")  # (defaults as can.Message's, as python-can's unpack)
            dlc = d.get("dlc")
            return Frame(int(d.get("arbitration_id", 0)), data, ts, bool(d.get("is_error_frame", False)),
                         bool(d.get("is_extended_id", True)), bool(d.get("is_remote_frame", False)),
                         len(data) if dlc is None else int(dlc))
        except Exception as exc:
            raise can.CanOperationError("could not unpack received message") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` as python-can would (its msgpack map, blocking send; ``timeout`` as
        python-can's: the socket's timeout, CanTimeoutError when it runs out)."""
        self.send_frame(msg.arbitration_id, msg.data, timeout, msg)

    def send_frame(self, arbitration_id: int, data: bytes, timeout: float | None = None,
                   msg: can.Message | None = None) -> None:
        """Send a classic standard-id data frame (or ``msg``'s fields when given)."""
        if msg is None:
            self.send_packed(self.pack(arbitration_id, data), timeout)
            return
        if msg.is_fd and not self._fd_ok:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        d = {"timestamp": msg.timestamp, "arbitration_id": msg.arbitration_id,
             "is_extended_id": msg.is_extended_id, "is_remote_frame": msg.is_remote_frame,
             "is_error_frame": msg.is_error_frame, "channel": msg.channel, "dlc": msg.dlc,
             "data": bytes(msg.data), "is_fd": msg.is_fd, "bitrate_switch": msg.bitrate_switch,
             "error_state_indicator": msg.error_state_indicator}
        self.send_packed(msgpack.packb(d, use_bin_type=True), timeout)

    def pack(self, arbitration_id: int, data: bytes) -> bytes:
        """The datagram :meth:`send_frame` would send for a classic standard-id data frame, packed
        ahead (the rig emulator's prepared answers: sending it is then one ``sendto``)."""
        data = bytes(data)
        if len(data) > 8:
            raise ValueError(f"a classic CAN frame carries at most 8 data bytes, got {len(data)}")
        return msgpack.packb({"timestamp": 0.0, "arbitration_id": arbitration_id, "is_extended_id": False,
                              "is_remote_frame": False, "is_error_frame": False, "channel": None,
                              "dlc": len(data), "data": data, "is_fd": False, "bitrate_switch": False,
                              "error_state_indicator": False}, use_bin_type=True)

    def send_packed(self, packed: bytes, timeout: float | None = None) -> None:
        """Send a datagram of :meth:`pack` (``timeout`` as :meth:`send`'s)."""
        if self._sock.gettimeout() != timeout:
            self._sock.settimeout(timeout)
        try:
            n = self._sock.sendto(packed, self._dest)
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as exc:
            raise can.CanOperationError("failed to send via socket") from exc
        if n < len(packed):
            raise can.CanTimeoutError()

    def shutdown(self) -> None:
        with contextlib.suppress(OSError):
            self._rsock.close()
        self._bus.shutdown()
