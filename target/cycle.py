"""The control cycle: read -> estimate -> control -> safety -> write -> sample.

One piece of code for all three clocks (README.md, Architecture): the offline simulation steps it
on a virtual clock as fast as it can (host/sim.py), the target's real-time process steps it on the
real clock at 1 kHz (target/loop.py) against the sim or the CAN backend. The state machine lives here
too, and commands (target/commands.py) reach it only through :meth:`Cycle.apply`, so an offline run
arms and starts exactly as the rig does.

States: IDLE (valve at null) -> ARMED (closed loop, holding the position captured at arm) ->
RUNNING (tracking the trajectory) -> ARMED again at the trajectory's end (or on ``stop``).
FAULT latches with the valve at null until ``reset`` (back to IDLE).

Supervision (target/safety.py): the position, velocity and load-pressure detectors look at every
valid reading, the error detector at |x_d - y| once the cycle's reference is known, the saturation
monitor at the valve command; all before the D/A is written, so an ``interlock`` nulls the valve in
the cycle whose reading fired it. The other actions: ``indicate`` (an ``info`` event), ``hold``
(ARMED at the measured position), ``stop`` (a running trajectory lands, then ARMED). In IDLE the
detectors only report (an ``info`` event per excursion): a piston beyond the position limit with the
valve at null is shown, not latched; ``arm`` refuses it and ``jog``/``home`` (:class:`Move`) brings it
back under closed loop at a bounded speed.

Neither end of a run has a velocity jump: ``start`` blends the trajectory in from the hold position
(fade-in), and at its end or on ``stop`` the ARMED hold lands on a fixed point over a C3 blend
(:class:`Landing`) instead of holding still at once (a 60 mm, 10 Hz sine ends at 3.8 m/s).
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Protocol

from hsa_rig.drivers.hal import HAL, HALError, Reading
from hsa_rig.target.commands import (
    ESTOP_REASON,
    Arm,
    Command,
    Disarm,
    Estop,
    Event,
    Jog,
    Reset,
    Result,
    SetController,
    SetGains,
    SetTrajectory,
    Start,
    Stop,
    Trip,
)
from hsa_rig.target.control.base import Controller, GainError, Measurement, Reference
from hsa_rig.target.control.registry import TelemetryLayout, telemetry_layout
from hsa_rig.target.control.trajectory import fade_in, smoothstep7
from hsa_rig.target.safety import DETECTOR_FAULTS, FAULTS, Safety


class Mode(IntEnum):
    IDLE = 0
    ARMED = 1
    RUNNING = 2
    FAULT = 3


class Trajectory(Protocol):
    duration: float  # s; math.inf for an endless reference

    def eval(self, t: float) -> Reference: ...


class Landing:
    """From the end of a run: r(tau) = (1 - S) traj(t_end + tau) + S x_end, S = S7(tau / T) the C3
    smoothstep of target.control.trajectory; x, v, a, j continuous at tau = 0, at rest at
    x_end = traj(t_end).x from tau = T on."""

    __slots__ = ("traj", "t_end", "T", "x_end", "duration")

    def __init__(self, traj: Trajectory, t_end: float, T: float) -> None:
        self.traj, self.t_end, self.T = traj, float(t_end), float(T)
        self.x_end = traj.eval(self.t_end).x
        self.duration = self.T

    def eval(self, tau: float) -> Reference:
        if tau >= self.T:
            return Reference(self.x_end, 0.0, 0.0, 0.0)
        T = self.T
        w, w1, w2, w3 = smoothstep7(tau / T)
        g, g1, g2, g3 = 1.0 - w, -w1 / T, -w2 / (T * T), -w3 / (T * T * T)
        r = self.traj.eval(self.t_end + tau)
        dx = r.x - self.x_end
        return Reference(self.x_end + g * dx, g1 * dx + g * r.v, g2 * dx + 2.0 * g1 * r.v + g * r.a,
                         g3 * dx + 3.0 * g2 * r.v + 3.0 * g1 * r.a + g * r.j)


class Move:
    """A point-to-point move from rest at ``x0`` to rest at ``x1``: x = x0 + (x1 - x0) S7(tau / T).
    The peak speed is 35/16 |x1 - x0| / T (S7' peaks at tau = T/2), so T follows from the speed bound."""

    __slots__ = ("x0", "x1", "T", "duration", "x_end")
    PEAK = 35.0 / 16.0

    def __init__(self, x0: float, x1: float, speed: float) -> None:
        self.x0, self.x1 = float(x0), float(x1)
        self.T = max(self.PEAK * abs(x1 - x0) / speed, 0.05)
        self.duration = self.T
        self.x_end = self.x1

    def eval(self, tau: float) -> Reference:
        if tau >= self.T:
            return Reference(self.x1, 0.0, 0.0, 0.0)
        T, d = self.T, self.x1 - self.x0
        w, w1, w2, w3 = smoothstep7(tau / T)
        return Reference(self.x0 + w * d, w1 * d / T, w2 * d / (T * T), w3 * d / (T * T * T))


LANDING_S = 0.2  # landing time when the trajectory has no fade-in of its own
MIN_FADE_S = 0.2  # shortest fade-in ``start`` applies (a trajectory without one gets this)


class StateError(RuntimeError):
    """A command not allowed in the current state (e.g. start while IDLE). Nothing changed."""


class BadValue(ValueError):
    """A command's value outside what the rig allows (e.g. a jog beyond the limit). Nothing changed."""


_NAN4 = (math.nan,) * 4
_ARMED, _RUNNING, _FAULT = Mode.ARMED, Mode.RUNNING, Mode.FAULT
_ACTIVE = (Mode.ARMED, Mode.RUNNING)  # the valve under closed-loop control


class Cycle:
    """One control period per :meth:`step`; commands between two steps through :meth:`apply`.

    Not thread-safe: the owner of the loop applies commands at the cycle boundary (the real-time
    process drains its mailbox there, target/loop.py; the offline simulation between two steps,
    host/sim.py). The loaded trajectory, its fade-in and the run's state live here, so the state
    rules are the same code on every clock.
    """

    def __init__(self, hal: HAL, controller: Controller, safety: Safety, dt: float,
                 layout: TelemetryLayout | None = None) -> None:
        self.hal = hal
        # the row's columns are layout.fields: base, the registered controllers' signals, tail
        self.layout = layout if layout is not None else telemetry_layout()
        self._nan_sig = self.layout.nan_signals
        self._sig = self.layout.signal_row(type(controller))
        self.controller = controller
        self.safety = safety
        self.dt = float(dt)
        self.mode = Mode.IDLE
        self.fault: str | None = None
        self.fault_detail = ""
        self.k = 0  # cycle counter (= telemetry seq)
        self.t = 0.0
        self.gains_version = 0
        self.loaded: Trajectory | None = None  # accepted by SetTrajectory, started by Start
        self.loaded_info: dict | None = None
        self.trajectory: Trajectory | None = None  # the one running (fade-in applied)
        self.run_k0 = 0  # cycle at which the running trajectory started
        self._run_done = 0.0  # fraction of its trajectory the last run reached (status after it ends)
        self._t0 = 0.0  # trajectory start time on the cycle clock
        self._fade = 0.0  # fade-in of the running trajectory (the landing takes as long)
        self._hold = Reference(0.0, 0.0, 0.0, 0.0)
        self._landing: Landing | Move | None = None
        self._t_land = 0.0
        self._move_then_idle = False  # a jog from IDLE goes back to IDLE at its end
        self._last = Reading(0.0, 0.0, 0.0, 0.0, ok=False, fault="no reading yet")
        self._good_seen = False
        self._hal_error = ""  # the last HAL error seen while IDLE (kept for arm's refusal)
        self._good = Measurement(0.0, 0.0, 0.0, 0.0)
        self._ref = self._hold
        self._truth = getattr(hal, "truth", None)
        self.events: list[Event] = []  # drained by the owner of the loop

    # --- commands (between cycles) ---------------------------------------------------------------

    def apply(self, cmd: Command) -> Result:
        """Apply one command at this cycle boundary; a refusal (``bad_state``, ``bad_value``) changes
        nothing. The one place where the state rules live."""
        handler = _HANDLERS.get(type(cmd))
        if handler is None:
            return Result.refused("bad_value", f"unknown command {type(cmd).__name__}")
        try:
            fields = handler(self, cmd)
        except StateError as exc:
            return Result.refused("bad_state", str(exc))
        except (GainError, BadValue) as exc:
            return Result.refused("bad_value", str(exc))
        return Result(True, fields if fields is not None else self._state_fields())

    def _state_fields(self) -> dict:
        return {"state": self.mode.name, "seq": self.k}

    def gains_fields(self) -> dict:
        c = self.controller
        return {"controller": c.name, "gains": dict(c.gains), "gains_version": self.gains_version}

    def _event(self, kind: str, text: str, fault: str | None = None, **extra) -> None:
        self.events.append(Event(self.t, kind, text, fault, extra))

    def _cmd_gains(self, cmd: SetGains) -> dict:
        self.controller.set_gains(cmd.gains)  # raises GainError, changing nothing
        self.gains_version += 1
        return {**self.gains_fields(), "applied_at_seq": self.k}

    def _cmd_controller(self, cmd: SetController) -> dict:
        if self.mode not in (Mode.IDLE, Mode.FAULT):
            raise StateError(f"controller: change only while IDLE or FAULT (state is {self.mode.name})")
        sig = self.layout.signal_row(type(cmd.controller))  # before anything changes
        self.controller = cmd.controller
        self._sig = sig
        self.gains_version += 1
        return {**self.gains_fields(), "applied_at_seq": self.k}

    def _cmd_trajectory(self, cmd: SetTrajectory) -> dict:
        if self.mode == Mode.RUNNING:
            raise StateError("trajectory: not while RUNNING (stop first)")
        self.loaded, self.loaded_info = cmd.trajectory, dict(cmd.info)
        self._run_done = 0.0
        return {"trajectory": dict(cmd.info)}

    def _cmd_arm(self, cmd: Arm) -> None:
        self._arm()

    def _cmd_start(self, cmd: Start) -> None:
        if self.mode != Mode.ARMED:
            raise StateError(f"start: only from ARMED (state is {self.mode.name})")
        if self.loaded is None:
            raise StateError("start: no trajectory loaded (load one first: hsa-host trajectory set NAME, "
                             "or cmd/trajectory)")
        self._start(self.loaded)

    def _cmd_stop(self, cmd: Stop) -> None:
        self._stop()

    def _cmd_disarm(self, cmd: Disarm) -> None:
        self._disarm()

    def _cmd_reset(self, cmd: Reset) -> dict:
        return self._reset()

    def _cmd_estop(self, cmd: Estop) -> dict:
        self.trip("estop", cmd.reason or ESTOP_REASON)
        return {**self._state_fields(), "fault": self.fault}

    def _cmd_jog(self, cmd: Jog) -> dict:
        lim = self.safety.limits
        target, speed = float(cmd.target), float(cmd.speed) or lim.jog_speed
        if not (math.isfinite(target) and abs(target) <= lim.position):
            raise BadValue(f"jog: target {target * 1e3:g} mm is not inside the position limit "
                            f"+-{lim.position * 1e3:g} mm")
        if not (math.isfinite(speed) and 0.0 < speed <= lim.jog_speed):
            raise BadValue(f"jog: speed {speed * 1e3:g} mm/s is not in (0, {lim.jog_speed * 1e3:g}] mm/s "
                            f"(limits.jog_speed)")
        if self.mode == Mode.ARMED:
            if self._landing is not None:
                raise StateError("jog: a landing or move is in progress; wait for ARMED at rest")
            x0 = self._hold.x
            self._move_then_idle = False
        elif self.mode == Mode.IDLE:
            self._arm(beyond_ok=True)
            x0 = self._hold.x
            self._move_then_idle = not cmd.stay_armed
        else:
            raise StateError(f"jog: only from IDLE or ARMED (state is {self.mode.name})")
        mv = Move(x0, target, speed)
        self.safety.allow_homing(x0)
        self._landing, self._t_land = mv, self.t
        self._hold = Reference(target, 0.0, 0.0, 0.0)
        self._event("state", f"ARMED, moving {x0 * 1e3:.2f} -> {target * 1e3:.2f} mm at <= "
                             f"{speed * 1e3:g} mm/s ({mv.T:.2f} s)", move_s=mv.T)
        return {**self._state_fields(), "target": target, "speed": speed, "move_s": mv.T,
                "then": "IDLE" if self._move_then_idle else "ARMED"}

    def _cmd_trip(self, cmd: Trip) -> dict:
        if self.mode in (Mode.ARMED, Mode.RUNNING):
            self.trip(cmd.fault, cmd.detail)
        return {**self._state_fields(), "fault": self.fault}

    def _arm(self, beyond_ok: bool = False) -> None:
        if self.mode != Mode.IDLE:
            raise StateError(f"arm: only from IDLE (state is {self.mode.name})")
        self._arm_limits(beyond_ok)
        # a recent valid reading, not necessarily this cycle's: one missed frame must not refuse arm
        if not self._good_seen or self.t - self._good.t > self.safety.stale_max * self.dt:
            why = self._hal_error or self._last.fault or "no valid reading"
            raise StateError(f"arm: no valid sensor reading in the last {self.safety.stale_max} cycles "
                             f"({why})")
        try:
            self.hal.activate()  # enable the output stage; a refusal leaves the valve at null
        except HALError as exc:
            raise StateError(f"arm: the I/O backend refused to activate: {exc}") from None
        self.controller.reset(self._good)
        self._hold = Reference(self._good.y, 0.0, 0.0, 0.0)
        self._landing = None
        self.safety.clear_active()  # the loop's own monitors start afresh
        self.safety.end_homing()
        self._move_then_idle = False
        self._ref = self._hold
        self.mode = Mode.ARMED
        self._event("state", f"ARMED, holding y = {self._good.y * 1e3:.3f} mm")

    def _arm_limits(self, beyond_ok: bool) -> None:
        """arm's refusals for a rig that would fault at once: beyond the position limit (unless a jog
        brings it back, ``beyond_ok``), supply pressure below the minimum."""
        if not self._good_seen:
            return  # arm refuses anyway (no valid reading)
        lim = self.safety.position_limit
        if not beyond_ok and abs(self._good.y) > lim:
            raise StateError(f"arm: |y| = {abs(self._good.y) * 1e3:.1f} mm is beyond the position limit "
                             f"{lim * 1e3:.1f} mm; bring the piston back first (hsa-host home, or "
                             "jog --to MM)")
        if self.safety.min_supply > 0 and self._good.p_s < self.safety.min_supply:
            raise StateError(f"arm: p_s = {self._good.p_s / 1e6:.2f} MPa is below the minimum "
                             f"{self.safety.min_supply / 1e6:.2f} MPa (is the pump on?)")

    def _start(self, trajectory: Trajectory) -> None:
        """ARMED -> RUNNING on ``trajectory``, blended in from the hold over its own ``fade_in``."""
        if self.mode != Mode.ARMED:
            raise StateError(f"start: only from ARMED (state is {self.mode.name})")
        if self._landing is not None:
            left = self._landing.duration - (self.t - self._t_land)
            raise StateError(f"start: the reference is still moving ({left:.2f} s left of a landing or "
                             "move); start from ARMED at rest")
        # always blended in from the hold (never a step): at least MIN_FADE_S (target/comms.py checks
        # the same fade-in from the same hold position for feasibility)
        self._fade = effective_fade(trajectory)
        self.trajectory = fade_in(trajectory, self._fade, self._hold.x)
        self._t0 = self.t
        self.run_k0 = self.k
        self._run_done = 0.0
        self.mode = Mode.RUNNING
        self._event("state", "RUNNING")

    def _stop(self) -> None:
        """RUNNING -> ARMED, landing near the reference reached (valve stays in closed loop)."""
        if self.mode != Mode.RUNNING:
            raise StateError(f"stop: only from RUNNING (state is {self.mode.name})")
        self._land(self.t - self._t0)
        self.mode = Mode.ARMED
        self._event("state", "ARMED (stopped)")

    def _land(self, tau: float) -> None:
        """Leave the trajectory at its time ``tau``: the ARMED hold lands smoothly (:class:`Landing`)."""
        traj = self.trajectory
        self._run_done = self._run_fraction()
        self._landing = Landing(traj, tau, self._fade if self._fade > 0 else LANDING_S)
        self._t_land = self.t
        self._hold = Reference(self._landing.x_end, 0.0, 0.0, 0.0)
        self.trajectory = None

    def _disarm(self) -> None:
        if self.mode == Mode.FAULT:
            raise StateError("disarm: state is FAULT, use reset")
        self._landing = None
        self._move_then_idle = False
        self.safety.end_homing()
        if self.mode == Mode.RUNNING:
            self._run_done = self._run_fraction()
            self.trajectory = None
        self.mode = Mode.IDLE
        self.hal.deactivate()
        self._event("state", "IDLE")

    def trip(self, fault: str, detail: str = "") -> None:
        """Latch a fault: valve to null now, FAULT until reset. Idempotent."""
        if self.mode == Mode.FAULT:
            return
        self._landing = None
        self._move_then_idle = False
        self.safety.end_homing()
        if self.mode == Mode.RUNNING:
            self._run_done = self._run_fraction()
        self.mode = Mode.FAULT
        self.fault = fault
        self.fault_detail = detail or FAULTS.get(fault, fault)
        self.trajectory = None
        self.hal.deactivate()
        self._event("fault", f"{fault}: {self.fault_detail}", fault)

    def _hal_fault(self, text: str) -> None:
        """A HAL error faults a rig under control; in IDLE (valve at null) it is an event, once per
        distinct message, and ``arm`` refuses, naming it, until readings are valid again."""
        if self.mode in (Mode.ARMED, Mode.RUNNING):
            self.trip("hal_error", text)
        elif self.mode == Mode.IDLE and text != self._hal_error:
            self._hal_error = text
            self._event("info", f"I/O error while IDLE: {text}")

    def _reset(self) -> dict:
        """FAULT -> IDLE, unless a condition that would fault the rig at once persists: then refused,
        naming it and what to do. A piston beyond the position limit is no such condition (IDLE only
        reports it): reset succeeds with a ``warning`` naming the remedy (``home``). In IDLE there is
        nothing to reset: a no-op that succeeds (``message`` says so); ARMED and RUNNING refuse it."""
        if self.mode == Mode.IDLE:
            return {**self._state_fields(), "message": "nothing to reset: already IDLE"}
        if self.mode != Mode.FAULT:
            raise StateError(f"reset: only from FAULT (state is {self.mode.name})")
        sf = self.safety
        if not self._good_seen or self.t - self._good.t > sf.stale_max * self.dt:
            why = self._hal_error or self._last.fault or "no valid reading"
            raise StateError(f"reset: {self.fault} cannot be cleared: no valid sensor reading in the last "
                             f"{sf.stale_max} cycles ({why}); check the sensors and the I/O link, then reset")
        if sf.min_supply > 0 and self._good.p_s < sf.min_supply:
            raise StateError(f"reset: {self.fault} cannot be cleared: p_s = {self._good.p_s / 1e6:.2f} "
                             f"MPa is below the minimum {sf.min_supply / 1e6:.2f} MPa; start the pump, then "
                             "reset")
        warning = ""
        if abs(self._good.y) > sf.position_limit:
            warning = (f"|y| = {abs(self._good.y) * 1e3:.1f} mm is beyond the position limit "
                       f"{sf.position_limit * 1e3:.1f} mm: arm is refused until `hsa-host home` (or "
                       f"`jog --to MM`) brings the piston back")
        self.mode = Mode.IDLE
        self.fault = None
        self.fault_detail = ""
        self.safety.bad_in_row = 0
        self._event("state", "IDLE (reset)" + (f"; {warning}" if warning else ""))
        out = self._state_fields()
        if warning:
            out["warning"] = warning
        return out

    def progress(self) -> float:
        """Fraction of the loaded trajectory done: live while RUNNING; after a run, what it reached
        (1 for a run to its end, less for one stopped or faulted) until the next load or start."""
        return self._run_fraction() if self.mode == Mode.RUNNING else self._run_done

    def _run_fraction(self) -> float:
        tr = self.trajectory
        if tr is None or not tr.duration > 0:
            return 0.0
        return min(1.0, (self.k - self.run_k0) * self.dt / tr.duration)

    # --- the cycle -------------------------------------------------------------------------------

    def _detected(self, fired: list[tuple[str, str]]) -> None:
        """Apply each firing detector's configured action (drivers/config.py LimitParams); in IDLE
        (valve at null) every detector only reports."""
        for det, detail in fired:
            mode = self.mode
            if mode == Mode.FAULT:
                return
            action = self.safety.actions[det] if mode != Mode.IDLE else "report"
            extra = {"detector": det, "action": action}
            if action == "interlock":
                self.trip(DETECTOR_FAULTS[det], detail)
            elif action == "report":
                hint = "; `hsa-host home` brings the piston back" if det == "position" else ""
                self._event("info", f"{det} detector while IDLE (valve at null, reported only): "
                                    f"{detail}{hint}", **extra)
            elif action == "hold":
                y = self._good.y
                if mode == Mode.RUNNING:
                    self._run_done = self._run_fraction()
                self.trajectory = None
                self._landing = None
                self._move_then_idle = False
                self._hold = Reference(y, 0.0, 0.0, 0.0)
                self._ref = self._hold
                self.mode = Mode.ARMED
                self._event("state", f"ARMED (hold: {det} detector: {detail}), holding y = {y * 1e3:.3f} mm",
                            **extra)
            elif action == "stop" and mode == Mode.RUNNING:
                self._land(self.t - self._t0)
                self.mode = Mode.ARMED
                self._event("state", f"ARMED (stop: {det} detector: {detail}), landing", **extra)
            else:  # indicate, or stop with nothing running
                self._event("info", f"{det} detector ({action}): {detail}", **extra)

    def step(self, lateness_us: float = 0.0, tet_us: float = 0.0) -> tuple:
        """Run one period at ``self.t``; return the telemetry row (protocol.fields order)."""
        # The modes as module constants (_ARMED...): an Enum member lookup costs ~70 ns, and the
        # cycle makes a dozen (target/loop.py measures this whole method in the TET).
        t = self.t
        mode = self.mode
        hal = self.hal
        try:
            rd = hal.read(t)
        except HALError as exc:
            rd = Reading(t, math.nan, math.nan, math.nan, ok=False, fault=str(exc))
            self._hal_fault(str(exc))
            mode = self.mode
        self._last = rd
        active = mode in _ACTIVE
        sf = self.safety
        valid = rd.ok and rd.finite()
        fault = sf.check_reading(rd, active, valid)
        g = self._good
        if valid:
            g.t, g.y, g.p_L, g.p_s = t, rd.position, rd.p_load, rd.p_supply
            g.fresh = True
            self._good_seen = True
            self._hal_error = ""
        else:
            g.fresh = False  # the controller gets the last good values, marked as held
        if fault is not None and mode != _FAULT:
            self.trip(fault, sf.last_detail)
        elif mode != _FAULT:
            fired = sf.detect_reading(rd, valid)
            if fired:
                self._detected(fired)
        mode = self.mode
        active = mode in _ACTIVE

        u = 0.0
        if active:
            ref = self._reference(t)
            mode = self.mode
            if g.fresh:
                fired = sf.detect_error(ref.x - rd.position)
                if fired:
                    self._detected(fired)
                    mode = self.mode
                    active = mode in _ACTIVE
                    ref = self._ref if mode == _ARMED and self._landing is None else self._reference(t)
        ctrl = self.controller
        if active:
            self._ref = ref
            u = ctrl.step(g, ref)
            if sf.check_command(u) is not None:
                self.trip("nonfinite_command")
                u = 0.0
            else:
                fired = sf.detect_command(u, mode == _ARMED and self._landing is None)
                if fired:
                    self._detected(fired)
            mode = self.mode
            if mode == _FAULT:
                u = 0.0
        try:
            u_w = hal.write(u, t) if mode != _FAULT else hal.write(0.0, t)
        except HALError as exc:
            self._hal_fault(str(exc))
            u_w = 0.0
        if active:
            ctrl.applied(u_w)
            sig = self._sig(ctrl.signal_values())
        else:
            sig = self._nan_sig
        xd = self._ref.x if active else math.nan
        truth = self._truth() if self._truth is not None else _NAN4
        # a lost or invalid sample has no measured error: e is NaN there (y keeps what was read)
        e = xd - rd.position if g.fresh else math.nan
        row = (self.k, t, int(self.mode), xd, rd.position, e, u_w, rd.p_load, rd.p_supply,
               *sig, *truth, self.gains_version, lateness_us, tet_us)
        if active and self._landing is None and self._move_then_idle:
            self._disarm()  # a jog from IDLE has arrived: back to IDLE (the row above was its last ARMED one)
        hal.advance(self.dt)
        k = self.k + 1
        self.k = k
        # k * dt, not t += dt: no drift of the cycle clock over long runs
        self.t = k * self.dt
        return row

    def _reference(self, t: float) -> Reference:
        """This cycle's reference: the running trajectory, else the ARMED hold (through a landing or
        a move while one lasts). Ends a finished trajectory (RUNNING -> ARMED, landing)."""
        if self.mode == _RUNNING:
            traj = self.trajectory
            tau = t - self._t0
            if tau < traj.duration:
                return traj.eval(tau)
            self._land(traj.duration)
            # the trajectory ended (tau - duration) before this cycle, less than one period: the
            # landing started then. Started now, it held x_d one cycle whenever the last RUNNING
            # cycle fell a rounding short of the duration (seen: e = -1.34 mm at a 1.26 m/s end)
            self._t_land -= tau - traj.duration
            self.mode = Mode.ARMED
            self._event("state", "ARMED (trajectory done)")
        landing = self._landing
        if landing is None:
            return self._hold
        tau = t - self._t_land
        ref = landing.eval(tau)
        if tau >= landing.duration:
            self._landing = None
            self.safety.end_homing()
            self._event("state", f"ARMED at rest, holding x_d = {landing.x_end * 1e3:.3f} mm", landed=True)
        return ref


def effective_fade(trajectory: object) -> float:
    """The fade-in ``start`` applies to ``trajectory``: its own ``fade_in``, at least MIN_FADE_S."""
    return max(float(getattr(trajectory, "fade_in", 0.0) or 0.0), MIN_FADE_S)


_HANDLERS = {SetGains: Cycle._cmd_gains, SetController: Cycle._cmd_controller,
             SetTrajectory: Cycle._cmd_trajectory, Arm: Cycle._cmd_arm, Start: Cycle._cmd_start,
             Stop: Cycle._cmd_stop, Disarm: Cycle._cmd_disarm, Reset: Cycle._cmd_reset,
             Estop: Cycle._cmd_estop, Trip: Cycle._cmd_trip, Jog: Cycle._cmd_jog}
