"""``hsa-host foxglove`` as a process between a real hsa-target and a real WebSocket client (the
``websockets`` package) speaking the Foxglove protocol: channels and schemas advertised as in the
recordings, telemetry decoded from binary Message Data frames with contiguous seq and the target's
clock as log time, status and events through, exit codes; and the shipped layout against the schemas.

Message Data (server -> client, binary): opcode 0x01, subscription id u32 LE, log time u64 LE ns,
payload (here a JSON message)."""

from __future__ import annotations

import json
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import free_port  # tests/conftest.py
from hsa_rig.host.client import RigClient
from hsa_rig.host.foxglove_bridge import layout_path
from hsa_rig.host.record import channels, event_schema, status_schema, telemetry_schema
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]
REPO = Path(__file__).resolve().parents[2]
SUBPROTOCOL = "foxglove.sdk.v1"
READY = re.compile(r"^foxglove: serving rig '([^']+)' \(([^)]+)\) on (ws://127\.0\.0\.1:(\d+))$")


class BridgeProc:
    """``hsa-host foxglove`` on a free port; its stdout read by a thread (lines kept)."""

    def __init__(self, target, *extra: str) -> None:
        self.cmd = [*HOST, "--timeout", "5", "foxglove", "--connect", target.endpoint, "--rig", target.rig,
                    "--port", "0", *extra]
        self.started_wall = time.time()
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     stdin=subprocess.DEVNULL)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_ready(self, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines:
                m = READY.match(line)
                if m:
                    return m.group(3)
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.proc.kill()
        raise AssertionError(f"bridge not ready: exit {self.proc.poll()}, stdout {self.lines}, "
                             f"stderr {self.proc.stderr.read()}")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self._reader.join(5)
        return self.proc.returncode, self.proc.stderr.read()


@pytest.fixture(scope="module")
def target(start_target_module):
    return start_target_module()


@pytest.fixture
def bridge(target):
    b = BridgeProc(target)
    yield b
    if b.proc.poll() is None:
        b.proc.kill()
        b.proc.wait(5)


_TYPES = {"integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
          "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
          "string": lambda v: isinstance(v, str), "object": lambda v: isinstance(v, dict)}


def _json_type_ok(value, schema: dict) -> bool:
    return _TYPES[schema["type"]](value)


def _conforms(msg: dict, schema: dict) -> list[str]:
    """What of ``msg`` breaks ``schema`` (the subset of jsonschema the recordings' schemas use)."""
    bad = [f"missing {k}" for k in schema.get("required", []) if k not in msg]
    props = schema["properties"]
    for k, v in msg.items():
        if k in props and not _json_type_ok(v, props[k]):
            bad.append(f"{k}={v!r} is not {props[k]['type']}")
    return bad


def test_live_channels_schemas_and_contiguous_telemetry(target, bridge):
    t0 = time.monotonic()
    url = bridge.wait_ready()
    t_ready = time.monotonic() - t0
    with RigClient(target.endpoint, rig=target.rig, timeout=5, operator=False) as rig:
        st0 = rig.status()  # after the bridge took its anchor from its own status request
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo" and target.rig in info["name"]
        # advertised channels: the recording's topics, JSON messages, the recording's jsonschemas
        chans: dict[str, dict] = {}
        deadline = time.monotonic() + 10
        while len(chans) < 3 and time.monotonic() < deadline:
            m = ws.recv(timeout=10)
            if isinstance(m, str) and json.loads(m)["op"] == "advertise":
                chans.update({c["topic"]: c for c in json.loads(m)["channels"]})
        want = {topic: schema for _, topic, schema in channels(target.rig)}
        assert set(chans) == set(want) == {f"/hsa/{target.rig}/{k}"
                                           for k in ("telemetry", "status", "events")}
        for topic, c in chans.items():
            assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema", c
            assert json.loads(c["schema"]) == want[topic] and c["schemaName"] == want[topic]["title"]
        tel_topic, st_topic, ev_topic = (f"/hsa/{target.rig}/{k}" for k in ("telemetry", "status", "events"))
        assert json.loads(chans[tel_topic]["schema"]) == telemetry_schema()
        assert json.loads(chans[st_topic]["schema"]) == status_schema()
        assert json.loads(chans[ev_topic]["schema"]) == event_schema()
        for name in ("y", "p_L", "alpha", "lateness_us"):  # per-field description with its unit
            assert re.search(r"\[[^]]+\]$", telemetry_schema()["properties"][name]["description"]), name

        subs = {1: tel_topic, 2: st_topic, 3: ev_topic}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": chans[topic]["id"]} for sid, topic in subs.items()]}))
        got: dict[str, list[tuple[int, dict]]] = {t: [] for t in subs.values()}
        with RigClient(target.endpoint, rig=target.rig, timeout=5) as rig:
            evented = False
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                m = ws.recv(timeout=5)
                if isinstance(m, str):
                    continue  # status / advertise updates
                op, sid, log_ns = struct.unpack_from("<BIQ", m)
                assert op == 0x01 and sid in subs, (op, sid)
                got[subs[sid]].append((log_ns, json.loads(m[13:])))
                if len(got[tel_topic]) >= 300 and not evented:
                    rig.estop("foxglove test")  # events: a fault, then the reset
                    rig.wait_state("FAULT", fault_ok=True)
                    rig.reset()
                    evented = True
                if len(got[tel_topic]) >= 2000 and got[st_topic] and len(got[ev_topic]) >= 2:
                    break
    tel = got[tel_topic]
    assert len(tel) >= 2000, {k: len(v) for k, v in got.items()}
    seqs = [msg["seq"] for _, msg in tel]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "telemetry seq not contiguous"
    for _, msg in tel[:50] + tel[-50:]:
        assert not _conforms(msg, telemetry_schema()), _conforms(msg, telemetry_schema())
        assert set(msg) <= set(TELEMETRY_FIELDS)
    # log time = the target's clock: wall0 + t in integer ns, one anchor for every sample, taken
    # from a status as wall - t. A missed deadline is skipped (target/loop.py: t falls behind wall by
    # a period), so wall - t - missed * dt is the target's start time, and the anchor lies between it
    # and it plus the periods missed until st0.
    offsets = {log_ns - round(msg["t"] * 1e9) for log_ns, msg in tel}
    assert len(offsets) == 1, f"{len(offsets)} different wall0 anchors"
    wall0 = offsets.pop() / 1e9
    dt = 1.0 / st0["loop"]["rate_hz"]
    start = st0["wall"] - st0["t"] - st0["loop"]["missed"] * dt
    assert start - 0.05 <= wall0 <= start + st0["loop"]["missed"] * dt + 0.05, (wall0, start, st0["loop"])
    # unix time: the samples are from after the bridge started (less the periods missed since the
    # anchor), none from the future
    missed = max(m["loop"]["missed"] for _, m in got[st_topic]) * dt
    assert bridge.started_wall - missed - 0.05 <= tel[0][0] / 1e9 <= tel[-1][0] / 1e9 <= time.time() + 0.05
    # status and events: as the target published them, stamped by their t on the same clock
    for topic, schema in ((st_topic, status_schema()), (ev_topic, event_schema())):
        for log_ns, msg in got[topic]:
            assert not _conforms(msg, schema), (topic, _conforms(msg, schema))
            assert log_ns == round(wall0 * 1e9) + round(msg["t"] * 1e9), (topic, msg)
    kinds = [msg["kind"] for _, msg in got[ev_topic]]
    assert "fault" in kinds, kinds
    rc, err = bridge.stop(signal.SIGINT)
    assert rc == 0, err
    assert any(line.startswith("foxglove: stopped; ") for line in bridge.lines), bridge.lines
    assert "Traceback" not in err
    print(f"bridge ready after {t_ready:.2f} s; {len(tel)} telemetry messages, {len(got[st_topic])} status, "
          f"{len(got[ev_topic])} events")


def test_client_offering_only_the_old_subprotocol_is_refused(bridge):
    """What the SDK's server speaks: a client offering only ``foxglove.websocket.v1`` gets no
    connection (so a client here must offer ``foxglove.sdk.v1``)."""
    url = bridge.wait_ready()
    with pytest.raises(InvalidStatus) as exc, connect(url, subprotocols=["foxglove.websocket.v1"],
                                                      open_timeout=10):
        pass
    assert exc.value.response.status_code == 400
    assert bridge.stop(signal.SIGTERM)[0] == 0


def test_port_in_use_exit_2_one_line(target):
    busy = BridgeProc(target)
    url = busy.wait_ready()
    port = url.rsplit(":", 1)[1]
    try:
        r = subprocess.run([*HOST, "--timeout", "5", "--connect", target.endpoint, "--rig", target.rig,
                            "foxglove", "--port", port], capture_output=True, text=True, timeout=60)
    finally:
        busy.stop()
    assert r.returncode == 2, r
    assert r.stderr.count("\n") == 1 and f"127.0.0.1:{port}" in r.stderr and "in use" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and ".rs" not in r.stderr


def test_unreachable_target_exit_3():
    port = free_port()
    r = subprocess.run([*HOST, "--timeout", "1", "foxglove", "--connect", f"tcp/127.0.0.1:{port}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and r.stderr.count("\n") == 1 and f"127.0.0.1:{port}" in r.stderr, r


def test_layout_plots_the_paper_signals_from_the_recordings_topics():
    """configs/foxglove/hsa-rig.json (shipped as package data): every path names a channel of the
    default rig and a property of its schema; the paper's plots are there."""
    path = layout_path()
    assert path == Path(path).resolve() and path.is_file()
    assert path.read_bytes() == (REPO / "configs" / "foxglove" / "hsa-rig.json").read_bytes()
    lay = json.loads(path.read_text())
    assert {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"} <= set(lay)
    schemas = {topic: schema for _, topic, schema in channels("rig1")}
    plotted: set[str] = set()

    def panels_in(node) -> set[str]:
        return {node} if isinstance(node, str) else panels_in(node["first"]) | panels_in(node["second"])

    assert panels_in(lay["layout"]) == set(lay["configById"])
    for pid, cfg in lay["configById"].items():
        paths = [p["value"] for p in cfg.get("paths", [])]
        paths += [cfg["topicPath"]] if "topicPath" in cfg else []
        assert paths, pid
        for value in paths:
            topic, _, field = value.partition(".")
            assert topic in schemas, (pid, value)
            if field:
                assert field in schemas[topic]["properties"], (pid, value)
                plotted.add(field)
    assert {"x_d", "y", "e", "u", "p_L", "x4_hat", "alpha", "lateness_us"} <= plotted
    pos = lay["configById"]["Plot!position"]["paths"]
    assert [p["value"].rsplit(".", 1)[1] for p in pos] == ["x_d", "y"]  # reference and measurement together


def _runs(msgs: list[tuple[int, dict]]) -> list[list[tuple[int, dict]]]:
    """``msgs`` split where seq is not the previous seq + 1."""
    runs: list[list[tuple[int, dict]]] = []
    for item in msgs:
        if runs and item[1]["seq"] == runs[-1][-1][1]["seq"] + 1:
            runs[-1].append(item)
        else:
            runs.append([item])
    return runs


def test_restarted_target_gets_its_own_clock_and_no_sample_the_old_one(tmp_path):
    """The target stopped and a new one started on the same endpoint: the bridge carries on; the
    new target's samples (its seq and t start again) are stamped wall0' + t with its own anchor,
    after the old target's last sample, one anchor per target."""
    from hsa_rig.host.launch import TargetProcess

    first = TargetProcess(log_path=tmp_path / "target-1.log").start(timeout=30)
    second = None
    try:
        br = BridgeProc(first)
        url = br.wait_ready()
        with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None) as ws:
            ws.recv(timeout=10)  # serverInfo
            adv = json.loads(ws.recv(timeout=10))
            tel = next(c["id"] for c in adv["channels"] if c["topic"] == f"/hsa/{first.rig}/telemetry")
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": tel}]}))

            def collect(until) -> list[tuple[int, dict]]:
                out: list[tuple[int, dict]] = []
                deadline = time.monotonic() + 40
                while time.monotonic() < deadline and not until(out):
                    try:
                        m = ws.recv(timeout=1)
                    except TimeoutError:
                        continue
                    if isinstance(m, bytes):
                        out.append((struct.unpack_from("<BIQ", m)[2], json.loads(m[13:])))
                return out

            before = collect(lambda out: len(out) >= 300)
            assert first.stop() == 0
            second = TargetProcess(rig=first.rig, port=first.port, log_path=tmp_path / "target-2.log")
            second.start(timeout=30)
            after = collect(lambda out: len(runs := _runs(before + out)) >= 2 and len(runs[-1]) >= 300)
            with RigClient(second.endpoint, rig=second.rig, timeout=5, operator=False) as rig:
                st = rig.status()
        rc, err = br.stop()
    finally:
        for tp in (first, second):
            if tp is not None:
                tp.stop()
    runs = _runs(before + after)  # the old target's samples, the new one's: two contiguous runs
    assert len(runs) == 2, [(r[0][1]["seq"], r[-1][1]["seq"]) for r in runs]
    old, new = runs
    assert len(old) >= 300 and len(new) >= 300
    anchors_old = {ns - round(m["t"] * 1e9) for ns, m in old}
    anchors_new = {ns - round(m["t"] * 1e9) for ns, m in new}
    assert len(anchors_old) == 1 and len(anchors_new) == 1, (len(anchors_old), len(anchors_new))
    assert new[0][0] > old[-1][0], "a new target's sample is stamped before the old one's last"
    assert abs(anchors_new.pop() / 1e9 - (st["wall"] - st["t"])) < 0.5
    assert rc == 0 and "re-anchored" in err, err
