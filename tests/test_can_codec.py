"""The rig's CAN database and codec: layouts from configs/rig.dbc, scaling and resolution, counters,
CRC, what a receiver refuses, and the [can] config section."""

from __future__ import annotations

import math
import random

import cantools
import pytest
from hsa_rig.drivers.can import codec as C
from hsa_rig.drivers.can.bus import parse_can_config, with_overrides
from hsa_rig.drivers.can.codec import FrameError, Nodes, RigCodec, crc8, crc8_j1850
from hsa_rig.drivers.config import ConfigError
from hypothesis import given, settings
from hypothesis import strategies as st


@pytest.fixture(scope="module")
def codec() -> RigCodec:
    return RigCodec()


@pytest.fixture(scope="module")
def slow() -> RigCodec:
    c = RigCodec()
    c.fast = False  # the cantools path
    return c


def test_dbc_ids_and_scalings() -> None:
    db = cantools.database.load_file(str(C.DBC_PATH))
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"SYNC": 0x080, "VALVE_CMD": 0x201, "POSITION": 0x182, "PRESSURE": 0x183,
                   "HB_VALVE": 0x701, "HB_POS": 0x702, "HB_PRES": 0x703,
                   "EMCY_VALVE": 0x081, "EMCY_POS": 0x082, "EMCY_PRES": 0x083}
    sig = {s.name: s for m in db.messages for s in m.signals}
    assert sig["Position"].scale == 1e-6 and sig["Position"].unit == "m"
    assert sig["LoadPressure"].scale == 1e4 and sig["SupplyPressure"].scale == 1e4
    assert sig["LoadPressure"].unit == "Pa"
    assert sig["ValveVoltage"].scale == 1e-3 and sig["ValveVoltage"].unit == "V"
    # every cyclic frame has a SYNC echo, a 4-bit rolling counter and a CRC byte
    for prefix in ("Cmd", "Pos", "Pres"):
        assert sig[f"{prefix}Sync"].length == 8
        assert sig[f"{prefix}Counter"].length == 4
        assert sig[f"{prefix}Crc"].start == 56 and sig[f"{prefix}Crc"].length == 8
    assert RigCodec().fast, RigCodec().layout_diffs


def test_crc_is_sae_j1850_over_id_and_data() -> None:
    assert crc8_j1850(b"123456789") == 0x4B  # the standard check value of CRC-8/SAE-J1850
    data = bytes(range(1, 9))
    assert crc8(0x182, data) == crc8_j1850(bytes((0x82, 0x01)) + data[:7])
    assert crc8(0x182, data) != crc8(0x183, data)  # the id is part of the CRC


def test_round_trip_resolution(codec: RigCodec) -> None:
    # position: 1 um LSB, round to nearest
    d = codec.encode_position(0.0123456, 17, C.STATUS_OK, 3)
    s = codec.decode_position(d)
    assert s.values[0] == pytest.approx(0.012346, abs=1e-12) and s.sync == 17 and s.counter == 3
    assert abs(codec.decode_position(codec.encode_position(-0.0000014, 0, 0, 0)).values[0] + 1e-6) < 1e-15
    # pressure: 10 kPa LSB
    p = codec.decode_pressure(codec.encode_pressure(1.234e6, 28.004e6, 200, 0, 15))
    assert p.values == (pytest.approx(1.23e6), pytest.approx(28.0e6)) and p.sync == 200 and p.counter == 15
    # voltage: 1 mV LSB
    c = codec.decode_command(codec.encode_command(-3.21449, 9, C.MODE_CLOSED_LOOP, 7))
    assert c.u == pytest.approx(-3.214) and c.mode == C.MODE_CLOSED_LOOP and c.counter == 7 and c.sync == 9


def test_counters_wrap(codec: RigCodec) -> None:
    s = codec.decode_position(codec.encode_position(0.0, 256 + 5, 0, 16 + 2))
    assert (s.sync, s.counter) == (5, 2)


@settings(max_examples=300, deadline=None)
@given(y=st.floats(-8.3, 8.3), pl=st.floats(-3.2e8, 3.2e8), ps=st.floats(0, 6.5e8), u=st.floats(-32.7, 32.7),
       sync=st.integers(0, 255), ctr=st.integers(0, 15), status=st.integers(0, 15))
def test_fast_path_equals_cantools(codec: RigCodec, slow: RigCodec, y, pl, ps, u, sync, ctr, status) -> None:
    """The struct fast path and cantools give the same bytes, and standard cantools decoding of the
    DBC reads the codec's frames (what `cantools decode` on the bus shows)."""
    db = codec.db
    for enc in ("encode_position", "encode_pressure", "encode_command"):
        args = {"encode_position": (y, sync, status, ctr), "encode_pressure": (pl, ps, sync, status, ctr),
                "encode_command": (u, sync, status, ctr)}[enc]
        a, b = getattr(codec, enc)(*args), getattr(slow, enc)(*args)
        assert a == b
    d = codec.encode_position(y, sync, status, ctr)
    std = db.decode_message(0x182, d, decode_choices=False)
    assert std["Position"] == pytest.approx(round(y * 1e6) * 1e-6, abs=1e-12)
    assert abs(std["Position"] - y) <= 0.5e-6 + 1e-12  # resolution: half an LSB
    assert std["PosSync"] == sync and std["PosCounter"] == ctr and std["PosStatus"] == status
    assert codec.decode_position(d) == slow.decode_position(d)
    d = codec.encode_pressure(pl, ps, sync, status, ctr)
    std = db.decode_message(0x183, d, decode_choices=False)
    assert abs(std["LoadPressure"] - pl) <= 5e3 + 1e-6 and abs(std["SupplyPressure"] - ps) <= 5e3 + 1e-6
    assert codec.decode_pressure(d) == slow.decode_pressure(d)
    d = codec.encode_command(u, sync, status, ctr)
    assert abs(db.decode_message(0x201, d, decode_choices=False)["ValveVoltage"] - u) <= 0.5e-3 + 1e-12
    assert codec.decode_command(d) == slow.decode_command(d)


def test_unrepresentable_values_refused(codec: RigCodec) -> None:
    with pytest.raises(ValueError, match="position"):
        codec.encode_position(9.0, 0, 0, 0)
    with pytest.raises(ValueError, match="supply pressure"):
        codec.encode_pressure(0.0, -1e5, 0, 0, 0)
    with pytest.raises(ValueError, match="valve voltage"):
        codec.encode_command(40.0, 0, 0, 0)


def test_receiver_refuses_bad_length_and_crc(codec: RigCodec) -> None:
    good = codec.encode_position(0.01, 1, 0, 1)
    codec.decode_position(good)
    with pytest.raises(FrameError, match="7 data bytes") as e:
        codec.decode_position(good[:7])
    assert e.value.kind == "malformed"
    bad = bytearray(good)
    bad[0] ^= 0x01  # one bit flipped
    with pytest.raises(FrameError, match="CRC"):
        codec.decode_position(bytes(bad))
    # a well-formed pressure frame on the position id fails the CRC (the id is in the CRC)
    with pytest.raises(FrameError, match="CRC"):
        codec.decode_position(codec.encode_pressure(1e6, 2e7, 1, 0, 1))
    r = random.Random(3)
    hits = sum(1 for _ in range(2000) if _decodes(codec, bytes(r.randrange(256) for _ in range(8))))
    assert hits < 30  # random bytes pass the 8-bit CRC about 1 time in 256


def _decodes(codec: RigCodec, data: bytes) -> bool:
    try:
        codec.decode_position(data)
        return True
    except FrameError:
        return False


def test_heartbeat_and_emcy(codec: RigCodec) -> None:
    hb = codec.decode_heartbeat("valve", codec.encode_heartbeat("valve", C.NMT_OPERATIONAL, applied=-1.25,
                                                                timeout=True))
    assert hb == {"state": 5, "applied": pytest.approx(-1.25), "timeout": True, "injecting": False}
    assert codec.decode_heartbeat("position", codec.encode_heartbeat("position"))["state"] == 5
    e = codec.decode_emcy("valve", codec.encode_emcy("valve", C.EMCY_RPDO_TIMEOUT, 0x11, 2.5))
    assert e == {"code": 0x8250, "register": 0x11, "detail": pytest.approx(2.5)}
    std = codec.db.decode_message(0x081, codec.encode_emcy("valve", C.EMCY_RPDO_TIMEOUT))
    assert std["ValveErrorCode"] == "RpdoTimeout"  # the DBC's value table names it for any tool


def test_node_ids_move_cob_ids() -> None:
    c = RigCodec(Nodes(valve=10, position=11, pressure=12))
    assert (c.cmd_id, c.pos_id, c.pres_id) == (0x20A, 0x18B, 0x18C)
    assert c.hb_id == {"valve": 0x70A, "position": 0x70B, "pressure": 0x70C}
    assert c.emcy_id["pressure"] == 0x08C
    assert c.decode_pressure(c.encode_pressure(1e6, 2e7, 1, 0, 1)).values == (1e6, 2e7)
    with pytest.raises(ValueError, match="must differ"):
        Nodes(1, 1, 3)
    with pytest.raises(ValueError, match="1..127"):
        Nodes(0, 2, 3)


def test_can_config_defaults_and_overrides() -> None:
    cfg = parse_can_config({})
    assert (cfg.interface, cfg.channel, cfg.deadline) == ("socketcan", "vcan0", 500e-6)
    cfg = parse_can_config(with_overrides({"interface": "socketcan", "deadline": "300 us",
                                           "options": {"hop_limit": 0}}, "udp_multicast", "239.74.163.2"),
                           period=1e-3)
    assert cfg.label == "udp_multicast:239.74.163.2" and cfg.deadline == pytest.approx(300e-6)
    assert cfg.options == {"hop_limit": 0}
    assert parse_can_config({"nodes": {"valve": 5}}).nodes == Nodes(5, 2, 3)


@pytest.mark.parametrize("raw, match", [
    ({"interfce": "x"}, r"\[can\]\.interfce: unknown key"),
    ({"interface": ""}, "interface: expected a non-empty string"),
    ({"deadline": "2 ms"}, r"deadline: 0.002 s is outside"),
    ({"deadline": "400 m"}, "not a time unit"),
    ({"bus_error_max": 0}, "bus_error_max: expected an integer >= 1"),
    ({"nodes": {"valve": 200}}, "nodes: CAN node id valve"),
    ({"nodes": {"dac": 1}}, r"nodes\.dac: unknown key"),
    ({"options": {"channel": "x"}}, r"options\.channel: set it as \[can\]\.channel"),
    ({"options": {"x": math.inf}}, "must be finite"),
])
def test_can_config_refused(raw: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_can_config(raw, period=1e-3)
