"""A secured rig end to end (issue 10): certificates from ``hsa-host pki``, a real ``hsa-target``
with ``--security`` listening on ``tls/127.0.0.1``, hosts as separate processes. The operator runs
an experiment (its recording and every command event name it); the viewer gets status and telemetry
and its ``arm`` is refused by its own host (not_permitted, exit 4), and sent past that check it
gets no reply from the target's access control within its timeout; a plain host gets no link;
an operator cannot command in another operator's name (the identity is the request key's, which
only its certificate may query). Refusals at start: an unsecured target
reachable beyond this machine exits 2 in one line, unless ``--insecure`` (then a warning at start
and in status); those run in a private network namespace (``unshare -n``), whose only interface is
its own loopback, so nothing listens on this machine's network.

Never skipped: a security property that is not checked does not hold.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hsa_rig.host import pki
from hsa_rig.host.client import CommandRefused, NoReply, RigClient
from hsa_rig.host.launch import TargetProcess, free_port
from hsa_rig.host.record import read_recording
from hsa_rig.protocol import keys, security
from hsa_rig.protocol.codec import decode
from hsa_rig.protocol.messages import make_request
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
RIG = "secrig"
TIMEOUT = 2.0  # s: the hosts' --timeout
PY_START_S = 3.0  # s: an hsa-host process's own start and session setup on a loaded 2-core VM
NETNS = ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$@"', "sh"]  # then the command


@pytest.fixture(scope="module")
def sec(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("lab") / "sec"
    pki.init_ca(d)
    pki.issue(d, RIG, "target")
    pki.issue(d, "alice", "operator")
    pki.issue(d, "mallory", "operator")
    pki.issue(d, "vic", "viewer")
    return d


@pytest.fixture(scope="module")
def target(sec, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("target")
    tp = TargetProcess(["--security", str(sec), "--identity", RIG, "--rig-config", str(tolerant_rig(tmp)),
                        "--gains", "bench"], rig=RIG, log_path=tmp / "target.log", proto="tls")
    with tp:
        yield tp
        assert tp.stop() == 0, tp.log()


def host(target, sec, identity: str | None, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    who = ["--security", str(sec), "--identity", identity] if identity else []
    cmd = [str(BIN / "hsa-host"), *who, "--connect", target.endpoint, "--rig", target.rig,
           "--timeout", f"{TIMEOUT:g}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def test_target_is_secured(target) -> None:
    assert target.endpoint.startswith("tls/127.0.0.1:")
    assert f"secured as {RIG}" in target.log()


def test_viewer_watches_and_its_arm_is_refused_by_its_host_and_dropped_by_the_target(target, sec,
                                                                                      tmp_path) -> None:
    r = host(target, sec, "vic", "status", "--json")
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    assert st["state"] == "IDLE" and st["security"] == {"tls": True, "identity": RIG, "warning": None}
    assert f"secured: mutual TLS as {RIG}" in host(target, sec, "vic", "status").stdout
    rec = host(target, sec, "vic", "record", str(tmp_path / "vic.mcap"), "--duration", "0.3", "--json")
    assert rec.returncode == 0, rec.stderr
    assert json.loads(rec.stdout)["samples"] >= 250  # telemetry reaches a viewer
    # the host knows the role from the roles file: refused there, one line, exit 4
    for verb in ("arm", "estop"):
        r = host(target, sec, "vic", verb)
        assert r.returncode == 4, (r.returncode, r.stderr)
        assert r.stderr.count("\n") == 1 and "not_permitted: vic is a viewer" in r.stderr, r.stderr
    # sent all the same (past the host's check), the target's access control drops it: no reply
    with RigClient(target.endpoint, RIG, security=sec, identity="vic", timeout=TIMEOUT) as c:
        t0 = time.monotonic()
        with pytest.raises(NoReply, match=security.no_reply_message("vic")):
            c._query("arm", make_request("arm"), None)
        assert time.monotonic() - t0 < TIMEOUT + PY_START_S  # within its timeout, no hang
    st = json.loads(host(target, sec, "vic", "status", "--json").stdout)
    assert st["state"] == "IDLE" and st["operators"] == 0  # nothing moved, no viewer token counted


def test_host_without_certificate_gets_no_link(target, sec) -> None:
    r = host(target, sec, None, "status")  # refused by the host itself: no certificate, no try
    assert r.returncode == 2 and "a tls/ endpoint needs --security DIR --identity NAME" in r.stderr, r.stderr
    plain = target.endpoint.replace("tls/", "tcp/")
    r = subprocess.run([str(BIN / "hsa-host"), "--connect", plain, "--rig", RIG, "--timeout", "1", "status"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 3, r.stderr


def test_operator_runs_and_is_named(target, sec, tmp_path) -> None:
    out = tmp_path / "alice.mcap"
    r = host(target, sec, "alice", "run", "--controller", "astsmc", "--trajectory", "step-10mm",
             "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["end"] == "state"
    rec = read_recording(out)
    assert rec.run["recorded_by"] == "alice" and rec.run["secured"] is True
    commands = [e for e in rec.events if e["kind"] == "command"]
    assert {e["verb"] for e in commands} >= {"arm", "start"}  # the disarm comes after the file
    for e in commands:
        assert e["identity"] == "alice" and e["verified"] is True, e
        assert "(by alice)" in e["text"]
    seq = rec.data["seq"]
    assert rec.lost == 0 and (seq[1:] - seq[:-1] == 1).all()


def _command_events(c: RigClient) -> tuple[queue.Queue, object]:
    got: queue.Queue = queue.Queue()
    return got, c.subscribe_events(lambda e: got.put(e) if e["kind"] == "command" else None)


def test_an_operator_cannot_command_in_anothers_name(target, sec) -> None:
    """mallory (a second operator certificate) names alice while alice holds control: in the
    attachment her command is refused (``bad_value``: the key names mallory) and the event names
    mallory; sent as herself it is ``not_in_control``; on alice's key (``cmd/gains/alice``) or on a
    key that names nobody the access control drops it unseen (zenoh ends the query with no reply);
    an estop on a key that names nobody is taken, attributed to nobody."""
    gains = make_request("gains", gains={"kp": 1.0})
    with RigClient(target.endpoint, rig=RIG, security=sec, identity="alice", timeout=TIMEOUT) as alice, \
            RigClient(target.endpoint, rig=RIG, security=sec, identity="mallory", timeout=TIMEOUT) as mallory:
        assert mallory.identity == "mallory" and mallory.role == "operator"
        got, sub = _command_events(mallory)
        with sub:
            time.sleep(0.3)  # the subscription reaches the target
            assert alice.take_over()["control"] == "alice"
            e = got.get(timeout=TIMEOUT)
            assert (e["verb"], e["ok"], e["identity"], e["verified"]) == ("take_over", True, "alice", True)
            version = alice.status()["gains_version"]
            replies = list(mallory.session.get(keys.cmd(RIG, "gains", "mallory"), payload=gains,
                                               attachment=b"alice", timeout=TIMEOUT))
            assert [r.ok for r in replies] == [None], replies
            err = decode(replies[0].err.payload.to_bytes())
            assert err["error"] == "bad_value"
            assert "'alice'" in err["message"] and "'mallory'" in err["message"]
            with pytest.raises(CommandRefused) as refused:
                mallory.set_gains({"kp": 1.0})
            assert refused.value.code == "not_in_control" and "alice holds control" in str(refused.value)
            events = [got.get(timeout=TIMEOUT), got.get(timeout=TIMEOUT)]
            assert [(e["verb"], e["ok"], e.get("error"), e["identity"], e["verified"]) for e in events] == [
                ("gains", False, "bad_value", "mallory", True),
                ("gains", False, "not_in_control", "mallory", True)]
            for key in (keys.cmd(RIG, "gains", "alice"), keys.cmd(RIG, "gains"), keys.cmd(RIG, "take_over")):
                t0 = time.monotonic()
                replies = list(mallory.session.get(key, payload=gains, attachment=b"alice", timeout=1.0))
                # denied at the target's access control: the query never reaches the queryable and
                # zenoh ends it with no reply at all, at once (measured: < 2 ms), not at its timeout
                assert replies == [], key
                assert time.monotonic() - t0 < 0.9, key
            raw = list(mallory.session.get(keys.cmd(RIG, "estop"), payload=make_request("estop"),
                                           attachment=b"alice", timeout=TIMEOUT))
            assert [r.ok is not None for r in raw] == [True]  # an estop: never refused for its key form
            e = got.get(timeout=TIMEOUT)
            assert (e["verb"], e["ok"], e["identity"], e["verified"]) == ("estop", True, None, False)
            assert got.empty()  # the denied ones never reached the target
        st = alice.status()
        assert st["control"] == "alice" and st["gains_version"] == version and st["state"] == "FAULT"
        assert alice.request("reset")["state"] == "IDLE"
        name, value = next(iter(st["gains"].items()))
        assert alice.set_gains({name: value})["gains_version"] == version + 1  # alice's own: taken


# --- refusals at start ---------------------------------------------------------------------------


def _netns_run(argv: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*NETNS, *argv], capture_output=True, text=True, timeout=timeout)


def test_refusals_at_start_are_one_line_exit_2(sec, tmp_path) -> None:
    tgt, rtr, p = str(BIN / "hsa-target"), str(BIN / "hsa-router"), free_port()
    cases = {
        "wide": ([tgt, "--listen", f"tcp/0.0.0.0:{p}"], "--security DIR"),
        "wide-router": ([rtr, "--listen", f"tcp/0.0.0.0:{p}"], "--insecure"),
        "wide-connect": ([tgt, "--listen", f"tcp/127.0.0.1:{p}", "--connect", "tcp/10.1.2.3:7447"],
                         "--connect tcp/10.1.2.3:7447"),
        "plain-secured": ([tgt, "--security", str(sec), "--identity", RIG, "--rig", RIG, "--listen",
                           f"tcp/127.0.0.1:{p}"], "tls/HOST:PORT"),
        "not-a-target": ([tgt, "--security", str(sec), "--identity", "alice", "--rig", RIG, "--listen",
                          f"tls/127.0.0.1:{p}"], "needs a target identity"),
        "other-rig": ([tgt, "--security", str(sec), "--identity", RIG, "--rig", "rig9", "--listen",
                       f"tls/127.0.0.1:{p}"], "not --rig rig9"),
        "viewer-host": ([str(BIN / "hsa-host"), "--security", str(sec), "--identity", "vic", "--connect",
                         f"tcp/127.0.0.1:{p}", "status"], "tls/HOST:PORT"),
    }
    procs = {k: subprocess.Popen([*NETNS, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, (argv, _) in cases.items()}
    for k, proc in procs.items():
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, f"{k}: exit {proc.returncode}\n{err}"
        assert err.count("\n") == 1 and cases[k][1] in err, f"{k}: {err!r}"


def test_insecure_warns_at_start_and_in_status(tmp_path) -> None:
    """--insecure on tcp/0.0.0.0 inside a private network namespace: a WARNING at start, the
    warning in status (asked from inside the same namespace)."""
    p = free_port()
    tp = TargetProcess(["--listen", f"tcp/0.0.0.0:{p}", "--insecure"], rig="wide", port=p,
                       log_path=tmp_path / "target.log", prefix=NETNS)
    with tp:
        assert "WARNING" in tp.log() and f"INSECURE: tcp/0.0.0.0:{p}" in tp.log()
        r = subprocess.run(["nsenter", f"--net=/proc/{tp.proc.pid}/ns/net", str(BIN / "hsa-host"),
                            "--connect", f"tcp/127.0.0.1:{p}", "--rig", "wide", "status", "--json"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        st = json.loads(r.stdout)["security"]
        assert st["tls"] is False and f"tcp/0.0.0.0:{p}" in st["warning"]
        r = subprocess.run(["nsenter", f"--net=/proc/{tp.proc.pid}/ns/net", str(BIN / "hsa-host"),
                            "--connect", f"tcp/127.0.0.1:{p}", "--rig", "wide", "status"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and f"WARNING INSECURE: tcp/0.0.0.0:{p}" in r.stdout, r.stdout
        assert tp.stop() == 0


def test_a_taken_rig_id_is_refused_through_a_secured_router(tmp_path) -> None:
    """Behind a secured router a second target certificate for a rig id already served is refused
    at start (exit 2): the access control lets a target ask for its own rig's alive token
    (protocol/security.py target-alive-ask) and the check asks the router as a client."""
    from test_lab_router import RouterProcess  # tests/integration/test_lab_router.py

    d = tmp_path / "sec"
    pki.init_ca(d)
    pki.issue(d, "hub", "router", sans=["IP:127.0.0.1"])
    pki.issue(d, "rigA", "target")
    pki.issue(d, "rigA2", "target", rig="rigA")
    router = RouterProcess(tmp_path / "router.log", ("--security", str(d), "--identity", "hub"), proto="tls")
    first = TargetProcess(["--security", str(d), "--identity", "rigA", "--connect", router.endpoint],
                          rig="rigA", log_path=tmp_path / "first.log", proto="tls")
    try:
        first.start()
        listen = f"tls/127.0.0.1:{free_port()}"
        r = subprocess.run([str(BIN / "hsa-target"), "--rig", "rigA", "--listen", listen,
                            "--connect", router.endpoint, "--security", str(d), "--identity", "rigA2"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "another target already serves this rig id" in r.stderr, r.stderr
    finally:
        first.kill()
        router.stop()
