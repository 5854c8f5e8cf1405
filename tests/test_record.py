"""MCAP recorder: real files written, read back with mcap's own reader and with read_recording,
including files cut at every kind of place (mid-chunk, no footer) and a recorder process killed."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.record import Recorder, read_recording, telemetry_schema
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from mcap.reader import make_reader


def batch(seq0: int, n: int, dt: float = 1e-3, state: int = 2) -> dict:
    seq = list(range(seq0, seq0 + n))
    f = {name: [0.001 * (s % 97) for s in seq] for name in TELEMETRY_FIELDS}
    f["seq"] = seq
    f["t"] = [s * dt for s in seq]
    f["state"] = [state] * n
    f["gains_version"] = [1] * n
    f["x1_hat"] = [math.nan] * n  # NaN must survive as null -> NaN
    f["e"] = [1e-4 * math.sin(s * dt * 30) for s in seq]
    return {"v": 1, "rig": "r", "seq0": seq0, "n": n, "fields": f}


def write(path: Path, n_batches: int = 50, n: int = 20, skip: set[int] = frozenset(), close=True,
          wall0: float | None = 1.7e9) -> Recorder:
    rec = Recorder(path, "r", wall0=wall0, metadata={"controller": "astsmc", "gains": {"k1": 1.5}},
                   flush_interval=0.0, chunk_size=4096)
    rec.add_status({"v": 1, "rig": "r", "t": 0.0, "wall": 1.7e9, "state": "ARMED", "fault": None,
                    "loop": {"lateness_us": {"p99": float("nan")}}})
    for b in range(n_batches):
        if b in skip:
            continue
        rec.add_telemetry(batch(b * n, n))
    rec.add_event({"v": 1, "t": 0.5, "seq": 3, "kind": "state", "text": "ARMED (trajectory done)"})
    if close:
        rec.close()
    return rec


def test_complete_file_read_by_mcap_reader_and_ours(tmp_path):
    p = tmp_path / "a.mcap"
    write(p)
    with open(p, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        topics = {c.topic: c for c in summ.channels.values()}
        assert set(topics) == {"/hsa/r/telemetry", "/hsa/r/status", "/hsa/r/events"}
        ch = topics["/hsa/r/telemetry"]
        schema = summ.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema" and ch.message_encoding == "json"
        assert json.loads(schema.data) == telemetry_schema()
        msgs = [(m.log_time, m.sequence, json.loads(m.data))
                for _, c, m in reader.iter_messages(topics=["/hsa/r/telemetry"])]
    assert len(msgs) == 1000
    # every message matches its schema (checked by hand: no jsonschema package here)
    sch = telemetry_schema()
    for _, _, row in msgs:
        assert set(sch["required"]) <= set(row) <= set(sch["properties"])
        for k, v in row.items():
            if sch["properties"][k]["type"] == "integer":
                assert isinstance(v, int) and not isinstance(v, bool)
            else:
                assert isinstance(v, int | float) and math.isfinite(v)
    assert [s for _, s, _ in msgs] == list(range(1000))
    # log_time = wall0 + t (ns)
    assert msgs[10][0] == round(1.7e9 * 1e9) + 10_000_000
    assert "x1_hat" not in msgs[0][2] and set(msgs[0][2]) == set(TELEMETRY_FIELDS) - {"x1_hat"}
    rec = read_recording(p)
    assert rec.complete and not rec.truncated_reason
    assert rec.samples == 1000 and rec.gaps == [] and rec.lost == 0
    assert np.array_equal(rec.data["seq"], np.arange(1000))
    assert np.isnan(rec.data["x1_hat"]).all()
    assert rec.run["controller"] == "astsmc" and rec.run["gains"] == {"k1": 1.5}
    assert rec.run["time_base"] == "target_wall"
    assert rec.metadata["hsa-run-end"]["samples"] == "1000"
    assert len(rec.status) == 1 and rec.status[0]["loop"]["lateness_us"] == {}  # NaN p99: left out
    assert "fault" not in rec.status[0] and rec.status[0]["state"] == "ARMED"  # None: left out
    assert rec.events[0]["text"].startswith("ARMED")


def test_every_telemetry_property_has_its_meaning_and_unit():
    """The schema's per-field descriptions (protocol/fields.py's table), units as the built-in
    controllers declare their signals (target/control/), and only keywords a strict validator (Ajv
    strict mode) knows."""
    from hsa_rig.protocol.fields import FIELD_UNITS, SIGNAL_FIELDS
    from hsa_rig.target.control.registry import controller_class

    props = telemetry_schema()["properties"]
    assert list(props) == list(TELEMETRY_FIELDS) == list(FIELD_UNITS)
    for name, prop in props.items():
        assert set(prop) == {"type", "description"} and prop["description"], name
        unit = FIELD_UNITS[name]
        assert prop["description"].endswith(f" [{unit}]") if unit else "[" not in prop["description"], name
    assert props["p_L"]["description"] == "measured load pressure [Pa]"
    assert props["lateness_us"]["description"].endswith("[us]")
    declared = {s.name: s.unit for c in ("pid", "smc", "astsmc") for s in controller_class(c).SIGNALS}
    assert set(declared) == set(SIGNAL_FIELDS)
    assert {name: FIELD_UNITS[name] for name in SIGNAL_FIELDS} == declared


def test_gap_in_seq_is_reported(tmp_path):
    p = tmp_path / "g.mcap"
    r = write(p, skip={3, 7})
    assert r.lost == 40 and r.gaps == [(60, 20), (140, 20)]
    rec = read_recording(p)
    assert rec.gaps == [(60, 20), (140, 20)] and rec.lost == 40 and rec.samples == 960


def test_recovered_batches_are_counted_and_still_checked_for_gaps(tmp_path):
    """A batch the target's cache delivered (protocol/streams.py) counts in ``recovered`` and in the
    end metadata; the seq contiguity check treats it as any other (a gap after it is still a gap)."""
    p = tmp_path / "rec.mcap"
    with Recorder(p, "r") as rec:
        rec.add_telemetry(batch(0, 10))
        rec.add_telemetry(batch(10, 10), recovered=True)
        rec.add_telemetry(batch(20, 10))
        rec.add_telemetry(batch(35, 10), recovered=True)
        assert (rec.samples, rec.recovered, rec.lost, rec.gaps) == (40, 20, 5, [(30, 5)])
    r = read_recording(p)
    assert r.metadata["hsa-run-end"]["recovered"] == "20" and r.gaps == [(30, 5)]


def test_time_base_t_without_status(tmp_path):
    p = tmp_path / "t.mcap"
    write(p, n_batches=2, wall0=None)
    with open(p, "rb") as f:
        lt = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/hsa/r/telemetry"])]
    assert lt[5] == 5_000_000
    assert read_recording(p).run["time_base"] == "target_t"


@pytest.mark.parametrize("frac", [0.3, 0.5, 0.77, 0.95, 0.999])
def test_truncated_file_reads_up_to_the_cut(tmp_path, frac):
    full = tmp_path / "full.mcap"
    write(full)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * frac)])
    rec = read_recording(cut)
    assert not rec.complete
    assert rec.samples > 0
    # a prefix of the full recording, contiguous, nothing invented
    assert np.array_equal(rec.data["seq"], np.arange(rec.samples))
    assert rec.run["controller"] == "astsmc"
    if frac < 0.9:
        assert rec.samples < 1000 and rec.truncated_reason


def test_not_an_mcap_file_is_refused(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap at all")
    with pytest.raises(ValueError, match="not a readable MCAP"):
        read_recording(p)


_WRITER = r"""
import sys, time
sys.path.insert(0, sys.argv[2])
from tests.test_record import batch
from hsa_rig.host.record import Recorder
rec = Recorder(sys.argv[1], "r", wall0=0.0, metadata={"controller": "pid"}, flush_interval=0.05)
k = 0
while True:
    rec.add_telemetry(batch(k * 20, 20))
    k += 1
    if k == 25:
        print("written", flush=True)
    time.sleep(0.02)
"""


def test_recorder_process_killed_leaves_an_analysable_file(tmp_path):
    p = tmp_path / "killed.mcap"
    root = str(Path(__file__).resolve().parent.parent)
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(p), root], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": root})
    try:
        assert proc.stdout.readline().strip() == "written"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    rec = read_recording(p)
    assert not rec.complete
    assert rec.samples >= 500  # 25 batches announced, flushed every 50 ms
    assert np.array_equal(rec.data["seq"], np.arange(rec.samples))
    assert rec.run["controller"] == "pid"


def test_black_box_keeps_t_mono_to_the_microsecond(tmp_path):
    """target/blackbox.py: a CLOCK_MONOTONIC of days (here 1e6 s) still reads back to 1 us; at the
    other columns' %.9g it would keep 10 ms, and a test judging stalls by it would see 10 ms gaps."""
    from hsa_rig.target import blackbox
    from hsa_rig.target.control.registry import telemetry_layout

    fields = telemetry_layout().fields
    rows = np.zeros((5, len(fields) + 1))
    rows[:, -1] = 1e6 + np.arange(5) * 1.001e-3
    rows[:, fields.index("lateness_us")] = 12.345
    box = blackbox.read(blackbox.write(tmp_path, "rig1", rows, "overrun", "test"))
    assert np.allclose(np.diff(box["t_mono"]), 1.001e-3, atol=2e-6)
    assert np.allclose(box["lateness_us"], 12.345)
