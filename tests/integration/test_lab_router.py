"""A lab network through one router (issue 10): a real ``hsa-router`` process, three real
``hsa-target`` processes (sim backend) connected to it and hosts as separate processes, all on
127.0.0.1. ``hsa-host rigs`` lists the three within a second and notices one that stops (a hung
target: its link lease), and two hosts run experiments on two rigs at once without interference."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import TargetProcess, free_port
from hsa_rig.host.record import read_recording
from hsa_rig.host.rigs import LIST_S, list_rigs
from hsa_rig.protocol.session import LEASE_MS
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
PY_SLACK_S = 0.2  # Python's own work around the listing's bounded zenoh queries, on a loaded 2-core VM


class RouterProcess:
    """One ``hsa-router`` child on a free loopback port; waits for its ready line."""

    def __init__(self, log: Path, args: tuple[str, ...] = (), proto: str = "tcp") -> None:
        self.endpoint = f"{proto}/127.0.0.1:{free_port()}"
        self.log_path = log
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([str(BIN / "hsa-router"), "--listen", self.endpoint, *args],
                                     stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + 20.0
        while "hsa-router ready" not in log.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise AssertionError(f"hsa-router did not come up:\n{log.read_text(errors='replace')}")
            time.sleep(0.05)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """The router and three targets connected to it (each also listens on its own loopback port)."""
    tmp = tmp_path_factory.mktemp("lab")
    router = RouterProcess(tmp / "router.log")
    rig = str(tolerant_rig(tmp))
    targets = [TargetProcess(["--connect", router.endpoint, "--rig-config", rig, "--gains", "bench"],
                             rig=f"lab{i}", log_path=tmp / f"target{i}.log") for i in range(3)]
    try:
        for t in targets:  # all three start at once
            t.launch()
        for t in targets:
            t.wait_ready()
        yield router, targets
    finally:
        for t in targets:
            t.kill()
        assert router.stop() == 0, router.log_path.read_text()


def host(router, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "hsa-host"), "--connect", router.endpoint, "--timeout", "3", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_router_help_and_version() -> None:
    r = subprocess.run([str(BIN / "hsa-router"), "--help"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "--security" in r.stdout and "exit status" in r.stdout
    r = subprocess.run([str(BIN / "hsa-router"), "--version"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and r.stdout.startswith("hsa-router ")


def test_a_taken_rig_id_is_refused_through_the_router(lab) -> None:
    """A target that connects to the router with a rig id another target behind it serves is refused
    (exit 2, one line) before it serves anything: the router holds the other's alive token, and the
    check asks it as a client (target/daemon.py duplicate_refusal)."""
    from hsa_rig.host.launch import target_command

    router, targets = lab
    listen = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run([*target_command(), "--rig", targets[0].rig, "--listen", listen,
                        "--connect", router.endpoint], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "another target already serves this rig id" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and "ready" not in r.stdout


def test_rigs_counts_two_targets_under_one_rig_id(tmp_path) -> None:
    """Two targets that came up apart under one rig id, joined later by a router that connects to
    both: ``rigs`` says 2 targets answer for it (exit 4), as a command through the router would."""
    twins = [TargetProcess([], rig="twin", log_path=tmp_path / f"twin{i}.log") for i in range(2)]
    router = None
    try:
        for t in twins:  # each alone: no peer to see the other's token
            t.start()
        router = RouterProcess(tmp_path / "router.log", ("--connect", twins[0].endpoint,
                                                          "--connect", twins[1].endpoint))
        deadline = time.monotonic() + 10
        while True:
            r = host(router, "rigs", "--json")
            rows = json.loads(r.stdout) if r.stdout else []
            if [row.get("targets") for row in rows] == [2] or time.monotonic() > deadline:
                break
            time.sleep(0.2)  # the router's links to both come up
        assert r.returncode == 4, (r.returncode, r.stdout, r.stderr)
        (row,) = rows
        assert row["rig"] == "twin" and row["targets"] == 2 and "2 targets answer" in row["error"]
        r = host(router, "--rig", "twin", "controller", "set", "pid")
        assert r.returncode == 4 and "2 targets answer for rig 'twin'" in r.stderr, r.stderr
    finally:
        for t in twins:
            t.kill()
        if router is not None:
            router.stop()


def test_rigs_lists_all_three_then_notices_one_stop(lab) -> None:
    router, targets = lab
    r = host(router, "rigs", "--json")
    assert r.returncode == 0, r.stderr
    rows = {row["rig"]: row for row in json.loads(r.stdout)}
    assert set(rows) == {"lab0", "lab1", "lab2"}
    for row in rows.values():
        assert row["state"] == "IDLE" and row["controller"] == "astsmc" and row["fault"] is None
        assert row["operators"] == 0 and row["error"] is None  # `rigs` holds no operator token
    human = host(router, "rigs")
    assert human.returncode == 0 and all(f"lab{i}" in human.stdout for i in range(3))
    assert human.stdout.splitlines()[0].split() == ["RIG", "STATE", "CONTROLLER", "FAULT", "OPERATORS",
                                                    "CONTROL", "LINK"]
    assert human.stdout.splitlines()[1].split() == ["lab0", "IDLE", "astsmc", "-", "0", "-", "tcp"]

    with RigClient(router.endpoint, operator=False, timeout=3.0) as c:
        assert c.mode == "client"  # found the router: relays for clients, not between peers
        t0 = time.monotonic()
        assert [row["rig"] for row in list_rigs(c.session)] == ["lab0", "lab1", "lab2"]
        assert time.monotonic() - t0 < LIST_S + PY_SLACK_S

        hung = targets[2]
        hung.proc.send_signal(signal.SIGSTOP)  # hung, not dead: its TCP link stays open
        stopped = time.monotonic()
        try:
            while True:
                seen = [row["rig"] for row in list_rigs(c.session)]
                if seen == ["lab0", "lab1"]:
                    break
                assert seen == ["lab0", "lab1", "lab2"], seen
                # its token goes with its link when the lease runs out; the listing in progress then
                # may still have seen it
                assert time.monotonic() - stopped < LEASE_MS / 1000 + LIST_S + PY_SLACK_S, "still listed"
        finally:
            hung.kill()  # SIGKILL ends a stopped process too
        noticed = time.monotonic() - stopped
        assert noticed < LEASE_MS / 1000 + LIST_S + PY_SLACK_S


def test_two_hosts_two_rigs_at_once(lab, tmp_path) -> None:
    """Two hsa-host processes ("two PCs") run an experiment each, on lab0 and lab1, at once through
    the router: both complete, each recording holds its own rig only and its seq is contiguous."""
    router, _ = lab
    cmds = {rig: [str(BIN / "hsa-host"), "--connect", router.endpoint, "--timeout", "3", "--rig", rig,
                  "--identity", f"pc-{rig}", "run", "--controller", "astsmc", "--trajectory", "step-10mm",
                  "--out", str(tmp_path / f"{rig}.mcap"), "--json"]
            for rig in ("lab0", "lab1")}
    procs = {rig: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for rig, cmd in cmds.items()}
    out = {rig: p.communicate(timeout=90) for rig, p in procs.items()}
    for rig, p in procs.items():
        assert p.returncode == 0, f"{rig}: exit {p.returncode}\n{out[rig][1]}"
    for rig in ("lab0", "lab1"):
        row = json.loads(out[rig][0])
        assert row["rig_id"] == rig and row["end"] == "state" and row["lost"] == 0
        rec = read_recording(tmp_path / f"{rig}.mcap")
        seq = rec.data["seq"]
        assert rec.samples > 400 and rec.lost == 0 and not rec.gaps
        assert (seq[1:] - seq[:-1] == 1).all(), f"{rig}: seq not contiguous"
        assert rec.run["rig_id"] == rig and rec.run["recorded_by"] == f"pc-{rig}"
        assert rec.run["secured"] is False
        assert {s["rig"] for s in rec.status} == {rig}  # nothing of the other rig
        by = {e["verb"]: e.get("identity") for e in rec.events if e["kind"] == "command"}
        assert by.get("arm") == f"pc-{rig}" and by.get("start") == f"pc-{rig}"
