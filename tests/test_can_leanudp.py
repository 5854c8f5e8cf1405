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


udp = canenv.transport_fixture("udp_multicast", name="udp")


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


def test_a_packed_frame_is_the_frame_send_frame_sends(udp) -> None:
    """``pack`` (the emulator's prepared answers, sent with ``send_packed``) is byte for byte the
    datagram python-can itself packs for that frame (its ``pack_message``, timestamp 0), and
    python-can's bus reads it as that frame."""
    from can.interfaces.udp_multicast.utils import pack_message

    data = b"\x01\x02\x03\x04\x05\x06\x07\x08"
    with _pair(udp) as (lean, plain):
        ref = pack_message(can.Message(timestamp=0.0, arbitration_id=0x183, data=data, is_extended_id=False))
        assert lean.pack(0x183, data) == ref
        lean.send_packed(lean.pack(0x183, data))
        a = _recv_id(plain, 0x183)
        assert (bytes(a.data), a.dlc, a.is_extended_id) == (data, 8, False)
        with pytest.raises(ValueError, match="at most 8 data bytes"):
            lean.pack(0x100, bytes(9))


def test_the_emulator_answers_a_prepared_sync_with_the_same_frames(udp) -> None:
    """Emulator._fast_answer (the SYNC answered with its prepared, packed frames before anything
    else) sends byte for byte what the ordinary path sends: 200 periods of SYNC + command on the same
    clock times through two emulators, one on the lean bus (fast path), one on python-can's
    ``virtual`` bus (no packing: the ordinary path); rolling counters go on across both paths; an
    open injection window takes the ordinary path (faults apply)."""
    import uuid

    from hsa_rig.drivers.can.codec import MODE_CLOSED_LOOP, RigCodec
    from hsa_rig.drivers.can.emulator import Emulator, Faults
    from hsa_rig.drivers.config import load_rig

    rig = load_rig("bench")
    c = RigCodec()
    ch = f"emu-{uuid.uuid4().hex[:8]}"
    twin_bus = can.Bus(interface="virtual", channel=ch)
    twin = Emulator(rig, parse_can_config({"interface": "virtual", "channel": ch}, period=rig.dt),
                    bus=can.Bus(interface="virtual", channel=ch))
    with _pair(udp) as (lean, plain):
        emu = Emulator(rig, parse_can_config(udp.can_cfg(), period=rig.dt), bus=lean,
                       faults=Faults(drop_rate=1.0, on_signal=True))
        # this test's clock is its own (t below): the fast path judges a SYNC's age on it, not on
        # the arrival stamps, which a loaded machine would make late (the next test has those)
        emu._stamped = False
        got, want, fast = [], [], 0
        try:
            for k in range(200):
                t = 100.0 + k * rig.dt
                s = (k + 1) & 0xFF
                plain.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(s), is_extended_id=False))
                msg = _recv_id(lean, c.sync_id)
                sent = emu._fast_answer(msg, t)
                fast += sent
                emu.on_sync(s, t, sent=sent)
                twin.on_sync(s, t)
                u = 2.0 if (k // 40) % 2 else -1.5  # a square wave: the plant moves
                cmd = c.encode_command(u, s, MODE_CLOSED_LOOP, k & 0xF)
                emu.on_command(cmd, t + 4e-4)
                twin.on_command(cmd, t + 4e-4)
                for bus, out in ((plain, got), (twin_bus, want)):
                    for arb_id in (c.pos_id, c.pres_id):
                        out.append(bytes(_recv_id(bus, arb_id).data))
            assert fast == 199  # every SYNC but the first (nothing prepared yet)
            assert got == want and len(set(got)) > 100
            emu.open_window()  # drop every A/D frame: the fast path must not answer
            plain.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(201), is_extended_id=False))
            assert not emu._fast_answer(_recv_id(lean, c.sync_id), 100.2)
            emu.on_sync(201, 100.2)
            assert emu.n_dropped == 2
        finally:
            twin_bus.shutdown()
            twin.bus.shutdown()


def test_the_emulator_run_loop_answers_only_the_newest_of_stale_syncs(udp) -> None:
    """Emulator.run with its fast path on the lean bus: two SYNCs that waited in the socket (this
    process stalled) get one answer, the newest's, not the older one's with its prepared sample
    (which the fast path would send at once if it did not look at the SYNC's arrival)."""
    import threading

    from hsa_rig.drivers.can.codec import MODE_CLOSED_LOOP, RigCodec
    from hsa_rig.drivers.can.emulator import Emulator
    from hsa_rig.drivers.config import load_rig

    rig = load_rig("bench")
    c = RigCodec()

    def answers(bus, timeout: float) -> list[int]:
        """The SYNC echoes of the position frames received within ``timeout``."""
        got, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            m = bus.recv(0.02)
            if m is not None and m.arbitration_id == c.pos_id:
                got.append(c.decode_position(bytes(m.data)).sync)
        return got

    def sync(bus, s: int) -> None:
        bus.send(can.Message(arbitration_id=c.sync_id, data=c.encode_sync(s), is_extended_id=False))

    with _pair(udp) as (lean, plain):
        emu = Emulator(rig, parse_can_config(udp.can_cfg(), period=rig.dt), bus=lean, plant_clock="sync")
        t = time.perf_counter()
        emu.on_sync(1, t)  # primed by hand: SYNC 1 answered, its command in, SYNC 2's sample prepared
        emu.on_command(c.encode_command(0.5, 1, MODE_CLOSED_LOOP, 0), t + 4e-4)
        assert emu._prepared is not None and emu._prepared[0] == 2
        for bus in (plain, lean):  # (SYNC 1's answer and its echoes: the SYNCs come first below)
            while bus.recv(0.05) is not None:
                pass
        sync(plain, 2)
        sync(plain, 3)
        time.sleep(0.005)  # both wait in the socket for 5 periods
        th = threading.Thread(target=emu.run, daemon=True)
        th.start()
        try:
            assert answers(plain, 0.3) == [3]
        finally:
            emu.stop()
            th.join(5)
