"""The rig's CAN I/O nodes in the test's own thread and on the test's clock.

:class:`VirtualCanRig` puts a :class:`drivers.can.backend.CanBackend` and the real emulator
(drivers/can/emulator.py: plant, sensor model, A/D and D/A nodes, codec) on one python-can
``virtual`` channel. Every frame the backend sends goes over that bus; before ``send`` returns, the
emulator takes it off its own end of the bus and handles it at ``clock.now()`` (the dispatch of
``Emulator.run``, without its thread), so its answers are queued when the backend waits for them:
no transport delay, no thread scheduling, no missed frame unless a fault is injected. With a
:class:`drivers.hal.VirtualClock` given to the backend, a run is the same under any machine load.
"""

from __future__ import annotations

import uuid

import can
from can.interfaces.virtual import VirtualBus
from hsa_rig.drivers.can.backend import CanBackend
from hsa_rig.drivers.can.bus import parse_can_config
from hsa_rig.drivers.can.codec import FrameError
from hsa_rig.drivers.can.emulator import Emulator, Faults
from hsa_rig.drivers.config import RigConfig
from hsa_rig.drivers.hal import VirtualClock


class _DeliveringBus(VirtualBus):
    """The backend's end of the channel: after each send the emulator handles what it received."""

    def __init__(self, channel: str, rig: VirtualCanRig) -> None:
        super().__init__(channel=channel)
        self._rig = rig

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        self._rig.pump()


class VirtualCanRig:
    """``backend`` and ``emulator`` on a fresh virtual channel; ``clock`` is the backend's (the
    test moves it, e.g. ``clock.set(t0 + cycle.t)`` after each step). ``deadline``: the backend's
    (on a clock that stands still during ``read`` it only bounds the real-time wait for frames
    that never come)."""

    def __init__(self, rig: RigConfig, *, seed: int = 0, deadline: str = "0.9 ms",
                 clock: VirtualClock | None = None, faults: Faults | None = None,
                 actuation: str = "arrival") -> None:
        ch = f"vcr-{uuid.uuid4().hex[:8]}"
        self.cfg = parse_can_config({"interface": "virtual", "channel": ch, "deadline": deadline},
                                    period=rig.dt)
        self.clock = clock if clock is not None else VirtualClock(1000.0)
        self._emu_bus = can.Bus(interface="virtual", channel=ch)
        self.emulator = Emulator(rig, self.cfg, seed=seed, faults=faults, actuation=actuation,
                                 bus=self._emu_bus)
        self.backend = CanBackend(rig, self.cfg, bus=_DeliveringBus(ch, self))
        self.backend.configure(self.clock)

    def pump(self) -> None:
        emu, c = self.emulator, self.emulator.codec
        now = self.clock.now()
        while (msg := self._emu_bus.recv(0.0)) is not None:
            if msg.is_error_frame:
                continue
            if msg.arbitration_id == c.sync_id:
                try:
                    emu.on_sync(c.decode_sync(msg.data), now)
                except FrameError:
                    emu.n_rejected += 1
            elif msg.arbitration_id == c.cmd_id:
                emu.on_command(bytes(msg.data), now)

    @property
    def applied(self) -> float:
        """The voltage the D/A node is applying now, V."""
        return self.emulator.applied

    def close(self) -> None:
        self.backend.close()
        self._emu_bus.shutdown()
