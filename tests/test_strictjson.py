"""The one JSON writer (protocol/strictjson.py): strict JSON everywhere: the writer itself, the
offline commands' --json (tune and sim of a run that faults wrote Infinity before) and the MCAP JSON
channels. Strictness is checked with a parser that refuses NaN / Infinity tokens."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.record import Recorder
from hsa_rig.protocol.fields import TELEMETRY_FIELDS
from hsa_rig.protocol.strictjson import dumps, plain
from mcap.reader import make_reader

HOST = [str(Path(sys.executable).parent / "hsa-host")]


def strict_loads(s: str | bytes):
    def refuse(token: str):
        raise ValueError(f"not strict JSON: {token}")

    return json.loads(s, parse_constant=refuse)


def test_strict_loads_refuses_what_python_writes_by_default():
    with pytest.raises(ValueError, match="Infinity"):
        strict_loads(json.dumps({"a": math.inf}))
    with pytest.raises(ValueError, match="NaN"):
        strict_loads(json.dumps([math.nan]))


@dataclasses.dataclass
class Report:
    peak: float
    limit: float


def test_non_finite_is_null_and_types_are_plain(tmp_path):
    obj = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "ok": 1.5, 3: "int key",
           "np": np.array([1.0, np.nan, np.inf]), "np_scalar": np.float32(2.5), "np_int": np.int64(7),
           "np_bool": np.bool_(True), "tuple": (1, math.nan), "path": tmp_path, "bytes": b"\x01\xff",
           "report": Report(math.inf, 2.0), "none": None}
    out = strict_loads(dumps(obj))
    assert out == {"nan": None, "inf": None, "-inf": None, "ok": 1.5, "3": "int key", "np": [1.0, None, None],
                   "np_scalar": 2.5, "np_int": 7, "np_bool": True, "tuple": [1, None], "path": str(tmp_path),
                   "bytes": "01ff", "report": {"peak": None, "limit": 2.0}, "none": None}
    assert type(out["np_int"]) is int and type(out["np_bool"]) is bool
    # drop_null: absent = null in a map (the MCAP channels); list entries stay
    assert strict_loads(dumps({"a": math.nan, "b": None, "c": [math.nan], "d": {"e": math.inf}},
                              drop_null=True)) == {"c": [None], "d": {}}
    assert dumps({"a": 1.0}, compact=True) == '{"a":1.0}'
    with pytest.raises(TypeError, match="object"):
        dumps({"x": object()})
    with pytest.raises(ValueError):  # clean=False: the caller promised finite values; a NaN raises
        dumps({"x": math.nan}, clean=False)
    kept = plain({"x": math.nan, "y": (math.inf,)}, nonfinite="keep")  # msgpack carries them
    assert math.isnan(kept["x"]) and kept["y"] == [math.inf]
    assert plain({"o": object}, default=lambda o: o.__name__) == {"o": "object"}


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*HOST, *args], capture_output=True, text=True, timeout=120)


def test_tune_and_sim_of_a_failed_run_print_strict_json(tmp_path):
    """Infinite results: the cost of a start gain set that saturates the valve (tune) and the indices
    of a run that trips the stroke limit (sim), which --json wrote as Infinity before."""
    gains = tmp_path / "unstable.toml"
    gains.write_text("[pid]\nkp = 10000.0\nki = 170.0\nkd = 0.033\ntf = 0.002\n")
    r = _run("tune", "--controller", "pid", "--gains", str(gains), "--trajectory", "train-sine",
             "--budget", "1", "--seeds", "1", "--json")
    assert r.returncode == 0, r.stderr
    out = strict_loads(r.stdout)
    assert out["start_cost"] is None and out["gains"]["kp"] == 10000.0
    far = tmp_path / "beyond-the-stroke.toml"
    far.write_text('type = "smoothstep"\nto = "200 mm"\nrise = "1 s"\nduration = "1.5 s"\n')
    r = _run("sim", "--controller", "pid", "--trajectory", str(far), "--force", "--json")
    assert r.returncode == 1, r.stderr  # the run faulted
    row = strict_loads(r.stdout)
    assert row["fault"] == "position_limit" and row["max_abs_error"] is None and row["mean_abs_error"] is None


def test_check_json_is_strict():
    r = _run("check", "--trajectory", "paper-sine", "--json")
    d = strict_loads(r.stdout)
    assert isinstance(d["ok"], bool) and d["peak_position"] > 0


def test_mcap_json_channels_are_strict(tmp_path):
    p = tmp_path / "r.mcap"
    rec = Recorder(p, "r", wall0=1.7e9, metadata={"gains": {"k1": math.inf}, "fade_in": math.nan})
    rec.add_status({"v": 1, "t": 0.0, "state": "IDLE", "loop": {"lateness_us": {"p99": math.nan,
                                                                                "max": math.inf}}})
    f = {name: [0.5, 0.5] for name in TELEMETRY_FIELDS}
    f["seq"], f["t"], f["state"], f["gains_version"] = [0, 1], [0.0, 0.001], [0, 0], [1, 1]
    f["e"] = [math.nan, math.inf]
    rec.add_telemetry({"n": 2, "fields": f})
    rec.add_event({"v": 1, "t": 0.0, "seq": 0, "kind": "info", "text": "x", "value": -math.inf})
    rec.close()
    n = 0
    with open(p, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, msg in reader.iter_messages():
            d = strict_loads(msg.data)
            n += 1
            if channel.topic.endswith("telemetry"):
                assert "e" not in d and d["y"] == 0.5
            if channel.topic.endswith("status"):
                assert d["loop"] == {"lateness_us": {}}
        for _schema in reader.get_summary().schemas.values():
            strict_loads(_schema.data)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert n == 4
    assert strict_loads(meta["hsa-run"]["gains"]) == {} and strict_loads(meta["hsa-run"]["fade_in"]) is None
