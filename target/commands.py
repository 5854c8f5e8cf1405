"""Command verbs of the target (protocol v1), independent of zenoh.

:meth:`Commands.handle` takes a verb and the raw request payload and returns ``(ok, reply_bytes)``:
the daemon sends ``ok`` replies with ``query.reply`` and refusals with ``query.reply_err``. Heavy or
allocating work (decoding, validating, building a controller, loading and feasibility-checking a
trajectory) happens here, in the command thread; only the final, validated change goes to the loop
as a closure run at a cycle boundary (:meth:`target.loop.Loop.call`). A refused command changes
nothing: every check runs before the closure is queued, and the closure itself only calls Cycle
methods that validate before they mutate.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Callable
from typing import Any

from hsa_rig.drivers.config import CONFIG_DIR, ConfigError, RigConfig
from hsa_rig.protocol.codec import encode
from hsa_rig.protocol.errors import ProtocolError
from hsa_rig.protocol.messages import SCHEMA_VERSION, error_reply, ok_reply, parse_request
from hsa_rig.target.control.base import GainError
from hsa_rig.target.cycle import Cycle, Mode, StateError
from hsa_rig.target.loop import Loop, LoopStopped

log = logging.getLogger("hsa.target.commands")

_PRESET = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}$")


class Commands:
    """Handles every verb against one running :class:`Loop`.

    ``gains_source``: the gain-set preset/path the daemon started with (defaults for ``controller``
    without full gains). ``operators``: callable returning the number of operator tokens present.
    ``emit``: callable ``(kind, text, **extra)`` that publishes an event.
    """

    def __init__(self, loop: Loop, rig: RigConfig, rig_id: str, backend: str, gains_source: str,
                 operators: Callable[[], int] = lambda: 1,
                 emit: Callable[..., None] = lambda kind, text, **kw: None,
                 hal_stats: Callable[[], dict] | None = None, rt_steps: dict[str, str] | None = None,
                 require_operator: bool = True) -> None:
        self.loop = loop
        self.cycle: Cycle = loop.cycle
        self.rig = rig
        self.rig_id = rig_id
        self.backend = backend
        self.gains_source = gains_source
        self.operators = operators
        self.emit = emit
        self.hal_stats = hal_stats or (lambda: self.cycle.hal.stats.as_dict())
        self.rt_steps = rt_steps if rt_steps is not None else {}
        self.require_operator = require_operator
        self.trajectory: Any = None  # accepted, not yet (or again) started
        self.trajectory_info: dict | None = None
        self._run_k0 = 0  # cycle at which the running trajectory started

    # --- entry point ---------------------------------------------------------------------------

    def handle(self, verb: str, payload: bytes | None) -> tuple[bool, bytes]:
        try:
            args = parse_request(verb, payload)
            reply = getattr(self, f"_v_{verb}")(**args)
            ok, msg = True, ok_reply(**reply)
        except ProtocolError as exc:
            ok, msg = False, error_reply(exc.code, exc.message)
        except StateError as exc:
            ok, msg = False, error_reply("bad_state", str(exc))
        except (GainError, ConfigError) as exc:
            ok, msg = False, error_reply("bad_value", str(exc))
        except (LoopStopped, TimeoutError) as exc:
            ok, msg = False, error_reply("internal", str(exc))
        except Exception as exc:  # a bug: answer, log, keep running
            log.exception("command %s failed", verb)
            ok, msg = False, error_reply("internal", f"{type(exc).__name__}: {exc}")
        if verb not in ("status", "config") and not (verb == "gains" and ok and "applied_at_seq" not in msg):
            extra = {"verb": verb, "ok": ok}
            if not ok:
                extra["error"] = msg["error"]
            self.emit("command", f"{verb}: {'ok' if ok else msg['error'] + ': ' + msg['message']}", **extra)
        return ok, encode(msg)

    # --- verbs ---------------------------------------------------------------------------------

    def _v_status(self) -> dict:
        s = self.status()
        del s["v"]
        return s

    def _v_config(self) -> dict:
        return {"rig": rig_summary(self.rig), "backend": self.backend, "rig_id": self.rig_id}

    def _gains_reply(self, c: Cycle) -> dict:
        return {"controller": c.controller.name, "gains": dict(c.controller.gains),
                "gains_version": c.gains_version}

    def _v_gains(self, gains: dict | None = None) -> dict:
        if gains is None:
            return self._gains_reply(self.cycle)
        type(self.cycle.controller).validate_gains(gains, partial=True, base=self.cycle.controller.gains)

        def apply(c: Cycle) -> dict:
            c.set_gains(gains)  # validates again against the controller current at this boundary
            return {**self._gains_reply(c), "applied_at_seq": c.k}

        return self.loop.call(apply)

    def _v_controller(self, name: str, gains: dict | None = None) -> dict:
        from hsa_rig.target.control import controller_class, load_gains, make_controller

        cls = controller_class(name)
        try:
            base = load_gains(self.gains_source, name)
        except (GainError, ConfigError):
            if gains is None:
                raise
            base = None
        full = cls.validate_gains(gains or {}, partial=base is not None, base=base)
        ctrl = make_controller(name, self.rig, full, self.rig.dt)

        def apply(c: Cycle) -> dict:
            c.set_controller(ctrl)
            return {**self._gains_reply(c), "applied_at_seq": c.k}

        return self.loop.call(apply)

    def _v_trajectory(self, preset: str | None = None, spec: dict | None = None,
                      points: dict | None = None, force: bool = False) -> dict:
        from hsa_rig.target.control.trajectory import Points, trajectory_from_dict

        if preset is not None:
            path = CONFIG_DIR / "trajectories" / f"{preset}.toml"
            if not _PRESET.match(preset) or not path.is_file():
                names = sorted(p.stem for p in (CONFIG_DIR / "trajectories").glob("*.toml"))
                raise ProtocolError("bad_value", f"'preset' = {preset!r}: no such trajectory preset "
                                                 f"(presets: {', '.join(names)})")
            from hsa_rig.drivers.config import load_toml

            traj = trajectory_from_dict(load_toml(path), str(path), path.parent)
            name = preset
        elif spec is not None:
            if "file" in spec:  # the network never names files on the target
                raise ProtocolError("bad_value", "spec.file: not accepted over the wire (send 'points')")
            traj = trajectory_from_dict(spec, "spec", None)
            name = str(spec.get("name", "spec"))
        else:
            try:
                traj = Points(points["t"], points["x"])
            except ValueError as exc:
                raise ProtocolError("bad_value", f"points: {exc}") from None
            traj.name = name = "points"
        feas = self._feasibility(traj)
        if not feas.get("ok", False) and not force:
            raise ProtocolError("infeasible",
                                f"{feas.get('message', '')}\n(send force: true to accept anyway)")
        info = {"name": name, "duration": float(traj.duration),
                "peaks": {k[5:]: v for k, v in feas.items() if k.startswith("peak_")}}

        def apply(c: Cycle) -> None:
            if c.mode == Mode.RUNNING:
                raise StateError("trajectory: not while RUNNING (stop first)")
            self.trajectory, self.trajectory_info = traj, info

        self.loop.call(apply)
        return {"trajectory": info, "feasibility": feas, "forced": bool(force and not feas.get("ok", False))}

    def _feasibility(self, traj) -> dict:
        """target.control.feasibility.check from the position the rig holds now (the fade-in starts
        there). Sampled at 2 kHz (>= the loop rate) to keep this GIL-holding work beside the loop short."""
        import dataclasses

        from hsa_rig.protocol.fields import FIELD_INDEX
        from hsa_rig.target.control.feasibility import check

        ring = self.loop.ring
        x0 = float(ring.buf[(ring.head - 1) % ring.capacity, FIELD_INDEX["y"]]) if ring.head else 0.0
        rep = check(traj, self.rig, x0=x0 if math.isfinite(x0) else 0.0, rate=2000.0)
        d = dataclasses.asdict(rep) if dataclasses.is_dataclass(rep) else {}
        d["ok"] = bool(rep.ok)
        d["message"] = rep.message()
        if hasattr(rep, "problems"):
            d["problems"] = list(rep.problems())
        return _plain(d)

    def _need_operator(self, verb: str) -> None:
        if self.require_operator and self.operators() < 1:
            raise StateError(f"{verb}: no operator present (a host must hold a liveliness token on "
                             f"hsa/{self.rig_id}/operator/<id>)")

    def _v_arm(self) -> dict:
        self._need_operator("arm")

        def apply(c: Cycle) -> dict:
            self._need_operator("arm")
            c.arm()
            return {"state": c.mode.name, "seq": c.k}

        return self.loop.call(apply)

    def _v_start(self) -> dict:
        self._need_operator("start")

        def apply(c: Cycle) -> dict:
            if self.trajectory is None:
                raise StateError("start: no trajectory loaded (send cmd/trajectory first)")
            if c.mode != Mode.ARMED:
                raise StateError(f"start: only from ARMED (state is {c.mode.name})")
            self._need_operator("start")
            c.fade_in = float(getattr(self.trajectory, "fade_in", 0.0))
            c.start(self.trajectory)
            self._run_k0 = c.k
            return {"state": c.mode.name, "seq": c.k}

        return self.loop.call(apply)

    def _simple(self, method: str) -> dict:
        def apply(c: Cycle) -> dict:
            getattr(c, method)()
            return {"state": c.mode.name, "seq": c.k}

        return self.loop.call(apply)

    def _v_stop(self) -> dict:
        return self._simple("stop")

    def _v_disarm(self) -> dict:
        return self._simple("disarm")

    def _v_reset(self) -> dict:
        return self._simple("reset")

    def _v_estop(self, reason: str | None = None) -> dict:
        def apply(c: Cycle) -> dict:
            c.trip("estop", reason or "emergency stop commanded by the operator")
            return {"state": c.mode.name, "fault": c.fault, "seq": c.k}

        return self.loop.call(apply)

    # --- status --------------------------------------------------------------------------------

    def status(self) -> dict:
        """The status map (protocol v1), built off the loop from values the loop publishes."""
        c = self.cycle
        ctrl = c.controller
        traj = None
        if self.trajectory_info is not None:
            traj = dict(self.trajectory_info)
            traj.pop("peaks", None)
            running = c.trajectory
            if c.mode == Mode.RUNNING and running is not None and running.duration > 0:
                traj["progress"] = min(1.0, (c.k - self._run_k0) * c.dt / running.duration)
            else:
                traj["progress"] = 0.0
        return {
            "v": SCHEMA_VERSION, "rig": self.rig_id, "t": c.t, "wall": time.time(),
            "state": Mode(c.mode).name, "fault": c.fault, "fault_detail": c.fault_detail,
            "controller": ctrl.name, "gains": dict(ctrl.gains), "gains_version": c.gains_version,
            "trajectory": traj, "seq": c.k - 1, "loop": self.loop.stats(), "hal": _plain(self.hal_stats()),
            "operators": int(self.operators()), "rt": dict(self.rt_steps),
        }


def rig_summary(rig: RigConfig) -> dict:
    return {
        "name": rig.name, "description": rig.description, "rate_hz": rig.loop.rate_hz, "dt": rig.dt,
        "u_max": rig.valve.u_max, "supply_pressure": rig.plant.supply_pressure,
        "half_stroke": rig.plant.half_stroke, "piston_area": rig.plant.piston_area,
        "limits": {"position": rig.limits.position, "min_supply_pressure": rig.limits.min_supply_pressure,
                   "load_pressure_fraction": rig.limits.load_pressure_fraction,
                   "valve_fraction": rig.limits.valve_fraction},
        "overrun": {"window": int(rig.loop.overrun_window), "max": int(rig.loop.overrun_max)},
        "stale_max": int(rig.loop.stale_max),
    }


def _plain(obj: Any) -> Any:
    """Make a value msgpack-safe (tuples -> lists, numpy scalars -> floats, other -> str)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    if hasattr(obj, "item"):
        return obj.item()
    return str(obj)
