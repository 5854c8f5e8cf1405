"""The verbs of protocol v1 on the communication process, independent of zenoh.

:meth:`Verbs.handle` takes a verb and the raw request payload and returns ``(ok, reply_bytes)``.
Everything that parses, validates, builds or checks runs here, in the communication process, at
normal scheduling (SCHED_OTHER, nice -10 by default): decoding (size-limited before msgpack sees it),
validation, building a controller, loading and feasibility-checking a trajectory. What reaches the
real-time process is one typed command (target/commands.py) applied at a cycle boundary by
``Cycle.apply``; ``estop`` takes the urgent channel of the shared memory instead (never queued
behind another command).

Bounds (protocol/codec.py, protocol/messages.py, this module; refused with ``bad_value`` beyond them):
request payload ``MAX_PAYLOAD`` bytes, nesting ``MAX_NESTING`` (a trajectory spec ``MAX_DEPTH``),
``MAX_POINTS`` points, ``MAX_COMPONENTS`` sine components, frequencies below half the loop rate,
finite durations up to ``MAX_DURATION`` (a periodic reference may be endless), and the feasibility
check samples at most ``FEAS_HORIZON`` s of a periodic reference (of a sine: its fade-in and two
periods). Inputs that made Python raise (RecursionError,
OverflowError, a math domain error) are ``bad_value`` naming the input, never ``internal``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import threading
import time
from collections.abc import Callable
from typing import Any

from hsa_rig.drivers.config import CONFIG_DIR, ConfigError, RigConfig
from hsa_rig.protocol.codec import MAX_PAYLOAD, encode
from hsa_rig.protocol.errors import ProtocolError
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.protocol.messages import (
    MAX_COMPONENTS,
    MAX_DURATION,
    SCHEMA_VERSION,
    error_reply,
    ok_reply,
    parse_request,
)
from hsa_rig.protocol.strictjson import plain
from hsa_rig.target.commands import (
    ESTOP_REASON,
    Arm,
    Command,
    Disarm,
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
from hsa_rig.target.control.base import GainError
from hsa_rig.target.control_owner import PRESENT, UNNAMED, ControlOwner, claim_of, is_guarded
from hsa_rig.target.cycle import effective_fade
from hsa_rig.target.loop import pcts
from hsa_rig.target.rtlink import LinkError, RtLink
from hsa_rig.target.shm import REASON_BYTES, STATS_WINDOW, W

log = logging.getLogger("hsa.target.comms")

Buffer = Any  # bytes, or a zenoh.ZBytes (len() and to_bytes(); handle copies it after its size check)


def _bytes(b: Buffer | None) -> bytes | None:
    return b if b is None or isinstance(b, bytes | bytearray) else b.to_bytes()


_PRESET = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}$")
FEAS_HORIZON = 60.0  # s of a periodic reference the feasibility check samples
PCTS_REFRESH_S = 0.05  # s: the status's lateness/TET percentiles are at most this old
START_MARGIN_S = 0.05  # s after the fade-in that start checks again from the hold position
# an estop request is {"v": 1, "reason": <= 256 characters}: under 1.1 kB. One up to this size is
# decoded in the zenoh callback (microseconds); a longer one goes to the estop worker as before.
ESTOP_FAST_BYTES = 2048


def _where_from(x0: Any, limit: float) -> str:
    """What an infeasible trajectory's refusal says first about where the check started: the piston
    beyond the position limit (the trajectory is not the problem: bring it back), or away from 0."""
    from hsa_rig.target.control.feasibility import AT_ZERO_M

    if not isinstance(x0, int | float) or not math.isfinite(x0) or abs(x0) < AT_ZERO_M:
        return ""
    if abs(x0) >= limit:
        return (f"the piston is at y = {x0 * 1e3:.1f} mm, beyond the position limit of {limit * 1e3:g} mm, "
                "and the check starts there: bring it back first (hsa-host home, or jog --to MM), then "
                "load the trajectory again.\n")
    return f"checked from y = {x0 * 1e3:.1f} mm, where the piston is now (hsa-host home brings it to 0):\n"


def _estop_reason(reason: str | None, identity: str | None, verified: bool = False) -> str:
    """An estop's fault detail: its reason (ESTOP_REASON when it states none) and who sent it, when
    the request names someone ("unverified" on a rig without security: a claim), cut on a character
    boundary to what the shared header holds (target/shm.py REASON_BYTES). A NUL, which would end
    the header's text there, reads as a space."""
    text = (reason or ESTOP_REASON).replace("\0", " ")
    tail = b""
    if identity and identity not in ("?", UNNAMED):
        tail = f" (sent by {identity}{'' if verified else ', unverified'})".encode()
    head = text.encode()[:max(0, REASON_BYTES - 1 - len(tail))].decode("utf-8", "ignore")
    return head + tail.decode()


class Verbs:
    """Every verb against one real-time process (:class:`RtLink`).

    ``gains_source``: the gain-set preset/path the daemon started with (defaults for ``controller``
    without full gains). ``emit``: callable ``(kind, text, **extra)`` that publishes an event.
    ``control``: the operator sessions present and who holds control (target/control_owner.py, which
    alone decides whether an operator is present for arm, jog and start; default: one that needs no
    operator session, for a bench without a daemon); each request's identity comes from its key,
    ``cmd/<verb>/<identity>``, which on a secured link only that certificate may query
    (``control.verified``), else unsecured from its query attachment (:meth:`handle`,
    :meth:`_identity`).
    ``security``: the status map's ``security`` entry (target/access.py). ``gc_pauses``: the
    status map's ``comms`` entry (target/rt.py ``GcPauses.summary``). :attr:`identity`: who
    sent the request being handled in this thread.
    """

    def __init__(self, link: RtLink, rig: RigConfig, rig_id: str, backend: str, gains_source: str,
                 emit: Callable[..., None] = lambda kind, text, **kw: None,
                 rt_steps: dict[str, str] | None = None,
                 security: dict[str, Any] | None = None, control: ControlOwner | None = None,
                 gc_pauses: Callable[[], dict[str, Any]] | None = None) -> None:
        self.link = link
        self.rig = rig
        self.rig_id = rig_id
        self.backend = backend
        self.gains_source = gains_source
        self.emit = emit
        self.rt_steps = rt_steps if rt_steps is not None else {}
        self.control = control if control is not None else ControlOwner(require_session=False)
        self._loaded: tuple[Any, bool] | None = None  # the trajectory last accepted, and its force flag
        # trajectory and start run on different threads (target/daemon.py): the cycle's trajectory and
        # _loaded change together, and start checks the one the cycle will run
        self._traj_lock = threading.Lock()
        self._pcts: tuple | None = None  # (monotonic time, cycles, lateness pcts, TET pcts): loop_stats
        self.security = security if security is not None else \
            {"tls": False, "identity": None, "warning": None}
        self._caller = threading.local()  # the workers handle requests at once (target/daemon.py)
        self._gc_pauses = gc_pauses

    @property
    def identity(self) -> str | None:
        """The identity that sent the request this thread is handling (None outside :meth:`handle`):
        a verb whose work is long checks control again with it before it applies anything."""
        return getattr(self._caller, "identity", None)

    # --- entry point ---------------------------------------------------------------------------

    def estop_now(self, payload: Buffer | None, attachment: Buffer | None = None,
                  named: str | None = None) -> int | None:
        """An ``estop``'s fast path, run in the zenoh callback that received it (target/daemon.py):
        a well-formed request of at most ESTOP_FAST_BYTES trips the loop at once, before any worker
        wakes; :meth:`handle` with the returned request number then answers it without asking the
        loop again. None for anything else (too long, malformed, the loop gone): :meth:`handle`
        refuses it, or asks, exactly as without this path."""
        try:
            if payload is not None and len(payload) > ESTOP_FAST_BYTES:
                return None
            args = parse_request("estop", _bytes(payload))
            who = self._identity("estop", attachment, bool(args), named)  # never refuses an estop
            return self.link.estop_request(_estop_reason(args.get("reason"), who, self.control.verified))
        except (ProtocolError, LinkError, RecursionError):
            return None

    def handle(self, verb: str, payload: Buffer | None, attachment: Buffer | None = None,
               named: str | None = None, estop_req: int | None = None) -> tuple[bool, bytes]:
        """``payload`` and ``attachment`` are bytes or zenoh's ``ZBytes``: a ``ZBytes`` is copied
        only once its length is within the limit (copying 16 MB holds the GIL for about 10 ms, which
        an ``estop`` on another worker would wait behind). ``named``: the identity in the request's
        key (``cmd/<verb>/<identity>``, protocol/keys.py command_of), ``attachment`` the one it
        states there (target/control_owner.py claim_of); :meth:`_identity` says which counts. The
        commanding verbs are checked against who holds control before anything is applied. The
        ``command`` event names the identity and whether a certificate backs it (``verified``).
        ``estop_req``: the request number :meth:`estop_now` got for this estop."""
        identity = named if named and self.control.verified else "?"  # the ACL vouches for it
        self._caller.estop_req = estop_req
        try:
            if payload is not None and len(payload) > MAX_PAYLOAD:
                raise ProtocolError("bad_value", f"request of {len(payload)} bytes exceeds the limit of "
                                                 f"{MAX_PAYLOAD} bytes")
            args = parse_request(verb, _bytes(payload))
            identity = self._identity(verb, attachment, bool(args), named)
            self._caller.identity = identity
            # control, and for arm, jog and start an operator present: decided by ControlOwner alone
            acquired, previous = self.control.authorize(verb, identity, has_args=bool(args))
            try:
                reply = getattr(self, f"_v_{verb}")(**args, **({"identity": identity} if verb == "take_over"
                                                               else {}))
            except BaseException:
                if acquired:
                    self.control.undo(identity, previous)
                raise
            if acquired:
                self.emit("info", f"control: {identity} holds control of the rig ({verb})", control=identity,
                          previous=None)
            if verb in PRESENT and not self.control.still_holds(identity):
                # its last session went after the check: the operator_lost trip sent then found the rig
                # still IDLE (ignored), and this command has since put it under control: trip it now
                self.link.post(Trip(fault="operator_lost", detail=f"{identity}'s last operator session "
                                                                  f"went while {verb} was being applied"))
            ok, msg = True, ok_reply(**reply)
        except ProtocolError as exc:
            ok, msg = False, error_reply(exc.code, exc.message)
        except (GainError, ConfigError) as exc:
            ok, msg = False, error_reply("bad_value", str(exc))
        except LinkError as exc:
            ok, msg = False, error_reply("internal", str(exc))
        except RecursionError:
            ok, msg = False, error_reply("bad_value", f"{verb}: the request nests too deep")
        except Exception as exc:  # a bug: answer, log, keep running
            log.exception("command %s failed", verb)
            ok, msg = False, error_reply("internal", f"{type(exc).__name__}: {exc}")
        if verb not in ("status", "config") and not (verb == "gains" and ok and "applied_at_seq" not in msg):
            who = None if identity in ("?", UNNAMED) else identity  # nobody named, or no token backs it
            extra = {"verb": verb, "ok": ok, "identity": who, "verified": bool(self.control.verified and who)}
            if not ok:
                extra["error"] = msg["error"]
            by = f" (by {who})" if who else ""
            self.emit("command", f"{verb}{by}: {'ok' if ok else msg['error'] + ': ' + msg['message']}",
                      **extra)
        self._caller.identity = self._caller.estop_req = None
        return ok, encode(msg)

    def _identity(self, verb: str, attachment: bytes | None, has_args: bool, named: str | None) -> str:
        """The request's identity. Secured (``control.verified``): the name in its key (``named``),
        which the access control lets only that certificate query (protocol/security.py
        command_key_exprs); a commanding verb whose key names nobody is refused (``bad_value``), any
        other counts as :data:`UNNAMED`. Unsecured: the key's name, else the attachment's (an
        unverified claim either way). A commanding verb is refused (``bad_value``) for a malformed
        attachment or one that names another identity than its key; for status, config and estop
        the attachment is ignored then (an estop is never refused for its attachment or key form)."""
        commanding = is_guarded(verb, has_args) or verb == "take_over"
        try:
            claim = claim_of(attachment)
        except ProtocolError:
            if commanding:
                raise
            claim = None
        if named is not None and claim is not None and claim != named:
            if commanding:
                raise ProtocolError("bad_value", f"{verb}: the attachment names {claim!r} but the key "
                                                 f"names {named!r}: one request has one identity")
            claim = None
        if self.control.verified:
            if named is None and commanding:
                raise ProtocolError("bad_value", f"{verb}: a secured rig takes commands only on a key "
                                                 f"that names the sender (hsa/<rig>/cmd/{verb}/<identity>)")
            return named or UNNAMED
        return self.control.identity(named or claim)

    def _apply(self, cmd: Command) -> dict:
        res: Result = self.link.call(cmd)
        if not res.ok:
            raise ProtocolError(res.code or "bad_state", res.message)
        return res.fields

    # --- verbs ---------------------------------------------------------------------------------

    def _v_status(self) -> dict:
        s = self.status()
        del s["v"]
        return s

    def _v_config(self) -> dict:
        return {"rig": rig_summary(self.rig), "backend": self.backend, "rig_id": self.rig_id}

    def _gains_now(self) -> dict:
        s = self.link.snapshot
        return {"controller": s.get("controller"), "gains": dict(s.get("gains", {})),
                "gains_version": s.get("gains_version", 0)}

    def _v_gains(self, gains: dict | None = None) -> dict:
        if gains is None:
            return self._gains_now()
        from hsa_rig.target.control import controller_class

        now = self._gains_now()
        controller_class(now["controller"]).validate_gains(gains, partial=True, base=now["gains"])
        return self._apply(SetGains(gains=gains))  # validated again against the controller at the boundary

    def _v_controller(self, name: str, gains: dict | None = None) -> dict:
        from hsa_rig.target.control import controller_class, load_gains, make_controller

        try:
            cls = controller_class(name)
        except ValueError as exc:
            raise ProtocolError("bad_value", str(exc)) from None
        try:
            base = load_gains(self.gains_source, name)
        except (GainError, ConfigError):
            if gains is None:
                raise
            base = None
        full = cls.validate_gains(gains or {}, partial=base is not None, base=base)
        ctrl = make_controller(name, self.rig, full, self.rig.dt)
        return self._apply(SetController(controller=ctrl))

    def _v_trajectory(self, preset: str | None = None, spec: dict | None = None,
                      points: dict | None = None, force: bool = False) -> dict:
        from hsa_rig.target.control.trajectory import Points, trajectory_from_dict

        try:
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
                traj = Points(points["t"], points["x"])
                traj.name = name = "points"
            self._check_bounds(traj)
            feas = self._feasibility(traj)
        except (ValueError, ArithmeticError) as exc:  # ConfigError is a ValueError
            if isinstance(exc, ProtocolError):
                raise
            raise ProtocolError("bad_value", f"trajectory: {exc}") from None
        if not feas.get("ok", False) and not force:
            raise ProtocolError("infeasible", f"{_where_from(feas.get('x0'), self.rig.limits.position)}"
                                              f"{feas.get('message', '')}\n(force: true accepts it anyway: "
                                              "hsa-host trajectory set --force, or run --force)")
        info = {"name": name, "duration": float(traj.duration), "fade_in": effective_fade(traj),
                "peaks": {k[5:]: v for k, v in feas.items() if k.startswith("peak_")}}
        with self._traj_lock:
            # checked again: control may have changed hands (an arm or a take_over on the commands
            # worker) while this worker checked the trajectory
            if self.identity is not None:
                self.control.authorize("trajectory", self.identity)
            self._apply(SetTrajectory(trajectory=traj, info=info))
            self._loaded = (traj, bool(force))
        return {"trajectory": info, "feasibility": feas, "forced": bool(force and not feas.get("ok", False))}

    def _check_bounds(self, traj: Any) -> None:
        """The contract's limits on what a trajectory may ask of the rig's time and memory."""
        nyq = 0.5 * self.rig.loop.rate_hz
        comps = getattr(traj, "components", None)
        freqs = [c[1] for c in comps] if comps is not None else \
            [traj.frequency] if hasattr(traj, "frequency") else []
        if comps is not None and len(comps) > MAX_COMPONENTS:
            raise ProtocolError("bad_value",
                                f"trajectory: {len(comps)} components (at most {MAX_COMPONENTS})")
        for f in freqs:
            if not (math.isfinite(f) and abs(f) < nyq):
                raise ProtocolError("bad_value", f"trajectory: frequency {f:g} Hz is not below half the loop "
                                                 f"rate ({nyq:g} Hz)")
        d = float(traj.duration)
        periodic = bool(freqs)
        if not (d > 0) or (math.isinf(d) and not periodic) or (math.isfinite(d) and d > MAX_DURATION):
            raise ProtocolError("bad_value", f"trajectory: duration {d:g} s (finite, > 0 and at most "
                                             f"{MAX_DURATION:g} s; only a periodic reference may be endless)")

    def _last_row(self, name: str, n: int = 1) -> tuple[float, ...]:
        """Field ``name`` of the last ``n`` telemetry rows, newest first (NaN where there is none yet).
        One read of the ring's head for all of them: two reads could straddle a cycle and return the
        same row twice (a moving reference would then look still)."""
        shm = self.link.shm
        head = int(shm.words[W.TEL_HEAD])
        col, rows = FIELD_INDEX[name], shm.layout.ring_rows
        return tuple(float(shm.ring[(head - b) % rows, col]) if head >= b else math.nan
                     for b in range(1, n + 1))

    def _feasibility(self, traj: Any, x0: float | None = None, span: float | None = None) -> dict:
        """target.control.feasibility.check with the fade-in ``start`` applies (target/cycle.py
        effective_fade, never less than MIN_FADE_S) from ``x0`` (default: the position measured now);
        at most FEAS_HORIZON s of a periodic reference (its peaks repeat), or the first ``span`` s."""
        from hsa_rig.target.control.feasibility import check

        if x0 is None:
            (x0,) = self._last_row("y")
        horizon = min(FEAS_HORIZON, traj.duration) if hasattr(traj, "frequency") or \
            hasattr(traj, "components") else None
        if hasattr(traj, "frequency") and traj.frequency > 0.0:
            # a sine's peaks repeat every period once the fade-in is over: two periods after it are
            # the whole story (a 1 Hz sine: 4500 samples, not FEAS_HORIZON's 120 000, which took
            # 1-3 s of this process's CPU on this VM and timed out a client's 3 s request)
            horizon = min(horizon, effective_fade(traj) + 2.0 / traj.frequency)
        if span is not None:
            horizon = min(span, traj.duration, horizon if horizon is not None else math.inf)
        probe = _Horizon(traj, horizon) if horizon is not None and horizon < traj.duration else traj
        x0 = x0 if math.isfinite(x0) else 0.0
        rep = check(probe, self.rig, fade=effective_fade(traj), x0=x0, rate=2000.0)
        d = dataclasses.asdict(rep) if dataclasses.is_dataclass(rep) else {}
        d["ok"] = bool(rep.ok)
        d["message"] = rep.message()
        if hasattr(rep, "problems"):
            d["problems"] = list(rep.problems())
        return plain(d, nonfinite="keep", default=str)

    def _v_arm(self) -> dict:
        return self._apply(Arm())

    def _v_start(self) -> dict:
        """The fade-in from the position held now is checked again before the start (the trajectory
        was checked from where the piston was when it was loaded). Only the fade-in and START_MARGIN_S
        after it: from there on the reference is the one checked at load, and a 60 s periodic check
        (0.3 s of CPU) would hold every later command in this worker for that long."""
        with self._traj_lock:
            return self._start_checked()

    def _start_checked(self) -> dict:
        snap = self.link.snapshot
        if self._loaded is not None and snap.get("state") == "ARMED":
            traj, force = self._loaded
            xd, prev = self._last_row("x_d", 2)
            if math.isfinite(prev) and xd != prev:  # a landing or a jog still moves the reference
                raise ProtocolError("bad_state", "start: the reference is still moving (a landing or a "
                                                 "move); start from ARMED at rest")
            if math.isfinite(xd):
                feas = self._feasibility(traj, x0=xd, span=effective_fade(traj) + START_MARGIN_S)
                if not feas.get("ok", False) and not force:
                    raise ProtocolError("infeasible", f"start: from the hold at {xd * 1e3:.2f} mm: "
                                                      f"{feas.get('message', '')}\n(reload the trajectory "
                                                      "with force: true to accept anyway: hsa-host "
                                                      "trajectory set --force)")
        return self._apply(Start())

    def _v_jog(self, target: float, speed: float = 0.0, stay_armed: bool = False) -> dict:
        return self._apply(Jog(target=target, speed=speed, stay_armed=stay_armed))

    def _v_stop(self) -> dict:
        return self._apply(Stop())

    def _v_disarm(self) -> dict:
        return self._apply(Disarm())

    def _v_reset(self) -> dict:
        return self._apply(Reset())

    def _v_take_over(self, identity: str) -> dict:
        previous = self.control.take_over(identity)
        if previous != identity:
            self.emit("info", f"control taken over by {identity} from {previous or 'nobody'}",
                      control=identity, previous=previous)
        return {"control": identity, "previous": previous}

    def _v_estop(self, reason: str | None = None) -> dict:
        return self.link.estop(_estop_reason(reason, self.identity, self.control.verified),
                               req=getattr(self._caller, "estop_req", None))

    # --- status --------------------------------------------------------------------------------

    def loop_stats(self) -> dict[str, Any]:
        """Loop statistics for the status map: percentiles over the last STATS_WINDOW cycles
        (recomputed at most every ``PCTS_REFRESH_S``: they cost 120 µs of GIL, and a monitor may ask
        200 times a second about a 4 s window), counters and maxima of this cycle."""
        shm = self.link.shm
        w = shm.words
        beat = int(w[W.RT_BEAT])
        now = time.monotonic()
        cached = self._pcts
        if cached is None or now - cached[0] >= PCTS_REFRESH_S or beat < cached[1]:
            n = min(beat, STATS_WINDOW)
            cached = self._pcts = (now, beat, pcts(shm.lateness_us[:n].copy(), math.nan),
                                   pcts(shm.tet_us[:n].copy(), math.nan))
        return {
            "rate_hz": self.rig.loop.rate_hz,
            "cycles": beat,
            "lateness_us": {**cached[2], "max": int(w[W.MAX_LATE_NS]) * 1e-3},
            "tet_us": {**cached[3], "max": int(w[W.MAX_TET_NS]) * 1e-3},
            "overruns": int(w[W.OVERRUNS]),
            "missed": int(w[W.MISSED]),
        }

    def status(self) -> dict:
        """The status map (protocol v1): seq and timing from the header words (this cycle), the rest
        from the last snapshot, which the real-time process posts with every change (so state and
        fault always agree) and every 100 cycles."""
        s = self.link.snapshot
        link = self.link
        state = s.get("state", "IDLE")
        fault, detail = s.get("fault"), s.get("fault_detail", "")
        if link.died is not None:
            state, fault, detail = "FAULT", "loop_died", link.died
        return {
            "v": SCHEMA_VERSION, "rig": self.rig_id, "t": (link.seq() + 1) * self.rig.dt, "wall": time.time(),
            "state": state, "fault": fault, "fault_detail": detail,
            "controller": s.get("controller"), "gains": dict(s.get("gains", {})),
            "gains_version": s.get("gains_version", 0), "trajectory": s.get("trajectory"),
            "seq": link.seq(), "loop": self.loop_stats(),
            "hal": plain(s.get("hal", {}), nonfinite="keep", default=str),
            "operators": self.control.count(), "rt": dict(self.rt_steps), "security": dict(self.security),
            "control": self.control.holder, "operator_identities": self.control.present(),
            "signals": self._signals(),
            "comms": self._gc_pauses() if self._gc_pauses is not None else {},
        }

    STATUS_SIGNALS = ("x_d", "y", "e", "u", "p_L", "p_s")

    def _signals(self) -> dict[str, float]:
        """The newest telemetry row's main signals (SI), for ``status`` (protocol/__init__.py)."""
        shm = self.link.shm
        head = int(shm.words[W.TEL_HEAD])
        if not head:
            return {}
        row = shm.ring[(head - 1) % shm.layout.ring_rows]
        return {k: float(row[FIELD_INDEX[k]]) for k in self.STATUS_SIGNALS}


class _Horizon:
    """A periodic reference cut to ``duration`` s for the feasibility check."""

    def __init__(self, traj: Any, duration: float) -> None:
        self.inner, self.duration = traj, float(duration)
        self.fade_in = getattr(traj, "fade_in", 0.0)
        self.name = getattr(traj, "name", "")

    def eval(self, t: float):
        return self.inner.eval(t)


def rig_summary(rig: RigConfig) -> dict:
    return {
        "name": rig.name, "description": rig.description, "rate_hz": rig.loop.rate_hz, "dt": rig.dt,
        "u_max": rig.valve.u_max, "supply_pressure": rig.plant.supply_pressure,
        "half_stroke": rig.plant.half_stroke, "piston_area": rig.plant.piston_area,
        "limits": plain(dataclasses.asdict(rig.limits), nonfinite="keep", default=str),
        "overrun": {"window": int(rig.loop.overrun_window), "max": int(rig.loop.overrun_max)},
        "stale_max": int(rig.loop.stale_max),
    }
