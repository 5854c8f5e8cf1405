"""One operator in control (issue 9, point 4), with real processes: ``hsa-target``, ``hsa-host`` one-shot
commands and host scripts, each its own zenoh session.

- the identity that arms holds control; another identity's arm/stop is refused (exit 4,
  ``not_in_control``) naming the holder, its estop and status work;
- the holder's one-shot commands keep working beside its held session (the README's `monitor` in
  one terminal, commands in another);
- ``--take-over`` moves control, logged as an event naming both identities;
- the holder's host SIGKILLed while another identity stays: ``operator_lost``;
- a second target with a rig id already served refuses to start (one line, exit 2); a host that
  reaches two targets with one rig id refuses to command (exit 4) and sends nothing.
"""

from __future__ import annotations

import contextlib
import json
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hsa_rig.host.client import RigClient, RigConflict
from hsa_rig.host.launch import TargetProcess, free_port, target_command
from rigfiles import tolerant_rig  # tests/rigfiles.py
from running_host import start_running_host  # tests/running_host.py

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]
# as tests/integration/test_host_faults.py: a killed host's token goes with its TCP link at once
OPERATOR_LOST_BOUND_S = 0.5


def target(tmp: Path, **kw) -> TargetProcess:
    return TargetProcess(["--rig-config", str(tolerant_rig(tmp))], log_path=tmp / f"target-{free_port()}.log",
                         **kw)


def host(tp: TargetProcess, *args: str, operator: str | None = None) -> subprocess.CompletedProcess:
    who = ["--operator", operator] if operator else []
    return subprocess.run([*HOST, "--connect", tp.endpoint, "--rig", tp.rig, *who, *args],
                          capture_output=True, text=True, timeout=60)


def wait_for(pred, timeout: float = 5.0, poll: float = 0.02):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    return pred()


@contextlib.contextmanager
def alice_running_bob_watching(tp: TargetProcess) -> Iterator[tuple[subprocess.Popen, RigClient]]:
    """alice's host (tests/running_host.py) running a 30 s sine, so holding control, and bob's
    session beside it, once the target counts it; alice's host is killed at the end."""
    alice = start_running_host(tp.endpoint, tp.rig, 30.0, operator="alice")
    try:
        with RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator="bob") as bob:
            assert wait_for(lambda: bob.sessions_of_identity() >= 1), bob.status()
            yield alice, bob
    finally:
        alice.kill()
        alice.wait(10)


def test_the_non_holder_is_refused_naming_the_holder_and_may_estop(tmp_path):
    with target(tmp_path) as tp, alice_running_bob_watching(tp) as (_, bob):
        st = bob.status()
        assert st["control"] == "alice" and set(st["operator_identities"]) == {"alice", "bob"}
        assert st["state"] == "RUNNING"
        for verb in ("stop", "disarm", "arm"):
            r = host(tp, verb, *(["--lone"] if verb == "arm" else []), operator="bob")
            assert r.returncode == 4, (verb, r.stderr)
            assert "not_in_control" in r.stderr and "alice holds control" in r.stderr, r.stderr
            assert r.stderr.count("\n") == 1, r.stderr
        r = host(tp, "trajectory", "set", "exp-40mm-5hz", operator="bob")
        assert r.returncode == 4 and "alice holds control" in r.stderr, r.stderr
        r = host(tp, "gains", "set", "k1=10", operator="bob")
        assert r.returncode == 4 and "alice holds control" in r.stderr, r.stderr
        assert bob.status()["state"] == "RUNNING"  # nothing of bob's reached the rig
        r = host(tp, "status", "--json", operator="bob")  # watching is open to everyone
        assert r.returncode == 0 and json.loads(r.stdout)["control"] == "alice"
        r = host(tp, "estop", operator="bob")  # and so is the emergency stop
        assert r.returncode == 0, r.stderr
        st = bob.wait_state("FAULT", timeout=3.0, fault_ok=True)
        assert st["fault"] == "estop"


def test_the_holder_commands_from_one_shots_beside_its_monitor(tmp_path):
    """The README's two terminals: `hsa-host --operator alice monitor` in one, one-shot
    `hsa-host --operator alice ...` commands in another, each its own session; carol is refused;
    the monitor killed (alice's last session) while ARMED trips operator_lost."""
    with target(tmp_path) as tp, RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator=False) as obs:
        mon = subprocess.Popen([*HOST, "--connect", tp.endpoint, "--rig", tp.rig, "--operator", "alice",
                                "monitor", "--duration", "120", "--json"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        try:
            assert wait_for(lambda: "alice" in obs.status()["operator_identities"], timeout=20.0)
            # a run that outlasts the one-shot hosts' start-up (a 2 s preset ended before `stop` on a
            # loaded machine, each host process taking over a second to start)
            long = tmp_path / "long-sine.toml"
            long.write_text('type = "sine"\namplitude = "20 mm"\nfrequency = "1 Hz"\nduration = "120 s"\n'
                            'fade_in = "0.25 s"\n')
            for args in (("trajectory", "set", str(long)), ("arm",), ("start",), ("stop",)):
                r = host(tp, *args, operator="alice")
                assert r.returncode == 0, (args, r.stderr)
            st = obs.wait_state("ARMED", timeout=5.0)
            assert st["control"] == "alice"  # the one-shot sessions ended; the monitor's keeps control
            assert list(st["operator_identities"]) == ["alice"]
            r = host(tp, "disarm", operator="carol")
            assert r.returncode == 4 and "alice holds control" in r.stderr and "carol" in r.stderr, r.stderr
            assert obs.status()["state"] == "ARMED"
            mon.send_signal(signal.SIGKILL)
            st = obs.wait_state("FAULT", timeout=3.0, fault_ok=True)
            assert st["fault"] == "operator_lost" and "alice" in st["fault_detail"], st
        finally:
            mon.kill()
            mon.wait(10)


def test_take_over_is_logged_naming_both_identities(tmp_path):
    with target(tmp_path) as tp, alice_running_bob_watching(tp) as (alice, bob):
        events: queue.Queue = queue.Queue()
        sub = bob.subscribe_events(events.put)
        r = host(tp, "stop", "--take-over", operator="bob")
        assert r.returncode == 0, r.stderr
        assert "bob took control from alice" in r.stderr
        st = bob.wait_state("ARMED", timeout=5.0)
        assert st["control"] == "bob"
        seen = []
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            try:
                e = events.get(timeout=0.2)
            except queue.Empty:
                continue
            seen.append(e)
            if e.get("control") == "bob" and e.get("previous") == "alice":
                break
        sub.close()
        took = [e for e in seen if e.get("control") == "bob" and e.get("previous") == "alice"]
        assert took, seen
        assert "bob" in took[0]["text"] and "alice" in took[0]["text"]
        # bob holds control now: alice's host dying trips nothing, bob's session holds the rig
        alice.send_signal(signal.SIGKILL)
        alice.wait(10)
        wait_for(lambda: "alice" not in bob.status()["operator_identities"])
        time.sleep(0.3)
        st = bob.status()
        assert st["state"] == "ARMED" and st["fault"] is None and st["control"] == "bob"
        bob.disarm()


def test_an_arm_the_host_refuses_takes_no_control_with_it(tmp_path):
    """`arm --take-over` from a one-shot command with no other session of its identity open is
    refused by the host (exit 4) before the take-over is sent: the identity in control keeps it."""
    with target(tmp_path) as tp, RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator="alice") as alice:
        assert wait_for(lambda: alice.sessions_of_identity() >= 1), alice.status()
        alice.take_over()
        assert alice.status()["control"] == "alice"
        r = host(tp, "arm", "--take-over", operator="bob")
        assert r.returncode == 4 and "no other operator session of bob" in r.stderr, r.stderr
        assert "took control" not in r.stderr, r.stderr
        st = alice.status()
        assert st["control"] == "alice" and st["state"] == "IDLE", st


def test_the_holders_last_session_killed_trips_operator_lost_while_another_identity_stays(tmp_path):
    with target(tmp_path) as tp, alice_running_bob_watching(tp) as (alice, bob):
        assert bob.status()["state"] == "RUNNING"
        t_kill = time.monotonic()
        alice.send_signal(signal.SIGKILL)
        st = wait_for(lambda: (s := bob.status())["state"] == "FAULT" and s, timeout=5.0, poll=0.005)
        delay = time.monotonic() - t_kill
        assert st and st["fault"] == "operator_lost", st
        assert "alice" in st["fault_detail"] and "bob (1)" in st["fault_detail"], st["fault_detail"]
        assert st["control"] is None and list(st["operator_identities"]) == ["bob"]
        print(f"operator_lost {delay * 1e3:.0f} ms after SIGKILL of alice's host (bob present)")
        assert delay < OPERATOR_LOST_BOUND_S, f"operator_lost {delay:.3f} s after the kill"
        bob.reset()  # nobody holds control now: bob may reset and take the rig
        assert bob.status()["state"] == "IDLE"


def test_a_second_target_with_a_served_rig_id_refuses_to_start(tmp_path):
    with target(tmp_path) as first:
        t0 = time.monotonic()
        r = subprocess.run([*target_command(), "--listen", f"tcp/127.0.0.1:{free_port()}", "--rig", first.rig,
                            "--rig-config", str(tolerant_rig(tmp_path)), "--blackbox-dir", "",
                            "--zenoh-config", f'connect/endpoints=["{first.endpoint}"]'],
                           capture_output=True, text=True, timeout=60)
        print(f"second target refused after {time.monotonic() - t0:.2f} s")
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "another target already serves" in lines[0], lines
        assert first.rig in lines[0]
        assert "hsa-target ready" not in r.stdout
        with RigClient(first.endpoint, rig=first.rig, timeout=3.0, operator=False) as c:
            assert c.status()["state"] == "IDLE"  # the first serves on, untouched


def test_a_host_that_reaches_two_targets_for_one_rig_refuses_to_command(tmp_path):
    """The second target listens elsewhere and connects to nothing, so its start-up check cannot
    see the first (the way around the refusal); a host connected to both gets two answers."""
    with target(tmp_path) as a, target(tmp_path, rig=a.rig) as b:
        both = f'connect/endpoints=["{a.endpoint}", "{b.endpoint}"]'
        r = subprocess.run([*HOST, "--rig", a.rig, "--zenoh-config", both, "arm", "--lone"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 4, r.stderr
        assert "2 targets answer" in r.stderr and a.rig in r.stderr and r.stderr.count("\n") == 1, r.stderr
        with RigClient(a.endpoint, rig=a.rig, timeout=3.0, zenoh_config=[both], operator="alice") as c, \
                pytest.raises(RigConflict):
            c.set_trajectory("exp-40mm-5hz")
        for t in (a, b):  # nothing reached either
            with RigClient(t.endpoint, rig=t.rig, timeout=3.0, operator=False) as c:
                st = c.status()
                assert st["state"] == "IDLE" and st["trajectory"] is None, st
