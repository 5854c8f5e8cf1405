"""The ``[can]`` configuration section and opening a python-can bus from it.

Schema (rig config ``[can]``, or a file given to ``hsa-rig-emulator --config``; SI or "<n> <unit>")::

    [can]
    interface = "socketcan"      # any python-can interface: socketcan, udp_multicast, virtual, ...
    channel = "vcan0"            # its channel: vcan0 / can0, a multicast group such as 239.74.163.2, ...
    deadline = "500 us"          # after SYNC, how long read() waits for the A/D frames (inside the cycle)
    wait = "auto"                # how read() waits: block (sleep in the bus's receive), spin (poll it
                                 # without sleeping), auto = spin on udp_multicast, block elsewhere
    io = "auto"                  # frame I/O: auto = drivers/can/leanudp.py on udp_multicast (python-can's
                                 # socket and wire format, cheaper per frame), python-can elsewhere;
                                 # "python-can" = python-can's own recv/send everywhere
    bus_error_max = 10           # error frames within 1 s that the backend turns into a HAL error
    command_timeout = "20 ms"    # D/A node (emulator): no valid command for this long -> 0 V
    heartbeat_period = "50 ms"   # I/O node heartbeats (emulator)
    [can.nodes]
    valve = 1                    # D/A node id; position = 2, pressure = 3 (A/D nodes)
    [can.options]                # passed unchanged to can.Bus(...) as keyword arguments,
    hop_limit = 0                # e.g. udp_multicast's hop_limit and port, socketcan's fd, bitrate

``--can-interface`` / ``--can-channel`` on the command line override ``interface`` / ``channel``.
An unknown key, a wrong type or an out-of-range value is refused with a ConfigError naming it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import can
from hsa_rig.drivers.can.codec import Nodes
from hsa_rig.drivers.config import ConfigError, load_toml, parse_quantity
from hsa_rig.drivers.hal import HALError

DEFAULTS: dict[str, Any] = {
    "interface": "socketcan",
    "channel": "vcan0",
    "deadline": 500e-6,
    "bus_error_max": 10,
    "command_timeout": 20e-3,
    "heartbeat_period": 50e-3,
    "wait": "auto",
    "io": "auto",
}
WAITS = ("auto", "block", "spin")
IOS = ("auto", "python-can")
STAMPED_INTERFACES = ("socketcan", "udp_multicast", "virtual")  # (CanConfig.arrival_stamps)
_KEYS = set(DEFAULTS) | {"nodes", "options"}


@dataclass(frozen=True)
class CanConfig:
    interface: str = DEFAULTS["interface"]
    channel: str = DEFAULTS["channel"]
    deadline: float = DEFAULTS["deadline"]  # s
    bus_error_max: int = DEFAULTS["bus_error_max"]
    command_timeout: float = DEFAULTS["command_timeout"]  # s
    heartbeat_period: float = DEFAULTS["heartbeat_period"]  # s
    wait: str = DEFAULTS["wait"]  # auto | block | spin (see spins)
    io: str = DEFAULTS["io"]  # auto | python-can (see lean)
    nodes: Nodes = field(default_factory=Nodes)
    options: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.interface}:{self.channel}"

    @property
    def arrival_stamps(self) -> bool:
        """Whether received frames carry their arrival time on time.time()'s clock: the kernel's
        receive stamp (SO_TIMESTAMPNS) on socketcan and udp_multicast, the send time on virtual
        unless it keeps the senders' stamps (``preserve_timestamps``). Other interfaces may stamp
        with an adapter's own clock."""
        return (self.interface in STAMPED_INTERFACES
                and not self.options.get("preserve_timestamps"))

    @property
    def lean(self) -> bool:
        """Whether frames go through drivers/can/leanudp.py instead of python-can's recv/send."""
        return self.io == "auto" and self.interface == "udp_multicast"

    @property
    def spins(self) -> bool:
        """Whether a node waiting for a frame polls the bus instead of sleeping in its receive.

        ``auto`` spins on udp_multicast: there every frame is a datagram through the host's network
        stack, and on a VM waking a process that sleeps for it costs an inter-processor interrupt
        (a VM exit) in the sender's send and a vCPU wake-up in the receiver; measured on this
        project's 2-vCPU VM (docs/timing-history.md, CAN), polling both ends cut the bad readings at the
        500 us deadline by about half. Elsewhere (SocketCAN: a frame is an interrupt, and a
        real-time kernel wakes the reader in microseconds) ``auto`` blocks. Spinning costs the
        waiting process's CPU for the wait (the target's read: SYNC to the last A/D frame)."""
        if self.wait == "auto":
            return self.interface == "udp_multicast"
        return self.wait == "spin"


def _time(raw: dict, key: str, where: str, lo: float, hi: float) -> float:
    x = parse_quantity(raw[key], "time", f"{where}.{key}") if key in raw else DEFAULTS[key]
    if not lo <= x <= hi:
        raise ConfigError(f"{where}.{key}: {x:g} s is outside [{lo:g}, {hi:g}] s")
    return x


def parse_can_config(raw: dict | None, where: str = "[can]", *, period: float | None = None) -> CanConfig:
    """Validate a ``[can]`` table. ``period`` (s), when given, bounds the deadline to 90 % of it."""
    raw = dict(raw or {})
    unknown = sorted(set(raw) - _KEYS)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(_KEYS))})")
    for key in ("interface", "channel"):
        v = raw.get(key, DEFAULTS[key])
        if not isinstance(v, str) or not v.strip():
            raise ConfigError(f"{where}.{key}: expected a non-empty string, got {v!r}")
    hi = 0.9 * period if period else 0.1
    deadline = _time(raw, "deadline", where, 20e-6, hi)
    bem = raw.get("bus_error_max", DEFAULTS["bus_error_max"])
    if isinstance(bem, bool) or not isinstance(bem, int) or bem < 1:
        raise ConfigError(f"{where}.bus_error_max: expected an integer >= 1, got {bem!r}")
    cmd_to = _time(raw, "command_timeout", where, 1e-3, 10.0)
    hb = _time(raw, "heartbeat_period", where, 1e-3, 10.0)
    wait = raw.get("wait", DEFAULTS["wait"])
    if wait not in WAITS:
        raise ConfigError(f"{where}.wait: expected one of {', '.join(WAITS)}, got {wait!r}")
    io = raw.get("io", DEFAULTS["io"])
    if io not in IOS:
        raise ConfigError(f"{where}.io: expected one of {', '.join(IOS)}, got {io!r}")
    nraw = raw.get("nodes", {})
    if not isinstance(nraw, dict):
        raise ConfigError(f"{where}.nodes: expected a table")
    bad = sorted(set(nraw) - {"valve", "position", "pressure"})
    if bad:
        raise ConfigError(f"{where}.nodes.{bad[0]}: unknown key (known: pressure, position, valve)")
    try:
        nodes = Nodes(**nraw)
    except ValueError as exc:
        raise ConfigError(f"{where}.nodes: {exc}") from None
    opts = raw.get("options", {})
    if not isinstance(opts, dict):
        raise ConfigError(f"{where}.options: expected a table of python-can keyword arguments")
    for k, v in opts.items():
        if k in ("interface", "channel", "can_filters", "bustype"):
            raise ConfigError(f"{where}.options.{k}: set it as [can].{k} (or not at all), not in options")
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{where}.options.{k}: value must be finite")
    return CanConfig(raw.get("interface", DEFAULTS["interface"]).strip(),
                     raw.get("channel", DEFAULTS["channel"]).strip(),
                     deadline, bem, cmd_to, hb, wait, io, nodes, dict(opts))


def load_can_file(path: str) -> dict:
    """The ``[can]`` table of a TOML file (a rig config or a CAN-only file); {} if it has none."""
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"CAN config: file not found: {path}")
    data = load_toml(p)
    can_t = data.get("can", {})
    if not isinstance(can_t, dict):
        raise ConfigError(f"{path}: [can]: expected a table")
    return can_t


def with_overrides(raw: dict | None, interface: str | None = None, channel: str | None = None) -> dict:
    """Copy of a raw ``[can]`` table with the command line's ``--can-interface/--can-channel``."""
    out = dict(raw or {})
    if interface:
        out["interface"] = interface
    if channel:
        out["channel"] = channel
    return out


def open_bus(cfg: CanConfig, receive_ids: list[int], who: str) -> can.BusABC:
    """Open the python-can bus of ``cfg``. Failure -> HALError naming the bus.

    On SocketCAN the kernel filters to the standard ids ``receive_ids`` (error frames still pass:
    python-can sets the raw socket's error filter). Elsewhere python-can would filter in user space
    after unpacking every frame anyway, and its filters would also drop error frames, so the caller
    gets everything and ignores ids it does not know."""
    filters = None
    if cfg.interface == "socketcan":
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in receive_ids]
    try:
        bus = can.Bus(interface=cfg.interface, channel=cfg.channel, can_filters=filters, **cfg.options)
        if cfg.lean:
            from hsa_rig.drivers.can.leanudp import LeanUdpMulticast

            try:
                return LeanUdpMulticast(bus)
            except TypeError as exc:  # another python-can's internals: its own path, said so
                logging.getLogger("hsa.can").warning("%s: %s; frames go through python-can's own "
                                                     "receive and send", who, exc)
            except BaseException:
                bus.shutdown()
                raise
        return bus
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        cause = f" ({exc.__cause__})" if exc.__cause__ else ""
        raise HALError(f"{who}: cannot open CAN bus {cfg.label} with options {cfg.options}: "
                       f"{exc}{cause}") from None


def describe_error(exc: BaseException) -> str:
    cause = exc.__cause__ or exc.__context__
    return f"{exc}" + (f" ({cause})" if cause and str(cause) not in str(exc) else "")
