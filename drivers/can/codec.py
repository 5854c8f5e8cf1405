"""Frames of the rig's CAN bus, encoded and decoded with cantools from ``configs/rig.dbc``.

The DBC is the single source of the frame layouts, so any standard tool (``cantools decode``,
``cantools monitor``, SavvyCAN, ...) reads the bus the same way this code does. This module adds what
a DBC cannot say: the CANopen-style COB-IDs for configurable node ids, the CRC-8 of each cyclic frame,
quantisation to the frames' LSBs and the checks a receiver makes.

COB-IDs (CANopen pre-defined connection set)::

    SYNC       0x080            target -> all, 1 byte counter (mod 256), one per control cycle
    EMCY       0x080 + node     node -> target, error code (0x8250 RPDO timeout, 0x8210 frame rejected)
    TPDO1      0x180 + node     A/D node -> target, the sample answering a SYNC
    RPDO1      0x200 + node     target -> D/A node, the valve command
    heartbeat  0x700 + node     node -> target, every 50 ms (the D/A's includes the voltage it applies)

Default nodes: D/A (valve) 1, position A/D 2, pressure A/D 3 (the ids in the DBC).

Scalings (SI on the wire): position 1 um per LSB (signed 24 bit, +-8.388 m representable), pressure
10 kPa per LSB (p_L signed 16 bit, p_s unsigned 16 bit), voltage 1 mV per LSB (signed 16 bit). The
ranges a rig accepts are those of its rig config (``drivers.hal.ChannelSpec``), checked by the
backend; the codec only refuses what a frame cannot represent.

Integrity of each cyclic frame (SYNC excepted): the SYNC counter it answers (``*Sync``), a 4-bit
rolling counter (+1 per frame, mod 16) and a CRC-8 in byte 7: SAE J1850 (poly 0x1D, init 0xFF, xorout
0xFF) over the CAN id as two little-endian bytes, then data bytes 0..6. Binding the id into the CRC
(as AUTOSAR E2E does with its data id) makes a well-formed frame on the wrong id fail.

Speed: cantools' generic encode costs ~10-30 us per frame in this VM, a large part of a 1 ms cycle
spent twice per frame (A/D node and target). So for the three cyclic frames the codec checks, when
it loads the DBC, that every signal sits where the fixed little-endian layout below expects it
(start bit, length, sign, scale); if so, those frames are packed and unpacked with ``struct`` (~1 us),
otherwise (an edited DBC) it falls back to cantools. tests/test_can_codec.py checks both paths give
the same bytes and values. Heartbeats and EMCY always go through cantools.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import cantools
from hsa_rig.drivers.config import CONFIG_DIR

DBC_PATH = Path(os.environ.get("HSA_CAN_DBC", CONFIG_DIR / "rig.dbc"))

SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
HEARTBEAT_BASE = 0x700

POSITION_LSB = 1e-6  # m
PRESSURE_LSB = 1e4  # Pa
VOLTAGE_LSB = 1e-3  # V

# CANopen NMT states as sent in heartbeats
NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOPERATIONAL = 0x00, 0x04, 0x05, 0x7F

# EMCY error codes (CiA 301)
EMCY_NO_ERROR = 0x0000
EMCY_PDO_REJECTED = 0x8210  # "PDO not processed due to length error": here length or CRC
EMCY_RPDO_TIMEOUT = 0x8250

# *Status of the A/D frames
STATUS_OK, STATUS_OVER_RANGE, STATUS_SENSOR_FAULT = 0, 1, 2

# valve command modes
MODE_NULL, MODE_CLOSED_LOOP = 0, 1


class FrameError(ValueError):
    """A received frame that cannot be used. ``kind`` is the counter it belongs to:
    ``malformed`` (wrong length or CRC)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _crc8_table() -> list[int]:
    table = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return table


_CRC_TABLE = _crc8_table()


def crc8_j1850(data: bytes | bytearray) -> int:
    """Plain CRC-8 SAE J1850 of ``data`` (check value of b"123456789": 0x4B)."""
    c = 0xFF
    for b in data:
        c = _CRC_TABLE[c ^ b]
    return c ^ 0xFF


_CRC_ID: dict[int, int] = {}  # CRC state after the two id bytes, per id


def crc8(frame_id: int, data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850 over ``frame_id`` (2 bytes, little-endian) and ``data[0:7]``."""
    t = _CRC_TABLE
    c = _CRC_ID.get(frame_id)
    if c is None:
        c = t[t[0xFF ^ (frame_id & 0xFF)] ^ ((frame_id >> 8) & 0xFF)]
        _CRC_ID[frame_id] = c
    for b in data[:7]:
        c = t[c ^ b]
    return c ^ 0xFF


def quantise(x: float, lsb: float) -> int:
    """Raw count nearest to ``x`` (round half to even, as Python's round)."""
    return round(x / lsb)


@dataclass(frozen=True, slots=True)
class Nodes:
    """CANopen node ids (1..127) of the rig's three I/O nodes."""

    valve: int = 1
    position: int = 2
    pressure: int = 3

    def __post_init__(self) -> None:
        ids = (self.valve, self.position, self.pressure)
        for name, n in zip(("valve", "position", "pressure"), ids, strict=True):
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 127:
                raise ValueError(f"CAN node id {name} = {n!r}: must be an integer in 1..127")
        if len(set(ids)) != 3:
            raise ValueError(f"CAN node ids must differ, got valve={self.valve}, position={self.position}, "
                             f"pressure={self.pressure}")


@dataclass(slots=True)
class Sample:
    """A decoded A/D frame: ``values`` in SI (1 for position, 2 for pressure), its SYNC echo,
    status and rolling counter."""

    values: tuple[float, ...]
    sync: int
    status: int
    counter: int


@dataclass(slots=True)
class Command:
    u: float  # V
    sync: int
    mode: int
    counter: int


class RigCodec:
    """Encoder/decoder of every frame on the rig's bus, for given node ids.

    The layouts are those of the DBC messages (looked up by name, so node ids other than the DBC's
    defaults keep the layout); ids follow the COB-ID table of the module docstring.
    """

    def __init__(self, nodes: Nodes | None = None, dbc_path: str | os.PathLike | None = None) -> None:
        self.nodes = nodes or Nodes()
        path = Path(dbc_path) if dbc_path is not None else DBC_PATH
        try:
            self.db = cantools.database.load_file(str(path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ValueError(f"CAN database {path}: cannot load: {exc}") from None
        m = self.db.get_message_by_name
        self.m_sync = m("SYNC")
        self.m_cmd = m("VALVE_CMD")
        self.m_pos = m("POSITION")
        self.m_pres = m("PRESSURE")
        self.m_hb = {"valve": m("HB_VALVE"), "position": m("HB_POS"), "pressure": m("HB_PRES")}
        self.m_emcy = {"valve": m("EMCY_VALVE"), "position": m("EMCY_POS"), "pressure": m("EMCY_PRES")}
        n = self.nodes
        self.sync_id = SYNC_ID
        self.cmd_id = RPDO1_BASE + n.valve
        self.pos_id = TPDO1_BASE + n.position
        self.pres_id = TPDO1_BASE + n.pressure
        self.hb_ids = {HEARTBEAT_BASE + getattr(n, k): k for k in ("valve", "position", "pressure")}
        self.emcy_ids = {EMCY_BASE + getattr(n, k): k for k in ("valve", "position", "pressure")}
        self.hb_id = {k: i for i, k in self.hb_ids.items()}  # node name -> heartbeat id
        self.emcy_id = {k: i for i, k in self.emcy_ids.items()}  # node name -> EMCY id
        # raw limits of the signals, for refusing what a frame cannot carry
        self._pos_raw = _raw_range(self.m_pos.get_signal_by_name("Position"))
        self._pl_raw = _raw_range(self.m_pres.get_signal_by_name("LoadPressure"))
        self._ps_raw = _raw_range(self.m_pres.get_signal_by_name("SupplyPressure"))
        self._u_raw = _raw_range(self.m_cmd.get_signal_by_name("ValveVoltage"))
        self.layout_diffs = layout_matches(self.db)
        self.fast = not self.layout_diffs

    # --- helpers ---------------------------------------------------------------------------------

    @staticmethod
    def _seal(frame_id: int, data: bytes | bytearray) -> bytes:
        b = bytearray(data)
        b[7] = crc8(frame_id, b)
        return bytes(b)

    @staticmethod
    def _check(frame_id: int, data: bytes | bytearray, length: int, what: str) -> None:
        if len(data) != length:
            raise FrameError("malformed", f"{what} frame 0x{frame_id:03X}: {len(data)} data bytes, "
                                          f"expected {length}")
        if length == 8 and crc8(frame_id, data) != data[7]:
            raise FrameError("malformed", f"{what} frame 0x{frame_id:03X}: CRC mismatch")

    @staticmethod
    def _raw(x: float, lsb: float, lim: tuple[int, int], what: str) -> int:
        r = quantise(x, lsb)
        if not lim[0] <= r <= lim[1]:
            raise ValueError(f"{what} = {x!r} cannot be represented in its CAN frame "
                             f"(range {lim[0] * lsb:g} .. {lim[1] * lsb:g})")
        return r

    # --- SYNC ------------------------------------------------------------------------------------

    def encode_sync(self, counter: int) -> bytes:
        return bytes((counter & 0xFF,))

    def decode_sync(self, data: bytes | bytearray) -> int:
        if len(data) != 1:
            raise FrameError("malformed", f"SYNC: {len(data)} data bytes, expected 1")
        return data[0]

    # --- valve command (RPDO1 of the D/A node) ---------------------------------------------------

    def encode_command(self, u: float, sync: int, mode: int, counter: int) -> bytes:
        """``u`` in volts, quantised to 1 mV (the caller has clamped it to the valve's range)."""
        raw = self._raw(u, VOLTAGE_LSB, self._u_raw, "valve voltage")
        if self.fast:
            mc = (mode & 0xF) | (counter & 0xF) << 4
            return self._seal(self.cmd_id, _CMD.pack(raw, sync & 0xFF, mc, 0))
        d = self.m_cmd.encode({"ValveVoltage": raw, "CmdSync": sync & 0xFF, "CmdMode": mode,
                               "CmdCounter": counter & 0xF, "CmdCrc": 0}, scaling=False, strict=False)
        return self._seal(self.cmd_id, d)

    def decode_command(self, data: bytes | bytearray) -> Command:
        self._check(self.cmd_id, data, 8, "valve command")
        if self.fast:
            raw, sync, mc, _ = _CMD.unpack(data)
            return Command(raw * VOLTAGE_LSB, sync, mc & 0xF, mc >> 4)
        s = self.m_cmd.decode(data, decode_choices=False)
        return Command(s["ValveVoltage"], s["CmdSync"], s["CmdMode"], s["CmdCounter"])

    # --- A/D samples (TPDO1 of the A/D nodes) ----------------------------------------------------

    def encode_position(self, y: float, sync: int, status: int, counter: int) -> bytes:
        raw = self._raw(y, POSITION_LSB, self._pos_raw, "position")
        if self.fast:
            b = bytearray(raw.to_bytes(3, "little", signed=True))
            b += bytes((sync & 0xFF, (status & 0xF) | (counter & 0xF) << 4, 0, 0, 0))
            return self._seal(self.pos_id, b)
        d = self.m_pos.encode({"Position": raw, "PosSync": sync & 0xFF, "PosStatus": status,
                               "PosCounter": counter & 0xF, "PosCrc": 0}, scaling=False, strict=False)
        return self._seal(self.pos_id, d)

    def decode_position(self, data: bytes | bytearray) -> Sample:
        self._check(self.pos_id, data, 8, "position")
        if self.fast:
            raw = int.from_bytes(data[0:3], "little", signed=True)
            sc = data[4]
            return Sample((raw * POSITION_LSB,), data[3], sc & 0xF, sc >> 4)
        s = self.m_pos.decode(data, decode_choices=False)
        return Sample((s["Position"],), s["PosSync"], s["PosStatus"], s["PosCounter"])

    def encode_pressure(self, p_L: float, p_s: float, sync: int, status: int, counter: int) -> bytes:
        rl = self._raw(p_L, PRESSURE_LSB, self._pl_raw, "load pressure")
        rs = self._raw(p_s, PRESSURE_LSB, self._ps_raw, "supply pressure")
        if self.fast:
            return self._seal(self.pres_id, _PRES.pack(rl, rs, sync & 0xFF,
                                                       (status & 0xF) | (counter & 0xF) << 4, 0))
        d = self.m_pres.encode({"LoadPressure": rl, "SupplyPressure": rs, "PresSync": sync & 0xFF,
                                "PresStatus": status, "PresCounter": counter & 0xF, "PresCrc": 0},
                               scaling=False, strict=False)
        return self._seal(self.pres_id, d)

    def decode_pressure(self, data: bytes | bytearray) -> Sample:
        self._check(self.pres_id, data, 8, "pressure")
        if self.fast:
            rl, rs, sync, sc, _ = _PRES.unpack(data)
            return Sample((rl * PRESSURE_LSB, rs * PRESSURE_LSB), sync, sc & 0xF, sc >> 4)
        s = self.m_pres.decode(data, decode_choices=False)
        return Sample((s["LoadPressure"], s["SupplyPressure"]), s["PresSync"], s["PresStatus"],
                      s["PresCounter"])

    # --- heartbeats and EMCY ---------------------------------------------------------------------

    def encode_heartbeat(self, node: str, state: int = NMT_OPERATIONAL, *, applied: float = 0.0,
                         timeout: bool = False, injecting: bool = False) -> bytes:
        """``node`` is ``valve``, ``position`` or ``pressure``; ``applied`` (V) and ``timeout`` only
        for the D/A (valve) node."""
        if node == "valve":
            raw = self._raw(applied, VOLTAGE_LSB, self._u_raw, "applied voltage")
            return self.m_hb[node].encode({"ValveNmtState": state, "AppliedVoltage": raw,
                                           "DaTimeout": int(timeout), "DaInjecting": int(injecting)},
                                          scaling=False, strict=False)
        p = "Pos" if node == "position" else "Pres"
        return self.m_hb[node].encode({f"{p}NmtState": state, f"{p}Injecting": int(injecting)}, strict=False)

    def decode_heartbeat(self, node: str, data: bytes | bytearray) -> dict:
        """{"state", "injecting"} and for the valve node also {"applied" (V), "timeout"}."""
        m = self.m_hb[node]
        if len(data) != m.length:
            raise FrameError("malformed", f"heartbeat of {node} node: {len(data)} data bytes, "
                                          f"expected {m.length}")
        s = m.decode(data, decode_choices=False)
        if node == "valve":
            return {"state": s["ValveNmtState"], "applied": s["AppliedVoltage"],
                    "timeout": bool(s["DaTimeout"]), "injecting": bool(s["DaInjecting"])}
        p = "Pos" if node == "position" else "Pres"
        return {"state": s[f"{p}NmtState"], "injecting": bool(s[f"{p}Injecting"])}

    def encode_emcy(self, node: str, code: int, register: int = 0, detail: float = 0.0) -> bytes:
        if node == "valve":
            raw = self._raw(detail, VOLTAGE_LSB, self._u_raw, "EMCY detail voltage")
            return self.m_emcy[node].encode({"ValveErrorCode": code, "ValveErrorRegister": register,
                                             "ValveErrorDetail": raw}, scaling=False, strict=False)
        p = "Pos" if node == "position" else "Pres"
        return self.m_emcy[node].encode({f"{p}ErrorCode": code, f"{p}ErrorRegister": register}, strict=False)

    def decode_emcy(self, node: str, data: bytes | bytearray) -> dict:
        m = self.m_emcy[node]
        if len(data) != m.length:
            raise FrameError("malformed", f"EMCY of {node} node: {len(data)} data bytes, expected {m.length}")
        s = m.decode(data, decode_choices=False)
        p = {"valve": "Valve", "position": "Pos", "pressure": "Pres"}[node]
        out = {"code": s[f"{p}ErrorCode"], "register": s[f"{p}ErrorRegister"]}
        if node == "valve":
            out["detail"] = s["ValveErrorDetail"]
        return out


# The fast path's layout: message -> {signal: (start bit, length, signed, scale)}; all little-endian.
FAST_LAYOUT = {
    "VALVE_CMD": {"ValveVoltage": (0, 16, True, VOLTAGE_LSB), "CmdSync": (16, 8, False, 1),
                  "CmdMode": (24, 4, False, 1), "CmdCounter": (28, 4, False, 1),
                  "CmdCrc": (56, 8, False, 1)},
    "POSITION": {"Position": (0, 24, True, POSITION_LSB), "PosSync": (24, 8, False, 1),
                 "PosStatus": (32, 4, False, 1), "PosCounter": (36, 4, False, 1),
                 "PosCrc": (56, 8, False, 1)},
    "PRESSURE": {"LoadPressure": (0, 16, True, PRESSURE_LSB),
                 "SupplyPressure": (16, 16, False, PRESSURE_LSB),
                 "PresSync": (32, 8, False, 1), "PresStatus": (40, 4, False, 1),
                 "PresCounter": (44, 4, False, 1), "PresCrc": (56, 8, False, 1)},
}
_CMD = struct.Struct("<hBB3xB")
_PRES = struct.Struct("<hHBB1xB")


def layout_matches(db) -> list[str]:
    """Differences between the DBC's cyclic frames and :data:`FAST_LAYOUT` (empty list = match)."""
    diffs = []
    for mname, sigs in FAST_LAYOUT.items():
        m = db.get_message_by_name(mname)
        if m.length != 8:
            diffs.append(f"{mname}: length {m.length}")
        if {s.name for s in m.signals} != set(sigs):
            diffs.append(f"{mname}: signals {sorted(s.name for s in m.signals)}")
            continue
        for name, (start, length, signed, scale) in sigs.items():
            g = m.get_signal_by_name(name)
            if (g.start, g.length, g.is_signed, g.byte_order) != (start, length, signed, "little_endian") \
                    or abs(g.scale - scale) > 1e-12 * scale or g.offset != 0:
                diffs.append(f"{mname}.{name}")
    return diffs


def _raw_range(sig) -> tuple[int, int]:
    """Raw integer range of a cantools signal (from its bit length and signedness)."""
    n = sig.length
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
