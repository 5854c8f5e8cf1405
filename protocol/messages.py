"""Message shapes of the wire contract v1: requests per verb, replies, telemetry batches, status,
events. Pure functions on maps and bytes, no I/O (both the target and the host import this).

Validation is strict and total: :func:`parse_request` either returns the checked arguments or raises
:class:`~protocol.errors.ProtocolError` with the code a target must answer with. What it cannot know
(gain ranges of a controller, whether a trajectory preset exists, feasibility) the target checks and
answers with ``bad_value`` / ``infeasible``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hsa_rig.protocol.codec import decode, encode
from hsa_rig.protocol.errors import ERROR_CODES, ProtocolError
from hsa_rig.protocol.fields import STATE_NAMES, TELEMETRY_FIELDS, is_extra_field

SCHEMA_VERSION = 1

VERBS: tuple[str, ...] = ("status", "config", "gains", "controller", "trajectory",
                          "arm", "disarm", "start", "stop", "estop", "reset", "jog", "take_over")
# a controller name as the target's registry spells them (drivers/registry.py NAME); which names
# exist only the target knows: an unknown one is its ``bad_value``
CONTROLLER_NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
STATES: tuple[str, ...] = STATE_NAMES
EVENT_KINDS: tuple[str, ...] = ("state", "fault", "command", "info")
INT_FIELDS: frozenset[str] = frozenset({"seq", "state", "gains_version"})

# Bounds on what one request may ask of the target's time and memory (refused with bad_value):
MAX_DEPTH = 6  # nesting of a trajectory spec
MAX_GAINS = 64
MAX_POINTS = 100_000  # points of a 'points' trajectory
MAX_COMPONENTS = 64  # sine components of a multisine
MAX_DURATION = 3600.0  # s, a finite trajectory; a periodic one (sine, multisine) may be endless
MAX_TEXT = 256
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}$")  # preset names: no path, no leading dot

STATUS_KEYS: tuple[str, ...] = ("v", "rig", "t", "wall", "state", "fault", "fault_detail", "controller",
                                "gains", "gains_version", "trajectory", "seq", "loop", "hal", "operators",
                                "rt", "control", "operator_identities")
LOOP_KEYS: tuple[str, ...] = ("rate_hz", "cycles", "lateness_us", "tet_us", "overruns", "missed")
PERCENTILE_KEYS: tuple[str, ...] = ("p50", "p99", "p999", "max")


# --- value checks --------------------------------------------------------------------------------


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ProtocolError("bad_value", f"{key!r} must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise ProtocolError("bad_value", f"{key!r} must be finite, got {v!r}")
    return x


def _text(key: str, v: Any, pattern: re.Pattern | None = None) -> str:
    if not isinstance(v, str):
        raise ProtocolError("bad_value", f"{key!r} must be a string, got {type(v).__name__}")
    if not v or len(v) > MAX_TEXT:
        raise ProtocolError("bad_value", f"{key!r} must be 1-{MAX_TEXT} characters")
    if pattern is not None and not pattern.match(v):
        raise ProtocolError("bad_value", f"{key!r} = {v!r}: a preset name (letters, digits, '_', '-', '.'; "
                                         "no path)")
    return v


def _bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ProtocolError("bad_value", f"{key!r} must be true or false, got {type(v).__name__}")
    return v


def _gains(key: str, v: Any) -> dict[str, float]:
    if not isinstance(v, dict):
        raise ProtocolError("bad_value",
                            f"{key!r} must be a map of gain name -> number, got {type(v).__name__}")
    if not v:
        raise ProtocolError("bad_value", f"{key!r} is empty (give at least one gain)")
    if len(v) > MAX_GAINS:
        raise ProtocolError("bad_value", f"{key!r} has {len(v)} entries (at most {MAX_GAINS})")
    return {k: _number(f"{key}.{k}", x) for k, x in v.items()}


def _plain(key: str, v: Any, depth: int = 0) -> Any:
    """A TOML-like value tree (str, number, bool, list, map), finite numbers, bounded depth."""
    if depth > MAX_DEPTH:
        raise ProtocolError("bad_value", f"{key!r} nests deeper than {MAX_DEPTH} levels")
    if isinstance(v, bool | str):
        return v
    if isinstance(v, int | float):
        return _number(key, v)
    if isinstance(v, list):
        if len(v) > MAX_POINTS:
            raise ProtocolError("bad_value", f"{key!r} has {len(v)} entries (at most {MAX_POINTS})")
        return [_plain(key, x, depth + 1) for x in v]
    if isinstance(v, dict):
        return {k: _plain(f"{key}.{k}", x, depth + 1) for k, x in v.items()}
    raise ProtocolError("bad_value", f"{key!r}: unsupported value type {type(v).__name__}")


def _points(key: str, v: Any) -> dict[str, list[float]]:
    if not isinstance(v, dict):
        raise ProtocolError("bad_value", f"{key!r} must be a map {{\"t\": [...], \"x\": [...]}}")
    extra = sorted(set(v) - {"t", "x"})
    if extra:
        raise ProtocolError("unknown_key", f"{key}.{extra[0]}: unknown key (points take 't' and 'x')")
    out: dict[str, list[float]] = {}
    for c in ("t", "x"):
        if c not in v:
            raise ProtocolError("bad_value", f"{key}.{c}: missing")
        col = v[c]
        if not isinstance(col, list):
            raise ProtocolError("bad_value", f"{key}.{c} must be a list of numbers")
        if not 2 <= len(col) <= MAX_POINTS:
            raise ProtocolError("bad_value", f"{key}.{c} has {len(col)} points (2..{MAX_POINTS})")
        out[c] = [_number(f"{key}.{c}[{i}]", x) for i, x in enumerate(col)]
    if len(out["t"]) != len(out["x"]):
        raise ProtocolError("bad_value", f"{key}: 't' has {len(out['t'])} points, 'x' has {len(out['x'])}")
    t = out["t"]
    for i in range(1, len(t)):
        if not t[i] > t[i - 1]:
            raise ProtocolError("bad_value", f"{key}.t must increase strictly (t[{i}] = {t[i]:g} after "
                                             f"{t[i - 1]:g})")
    return out


# verb -> {arg: (required, checker)}
_ARGS: dict[str, dict[str, tuple[bool, Any]]] = {
    "status": {},
    "config": {},
    "gains": {"gains": (False, _gains)},
    "controller": {"name": (True, lambda k, v: _controller_name(k, v)), "gains": (False, _gains)},
    "trajectory": {"preset": (False, lambda k, v: _text(k, v, _NAME)), "spec": (False, None),
                   "points": (False, _points), "force": (False, _bool)},
    "arm": {},
    "disarm": {},
    "start": {},
    "stop": {},
    "estop": {"reason": (False, _text)},
    "reset": {},
    # move the piston under closed loop (from IDLE or ARMED at rest): target m, speed m/s (0 or
    # absent: the rig's limits.jog_speed); the target checks both against its limits
    "jog": {"target": (True, _number), "speed": (False, _number), "stay_armed": (False, _bool)},
    "take_over": {},  # the requester's identity (query attachment) takes control (target/control_owner.py)
}


def _controller_name(key: str, v: Any) -> str:
    name = _text(key, v)
    if not CONTROLLER_NAME.match(name):
        raise ProtocolError("bad_value", f"{key!r} = {name!r}: not a controller name (lower-case letters, "
                                         "digits, '_', starting with a letter, at most 32)")
    return name


def _spec(key: str, v: Any) -> dict:
    if not isinstance(v, dict) or not v:
        raise ProtocolError("bad_value", f"{key!r} must be a non-empty map (a trajectory table as in "
                                         "configs/trajectories/*.toml)")
    return _plain(key, v)


_ARGS["trajectory"]["spec"] = (False, _spec)


def check_version(msg: Mapping[str, Any], what: str = "request") -> None:
    """Raise ``bad_version`` unless ``msg["v"]`` is exactly :data:`SCHEMA_VERSION` (an int)."""
    if "v" not in msg:
        raise ProtocolError("bad_version",
                            f"{what} has no schema version 'v' (this side speaks v{SCHEMA_VERSION})")
    v = msg["v"]
    if isinstance(v, bool) or not isinstance(v, int) or v != SCHEMA_VERSION:
        raise ProtocolError("bad_version", f"{what} is v{v!r}, this side speaks v{SCHEMA_VERSION}")


def validate_request(verb: str, msg: Mapping[str, Any]) -> dict[str, Any]:
    """Check a decoded request map for ``verb``; return its arguments (without ``v``)."""
    if verb not in _ARGS:
        raise ProtocolError("unknown_verb", f"no verb {verb!r} (verbs: {', '.join(VERBS)})")
    check_version(msg)
    spec = _ARGS[verb]
    unknown = sorted(k for k in msg if k != "v" and k not in spec)
    if unknown:
        takes = ", ".join(spec) or "no arguments"
        raise ProtocolError("unknown_key", f"{verb}: unknown key {unknown[0]!r} (takes: {takes})")
    out: dict[str, Any] = {}
    for k, (required, check) in spec.items():
        if k in msg:
            out[k] = check(k, msg[k])
        elif required:
            raise ProtocolError("bad_value", f"{verb}: missing required key {k!r}")
    if verb == "trajectory":
        given = [k for k in ("preset", "spec", "points") if k in out]
        if len(given) != 1:
            raise ProtocolError("bad_value", "trajectory: give exactly one of 'preset', 'spec', 'points' "
                                             f"(got {', '.join(given) or 'none'})")
    return out


def parse_request(verb: str, payload: bytes | bytearray | memoryview | None) -> dict[str, Any]:
    """Decode and validate a request payload; the target's first step for every query.

    An absent payload is ``bad_payload`` (every request carries at least ``{"v": 1}``).
    """
    if verb not in _ARGS:
        raise ProtocolError("unknown_verb", f"no verb {verb!r} (verbs: {', '.join(VERBS)})")
    return validate_request(verb, decode(payload))


def make_request(verb: str, **args: Any) -> bytes:
    """Encode a request (client side), validating it first so a bad one never leaves the host."""
    msg = {"v": SCHEMA_VERSION, **args}
    validate_request(verb, msg)
    return encode(msg)


# --- replies -------------------------------------------------------------------------------------


def ok_reply(**fields: Any) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "ok": True, **fields}


def error_reply(code: str, message: str) -> dict[str, Any]:
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}")
    return {"v": SCHEMA_VERSION, "ok": False, "error": code, "message": str(message)}


def encode_ok(**fields: Any) -> bytes:
    return encode(ok_reply(**fields))


def encode_error(code: str, message: str) -> bytes:
    return encode(error_reply(code, message))


def parse_reply(payload: bytes | bytearray | memoryview | None, is_error: bool = False) -> dict[str, Any]:
    """Client side: decode a reply. Returns the ok map, or raises ProtocolError with the target's code.

    ``is_error``: the reply came through zenoh's error reply (``reply.err``).
    """
    msg = decode(payload)
    check_version(msg, "reply")
    if is_error or msg.get("ok") is not True:
        code = msg.get("error")
        if code not in ERROR_CODES:
            raise ProtocolError("bad_payload",
                                f"error reply with unknown code {code!r}: {msg.get('message')!r}")
        raise ProtocolError(code, str(msg.get("message", "")))
    return msg


# --- telemetry -----------------------------------------------------------------------------------


@dataclass
class TelemetryBatch:
    """``n`` consecutive samples, ``seq0 .. seq0 + n - 1``; ``fields[name]`` is a list of ``n`` values."""

    rig: str
    seq0: int
    n: int
    fields: dict[str, list]
    recovered: bool = False  # set by a host: it came from the target's cache (protocol/streams.py)

    def rows(self) -> list[dict[str, Any]]:
        """One map per sample (for a recorder): the contract's columns, then any extra ones."""
        names = [*TELEMETRY_FIELDS, *(f for f in self.fields if f not in TELEMETRY_FIELDS)]
        cols = [self.fields[f] for f in names]
        return [dict(zip(names, vals, strict=True)) for vals in zip(*cols, strict=True)]


def encode_telemetry(rig: str, block: Any, fields: Sequence[str] | None = None) -> bytes:
    """Pack one batch: the target's one encoder (its publisher calls it every ~10 ms).

    ``block``: an ``(n, len(fields))`` float array, column ``i`` the values of ``fields[i]`` (default
    TELEMETRY_FIELDS; the target passes its layout: the contract's columns, then any plug-in signal
    columns, :func:`protocol.fields.is_extra_field`); one more column is the optional top-level
    ``t_mono`` list (see the contract above). Each column goes out with one ``tolist()`` (17 us for a
    10-row batch on the dev VM), the INT_FIELDS columns as ints. A mapping ``{name: sequence}`` (every
    contract column, extra signal columns after them, optional ``"t_mono"``) is stacked into such a
    block first (tests, other tools)."""
    import numpy as np

    if isinstance(block, Mapping):
        missing = [f for f in TELEMETRY_FIELDS if f not in block]
        if missing:
            raise ValueError(f"telemetry columns: missing {missing[0]!r}")
        fields = [*TELEMETRY_FIELDS, *(f for f in block if f not in TELEMETRY_FIELDS and f != "t_mono")]
        names = [*fields, "t_mono"] if "t_mono" in block else list(fields)
        n = len(block["seq"])
        for f in names:
            if len(block[f]) != n:
                raise ValueError(f"telemetry column {f!r} has {len(block[f])} values, 'seq' has {n}")
        block = np.array([block[f] for f in names], dtype=float).T.reshape(n, len(names))
    else:
        block = np.asarray(block, dtype=float)
    fields = TELEMETRY_FIELDS if fields is None else tuple(fields)
    bad = [f for f in fields if f not in TELEMETRY_FIELDS and not is_extra_field(f)]
    if bad:
        raise ValueError(f"telemetry column {bad[0]!r}: not a signal name")
    nf = len(fields)
    if block.ndim != 2 or block.shape[1] not in (nf, nf + 1):
        raise ValueError(f"telemetry block of shape {block.shape}: expected (n, {nf}) or (n, {nf + 1})")
    n = block.shape[0]
    cols: dict[str, list] = {}
    for i, f in enumerate(fields):
        col = block[:, i]
        cols[f] = col.astype(np.int64).tolist() if f in INT_FIELDS else col.tolist()
    msg: dict[str, Any] = {"v": SCHEMA_VERSION, "rig": rig, "seq0": cols["seq"][0] if n else 0, "n": n,
                           "fields": cols}
    if block.shape[1] == nf + 1:
        msg["t_mono"] = block[:, nf].tolist()
    return encode(msg)


def decode_telemetry(payload: bytes | bytearray | memoryview | None) -> TelemetryBatch:
    """Unpack and check a batch: version, every field present and no other, lengths, contiguous seq.

    Floats may be NaN (a signal a controller or backend does not have); ints are ints.
    """
    msg = decode(payload)
    check_version(msg, "telemetry batch")
    for k in ("rig", "seq0", "n", "fields"):
        if k not in msg:
            raise ProtocolError("bad_payload", f"telemetry batch: missing {k!r}")
    seq0, n, cols = msg["seq0"], msg["n"], msg["fields"]
    if isinstance(seq0, bool) or not isinstance(seq0, int) or isinstance(n, bool) or not isinstance(n, int) \
            or n < 0 or not isinstance(cols, dict):
        raise ProtocolError("bad_payload", "telemetry batch: 'seq0'/'n' must be ints, 'fields' a map")
    missing = [f for f in TELEMETRY_FIELDS if f not in cols]
    if missing:
        raise ProtocolError("bad_payload", f"telemetry batch: missing field {missing[0]!r}")
    extra = [f for f in cols if f not in TELEMETRY_FIELDS]  # a plug-in controller's signals
    bad = sorted(str(f) for f in extra if not is_extra_field(f))
    if bad:
        raise ProtocolError("unknown_key", f"telemetry batch: unknown field {bad[0]!r}")
    for f in (*TELEMETRY_FIELDS, *extra):
        c = cols[f]
        if not isinstance(c, list) or len(c) != n:
            raise ProtocolError("bad_payload", f"telemetry batch: field {f!r} must be a list of {n} values")
        if f in extra and not all(isinstance(x, float | int) and not isinstance(x, bool) for x in c):
            raise ProtocolError("bad_payload", f"telemetry batch: extra field {f!r} must hold numbers")
    if cols["seq"] != list(range(seq0, seq0 + n)):
        raise ProtocolError("bad_payload", "telemetry batch: 'seq' is not seq0, seq0+1, ...")
    return TelemetryBatch(rig=str(msg["rig"]), seq0=seq0, n=n, fields=cols)


# --- status and events ---------------------------------------------------------------------------


def decode_status(payload: bytes | bytearray | memoryview | None) -> dict[str, Any]:
    """Unpack a status map (the ``status`` publication or the ``cmd/status`` reply) and check its keys."""
    msg = decode(payload)
    check_version(msg, "status")
    missing = [k for k in STATUS_KEYS if k not in msg]
    if missing:
        raise ProtocolError("bad_payload", f"status: missing {missing[0]!r}")
    if msg["state"] not in STATES:
        raise ProtocolError("bad_payload", f"status: unknown state {msg['state']!r}")
    return msg


def make_event(seq: int, t: float, kind: str, text: str, **extra: Any) -> dict[str, Any]:
    """An ``events`` message; ``seq`` counts events (not samples) from 0, contiguous."""
    if kind not in EVENT_KINDS:
        raise ValueError(f"unknown event kind {kind!r}")
    return {"v": SCHEMA_VERSION, "t": float(t), "seq": int(seq), "kind": kind, "text": str(text), **extra}


def decode_event(payload: bytes | bytearray | memoryview | None) -> dict[str, Any]:
    msg = decode(payload)
    check_version(msg, "event")
    for k in ("t", "seq", "kind", "text"):
        if k not in msg:
            raise ProtocolError("bad_payload", f"event: missing {k!r}")
    if msg["kind"] not in EVENT_KINDS:
        raise ProtocolError("bad_payload", f"event: unknown kind {msg['kind']!r}")
    return msg
