"""The ``can`` HAL backend: the rig's I/O nodes reached over a CAN bus through python-can.

Selected with ``hsa-target --backend can``; configured by the rig config's ``[can]`` section
(drivers/can/bus.py: interface, channel, deadline, node ids, python-can options), so the same code
runs on SocketCAN ``vcan0``/``can0``, ``udp_multicast`` and ``virtual``. Frames: drivers/can/codec.py
and configs/rig.dbc.

One control cycle (drivers/hal.py contract):

1. ``read(t)`` sends SYNC with the next counter (mod 256), then collects the position and pressure
   TPDOs that answer *this* SYNC until ``deadline`` after it on the backend's clock (default 500 us,
   inside the 1 ms cycle; bench/bench_can.py measures the latency it has to cover). The clock is
   the one given to ``configure`` (drivers/hal.py): real time on the target, a test's
   VirtualClock in tests/test_can_backend.py, so a test that owns the clock does not depend on load.
   It waits for the frames as ``[can] wait`` says: sleeping in the bus's receive, or polling it
   without sleeping (the default on udp_multicast: drivers/can/bus.py ``CanConfig.spins``).
   On real time, with a bus that stamps frames on arrival (``CanConfig.arrival_stamps``), a frame still
   in the socket at the deadline counts when its stamp is within the deadline: it came in time and
   only this process was late to take it (a vCPU stall, python-can's 22-50 us per receive here);
   the read takes at most ``_DRAIN_MAX`` such frames and counts the readings they completed as
   ``drained``. A frame stamped after the deadline is late, as one taken after it always was.
   The Reading is ok only if both frames arrived in time, with a good CRC and length, the SYNC echo
   of this cycle, a rolling counter that moved, A/D status ok and values inside the rig's converter
   ranges. Otherwise ok=False with the reason, holding the last good values, and the cause counted.
2. ``write(u, t)`` (HALBase has applied :func:`drivers.hal.safe_command`: non-finite -> 0 V, clamp
   to +-u_max, and quantised to the 1 mV the frame carries) sends the valve command (RPDO1 of the D/A
   node) carrying this cycle's SYNC counter. Returns the voltage sent. On a bus that hands our own
   frames back (udp_multicast; another interface with ``receive_own_messages``), the write then
   receives the command's echo (and what came before
   it): otherwise the next read would spend part of its deadline on it.
3. ``advance(dt)``: nothing; real time passes on its own. ``null()`` sends a 0 V command (mode Null)
   at once.

Lifecycle: ``activate`` (on arm) puts the D/A into mode ClosedLoop from the next write on, refused
when its heartbeat reports it not operational; ``deactivate`` (disarm, trip) sends 0 V mode Null,
and writes of exactly 0 V keep mode Null until the next ``activate`` (without ``activate`` the first
non-zero write switches to ClosedLoop); ``close`` nulls and shuts the bus down.

Faults. A bad reading is not a fault by itself: the safety layer (target/safety.py) trips
``stale_sensor`` after ``rig.loop.stale_max`` bad readings in a row (5 on the bench and paper rigs),
i.e. within 5 cycles of the first bad one, valve to null in that cycle. These raise HALError, which
the cycle turns into fault ``hal_error`` at once: a send or receive failure (interface down or gone,
transmit buffer full), a bus-off error frame, more than ``bus_error_max`` error frames within 1 s, an
EMCY from the D/A node (it rejected or stopped getting commands), and the D/A heartbeat missing for
4 heartbeat periods after it was seen once.

Counters in ``stats.extra`` (status): ``frames`` (A/D frames accepted), ``drained`` (good readings
completed after the deadline from frames stamped in time), ``rx`` (all frames received),
``missing`` (A/D frames not in by the deadline, counted per frame), ``late`` (frames that then arrived
after their deadline, a subset of missing), ``out_of_sequence`` (SYNC echo of no outstanding SYNC,
repeated rolling counter: duplicated or frozen frames), ``out_of_range`` (A/D status not ok or value
outside the converter range), ``malformed`` (wrong length or CRC), ``bus_errors`` (error frames),
``emcy``, ``last_emcy``, ``da_applied`` (the voltage the D/A reports applying, from its heartbeat),
and SYNC-to-last-A/D-frame latency percentiles (to when the frame was taken: past the deadline for a
drained reading) ``latency_us`` over the last 65536 good readings
(:class:`CanStats`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping
from typing import Any

import can
from hsa_rig.drivers.can.bus import CanConfig, describe_error, open_bus, parse_can_config
from hsa_rig.drivers.can.codec import (
    EMCY_NO_ERROR,
    MODE_CLOSED_LOOP,
    MODE_NULL,
    NMT_OPERATIONAL,
    STATUS_OK,
    VOLTAGE_LSB,
    FrameError,
    RigCodec,
    Sample,
)
from hsa_rig.drivers.can.timings import WINDOW, LatencyWindow
from hsa_rig.drivers.config import RigConfig
from hsa_rig.drivers.hal import ChannelSpec, HALBase, HALError, HALStats, MonotonicClock, Reading
from hsa_rig.drivers.registry import BackendOption

# socketcan error-frame classes (linux/can/error.h)
CAN_ERR_BUSOFF = 0x40
CAN_ERR_RESTARTED = 0x100

LATENCY_RING = WINDOW
_LATE_WINDOW = 16  # SYNCs for which a late answer is still recognised as late (not out of sequence)
_SEND_TIMEOUT = 1e-3  # s a send may block on a full transmit queue before it is a HAL error
_ECHO_MAX = 8  # frames :meth:`CanBackend._take_echo` receives at most after a command
_DRAIN_MAX = 4  # frames :meth:`CanBackend._drain` receives at most after a read's deadline


class CanStats(HALStats):
    """HALStats whose dict adds the SYNC-to-last-frame latency percentiles (us) of the last
    LATENCY_RING good readings: a :class:`~hsa_rig.drivers.can.timings.LatencyWindow` whose 1 us bins
    reach the deadline, so :meth:`record` is O(1) per reading and a status query (:meth:`as_dict`,
    also posted by the real-time loop's snapshot, target/loop.py) reads the percentiles off ~500
    cumulative counts instead of sorting 65536 values (bench/bench_can_stats.py measures both); p50,
    p99 and max are the upper edge of their bin, exact beyond the deadline."""

    __slots__ = ("window",)

    def __init__(self, deadline: float = 1e-3) -> None:
        super().__init__()
        self.window = LatencyWindow(deadline, LATENCY_RING)

    def record(self, x: float) -> None:
        """One good reading's SYNC-to-last-frame latency, s."""
        self.window.add(x)

    def latencies(self) -> list[float]:
        """The recorded latencies (s), oldest first (at most the last 65536)."""
        return self.window.ordered()

    def percentiles_us(self) -> dict:
        """{"n", "p50", "p99", "max"} over the window, us (None when empty)."""
        return self.window.percentiles_us()

    def as_dict(self) -> dict:
        d = super().as_dict()
        d["latency_us"] = self.percentiles_us()
        return d


class CanBackend(HALBase):
    """HAL over CAN. ``can_cfg`` is the raw ``[can]`` table (with command-line overrides applied) or
    a parsed :class:`CanConfig`. Opening the bus fails with HALError naming the bus. ``bus``: an
    already open python-can bus to use instead of opening ``can_cfg``'s (a test's in-process bus);
    it is shut down by :meth:`close` all the same."""

    kind = "CAN"  # in HALBase messages

    # registry declaration (drivers/registry.py): owns the rig file's [can] section; the options
    # override its interface and channel
    name = "can"
    SECTION = "can"
    OPTIONS = (BackendOption("interface", "python-can interface (e.g. socketcan, udp_multicast)"),
               BackendOption("channel", "python-can channel (e.g. vcan0)"))

    @classmethod
    def from_config(cls, rig: RigConfig, section: Mapping[str, Any], options: Mapping[str, Any],
                    seed: int) -> CanBackend:
        return cls(rig, {**section, **options})

    def __init__(self, rig: RigConfig, can_cfg: dict | CanConfig | None = None, *,
                 bus: can.BusABC | None = None) -> None:
        self.rig = rig
        self.cfg = (can_cfg if isinstance(can_cfg, CanConfig)
                    else parse_can_config(can_cfg, f"{rig.source or rig.name}: [can]", period=rig.dt))
        self.codec = c = RigCodec(self.cfg.nodes)
        v, s = rig.valve, rig.sensors
        # D/A: the frame's 1 mV LSB is coarser than the bench D/A's 0.3 mV, so it is the resolution.
        self.valve = ChannelSpec("valve", "V", -v.u_max, v.u_max, max(VOLTAGE_LSB, v.resolution))
        self.position = ChannelSpec("position", "m", -s.position_range, s.position_range, 1e-6)
        self.p_load = ChannelSpec("p_load", "Pa", -s.pressure_range, s.pressure_range, 1e4)
        self.p_supply = ChannelSpec("p_supply", "Pa", 0.0, s.pressure_range, 1e4)
        super().__init__(CanStats(self.cfg.deadline))
        self.stats.extra.update(
            interface=self.cfg.interface, channel=self.cfg.channel, deadline_us=self.cfg.deadline * 1e6,
            wait="spin" if self.cfg.spins else "block", io=None,
            frames=0, drained=0, rx=0, missing=0, late=0, out_of_sequence=0, out_of_range=0, malformed=0,
            bus_errors=0, emcy=0, last_emcy=None, da_applied=None, da_timeout=None,
            heartbeats={"valve": None, "position": None, "pressure": None})
        self._x = self.stats.extra
        self.deadline = self.cfg.deadline
        self._ids = {c.pos_id: 0, c.pres_id: 1}
        self.bus = bus if bus is not None else open_bus(
            self.cfg, [c.pos_id, c.pres_id, *c.hb_ids, *c.emcy_ids], "CAN backend")
        self._sync = 0
        self._cmd_counter = 0
        self._last_counter = [-1, -1]
        # per node, per SYNC counter: True while that SYNC's answer is outstanding
        self._pending = [bytearray(256), bytearray(256)]
        self._fresh: list[Sample | None] = [None, None]
        self._why: list[str | None] = [None, None]
        self._good = [0.0, 0.0, 0.0]  # last good y, p_L, p_s
        self._nulled = True
        self._err_times: list[float] = []
        self._hb_seen: float | None = None  # clock time of the last D/A heartbeat
        self._hb_timeout = 4.0 * self.cfg.heartbeat_period
        # does the bus hand our own frames back? udp_multicast always (every member of the group gets
        # every datagram), python-can's other interfaces when asked to (receive_own_messages)
        # (SocketCAN's kernel filter, drivers/can/bus.py, keeps our command's id out: no echo there)
        self._echoes = self.cfg.interface == "udp_multicast" or (
            self.cfg.interface != "socketcan" and bool(self.cfg.options.get("receive_own_messages")))
        self._open = False  # inside a read's deadline window (frames may answer its SYNC in time)
        self._spin = self.cfg.spins
        # judge a frame taken after the deadline by its arrival stamp (real time only: a test's
        # VirtualClock keeps the deadline on its own timeline)
        self._stamped = self.cfg.arrival_stamps
        self._send_frame = getattr(self.bus, "send_frame", None)
        self._x["io"] = "python-can" if self._send_frame is None else "lean"  # (drivers/can/leanudp.py)

    # --- frames ----------------------------------------------------------------------------------

    def _send(self, arb_id: int, data: bytes, what: str) -> None:
        try:
            if self._send_frame is not None:  # (drivers/can/leanudp.py: no can.Message to build)
                self._send_frame(arb_id, data, _SEND_TIMEOUT)
            else:
                self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False),
                              timeout=_SEND_TIMEOUT)
        except (can.CanError, OSError) as exc:
            raise HALError(f"CAN {self.cfg.label}: sending {what} failed: {describe_error(exc)} "
                           f"(interface down or gone, or no node acknowledging)") from None

    def _on_frame(self, msg: can.Message, now: float) -> None:
        x = self._x
        x["rx"] += 1
        if msg.is_error_frame:
            self._on_error_frame(msg, now)
            return
        aid = msg.arbitration_id
        k = self._ids.get(aid)
        c = self.codec
        if k is None:
            if aid in c.hb_ids:
                self._on_heartbeat(c.hb_ids[aid], msg.data, now)
            elif aid in c.emcy_ids:
                self._on_emcy(c.emcy_ids[aid], msg.data)
            return
        name = "position" if k == 0 else "pressure"
        try:
            smp = c.decode_position(msg.data) if k == 0 else c.decode_pressure(msg.data)
        except FrameError as exc:
            x["malformed"] += 1
            self._why[k] = str(exc)
            return
        pend = self._pending[k]
        if smp.sync != self._sync or self._fresh[k] is not None or not self._open:
            if pend[smp.sync] and (smp.sync != self._sync or not self._open):
                pend[smp.sync] = 0
                x["late"] += 1
                self._last_counter[k] = smp.counter
                self._why[k] = f"{name} frame late (answer to SYNC {smp.sync} after its deadline)"
            else:
                x["out_of_sequence"] += 1
                self._why[k] = (f"{name} frame out of sequence (SYNC echo {smp.sync}, expected "
                                f"{self._sync}: duplicated or frozen node)")
            return
        if smp.counter == self._last_counter[k]:
            x["out_of_sequence"] += 1
            self._why[k] = f"{name} frame repeats rolling counter {smp.counter} (frozen node)"
            return
        self._last_counter[k] = smp.counter
        pend[smp.sync] = 0
        if smp.status != STATUS_OK:
            x["out_of_range"] += 1
            self._why[k] = f"{name} A/D status {smp.status} (1 over range, 2 sensor fault)"
            return
        if k == 0:
            ok = self.position.lo <= smp.values[0] <= self.position.hi
        else:
            ok = (self.p_load.lo <= smp.values[0] <= self.p_load.hi
                  and self.p_supply.lo <= smp.values[1] <= self.p_supply.hi)
        if not ok:
            x["out_of_range"] += 1
            self._why[k] = f"{name} value {smp.values} outside the converter range"
            return
        x["frames"] += 1
        self._fresh[k] = smp

    def _on_error_frame(self, msg: can.Message, now: float) -> None:
        x = self._x
        x["bus_errors"] += 1
        cls = msg.arbitration_id
        if cls & CAN_ERR_BUSOFF:
            raise HALError(f"CAN {self.cfg.label}: controller is bus-off (error frame class 0x{cls:X})")
        t = self._err_times
        t.append(now)
        while t and now - t[0] > 1.0:
            t.pop(0)
        if len(t) > self.cfg.bus_error_max:
            raise HALError(f"CAN {self.cfg.label}: {len(t)} error frames within 1 s (last class 0x{cls:X}, "
                           f"data {bytes(msg.data).hex()})")

    def _on_heartbeat(self, node: str, data: bytes, now: float) -> None:
        try:
            hb = self.codec.decode_heartbeat(node, data)
        except FrameError:
            self._x["malformed"] += 1
            return
        self._x["heartbeats"][node] = hb["state"]
        if node == "valve":
            self._hb_seen = now
            self._x["da_applied"] = hb["applied"]
            self._x["da_timeout"] = hb["timeout"]

    def _on_emcy(self, node: str, data: bytes) -> None:
        try:
            e = self.codec.decode_emcy(node, data)
        except FrameError:
            self._x["malformed"] += 1
            return
        x = self._x
        x["emcy"] += 1
        x["last_emcy"] = {"node": node, **e}
        if node == "valve" and e["code"] != EMCY_NO_ERROR:
            what = "commands stopped: output at 0 V" if e["code"] == 0x8250 else "command rejected"
            raise HALError(f"CAN {self.cfg.label}: D/A node EMCY 0x{e['code']:04X} ({what})")

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise HALError(f"CAN {self.cfg.label}: receive failed: {describe_error(exc)} "
                           f"(interface down or gone)") from None

    # --- HAL -------------------------------------------------------------------------------------

    def _read(self, t: float) -> Reading:
        st = self.stats
        s = self._sync = (self._sync + 1) & 0xFF
        old = (s - _LATE_WINDOW) & 0xFF
        for pend in self._pending:
            pend[old] = 0
            pend[s] = 1
        fresh = self._fresh
        fresh[0] = fresh[1] = None
        why = self._why
        why[0] = why[1] = None
        now = self.clock.now
        stamped = self._stamped and type(self.clock) is MonotonicClock
        t_wall = time.time() if stamped else 0.0  # (the arrival stamps' clock; before the send)
        t_sync = now()
        self._send(self.codec.sync_id, self.codec.encode_sync(s), "SYNC")
        end = t_sync + self.deadline
        limit = t_wall + self.deadline
        t_last = t_sync
        self._open = True
        try:
            # a frame a receive returns after the deadline (this process stalled inside it) is in
            # time only if its arrival stamp says so, as in the drain
            if self._spin:  # poll without sleeping (CanConfig.spins); also bounded in real time, in
                rt_end = time.perf_counter() + self.deadline  # case the clock stands still (a test's)
                while fresh[0] is None or fresh[1] is None:
                    if now() >= end or time.perf_counter() >= rt_end:
                        break
                    msg = self._recv(0.0)
                    if msg is not None:
                        t_last = now()
                        if t_last > end:
                            self._open = stamped and t_wall <= msg.timestamp <= limit
                        self._on_frame(msg, t_last)
            else:
                while fresh[0] is None or fresh[1] is None:
                    left = end - now()
                    if left <= 0.0:
                        break
                    msg = self._recv(left)
                    if msg is None:
                        break
                    t_last = now()
                    if t_last > end:
                        self._open = stamped and t_wall <= msg.timestamp <= limit
                    self._on_frame(msg, t_last)
            if stamped and (fresh[0] is None or fresh[1] is None):
                self._drain(t_wall, limit)
                if fresh[0] is not None and fresh[1] is not None:
                    t_last = now()
            if t_last > end and fresh[0] is not None and fresh[1] is not None:
                self._x["drained"] += 1  # (taken after the deadline, stamped in time)
        finally:
            self._open = False  # an answer to this SYNC that comes later (at the write) is late
        if self._hb_seen is not None and t_last - self._hb_seen > self._hb_timeout:
            raise HALError(f"CAN {self.cfg.label}: D/A node heartbeat lost for "
                           f"{(t_last - self._hb_seen) * 1e3:.0f} ms")
        g = self._good
        p, q = fresh
        if p is not None and q is not None:
            st.record(t_last - t_sync)
            g[0] = p.values[0]
            g[1], g[2] = q.values
            return Reading(t, g[0], g[1], g[2])
        reasons = []
        for k, name in ((0, "position"), (1, "pressure")):
            if fresh[k] is None:
                if self._pending[k][s]:
                    self._x["missing"] += 1
                reasons.append(why[k] or f"{name} frame missing at the {self.deadline * 1e6:.0f} us deadline")
        if p is not None:
            g[0] = p.values[0]
        if q is not None:
            g[1], g[2] = q.values
        return Reading(t, g[0], g[1], g[2], ok=False, fault="; ".join(reasons))

    def _drain(self, t_wall: float, limit: float) -> None:
        """After the deadline, the frames already in the socket: an answer stamped on arrival
        between the SYNC's send (``t_wall``) and ``limit`` (``time.time()`` clock) came in time, and
        only this process was late to take it (a vCPU stall, a slow receive), so it counts; one
        stamped later is late, and so is one whose stamp is no arrival (before the SYNC: a bus that
        keeps senders' stamps). Never waits; at most ``_DRAIN_MAX`` frames, so a flooded bus costs a
        bounded few receives."""
        fresh = self._fresh
        now = self.clock.now
        for _ in range(_DRAIN_MAX):
            msg = self._recv(0.0)
            if msg is None:
                return
            self._open = t_wall <= msg.timestamp <= limit
            self._on_frame(msg, now())
            if fresh[0] is not None and fresh[1] is not None:
                return

    def _write(self, u: float, t: float) -> float:
        c = self.valve.clamp(round(u / VOLTAGE_LSB) * VOLTAGE_LSB)  # the frame's LSB (a no-op at 1 mV)
        if c != 0.0:
            self._nulled = False
        self._send_command(c, MODE_NULL if self._nulled else MODE_CLOSED_LOOP)
        self._take_echo(self.codec.cmd_id)  # (not in null: that must not raise for what it receives)
        return c

    def _send_command(self, u: float, mode: int) -> None:
        self._cmd_counter = (self._cmd_counter + 1) & 0xF
        self._send(self.codec.cmd_id, self.codec.encode_command(u, self._sync, mode, self._cmd_counter),
                   "valve command")

    def _take_echo(self, arb_id: int) -> None:
        """On a bus that hands our own frames back (``_echoes``), receive the copy of the frame just
        sent, and what came in before it, now: otherwise the next read receives it after its SYNC,
        inside the deadline window (one python-can receive: 22-86 us on this VM, of the 500 us).
        Never waits; at most ``_ECHO_MAX`` frames. Frames other than the echo are handled as in a
        read (heartbeats, EMCY, late A/D frames: the read's window is closed, so an answer to its
        SYNC is counted late); an EMCY or bus error among them raises HALError from the write."""
        if not self._echoes:
            return
        now = self.clock.now
        for _ in range(_ECHO_MAX):
            msg = self._recv(0.0)
            if msg is None:
                return
            self._on_frame(msg, now())  # (our own id: only counted in rx)
            if msg.arbitration_id == arb_id and not msg.is_error_frame:
                return

    def _null(self) -> None:
        """Send 0 V (mode Null) now; later writes of exactly 0 V keep mode Null until activate.

        HALBase.null never raises: a failed send is counted (``null_failed``, ``last_error``); the
        D/A node then goes to 0 V by itself when its command timeout expires."""
        self._nulled = True
        self._send_command(0.0, MODE_NULL)

    def _activate(self) -> None:
        """Closed-loop mode from the next write on, 0 V included. Refused (HALError) when the D/A
        node's heartbeat says it is not operational (stopped, pre-operational, booting)."""
        st = self._x["heartbeats"]["valve"]
        if st is not None and st != NMT_OPERATIONAL:
            raise HALError(f"CAN {self.cfg.label}: D/A node is not operational (NMT state 0x{st:02X})")
        self._nulled = False

    def _close(self) -> None:
        with contextlib.suppress(can.CanError, OSError):
            self.bus.shutdown()
