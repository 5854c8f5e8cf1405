"""protocol/: keys, codec, per-verb request validation (every malformed class -> its error code),
replies, telemetry batches, status and events."""

from __future__ import annotations

import math

import msgpack
import pytest
from hsa_rig import protocol as P
from hsa_rig.protocol import keys, security
from hsa_rig.protocol.errors import ERROR_CODES, ProtocolError
from hypothesis import given, settings
from hypothesis import strategies as st


def code_of(verb: str, payload: bytes | None) -> str:
    with pytest.raises(ProtocolError) as ei:
        P.parse_request(verb, payload)
    return ei.value.code


def pk(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# --- keys ----------------------------------------------------------------------------------------


def test_keys():
    assert keys.cmd("rig1", "gains") == "hsa/rig1/cmd/gains"
    assert keys.cmd("rig1", "gains", "alice") == "hsa/rig1/cmd/gains/alice"
    assert keys.cmd_all("rig1") == "hsa/rig1/cmd/**"
    assert keys.telemetry("r") == "hsa/r/telemetry"
    assert keys.status("r") == "hsa/r/status"
    assert keys.events("r") == "hsa/r/events"
    assert keys.alive("r") == "hsa/r/alive"
    assert keys.operator("r", "h-1") == "hsa/r/operator/h-1"
    assert keys.operator_all("r") == "hsa/r/operator/**"
    assert keys.verb_of("r", "hsa/r/cmd/arm") == "arm"
    assert keys.verb_of("r", "hsa/other/cmd/arm") is None
    assert keys.verb_of("r", "hsa/r/cmd/a/b") == "a"
    assert keys.verb_of("r", "hsa/r/cmd/a/b/c") is None
    assert keys.operator_id("r", "hsa/r/operator/h1") == "h1"
    for bad in ("", "a/b", "a*", "$x", "x?", "..", "a" * 65, "a b"):
        with pytest.raises(ValueError):
            keys.cmd(bad, "arm")


def test_command_keys_name_their_sender():
    """``cmd/<verb>/<identity>`` (a secured host's form) and ``cmd/<verb>`` parse to (verb, identity);
    an identity is a certificate name (protocol/security.py check_name), nothing else."""
    assert keys.command_of("r", "hsa/r/cmd/arm") == ("arm", None)
    assert keys.command_of("r", "hsa/r/cmd/arm/alice") == ("arm", "alice")
    assert keys.command_of("r", keys.cmd("r", "gains", "a.b-9")) == ("gains", "a.b-9")
    for key in ("hsa/other/cmd/arm/alice", "hsa/r/cmd/arm/alice/x", "hsa/r/cmd", "hsa/r/cmd/",
                "hsa/r/cmd/arm/*", "hsa/r/cmd/arm/**", "hsa/r/cmd/*/alice", "hsa/r/cmd/arm/al$*",
                "hsa/r/cmd/arm/al_ice", "hsa/r/cmd/arm/-alice", "hsa/r/cmd/arm/a..b", "hsa/r/cmd/arm/",
                "hsa/r/cmd/arm/" + "a" * 65, "hsa/r/status", "hsa/r/cmd/../alice"):
        assert keys.command_of("r", key) is None, key
    for bad in ("al_ice", "a*", "", "-a", "a-", "a..b", "a/b", "a" * 65, "a b"):
        with pytest.raises(ValueError, match="identity"):
            keys.cmd("r", "arm", bad)
    for good in ("alice", "a", "user-at-host", "a.b", "9" * 64):
        assert keys.check_identity(good) == good
        assert security.check_name(good) == good  # the same rule as a certificate name


# --- codec ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("payload", [None, b"", b"\xc1", b"\x92\x01", pk([1, 2]), pk(3), pk("x"),
                                     pk({1: 2}), pk({"v": 1}) + b"\x00", b"\xa2\xff\xfe", b"\x85",
                                     pk({"v": 1, "gains": {2: 1.0}})])
def test_not_a_string_keyed_map_is_bad_payload(payload):
    assert code_of("status", payload) == "bad_payload"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_random_bytes_never_escape_as_anything_but_protocol_error(data):
    try:
        P.parse_request("gains", data)
    except ProtocolError as exc:
        assert exc.code in ERROR_CODES


def test_roundtrip_and_reply_parsing():
    assert P.decode(P.encode({"a": [1, 2.5, "x", None, True]})) == {"a": [1, 2.5, "x", None, True]}
    ok = P.encode_ok(state="ARMED")
    assert P.parse_reply(ok) == {"v": 1, "ok": True, "state": "ARMED"}
    with pytest.raises(ProtocolError) as ei:
        P.parse_reply(P.encode_error("bad_state", "start while IDLE"), is_error=True)
    assert (ei.value.code, ei.value.message) == ("bad_state", "start while IDLE")
    with pytest.raises(ProtocolError) as ei:
        P.parse_reply(P.encode({"v": 1, "ok": False, "error": "nonsense", "message": ""}), is_error=True)
    assert ei.value.code == "bad_payload"
    with pytest.raises(ValueError):
        P.error_reply("not_a_code", "x")


# --- version -------------------------------------------------------------------------------------


@pytest.mark.parametrize("msg", [{}, {"v": 2}, {"v": 0}, {"v": "1"}, {"v": 1.0}, {"v": True}, {"v": None}])
def test_version(msg):
    assert code_of("status", pk(msg)) == "bad_version"


def test_version_message_names_both():
    with pytest.raises(ProtocolError) as ei:
        P.parse_request("arm", pk({"v": 7}))
    assert "7" in ei.value.message and "v1" in ei.value.message


# --- verbs ---------------------------------------------------------------------------------------


def test_unknown_verb():
    assert code_of("fly", pk({"v": 1})) == "unknown_verb"
    assert code_of("", pk({"v": 1})) == "unknown_verb"


@pytest.mark.parametrize("verb", ["status", "config", "arm", "disarm", "start", "stop", "reset"])
def test_argless_verbs(verb):
    assert P.parse_request(verb, pk({"v": 1})) == {}
    with pytest.raises(ProtocolError) as ei:
        P.parse_request(verb, pk({"v": 1, "extra": 1}))
    assert ei.value.code == "unknown_key" and "'extra'" in ei.value.message


def test_gains_requests():
    assert P.parse_request("gains", pk({"v": 1})) == {}
    assert P.parse_request("gains", pk({"v": 1, "gains": {"k1": 3, "k2": 1.5}})) == {"gains": {"k1": 3.0,
                                                                                             "k2": 1.5}}
    bad = [{"gains": {"k1": math.nan}}, {"gains": {"k1": math.inf}}, {"gains": {"k1": -math.inf}},
           {"gains": {"k1": "3"}}, {"gains": {"k1": True}}, {"gains": {"k1": None}}, {"gains": {"k1": [1]}},
           {"gains": [1, 2]}, {"gains": 3}, {"gains": {}}, {"gains": {f"g{i}": 1 for i in range(65)}}]
    for b in bad:
        with pytest.raises(ProtocolError) as ei:
            P.parse_request("gains", pk({"v": 1, **b}))
        assert ei.value.code == "bad_value", b
        assert "gains" in ei.value.message
    assert code_of("gains", pk({"v": 1, "gain": {"k1": 1}})) == "unknown_key"


def test_controller_requests():
    assert P.parse_request("controller", pk({"v": 1, "name": "pid"})) == {"name": "pid"}
    r = P.parse_request("controller", pk({"v": 1, "name": "smc", "gains": {"k": 1}}))
    assert r["gains"] == {"k": 1.0}
    # any well-formed name passes the wire: which controllers exist only the target's registry knows
    # (an unknown one is its bad_value, tests/test_registry.py)
    assert P.parse_request("controller", pk({"v": 1, "name": "lqr"})) == {"name": "lqr"}
    for b in [{}, {"name": 3}, {"name": ""}, {"name": "PID"}, {"name": "../pid"}, {"name": "a" * 33},
              {"name": "pid", "gains": {"k": math.nan}}]:
        assert code_of("controller", pk({"v": 1, **b})) == "bad_value", b
    assert code_of("controller", pk({"v": 1, "name": "pid", "x": 1})) == "unknown_key"


def test_trajectory_requests():
    r = P.parse_request("trajectory", pk({"v": 1, "preset": "exp-40mm-7.5hz"}))
    assert r == {"preset": "exp-40mm-7.5hz"}
    r = P.parse_request("trajectory", pk({"v": 1, "points": {"t": [0, 1], "x": [0, 0.01]}, "force": True}))
    assert r == {"points": {"t": [0.0, 1.0], "x": [0.0, 0.01]}, "force": True}
    spec = {"type": "sine", "amplitude": "10 mm", "frequency": 2, "duration": "1 s"}
    assert P.parse_request("trajectory", pk({"v": 1, "spec": spec}))["spec"] == {**spec, "frequency": 2.0}
    bad = [
        {},  # none of preset/spec/points
        {"preset": "a", "spec": {"type": "sine"}},  # two of them
        {"preset": "../../etc/passwd"}, {"preset": "/abs"}, {"preset": ".hidden"}, {"preset": 5},
        {"spec": {}}, {"spec": [1]}, {"spec": {"type": "sine", "amplitude": math.nan}},
        {"points": {"t": [0, 1], "x": [0]}},  # lengths differ
        {"points": {"t": [0, 0], "x": [0, 1]}},  # not increasing
        {"points": {"t": [1, 0], "x": [0, 1]}},
        {"points": {"t": [0], "x": [0]}},  # too short
        {"points": {"t": [0, math.nan], "x": [0, 1]}},
        {"points": {"t": [0, 1], "x": [0, "1"]}},
        {"points": {"t": [0, 1]}},
        {"points": [0, 1]},
        {"preset": "a", "force": "yes"},
    ]
    for b in bad:
        assert code_of("trajectory", pk({"v": 1, **b})) == "bad_value", b
    three = {"t": [0, 1], "x": [0, 1], "y": [0, 1]}
    assert code_of("trajectory", pk({"v": 1, "points": three})) == "unknown_key"
    assert code_of("trajectory", pk({"v": 1, "preset": "a", "speed": 2})) == "unknown_key"


def test_estop_reason():
    assert P.parse_request("estop", pk({"v": 1})) == {}
    assert P.parse_request("estop", pk({"v": 1, "reason": "hand in rig"})) == {"reason": "hand in rig"}
    assert code_of("estop", pk({"v": 1, "reason": 3})) == "bad_value"
    assert code_of("estop", pk({"v": 1, "reason": "x" * 300})) == "bad_value"


def test_make_request_validates_before_sending():
    assert P.decode(P.make_request("gains", gains={"k1": 2.0})) == {"v": 1, "gains": {"k1": 2.0}}
    with pytest.raises(ProtocolError):
        P.make_request("gains", gains={"k1": math.nan})
    with pytest.raises(ProtocolError):
        P.make_request("nope")


# --- telemetry, status, events -------------------------------------------------------------------


def _cols(seq0: int, n: int) -> dict:
    c = {f: [0.5 * i for i in range(n)] for f in P.TELEMETRY_FIELDS}
    c["seq"] = list(range(seq0, seq0 + n))
    c["x1_hat"] = [math.nan] * n
    return c


def test_telemetry_roundtrip():
    b = P.decode_telemetry(P.encode_telemetry("rig1", _cols(100, 20)))
    assert (b.rig, b.seq0, b.n) == ("rig1", 100, 20)
    assert b.fields["seq"] == list(range(100, 120))
    assert all(isinstance(x, int) for x in b.fields["state"] + b.fields["gains_version"])
    assert math.isnan(b.fields["x1_hat"][3])
    rows = b.rows()
    assert len(rows) == 20 and rows[5]["seq"] == 105 and set(rows[0]) == set(P.TELEMETRY_FIELDS)


def test_telemetry_carries_a_plugin_signal_column():
    """A plug-in controller's own signal is an extra float column: packed, accepted, in the rows."""
    c = _cols(0, 4) | {"e_dot": [0.0, 1.0, math.nan, 3.0]}
    b = P.decode_telemetry(P.encode_telemetry("rig1", c))
    assert b.fields["e_dot"][:2] == [0.0, 1.0] and math.isnan(b.fields["e_dot"][2])
    assert list(b.rows()[3])[-1] == "e_dot" and b.rows()[3]["e_dot"] == 3.0
    with pytest.raises(ValueError, match="'u-2'"):
        P.encode_telemetry("rig1", _cols(0, 4) | {"u-2": [0.0] * 4})


def test_telemetry_malformed():
    good = P.decode(P.encode_telemetry("r", _cols(0, 3)))

    def variant(**kw):
        m = {**good, **kw}
        return P.encode(m)

    cases = {
        "bad_version": [variant(v=2)],
        "bad_payload": [variant(seq0="0"), variant(n=-1), variant(fields=[1]),
                        variant(fields={k: v for k, v in good["fields"].items() if k != "y"}),
                        variant(fields={**good["fields"], "y": [1.0]}),
                        variant(fields={**good["fields"], "seq": [0, 2, 3]}),  # not contiguous
                        variant(fields={**good["fields"], "e_dot": [1.0, 2.0]}),  # extra: length
                        variant(fields={**good["fields"], "e_dot": [1.0, "a", 2.0]}),  # not numbers
                        P.encode({k: v for k, v in good.items() if k != "seq0"})],
        "unknown_key": [variant(fields={**good["fields"], "x-y": [1, 2, 3]}),
                        variant(fields={**good["fields"], "_e": [1, 2, 3]})],
    }
    for code, payloads in cases.items():
        for p in payloads:
            with pytest.raises(ProtocolError) as ei:
                P.decode_telemetry(p)
            assert ei.value.code == code
    with pytest.raises(ValueError):
        P.encode_telemetry("r", {**_cols(0, 3), "y": [1.0]})


def test_status_and_events():
    st = {k: None for k in P.messages.STATUS_KEYS} | {"v": 1, "state": "IDLE"}
    assert P.decode_status(P.encode(st))["state"] == "IDLE"
    with pytest.raises(ProtocolError):
        P.decode_status(P.encode({**st, "state": "FLYING"}))
    with pytest.raises(ProtocolError):
        P.decode_status(P.encode({"v": 1}))
    e = P.make_event(3, 1.5, "fault", "overrun: x", fault="overrun")
    assert P.decode_event(P.encode(e)) == {"v": 1, "t": 1.5, "seq": 3, "kind": "fault", "text": "overrun: x",
                                           "fault": "overrun"}
    with pytest.raises(ValueError):
        P.make_event(0, 0, "gossip", "")
    with pytest.raises(ProtocolError):
        P.decode_event(P.encode({"v": 1, "t": 0, "seq": 0, "kind": "gossip", "text": ""}))


def test_telemetry_block_is_what_the_target_sends():
    """The target's numpy block (seq, ..., optional t_mono column) packs to ints where the contract
    says ints, floats elsewhere (NaN kept), t_mono at the top level; the mapping form gives the same bytes."""
    import numpy as np

    nf = len(P.TELEMETRY_FIELDS)
    block = np.full((4, nf + 1), 0.25)
    seq, state = P.TELEMETRY_FIELDS.index("seq"), P.TELEMETRY_FIELDS.index("state")
    block[:, seq] = [41, 42, 43, 44]
    block[:, state] = 2
    block[1, P.TELEMETRY_FIELDS.index("e")] = math.nan
    block[:, nf] = [10.0, 10.001, 10.002, 10.003]
    raw = P.decode(P.encode_telemetry("r", block))
    assert raw["seq0"] == 41 and raw["n"] == 4 and raw["t_mono"] == [10.0, 10.001, 10.002, 10.003]
    assert raw["fields"]["state"] == [2, 2, 2, 2] and all(type(v) is int for v in raw["fields"]["seq"])
    assert type(raw["fields"]["t"][0]) is float and math.isnan(raw["fields"]["e"][1])
    b = P.decode_telemetry(P.encode_telemetry("r", block[:, :nf]))
    assert b.seq0 == 41 and "t_mono" not in P.decode(P.encode_telemetry("r", block[:, :nf]))
    cols = {f: block[:, i].tolist() for i, f in enumerate(P.TELEMETRY_FIELDS)}
    cols["t_mono"] = block[:, nf].tolist()
    assert P.encode_telemetry("r", cols) == P.encode_telemetry("r", block)
    with pytest.raises(ValueError, match="shape"):
        P.encode_telemetry("r", block[:, :3])
    assert P.decode(P.encode_telemetry("r", np.zeros((0, nf))))["n"] == 0
