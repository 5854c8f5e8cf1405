"""Commands as data: every verb that changes the rig is a typed, picklable record.

A command is validated once where it enters (the wire: target/comms.py; the CLI's and the offline
simulation's loaders: host/sim.py) and applied by exactly one :meth:`hsa_rig.target.cycle.Cycle.apply`
at a cycle boundary, which answers with a :class:`Result`. So every state rule ("trajectory: not
while RUNNING", "start: needs a trajectory") is one piece of code on all three clocks: offline
(virtual clock), the target on the sim backend and on CAN.

Commands cross the process boundary between the communication process and the real-time process
(target/rtproc.py) through the shared-memory mailbox (target/shm.py) as pickles. Only our own two
processes write that mailbox; nothing from the network is unpickled. Heavy parts (a built controller,
a trajectory with its spline coefficients) are built before the command is made, never in the
real-time process.

Events are one typed record too (:class:`Event`): kind, text, the fault code as a field, extras.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

EVENT_KINDS = ("state", "fault", "command", "info")


@dataclass(frozen=True, slots=True)
class Event:
    """Something that happened, at ``t`` on the cycle clock. ``fault`` is the fault code of a
    ``fault`` event (None otherwise); ``extra`` holds further fields published with it."""

    t: float
    kind: str
    text: str
    fault: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def fields(self) -> dict[str, Any]:
        """The event's fields for the wire (protocol.messages.make_event's ``extra``)."""
        d = dict(self.extra)
        if self.fault is not None:
            d["fault"] = self.fault
        return d


@dataclass(frozen=True, slots=True)
class Result:
    """The answer to one command: applied (``ok``, reply ``fields``) or refused (``code`` is a
    protocol error code, ``message`` says why; a refused command changed nothing)."""

    ok: bool
    fields: dict[str, Any] = field(default_factory=dict)
    code: str = ""
    message: str = ""

    @staticmethod
    def refused(code: str, message: str) -> Result:
        return Result(False, {}, code, message)


@dataclass(frozen=True, slots=True)
class Command:
    """Base of every command. ``operator`` names who sent it (empty: the rig itself)."""

    operator: str = ""

    verb = ""  # the protocol verb this command implements


@dataclass(frozen=True, slots=True)
class SetGains(Command):
    gains: dict[str, float] = field(default_factory=dict)
    verb = "gains"


@dataclass(frozen=True, slots=True)
class SetController(Command):
    controller: Any = None  # a built hsa_rig.target.control.base.Controller
    verb = "controller"


@dataclass(frozen=True, slots=True)
class SetTrajectory(Command):
    trajectory: Any = None  # a built trajectory (hsa_rig.target.control.trajectory), fade_in set
    info: dict[str, Any] = field(default_factory=dict)  # name, duration, peaks (for status)
    verb = "trajectory"


@dataclass(frozen=True, slots=True)
class Arm(Command):
    verb = "arm"


@dataclass(frozen=True, slots=True)
class Start(Command):
    verb = "start"


@dataclass(frozen=True, slots=True)
class Stop(Command):
    verb = "stop"


@dataclass(frozen=True, slots=True)
class Disarm(Command):
    verb = "disarm"


@dataclass(frozen=True, slots=True)
class Reset(Command):
    verb = "reset"


ESTOP_REASON = "emergency stop commanded by the operator"  # an estop's fault detail when it names none


@dataclass(frozen=True, slots=True)
class Estop(Command):
    reason: str = ""
    verb = "estop"


@dataclass(frozen=True, slots=True)
class Jog(Command):
    """Move the piston to ``target`` (m) under closed loop at a peak speed of ``speed`` (m/s, at most
    the rig's ``limits.jog_speed``; 0: that bound), over a C3 smoothstep. Allowed from IDLE (the loop
    closes for the move; back to IDLE at its end unless ``stay_armed``) and from ARMED at rest. The
    remedy for a piston beyond the position limit: ``home`` is a jog to 0."""

    target: float = 0.0
    speed: float = 0.0
    stay_armed: bool = False
    verb = "jog"


@dataclass(frozen=True, slots=True)
class Trip(Command):
    """A fault raised outside the cycle (operator lost, communication lost); trips only while the
    valve is under control (ARMED or RUNNING), like every supervision fault."""

    fault: str = ""
    detail: str = ""
    verb = "trip"


__all__ = ["EVENT_KINDS", "Arm", "Command", "Disarm", "Estop", "Event", "Jog", "Reset", "Result",
           "SetController", "SetGains", "SetTrajectory", "Start", "Stop", "Trip"]
