"""drivers/can/leanudp.py against python-can's own udp_multicast bus, on a real multicast group in a
private network namespace (tests/canenv.py): frames cross both ways unchanged, with the kernel's
arrival stamp; a receive that must not wait does not; what python-can refuses is refused."""

from __future__ import annotations

import contextlib
import time

import can
import canenv
import pytest
from hsa_rig.drivers.can.bus import open_bus, parse_can_config
from hsa_rig.drivers.can.leanudp import Frame, LeanUdpMulticast

pytestmark = [pytest.mark.can]


@pytest.fixture(scope="module")
def udp():
    tr = canenv.pytest_transport("udp_multicast")
    yield tr
    tr.close()


@contextlib.contextmanager
def _pair(tr):
    """(lean bus, python-can bus) on the transport's group, both shut down at the end."""
    with tr.inside():
        lean = open_bus(parse_can_config(tr.can_cfg()), [], "test")
        plain = can.Bus(interface=tr.interface, channel=tr.channel, **tr.options)
    try:
        assert isinstance(lean, LeanUdpMulticast)
        yield lean, plain
    finally:
        lean.shutdown()
        plain.shutdown()


def _recv_id(bus, arb_id: int, timeout: float = 1.0):
    """The next frame with ``arb_id`` (every member receives its own frames too)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == arb_id:
            return m
    raise AssertionError(f"no frame 0x{arb_id:X} within {timeout} s")


def test_frames_cross_both_ways_unchanged(udp) -> None:
    with _pair(udp) as (lean, plain):
        t0 = time.time()
        plain.send(can.Message(arbitration_id=0x182, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]),
                               is_extended_id=False))
        f = _recv_id(lean, 0x182)
        assert isinstance(f, Frame) and f.data == bytes([1, 2, 3, 4, 5, 6, 7, 8]) and f.dlc == 8
        assert not f.is_error_frame and not f.is_extended_id and not f.is_remote_frame
        assert t0 <= f.timestamp <= time.time()  # the kernel's arrival stamp, on time.time()'s clock
        lean.send_frame(0x201, b"\x10\x20\x30")
        m = _recv_id(plain, 0x201)
        assert isinstance(m, can.Message) and bytes(m.data) == b"\x10\x20\x30" and m.dlc == 3
        assert not m.is_extended_id
        lean.send(can.Message(arbitration_id=0x1ABCDE, data=b"\xff", is_extended_id=True))
        m = _recv_id(plain, 0x1ABCDE)
        assert m.is_extended_id and bytes(m.data) == b"\xff"
        assert _recv_id(lean, 0x1ABCDE).is_extended_id  # its own frame comes back, as on python-can


def test_receive_waits_only_as_asked(udp) -> None:
    with _pair(udp) as (lean, plain):
        while lean.recv(0.0) is not None:  # (nothing left over)
            pass
        t = time.perf_counter()
        assert lean.recv(0.0) is None
        assert time.perf_counter() - t < 0.05  # did not wait (generous: a loaded machine)
        t = time.perf_counter()
        assert lean.recv(0.03) is None
        assert time.perf_counter() - t >= 0.029


def test_refusals(udp) -> None:
    with _pair(udp) as (lean, plain):
        with pytest.raises(ValueError, match="at most 8 data bytes"):
            lean.send_frame(0x100, bytes(9))
        # an undecodable datagram on the group: python-can refuses it the same way
        with udp.inside():
            import socket

            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            s.sendto(b"\xc1 not msgpack", (udp.channel, plain._multicast._send_destination[1]))
            s.close()
        with pytest.raises(can.CanOperationError, match="could not unpack"):
            lean.recv(1.0)


def test_python_can_io_keeps_python_can(udp) -> None:
    """``[can] io = "python-can"`` opens python-can's own bus."""
    with udp.inside():
        bus = open_bus(parse_can_config({**udp.can_cfg(), "io": "python-can"}), [], "test")
    try:
        assert not isinstance(bus, LeanUdpMulticast)
    finally:
        bus.shutdown()
