"""host.client against a real hsa-target process over zenoh on loopback (free port, unique rig id):
a gain change mid-run lands at a cycle boundary; every malformed command gets an error reply while
the loop keeps running; a recording read back with mcap's reader."""

from __future__ import annotations

import json
import math
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hsa_rig.host.client import CommandRefused, RigClient, RigUnreachable
from hsa_rig.host.launch import TargetProcess, free_port
from hsa_rig.host.record import telemetry_schema
from hsa_rig.protocol import keys
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from hsa_rig.protocol.session import session_config
from mcap.reader import make_reader
from rigfiles import tolerant_rig  # tests/rigfiles.py

pytestmark = pytest.mark.integration

# A long, gentle reference so the rig stays RUNNING while we poke it (SI units, as a TOML table).
LONG_SINE = {"type": "sine", "amplitude": 0.01, "frequency": 1.0, "duration": 8.0, "fade_in": 0.25}




@pytest.fixture(scope="module")
def target(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("target")
    log = tmp / "target.log"
    with TargetProcess(["--rig-config", str(tolerant_rig(tmp))], log_path=log) as tp:
        yield tp
        rc = tp.stop()
    assert rc == 0, f"hsa-target exit status {rc} after SIGTERM (log {log})"


@pytest.fixture
def rig(target):
    with RigClient(target.endpoint, rig=target.rig, timeout=3.0) as c:
        st = c.status()
        if st["state"] == "FAULT":
            c.reset()
        elif st["state"] in ("ARMED", "RUNNING"):
            c.disarm()
        yield c
        st = c.status()
        if st["state"] in ("ARMED", "RUNNING"):
            c.disarm()


class Collector:
    """Every telemetry batch, kept in arrival order."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.batches = []

    def __call__(self, b) -> None:
        with self.lock:
            self.batches.append(b)

    def columns(self) -> dict[str, np.ndarray]:
        with self.lock:
            bs = list(self.batches)
        return {f: np.concatenate([np.asarray(b.fields[f]) for b in bs]) for f in TELEMETRY_FIELDS}

    def wait_seq(self, seq: int, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if self.batches and self.batches[-1].seq0 + self.batches[-1].n - 1 >= seq:
                    return
            time.sleep(0.01)
        raise AssertionError(f"telemetry did not reach seq {seq} within {timeout} s")


def start_long_run(c: RigClient, controller: str = "astsmc") -> None:
    c.set_controller(controller)
    c.set_trajectory(spec=LONG_SINE)
    c.arm()
    c.start()
    c.wait_state("RUNNING", timeout=3.0)


def test_unreachable_is_reported_with_endpoint_and_quickly():
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(RigUnreachable, match=f"127.0.0.1:{port}"):
        RigClient(f"tcp/127.0.0.1:{port}", rig="nobody", timeout=1.0)
    assert time.monotonic() - t0 < 3.0


def test_wrong_rig_id_gets_no_reply_within_timeout(target):
    with RigClient(target.endpoint, rig="no-such-rig", timeout=0.5) as c:
        t0 = time.monotonic()
        with pytest.raises(RigUnreachable, match="no-such-rig"):
            c.status()
        assert time.monotonic() - t0 < 2.5


def test_status_config_and_refusal(rig):
    st = rig.status()
    assert st["state"] == "IDLE" and st["rig"] == rig.rig
    assert st["operators"] >= 1
    cf = rig.config()
    assert cf["backend"] == "sim" and cf["rig_id"] == rig.rig
    with pytest.raises(CommandRefused) as ei:
        rig.start()  # IDLE: start is refused, nothing changes
    assert ei.value.code == "bad_state"
    assert rig.status()["state"] == "IDLE"
    with pytest.raises(CommandRefused) as ei:
        rig.set_trajectory("no-such-preset")
    assert ei.value.code in ("bad_value", "unknown_key")


def test_gain_change_mid_run_lands_at_a_cycle_boundary(rig):
    col = Collector()
    with rig.subscribe_telemetry(col):
        start_long_run(rig)
        before = rig.gains()
        seq_before = rig.status()["seq"]  # from here on, only our change may bump the version
        name = "k1" if "k1" in before["gains"] else sorted(before["gains"])[0]
        new_val = before["gains"][name] * 1.1
        time.sleep(0.3)
        r = rig.set_gains({name: new_val})
        assert r["gains"][name] == pytest.approx(new_val)
        assert r["gains_version"] == before["gains_version"] + 1
        at = int(r["applied_at_seq"])
        col.wait_seq(at + 200)
        assert rig.gains()["gains"][name] == pytest.approx(new_val)
        rig.disarm()
    d = col.columns()
    seq = d["seq"]
    assert np.all(np.diff(seq) == 1), "telemetry seq not contiguous"
    gv = d["gains_version"]
    i = int(np.nonzero(seq == at)[0][0])
    # exactly at the applied_at_seq sample, never before, and no intermediate value
    assert gv[i - 1] == before["gains_version"] and gv[i] == r["gains_version"]
    assert np.all(gv[(seq >= seq_before) & (seq < at)] == before["gains_version"])
    assert np.all(gv[i:i + 200] == r["gains_version"])
    # it landed while the rig ran, not at a stop
    assert np.all(d["state"][i - 50:i + 50] == 2)


def _raw(session: zenoh.Session, key: str, payload: bytes | None,
         identity: str | None = None) -> tuple[bool, dict]:
    """One raw query; ``identity``: the operator identity stated in its attachment (protocol/__init__.py)."""
    kw = {"attachment": identity.encode()} if identity else {}
    replies = list(session.get(key, payload=payload, timeout=3.0, **kw)) if payload is not None \
        else list(session.get(key, timeout=3.0, **kw))
    assert len(replies) == 1, f"{key}: expected exactly one reply, got {len(replies)}"
    r = replies[0]
    if r.ok is not None:
        return True, msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
    return False, msgpack.unpackb(r.err.payload.to_bytes(), raw=False)


def P(obj) -> bytes:  # noqa: N802
    return msgpack.packb(obj, use_bin_type=True)


MALFORMED = [
    # (verb, payload, expected code)
    ("status", b"\xc1\xc1\xc1", "bad_payload"),  # not msgpack
    ("status", b"", "bad_payload"),
    ("status", P([1, 2, 3]), "bad_payload"),  # not a map
    ("status", P({1: 2}), "bad_payload"),  # non-string key
    ("status", P({"v": 1}) + b"junk", "bad_payload"),  # trailing bytes
    ("status", P({}), "bad_version"),  # missing v
    ("status", P({"v": 2}), "bad_version"),
    ("status", P({"v": "1"}), "bad_version"),
    ("status", P({"v": 1, "bogus": 1}), "unknown_key"),
    ("gains", P({"v": 1, "gains": {"k1": "abc"}}), "bad_value"),
    ("gains", P({"v": 1, "gains": {"k1": math.nan}}), "bad_value"),
    ("gains", P({"v": 1, "gains": {"k1": math.inf}}), "bad_value"),
    ("gains", P({"v": 1, "gains": {"k1": -1.0}}), "bad_value"),  # out of range
    ("gains", P({"v": 1, "gains": {"k1": 1e300}}), "bad_value"),
    ("gains", P({"v": 1, "gains": {"no_such_gain": 1.0}}), None),  # unknown_key or bad_value
    ("gains", P({"v": 1, "gains": [1, 2]}), "bad_value"),
    ("controller", P({"v": 1, "name": "foo"}), "bad_value"),
    ("controller", P({"v": 1, "name": "pid"}), "bad_state"),  # RUNNING: not allowed
    ("trajectory", P({"v": 1, "preset": "paper-sine", "spec": {}}), None),  # two sources
    ("trajectory", P({"v": 1, "preset": "../../etc/passwd"}), "bad_value"),
    ("trajectory", P({"v": 1, "points": {"t": [0, 1], "x": [0.0, math.nan]}}), "bad_value"),
    ("arm", P({"v": 1}), "bad_state"),  # already RUNNING
    ("reset", P({"v": 1}), "bad_state"),
    ("no_such_verb", P({"v": 1}), "unknown_verb"),
]


def test_every_malformed_command_is_answered_and_changes_nothing(target, rig):
    col = Collector()
    with rig.subscribe_telemetry(col):
        start_long_run(rig)
        g0 = rig.gains()
        st0 = rig.status()
        with zenoh.open(session_config(connect=target.endpoint)) as s:
            for verb, payload, code in MALFORMED:
                # as the identity holding control (it armed): the payload, not the sender, is refused
                ok, msg = _raw(s, keys.cmd(target.rig, verb), payload, identity=rig.identity)
                assert not ok, f"{verb} {payload!r}: accepted ({msg})"
                assert msg["v"] == 1 and msg["ok"] is False and msg["message"], msg
                if code is None:
                    assert msg["error"] in ("unknown_key", "bad_value"), (verb, payload, msg)
                else:
                    assert msg["error"] == code, (verb, payload, msg)
            # a request without any payload at all
            ok, msg = _raw(s, keys.cmd(target.rig, "status"), None)
            assert not ok and msg["error"] == "bad_payload"
            # a well-formed stop that names no identity: not the holder's, refused naming it
            ok, msg = _raw(s, keys.cmd(target.rig, "stop"), P({"v": 1}))
            assert not ok and msg["error"] == "not_in_control" and rig.identity in msg["message"], msg
            # the key form, cmd/<verb>/<identity>, unsecured: the key's name counts (an unverified
            # claim, as the attachment's); an attachment naming another refuses a commanding verb
            ok, msg = _raw(s, keys.cmd(target.rig, "stop", "intruder"), P({"v": 1}))
            assert not ok and msg["error"] == "not_in_control" and "(you are intruder)" in msg["message"], msg
            ok, msg = _raw(s, keys.cmd(target.rig, "stop", "intruder"), P({"v": 1}), identity=rig.identity)
            assert not ok and msg["error"] == "bad_value" and "attachment" in msg["message"], msg
            ok, msg = _raw(s, keys.cmd(target.rig, "status", "intruder"), P({"v": 1}), identity=rig.identity)
            assert ok and msg["state"] == "RUNNING", msg  # status: the attachment is ignored
            ok, msg = _raw(s, f"{keys.cmd(target.rig, 'status')}/not_a_name", P({"v": 1}))
            assert not ok and msg["error"] == "unknown_verb", msg
        time.sleep(0.3)  # the loop keeps running after the refusals
        g1 = rig.gains()
        st1 = rig.status()
        seq_end = st1["seq"]
        col.wait_seq(seq_end)
        rig.disarm()
    assert g1["gains"] == g0["gains"] and g1["gains_version"] == g0["gains_version"]
    assert st1["state"] == st0["state"] == "RUNNING" and st1["controller"] == st0["controller"]
    d = col.columns()
    assert np.all(np.diff(d["seq"]) == 1), "telemetry seq not contiguous while commands were refused"
    run = (d["seq"] >= st0["seq"]) & (d["seq"] <= seq_end)
    assert run.sum() > 100
    assert np.all(d["state"][run] == 2) and np.all(d["gains_version"][run] == g0["gains_version"])


def test_recording_read_back_with_mcap_reader(rig, tmp_path):
    out = tmp_path / "rec.mcap"
    started = threading.Event()
    res: dict = {}
    th = threading.Thread(target=lambda: res.update(rig.record(out, duration=1.0, started=started)))
    th.start()
    assert started.wait(5)
    rig.set_trajectory(spec=LONG_SINE)
    rig.arm()
    th.join(15)
    assert not th.is_alive()
    assert res["end"] == "duration" and res["lost"] == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        chans = {c.topic: c for c in summ.channels.values()}
        tel = chans[f"/hsa/{rig.rig}/telemetry"]
        sch = summ.schemas[tel.schema_id]
        assert sch.encoding == "jsonschema" and json.loads(sch.data) == telemetry_schema()
        assert tel.message_encoding == "json"
        assert f"/hsa/{rig.rig}/status" in chans and f"/hsa/{rig.rig}/events" in chans
        seqs, times = [], []
        for _, _, m in reader.iter_messages(topics=[tel.topic]):
            row = json.loads(m.data)
            assert {"seq", "t", "state", "gains_version"} <= set(row) <= set(TELEMETRY_FIELDS)
            assert all(isinstance(v, int | float) for v in row.values())
            seqs.append(row["seq"])
            times.append(m.log_time)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(seqs) == res["samples"] >= 1000
    assert np.all(np.diff(seqs) == 1)
    # log_time = target wall time of the sample: 1 ms apart at 1 kHz, and near now
    assert np.all(np.diff(times) == 1_000_000)
    assert abs(times[-1] / 1e9 - time.time()) < 10
    assert meta["hsa-run"]["rig_id"] == rig.rig and meta["hsa-run"]["time_base"] == "target_wall"


def test_run_experiment_through_the_api(rig, tmp_path):
    seen: list[tuple[float, str]] = []
    res = rig.run_experiment("pid", "bench", "exp-40mm-5hz", tmp_path / "pid.mcap",
                             progress=lambda f, s: seen.append((f, s)))
    assert res["end"] == "state" and res["lost"] == 0 and res["controller"] == "pid"
    assert res["reference"] == "exp-40mm-5hz" and res["skip_s"] == pytest.approx(0.25)
    assert 0 < res["mean_abs_error"] < res["max_abs_error"] < 20e-3  # PID: worst of the three, < A/2
    assert res["evaluated"] == pytest.approx(1750, abs=5)
    assert rig.status()["state"] == "IDLE"
    stages = [s for _, s in seen]
    assert stages.index("arm") < stages.index("start") < stages.index("running") < stages.index("analysis")
    fr = [f for f, s in seen if s == "running"]
    assert fr == sorted(fr) and fr[-1] > 0.9


def test_iter_telemetry_and_events(rig):
    got = []
    for b in rig.iter_telemetry(timeout=2.0):
        got.append(b)
        if len(got) == 5:
            break
    assert len(got) == 5 and all(g.n > 0 for g in got)
    assert all(b.seq0 == a.seq0 + a.n for a, b in zip(got, got[1:], strict=False))
    events: list[dict] = []
    with rig.subscribe_events(events.append):
        time.sleep(0.1)
        rig.arm()
        rig.disarm()
        assert rig.reset()["message"] == "nothing to reset: already IDLE"  # IDLE: a no-op, not refused
        with pytest.raises(CommandRefused):
            rig.stop()
        time.sleep(0.3)
    texts = [e["text"] for e in events]
    assert any(e["kind"] == "state" and e["text"].startswith("ARMED") for e in events), texts
    assert any(e["kind"] == "command" and e.get("verb") == "stop" and e.get("ok") is False
               for e in events), texts


def test_run_interrupted_by_estop_from_another_session(target, rig, tmp_path):
    res: dict = {}
    out = tmp_path / "estop.mcap"
    th = threading.Thread(target=lambda: res.update(
        rig.run_experiment("astsmc", "bench", "exp-40mm-5hz", out)))
    th.start()
    with RigClient(target.endpoint, rig=target.rig) as other:
        other.wait_state("RUNNING", timeout=5.0)
        time.sleep(0.5)
        other.estop("integration test")
    th.join(20)
    assert not th.is_alive()
    assert res["end"] == "fault" and "estop" in res["end_message"]
    assert "recording ended early" in res["warning"]
    assert res["evaluated"] > 100 and math.isfinite(res["max_abs_error"])
    assert rig.status()["state"] == "FAULT"
    from hsa_rig.host.record import read_recording

    d = read_recording(out).data
    i = int(np.nonzero(d["state"] == 3)[0][0])
    assert d["state"][i - 1] == 2 and np.all(d["u"][i:] == 0.0)
    rig.reset()
