"""Issue 9 point 6, host side, with real processes and real MCAP files: ``record`` refuses an existing
file unless --overwrite, refuses a duration that is not positive and finite, ends within a second of a
full disk with one line and a readable file; ``run`` that faults exits 1 naming the fault and its
detail; ``analyze`` of that recording reports it (``fault``, ``fault_detail``, ``complete: false``)."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.host.client import RigClient
from hsa_rig.host.record import read_recording

pytestmark = pytest.mark.integration

HOST = [str(Path(sys.executable).parent / "hsa-host")]




def host(target, *args: str, timeout: float = 60.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*HOST, "--connect", target.endpoint, "--rig", target.rig, *args],
                          capture_output=True, text=True, timeout=timeout, **kw)


def one_line(r: subprocess.CompletedProcess) -> str:
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    return r.stderr


def test_record_refuses_an_existing_file_unless_overwrite(target, tmp_path):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"precious")
    r = host(target, "record", str(out), "--duration", "0.2")
    assert r.returncode == 2
    assert "exists" in one_line(r) and "--overwrite" in r.stderr and str(out) in r.stderr
    assert out.read_bytes() == b"precious"
    r = host(target, "record", str(out), "--duration", "0.2", "--overwrite", "--json")
    assert r.returncode == 0, r.stderr
    assert read_recording(out).samples == json.loads(r.stdout)["samples"] >= 200
    # run too: refused before anything is sent to the target
    gv = json.loads(host(target, "gains", "get", "--json").stdout)["gains_version"]
    r = host(target, "run", "--controller", "pid", "--trajectory", "exp-40mm-5hz", "--out", str(out))
    assert r.returncode == 2 and "exists" in one_line(r)
    assert json.loads(host(target, "gains", "get", "--json").stdout)["gains_version"] == gv


@pytest.mark.parametrize("duration", ["nan", "-1", "0", "inf", "-inf"])
def test_record_refuses_a_duration_that_is_not_positive_and_finite(target, tmp_path, duration):
    out = tmp_path / "d.mcap"
    t0 = time.monotonic()
    r = host(target, "record", str(out), f"--duration={duration}")
    assert r.returncode == 2 and "positive, finite" in one_line(r)
    assert time.monotonic() - t0 < 10 and not out.exists()


@contextlib.contextmanager
def small_disk(tmp: Path, size: int):
    """A directory on a filesystem of ``size`` bytes: a tmpfs when we may mount one (root); else a
    per-process file-size limit (RLIMIT_FSIZE: writes past it fail with EFBIG; Python ignores
    SIGXFSZ). Yields (directory, preexec_fn for the recorder process)."""
    d = tmp / "small"
    d.mkdir()
    mounted = os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True).returncode == 0
    try:
        if mounted:
            yield d, None
        else:
            yield d, lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    finally:
        if mounted:
            subprocess.run(["umount", str(d)], check=True)


def test_full_disk_ends_the_recorder_within_a_second_with_one_line(target, tmp_path):
    with small_disk(tmp_path, 256 * 1024) as (d, preexec):
        out = d / "full.mcap"
        p = subprocess.Popen([*HOST, "--connect", target.endpoint, "--rig", target.rig, "record", str(out),
                              "--duration", "60", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, preexec_fn=preexec)
        size, t_grew = -1, time.monotonic()
        deadline = time.monotonic() + 50
        while p.poll() is None and time.monotonic() < deadline:
            s = out.stat().st_size if out.exists() else -1
            if s != size:
                size, t_grew = s, time.monotonic()
            time.sleep(0.01)
        t_end = time.monotonic()
        if p.poll() is None:
            p.kill()
        stdout, stderr = p.communicate(timeout=10)
        assert p.returncode == 1, stderr
        assert t_end - t_grew < 1.0, f"the recorder ran {t_end - t_grew:.2f} s after the file stopped growing"
        assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
        assert "failed" in stderr and str(out) in stderr
        assert "No space left" in stderr or "too large" in stderr
        res = json.loads(stdout)
        assert res["end"] == "write_error"
        rec = read_recording(out)  # readable up to the last flushed chunk
        assert not rec.complete and rec.samples >= 1000
        assert rec.samples <= res["samples"] and np.all(np.diff(rec.data["seq"]) == 1)
        assert rec.run["rig_id"] == target.rig
        print(f"full disk: file {size} B, {rec.samples} samples readable of {res['samples']} received; "
              f"recorder exited {t_end - t_grew:.3f} s after the last growth; stderr: {stderr.strip()}")


LONG = 'type = "sine"\namplitude = "10 mm"\nfrequency = "1 Hz"\nduration = "8 s"\nfade_in = "0.25 s"\n'


def test_run_that_faults_exits_1_naming_it_and_analyze_reports_it(target, tmp_path):
    traj = tmp_path / "long.toml"
    traj.write_text(LONG)
    out = tmp_path / "faulted.mcap"
    with RigClient(target.endpoint, rig=target.rig) as c:
        p = subprocess.Popen([*HOST, "--connect", target.endpoint, "--rig", target.rig, "run", "--controller",
                              "astsmc", "--trajectory", str(traj), "--out", str(out), "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            c.wait_state("RUNNING", timeout=30)
            time.sleep(0.5)
            c.estop("test: a fault injected mid-run")
            stdout, stderr = p.communicate(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
        c.reset()
    assert p.returncode == 1, stderr
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    assert "estop" in stderr and "a fault injected mid-run" in stderr and str(out) in stderr
    row = json.loads(stdout)
    assert row["fault"] == "estop" and "a fault injected mid-run" in row["fault_detail"]
    assert row["complete"] is False and row["end"] == "fault"
    a = subprocess.run([*HOST, "analyze", str(out), "--json"], capture_output=True, text=True, timeout=60)
    assert a.returncode == 1 and "estop" in one_line(a)
    ar = json.loads(a.stdout)
    assert ar["fault"] == "estop" and "a fault injected mid-run" in ar["fault_detail"]
    assert ar["complete"] is False and ar["file_complete"] is True
    assert ar["evaluated"] > 100 and ar["max_abs_error"] > 0  # RUNNING 0.5 s before the fault: indices
    human = subprocess.run([*HOST, "analyze", str(out)], capture_output=True, text=True, timeout=60)
    assert "FAULT estop: test: a fault injected mid-run" in human.stdout
