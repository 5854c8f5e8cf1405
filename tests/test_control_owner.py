"""target/control_owner.py: one operator identity holds control (issue 9, point 4), no zenoh."""

from __future__ import annotations

import contextlib
import threading

import pytest
from hsa_rig.protocol.errors import ProtocolError
from hsa_rig.protocol.security import operator_host_id
from hsa_rig.target.control_owner import UNNAMED, ControlOwner, claim_of, is_guarded

A1, A2 = operator_host_id("alice", "1-aa"), operator_host_id("alice", "2-bb")
B1 = operator_host_id("bob", "3-cc")


def owner(*hosts: str, **kw) -> ControlOwner:
    c = ControlOwner(**kw)
    for h in hosts:
        c.joined(h)
    return c


def test_the_identity_that_arms_holds_control_and_others_are_refused_naming_it():
    c = owner(A1, B1)
    assert c.authorize("arm", "alice") == (True, None) and c.holder == "alice"
    for verb in ("start", "stop", "disarm", "trajectory", "jog", "reset", "controller"):
        with pytest.raises(ProtocolError) as ei:
            c.authorize(verb, "bob")
        assert ei.value.code == "not_in_control" and "alice holds control" in ei.value.message
        assert "bob" in ei.value.message and "--take-over" in ei.value.message
    with pytest.raises(ProtocolError):
        c.authorize("gains", "bob", has_args=True)
    for verb in ("status", "config", "estop"):  # watching and estop are open to every identity
        assert c.authorize(verb, "bob") == (False, None)
    assert c.authorize("gains", "bob", has_args=False) == (False, None)  # reading gains
    assert c.authorize("stop", "alice") == (False, "alice")
    assert c.holder == "alice"


def test_control_lives_while_any_session_of_the_holder_does():
    c = owner(A1, A2, B1)
    c.authorize("arm", "alice")
    assert c.left(A1) is None and c.holder == "alice"  # alice's monitor (A2) still holds it
    loss = c.left(A2)
    assert loss is not None and loss.identity == "alice" and loss.others == {"bob": 1}
    assert "alice" in loss.detail() and "bob (1)" in loss.detail()
    assert c.holder is None  # released: bob may arm now
    assert c.authorize("arm", "bob") == (True, None)
    assert c.left(B1) is not None and c.count() == 0


def test_another_identity_leaving_changes_nothing():
    c = owner(A1, B1)
    c.authorize("arm", "alice")
    assert c.left(B1) is None and c.holder == "alice"
    assert c.left("never-joined") is None


def test_take_over_is_explicit_and_returns_the_previous_holder():
    c = owner(A1, B1)
    c.authorize("arm", "alice")
    assert c.take_over("bob") == "alice" and c.holder == "bob"
    with pytest.raises(ProtocolError) as ei:
        c.authorize("stop", "alice")
    assert ei.value.code == "not_in_control" and "bob holds control" in ei.value.message
    assert c.left(A1) is None  # alice no longer holds control: her leaving trips nothing
    with pytest.raises(ProtocolError) as ei:
        c.take_over("carol")  # no session of carol: control would be lost at once
    assert ei.value.code == "bad_state" and "carol" in ei.value.message and c.holder == "bob"
    with pytest.raises(ProtocolError) as ei:
        c.take_over(UNNAMED)
    assert ei.value.code == "bad_value"


def test_arm_needs_a_session_of_the_sender_unless_the_check_is_off():
    c = owner(B1)
    with pytest.raises(ProtocolError) as ei:
        c.authorize("arm", "alice")
    assert ei.value.code == "bad_state" and "alice holds no operator session" in ei.value.message
    assert c.holder is None
    with pytest.raises(ProtocolError) as ei:
        owner().authorize("jog", "alice")
    assert "no operator present" in ei.value.message
    bench = owner(require_session=False)
    assert bench.authorize("arm", UNNAMED) == (True, None) and bench.holder == UNNAMED


def test_arm_jog_and_start_need_an_operator_present_unless_the_check_is_off():
    """The one presence rule target/comms.py relies on: ``start`` acquires nothing, yet is refused
    while no operator session is present, naming the rig's token key."""
    c = owner(A1, rig="rig7")
    c.authorize("arm", "alice")
    assert c.authorize("start", "alice") == (False, "alice")
    c.left(A1)  # control released with alice's last session
    for verb in ("arm", "jog", "start"):
        with pytest.raises(ProtocolError) as ei:
            c.authorize(verb, "alice")
        assert ei.value.code == "bad_state" and ei.value.message.startswith(f"{verb}: no operator present")
        assert "hsa/rig7/operator/<id>" in ei.value.message and c.holder is None
    assert c.authorize("stop", "alice") == (False, None)  # the other verbs do not ask for one
    assert owner(require_session=False).authorize("start", UNNAMED) == (False, None)


def test_undo_gives_control_back_after_a_failed_command():
    c = owner(A1)
    acquired, prev = c.authorize("arm", "alice")
    c.undo("alice", prev)
    assert acquired and c.holder is None


def test_unnamed_tokens_and_requests_are_one_identity():
    c = owner("bare-1", "bare-2")
    assert c.present() == {UNNAMED: ["bare-1", "bare-2"]}
    assert c.identity(None) == UNNAMED
    c.authorize("arm", UNNAMED)
    assert c.left("bare-1") is None and c.left("bare-2").identity == UNNAMED


def test_claims():
    assert claim_of(None) is None and claim_of(b"") is None
    assert claim_of(b"alice-at-pc") == "alice-at-pc"
    for bad in (b"al_ice", b"a@b", b"\xff", b"x" * 65, b"-a"):
        with pytest.raises(ProtocolError) as ei:
            claim_of(bad)
        assert ei.value.code == "bad_value" and "attachment" in ei.value.message
    assert owner(A1).identity("mallory") == "mallory"  # unsecured: what the host says
    assert is_guarded("arm") and not is_guarded("estop") and not is_guarded("gains", has_args=False)


def test_a_holder_without_sessions_never_remains_after_races():
    """Arms by alice race with alice's only session coming and going (a host dying while its arm
    is decided): whenever her session is gone, she does not hold control (else her loss could
    never trip operator_lost). 50 rounds of a churning thread against arms and take-overs."""
    for _ in range(50):
        c = owner(B1)
        stop = threading.Event()

        def churn(c: ControlOwner = c, stop: threading.Event = stop) -> None:
            while not stop.is_set():
                c.joined(A1)
                c.left(A1)

        th = threading.Thread(target=churn)
        th.start()
        try:
            for _ in range(200):
                for who in ("alice", "bob"):
                    with contextlib.suppress(ProtocolError):
                        c.authorize("arm", who)
                if c.holder == "bob":
                    c.undo("bob", None)
        finally:
            stop.set()
            th.join()
        assert "alice" not in c.present() and c.holder != "alice", c.holder
