"""hsa-rig wire contract, schema version 1: everything a client in any language needs.

Transport
---------
Eclipse Zenoh 1.x (peer or client mode). The target LISTENS on ``tcp/127.0.0.1:7447`` by default; a
host CONNECTS to it. Multicast scouting and gossip are off on both sides
(``scouting.multicast.enabled = false``, ``scouting.gossip.enabled = false``); see
``configs/zenoh/*.json5``. All payloads are msgpack (maps with string keys, 64-bit floats, UTF-8
strings). Units are SI everywhere (m, Pa, V, s); ``*_us`` fields are microseconds, as named.

Keys (``<rig>`` is the rig id, default ``rig1``; 1-64 of ``[A-Za-z0-9_.-]``)
--------------------------------------------------------------------------------------------------
=============================  ===========================  =========================================
key                            kind                         payload
=============================  ===========================  =========================================
``hsa/<rig>/cmd/<verb>[/<n>]`` queryable (target)           request map -> one reply (below)
``hsa/<rig>/telemetry``        publication (target, ~100/s) telemetry batch (below)
``hsa/<rig>/status``           publication (target, ~5 Hz)  status map (below)
``hsa/<rig>/events``           publication (target)         event map (below)
``hsa/<rig>/alive``            liveliness token (target)    (none) present while the target runs
``hsa/<rig>/operator/<id>``    liveliness token (host)      (none) one per host session; ``<id>`` unique
=============================  ===========================  =========================================

The target watches ``hsa/<rig>/operator/**``. ``<id>`` is ``IDENTITY_SESSION``: the operator identity
(a certificate's name on a secured link; else what the host states, default ``user-at-host``; letters,
digits, ``-``, ``.``) in front of ``_``. The identity that arms (or jogs) holds control while any of
its sessions' tokens exists; if its last token disappears while the rig is ARMED or RUNNING the target
trips fault ``operator_lost`` (valve to null), whatever other identities are present. A host that
wants to keep the rig moving must hold a token for as long as it is connected. Every request names its
identity: in its **key**, ``hsa/<rig>/cmd/<verb>/<identity>`` (``<n>`` above; a certificate name:
letters, digits, ``-``, ``.``), and/or in the query **attachment** (UTF-8 bytes of the name); none:
``(unnamed)``, as a token without ``IDENTITY_``. The target declares its queryable on
``hsa/<rig>/cmd/**`` and answers both forms. Unsecured, the key's name counts, else the attachment's
(what the host says). On a secured target (protocol/security.py) only the certificate ``<identity>``
may query ``cmd/<verb>/<identity>``, so the key's name is who sent it; there a commanding verb on a
key without a name is refused (``bad_value``); ``status``, ``config`` and ``estop`` without one count
as ``(unnamed)``. Either way a commanding verb whose attachment names another identity than its key is
refused (``bad_value``); for ``status``, ``config`` and ``estop`` the attachment is then ignored (an
``estop`` is never refused for its attachment or key form). Another identity's commanding verbs
(everything but ``status``, ``config``, ``gains`` without arguments and ``estop``) are refused with
``not_in_control`` naming the holder; ``take_over`` moves control explicitly (an ``info`` event names
both). A target does not start when the ``alive`` token of its rig id exists already; a host that gets
two answers for one rig refuses to command it.

Requests and replies
--------------------
Send a zenoh query (``get``) on ``hsa/<rig>/cmd/<verb>/<identity>`` (or ``hsa/<rig>/cmd/<verb>``,
unsecured or for ``status``, ``config``, ``estop``) with a msgpack map payload
``{"v": 1, ...arguments}``. The target answers with exactly one reply:

- success, a normal reply: ``{"v": 1, "ok": true, ...fields}``
- refusal, through zenoh's *error* reply (``reply_err``): ``{"v": 1, "ok": false, "error": <code>,
  "message": <text>}``. A refused command changes nothing.

Error codes (:data:`protocol.errors.ERROR_CODES`): ``bad_payload`` (not msgpack, not a map, non-string
keys, empty), ``bad_version`` (``v`` missing or not 1; the message names both versions),
``unknown_key`` (names it), ``bad_value`` (wrong type, non-finite number, out of range; names the key;
also a commanding request that names no identity on a secured target, or whose attachment and key name
two), ``bad_state`` (not allowed in this state), ``infeasible`` (trajectory exceeds the rig; numbers
in the message), ``unknown_verb``, ``internal``, ``not_in_control`` (another identity holds control;
named). Raised by clients only, never sent: ``timeout``, and ``not_permitted`` (a viewer's verb other
than status and config: a secured target's access control drops it without a reply).

Bounds, each refused with ``bad_value`` naming it (protocol/codec.py, protocol/messages.py,
target/comms.py): a payload of at most 8 MiB (``MAX_PAYLOAD``, checked before decoding), maps and
lists nested at most 16 deep (``MAX_NESTING``; a trajectory spec 6, ``MAX_DEPTH``), at most 64 gains,
100 000 trajectory points, 64 multi-sine components, texts of 1-256 characters, frequencies below
half the loop rate, finite durations up to 3600 s (a sine or multi-sine may be endless).

Verbs (arguments -> reply fields besides ``v`` and ``ok``):

=============  ============================================  =======================================
verb           arguments                                      reply
=============  ============================================  =======================================
status         (none)                                        the status map
config         (none)                                        ``rig`` (summary map: name, rate_hz,
                                                             u_max, limits, ...), ``backend``
                                                             (a registered name: "sim", "can", a
                                                             plug-in's), ``rig_id``
gains          (none)                                        ``controller``, ``gains`` {name: float},
                                                             ``gains_version``
gains          ``gains``: {name: number} (subset allowed)    same plus ``applied_at_seq``: the first
                                                             telemetry seq computed with the new gains
controller     ``name``: a controller name (built-ins "pid",  as ``gains``; only in IDLE or FAULT;
               "smc", "astsmc"; plug-ins add others),        a name the target has not registered
               optional ``gains`` {name: number}             is ``bad_value`` listing its names
trajectory     exactly one of ``preset``: name |             ``trajectory`` {name, duration (s),
               ``spec``: {table as in                        peaks {...}}, ``feasibility`` {...};
               configs/trajectories/*.toml} |                not while RUNNING
               ``points``: {"t": [s...], "x": [m...]};
               optional ``force``: bool (accept although
               infeasible)
arm            (none)                                        ``state``; IDLE -> ARMED (holds position)
start          (none)                                        ``state``, ``seq``; ARMED -> RUNNING (needs
                                                             a trajectory)
stop           (none)                                        ``state``; RUNNING -> ARMED
disarm         (none)                                        ``state``; ARMED/RUNNING -> IDLE
estop          optional ``reason``: str                      ``state`` (FAULT, fault ``estop``; its
                                                             detail: the reason, and "(sent by NAME)"
                                                             when the request names one, ", unverified"
                                                             on an unsecured rig), ``tripped_ns``
reset          (none)                                        ``state``; FAULT -> IDLE; refused
                                                             (``bad_state``) while the fault's cause
                                                             persists, naming it; ``warning`` when the
                                                             piston is beyond the position limit; in
                                                             IDLE a no-op, ``message`` "nothing to
                                                             reset: already IDLE"; refused in ARMED
                                                             and RUNNING
jog            ``target``: m; optional ``speed``: m/s (0:     ``state``, ``target``, ``speed``,
               the rig's limits.jog_speed), ``stay_armed``:   ``move_s``, ``then``; from IDLE (back to
               bool                                          IDLE at the end) or ARMED at rest
take_over      (none; the identity is the key's or           ``control`` (the requester), ``previous``
               attachment's)
                                                             (who held it, or null)
=============  ============================================  =======================================

A gain change is applied between two control cycles: sample ``applied_at_seq`` is the first one
computed with the new gains and its ``gains_version`` telemetry value is the new version.

Telemetry batch (``hsa/<rig>/telemetry``)
-----------------------------------------
``{"v": 1, "rig": <rig>, "seq0": int, "n": int, "fields": {name: [n values]}}``, columnar; the names
are :data:`protocol.fields.TELEMETRY_FIELDS`, all of them (``seq``, ``state``, ``gains_version`` are
ints, the rest floats, NaN where a signal does not exist, and ``e`` NaN in a cycle whose A/D sample was
lost or invalid), plus a float column per signal a plug-in controller declares beyond those
(:func:`protocol.fields.is_extra_field`; a reader may ignore them). ``fields["seq"]`` is
``seq0 .. seq0+n-1`` and ``seq`` is contiguous across batches from target start: a gap is lost
samples. ``state`` is 0 IDLE, 1 ARMED, 2 RUNNING, 3 FAULT. ``t`` is the target's cycle clock (s,
= seq / rate_hz). Optional top-level ``"t_mono": [n floats]``: the target's CLOCK_MONOTONIC time (s)
at which each sample's cycle started; comparable only on the same machine (used to measure
sample-to-host latency); ignore it otherwise. The target sends a batch every ~10 ms.

Status map (``hsa/<rig>/status`` and the ``status`` reply)
----------------------------------------------------------
``{"v": 1, "rig", "t": target time s, "wall": unix time s, "state": "IDLE"|"ARMED"|"RUNNING"|"FAULT",
"fault": code|null, "fault_detail": str, "controller": name, "gains": {..}, "gains_version": int,
"trajectory": {"name", "duration", "progress"}|null, "seq": last seq, "loop": {"rate_hz", "cycles",
"lateness_us": {"p50","p99","p999","max"}, "tet_us": {same}, "overruns": int (cycles that started more
than one period late), "missed": int (deadlines skipped)}, "hal": {backend counters}, "operators": int
(operator tokens present), "rt": {step: "ok" | reason}, "security": {"tls": bool, "identity": the
target's certificate name|null, "warning": the --insecure warning|null}, "control": identity holding
control | null, "operator_identities": {identity: [host ids of its tokens]}, "signals": {"x_d", "y",
"e", "u", "p_L", "p_s"}, "comms": {"gc_collections", "gc_max_ms", "gc_full", "gc_full_max_ms",
"gc_frozen"}}`` (the ``status`` reply adds ``"ok": true``). Percentiles cover the last 4096
cycles and are at most 50 ms old; ``max`` and the counters are of the newest cycle. ``signals``
(added in protocol v1, optional for a reader): the newest telemetry row's values in SI (m, V, Pa),
NaN where the cycle had no valid value (``e`` of a lost sample), absent before the first cycle.
``comms`` (added in protocol v1, optional for a reader): the communication process's cyclic
garbage collector since start (every thread of that process waits out a collection): how many,
the longest (ms), how many full ones and the longest of those, and how many objects were frozen
out of its reach at start (target/rt.py ``freeze_startup_gc``); ``{}`` where not measured.

Event map (``hsa/<rig>/events``)
--------------------------------
``{"v": 1, "t": target time s, "seq": event counter, "kind": "state"|"fault"|"command"|"info",
"text": str, ...}``; ``fault`` events carry ``"fault": code``, ``command`` events ``"verb"`` and
``"ok"`` (and ``"error"`` when refused), ``"identity"`` (who sent it: on a secured target the name
in the request's key, unsecured the key's or else the attachment's; null: nobody named,
target/access.py) and ``"verified"`` (true: a secured target, so the access control vouches for the
name).

Python API: :mod:`protocol.keys` (key builders), :mod:`protocol.messages` (validation, replies,
telemetry), :mod:`protocol.codec` (msgpack), :mod:`protocol.errors` (codes).
"""

from hsa_rig.protocol import keys
from hsa_rig.protocol.codec import decode, encode
from hsa_rig.protocol.errors import ERROR_CODES, ProtocolError
from hsa_rig.protocol.fields import FIELD_INDEX, STATE_NAMES, TELEMETRY_FIELDS
from hsa_rig.protocol.messages import (
    CONTROLLER_NAME,
    EVENT_KINDS,
    SCHEMA_VERSION,
    VERBS,
    TelemetryBatch,
    decode_event,
    decode_status,
    decode_telemetry,
    encode_error,
    encode_ok,
    encode_telemetry,
    error_reply,
    make_event,
    make_request,
    ok_reply,
    parse_reply,
    parse_request,
    validate_request,
)

__all__ = [
    "CONTROLLER_NAME", "ERROR_CODES", "EVENT_KINDS", "FIELD_INDEX", "SCHEMA_VERSION", "STATE_NAMES",
    "TELEMETRY_FIELDS", "VERBS", "ProtocolError", "TelemetryBatch", "decode", "decode_event",
    "decode_status", "decode_telemetry", "encode", "encode_error", "encode_ok", "encode_telemetry",
    "error_reply", "keys", "make_event", "make_request", "ok_reply", "parse_reply", "parse_request",
    "validate_request",
]
