"""Offline closed loop through the target's cycle, and the paper's comparison (issue 2, items 8-9)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.host import offline
from hsa_rig.host.sim import simulate, simulate_named
from hsa_rig.host.tune import cost_of, tune, write_gain_section
from hsa_rig.target.control import load_gains
from hsa_rig.target.control.trajectory import Sine, load_trajectory
from hsa_rig.target.cycle import Mode

BENCH_REST = Path(__file__).resolve().parent.parent / "bench" / "bench_rest.py"


def test_offline_run_goes_through_the_state_machine() -> None:
    r = simulate_named("bench", "astsmc", "exp-40mm-5hz", seed=0)
    state = r.data["state"]
    # IDLE first sample, ARMED while settling, RUNNING, then ARMED again at the trajectory's end
    assert state[0] == Mode.IDLE and state[1] == Mode.ARMED
    assert (state == Mode.RUNNING).sum() >= 1999
    assert np.all(np.diff(r.data["seq"]) == 1)
    assert r.fault is None
    assert r.indices["max_abs_error"] < 5e-3  # 40 mm at 5 Hz tracked within 5 mm
    # telemetry carries the ESO estimates and the plant truth they estimate
    run = state == Mode.RUNNING
    v_err = np.abs(r.data["x2_hat"][run] - r.data["v_true"][run])
    assert np.median(v_err) < 0.05 * np.abs(r.data["v_true"][run]).max()


def test_same_seed_same_result_other_seed_differs() -> None:
    a = simulate_named("bench", "pid", "exp-40mm-5hz", seed=3)
    b = simulate_named("bench", "pid", "exp-40mm-5hz", seed=3)
    c = simulate_named("bench", "pid", "exp-40mm-5hz", seed=4)
    assert a.indices == b.indices
    assert a.indices != c.indices


def _table2(capsys, *args: str) -> tuple[int, str, str]:
    code = offline.main(["sim", "paper-table2", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_paper_table2_on_bench(capsys) -> None:
    """What holds on the bench rig with the fairly tuned gains (README, Results): SMC and ASTSMC
    below PID on Me and mu_e on both references, with Me reductions versus PID at least the paper's.
    The paper's ASTSMC < SMC does not hold here (SMC has the lower Me on both): not asserted."""
    code, out, _ = _table2(capsys, "--rig", "bench", "--json")
    assert code == 0
    rows = json.loads(out)
    assert len(rows) == 8
    keys = {"rig", "reference", "controller", "max_abs_error", "mean_abs_error", "std_error", "std_abs_error",
            "paper"}
    for r in rows:
        assert keys <= set(r)
        assert r["paper"] is None if r["controller"] == "pid_ff" else len(r["paper"]) == 3
    paper_reduction = {"paper-sine": (0.183, 0.488), "paper-multisine": (0.305, 0.575)}
    for ref, (smc_red, ast_red) in paper_reduction.items():
        by = {r["controller"]: r for r in rows if r["reference"] == ref}
        for k in ("max_abs_error", "mean_abs_error"):
            assert max(by["astsmc"][k], by["smc"][k]) < by["pid"][k], (ref, k)
        pid = by["pid"]["max_abs_error"]
        assert 1 - by["smc"]["max_abs_error"] / pid >= smc_red, ref
        assert 1 - by["astsmc"]["max_abs_error"] / pid >= ast_red, ref
        # the feedforward baseline: better than the PID, not as good as ASTSMC on seed 1
        assert by["astsmc"]["max_abs_error"] < by["pid_ff"]["max_abs_error"] < pid, ref


def test_paper_rig_references_are_infeasible_with_numbers(capsys) -> None:
    code, out, err = _table2(capsys, "--rig", "paper")
    assert code == 2  # infeasible is bad input (host/cli.py EXIT_CODES)
    assert "paper-sine" in err and "paper-multisine" in err
    assert "MPa" in err  # the load pressure the reference would need


def test_sim_json_row(capsys) -> None:
    code = offline.main(["sim", "--rig", "bench", "--controller", "smc", "--trajectory", "exp-40mm-5hz",
                         "--duration", "0.5", "--json"])
    row = json.loads(capsys.readouterr().out)
    assert code == 0
    assert row["samples"] > 500 and row["wall_s"] > 0 and row["paper"] is None
    assert row["reference"] == "exp-40mm-5hz" and row["controller"] == "smc"


def test_bad_input_is_a_clear_error(capsys) -> None:
    assert offline.main(["sim", "--rig", "nope", "--controller", "pid", "--trajectory", "paper-sine"]) == 2
    assert "no preset named 'nope'" in capsys.readouterr().err
    assert offline.main(["tune", "--controller", "pid", "--trajectory", "paper-sine", "--budget", "2"]) == 2
    assert "evaluated reference" in capsys.readouterr().err


@pytest.mark.parametrize("args, said", [
    (["--duration", "-1"], "--duration: -1 s; give a positive number of seconds"),
    (["--duration", "nan"], "--duration: nan s"),
    (["--duration", "0.1"], "ends inside exp-40mm-5hz's 0.25 s fade-in"),
    (["--seeds", "1-2", "--seed", "3"], "--seed and --seeds: give one"),
    (["--seeds", "1-2", "--plot", "PLOTS"], "--plot and --seeds: give one"),
])
def test_sim_refuses_what_it_would_ignore_or_cannot_evaluate(capsys, tmp_path, args, said) -> None:
    """Each is one line, exit 2, before any run; a refused --plot leaves no directory."""
    args = [str(tmp_path / "plots") if a == "PLOTS" else a for a in args]
    code = offline.main(["sim", "--controller", "pid", "--trajectory", "exp-40mm-5hz", *args])
    err = capsys.readouterr().err
    assert code == 2 and said in err and "Traceback" not in err, err
    assert not (tmp_path / "plots").exists()
    if "--plot" in args:  # and the same for paper-table2
        assert offline.main(["sim", "paper-table2", *args]) == 2
        assert said in capsys.readouterr().err


def test_a_duration_inside_a_table2_references_fade_in_is_refused(capsys) -> None:
    assert offline.main(["sim", "paper-table2", "--duration", "0.1"]) == 2
    assert "ends inside paper-sine's 0.25 s fade-in" in capsys.readouterr().err


def test_tune_refuses_an_out_that_is_not_a_gain_set_before_the_search(capsys, tmp_path) -> None:
    (tmp_path / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)))
    code = offline.main(["tune", "--controller", "smc", "--gains", "bench-hand", "--trajectory", "train-sine",
                         "--budget", "50", "--out", str(tmp_path / "run.mcap")])
    err = capsys.readouterr().err
    assert code == 2 and "not a gain-set TOML file" in err and "best cost" not in err, err
    assert offline.main(["tune", "--controller", "smc", "--gains", "bench-hand", "--trajectory", "train-sine",
                         "--budget", "50", "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_tune_refuses_an_out_it_cannot_write_before_the_search(capsys, tmp_path) -> None:
    """Refused before the search: no progress line (each evaluation prints one to a log, at least
    one per tenth of the budget) came before the refusal."""
    code = offline.main(["tune", "--controller", "smc", "--gains", "bench-hand", "--trajectory", "train-sine",
                         "--budget", "50", "--out", str(tmp_path / "nosuch" / "g.toml")])
    err = capsys.readouterr().err
    assert code == 2 and "no such directory" in err and "best cost" not in err, err


def test_tune_never_worsens_and_writes_a_loadable_set(tmp_path) -> None:
    rig = load_rig("bench")
    traj = load_trajectory("train-multisine")
    start = load_gains("bench", "pid")
    res = tune(rig, "pid", start, [traj], budget=4, seed=100, n_seeds=1)
    assert res.cost <= res.start_cost and len(res.history) == 4
    assert res.cost == pytest.approx(cost_of(rig, "pid", res.gains, [traj], range(100, 101)))
    out = tmp_path / "g.toml"
    write_gain_section(out, "pid", res.gains, "test")
    write_gain_section(out, "smc", load_gains("bench", "smc"), "smc note")
    write_gain_section(out, "pid", res.gains, "again")  # replaces, does not duplicate
    text = out.read_text()
    assert text.count("[pid]") == 1 and "# pid: test" not in text and "# pid: again" in text
    assert "# smc: smc note\n[smc]" in text  # the other table keeps its introduction
    assert load_gains(str(out), "pid") == pytest.approx(res.gains)
    assert load_gains(str(out), "smc") == load_gains("bench", "smc")


def test_fault_ends_a_run_with_infinite_indices() -> None:
    # a reference beyond the 140 mm safety limit: the piston follows it into the limit and trips
    rig = load_rig("bench")
    traj = Sine(0.145, 1.0, duration=2.0)
    r = simulate(rig, "astsmc", load_gains("bench", "astsmc"), traj, seed=0)
    assert r.fault == "position_limit"
    assert r.data["state"][-1] == Mode.FAULT and r.data["u"][-1] == 0.0
    assert math.isinf(r.indices["max_abs_error"])


def test_seeds_rows_hold_median_min_max_and_per_seed(capsys) -> None:
    """sim --seeds: the index keys hold the median over the seeds, min/max their extremes, per_seed
    each seed's own run (the same numbers a single-seed run gives)."""
    code = offline.main(["sim", "--controller", "smc", "--trajectory", "exp-40mm-5hz", "--duration", "0.6",
                         "--seeds", "1-3", "--json"])
    out, _ = capsys.readouterr()
    assert code == 0
    row = json.loads(out)
    assert row["seeds"] == [1, 2, 3] and [p["seed"] for p in row["per_seed"]] == [1, 2, 3]
    me = sorted(p["max_abs_error"] for p in row["per_seed"])
    assert row["max_abs_error"] == me[1] and row["min"]["max_abs_error"] == me[0]
    assert row["max"]["max_abs_error"] == me[2] and me[0] < me[2]
    one = simulate_named("bench", "smc", "exp-40mm-5hz", duration=0.6, seed=2)
    assert row["per_seed"][1]["max_abs_error"] == one.indices["max_abs_error"]
    assert offline.parse_seeds("1,3,5-7") == [1, 3, 5, 6, 7]
    with pytest.raises(offline.CliError):
        offline.parse_seeds("3-1")


def test_periodic_reference_runs_for_any_duration_with_windows() -> None:
    """A sine preset of 2 s runs for 5.25 s when asked; the windows cover the evaluation window and
    their worst Me is the run's Me."""
    rig = load_rig("bench")
    traj = load_trajectory("paper-sine")
    r = simulate(rig, "smc", load_gains("bench", "smc"), traj, duration=5.25, seed=1, windows=1.0)
    assert traj.duration == 2.0  # the preset itself is unchanged
    assert (r.data["state"] == Mode.RUNNING).sum() == 5250
    assert len(r.windows) == 5
    assert r.windows[0]["t0"] == pytest.approx(0.25) and r.windows[-1]["t1"] == pytest.approx(5.249)
    assert max(w["max_abs_error"] for w in r.windows) == r.indices["max_abs_error"]


def test_rest_ripple_measured_in_both_holds() -> None:
    """rest=True: the landing and a hold after it are simulated; the arm hold and the landing hold
    are measured, and a limit-cycling hold (PID with ten times its kp) is seen as one."""
    rig = load_rig("bench")
    traj = load_trajectory("exp-40mm-5hz")
    r = simulate(rig, "smc", load_gains("bench", "smc"), traj, duration=0.6, seed=1, rest=True)
    assert [h["hold"] for h in r.rest] == ["arm", "landing"]
    for h in r.rest:
        assert h["t1"] - h["t0"] > 0.3
        assert h["u_rms"] < 0.2 and h["y_pp"] < 1e-3
    g = load_gains("bench", "pid")
    g["kp"] *= 10.0
    bad = simulate(rig, "pid", g, traj, duration=0.6, seed=1, rest=True)
    assert bad.rest and max(h["u_rms"] for h in bad.rest) > 10 * max(h["u_rms"] for h in r.rest)


def test_rest_hold_length_is_stated_and_checked() -> None:
    """rest_s sets the hold after the landing (bench/bench_rest.py's long hold); out of (0, 60] s it is
    refused with a message naming it, before anything runs."""
    rig = load_rig("bench")
    traj = load_trajectory("exp-40mm-5hz")
    g = load_gains("bench", "smc")
    short = simulate(rig, "smc", g, traj, duration=0.3, seed=1, rest=True)
    long = simulate(rig, "smc", g, traj, duration=0.3, seed=1, rest=True, rest_s=1.5)
    hold = [h["t1"] - h["t0"] for r in (short, long) for h in r.rest if h["hold"] == "landing"]
    assert hold[1] - hold[0] == pytest.approx(1.0, abs=2 * rig.dt)
    for bad in (0.0, -1.0, math.inf, math.nan, 61.0):
        with pytest.raises(ValueError, match="rest_s"):
            simulate(rig, "smc", g, traj, duration=0.3, seed=1, rest=True, rest_s=bad)


def test_bench_rest_attributes_the_ripple(tmp_path) -> None:
    """bench/bench_rest.py runs, and for bench-rest's SMC the flow disturbance is what moves the
    piston at rest: its hold ripple falls several-fold without it, and to a few um with no excitation."""
    out = tmp_path / "rest.json"
    p = subprocess.run([sys.executable, str(BENCH_REST), "--gains", "bench-rest",
                        "--controllers", "smc", "--seeds", "1", "--jobs", "1", "--long-hold", "1",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "| bench-rest | smc | nominal |" in p.stdout
    rows = {r["variant"]: r for r in json.loads(out.read_text())["holds"]}
    assert rows["no flow dist."]["y_pp"] < rows["nominal"]["y_pp"] / 2
    assert rows["none"]["y_pp"] < 10e-6 < rows["nominal"]["y_pp"]
    long = json.loads(out.read_text())["long_hold"]
    assert len(long) == 2 and all(math.isnan(r["pp"][-1]) for r in long)  # 1 s: no 2.5-3 s window


@pytest.mark.parametrize("args, named", [
    (["--seeds", "abc"], "--seeds"), (["--gains", "nosuch"], "nosuch"),
    (["--controllers", "nosuch"], "nosuch"), (["--rig", "nosuch"], "nosuch"),
    (["--long-hold", "99"], "--long-hold")])
def test_bench_rest_refuses_bad_input_before_any_run(args, named) -> None:
    """bench/bench_rest.py: bad input is one usage error naming it (exit 2), no traceback, no run."""
    p = subprocess.run([sys.executable, str(BENCH_REST), *args],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and named in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert p.stdout == ""


def test_rest_penalty_is_the_relative_excess_over_the_goals() -> None:
    from hsa_rig.host.tune import rest_penalty

    quiet = {"u_rms": 0.01, "y_pp": 5e-6}
    assert rest_penalty([quiet, quiet]) == 0.0
    loud = {"u_rms": 0.10, "y_pp": 60e-6}  # 2x and 3x the goals: excess 1 + 2
    assert rest_penalty([quiet, loud]) == pytest.approx(3.0)


def test_paper_table2_over_seeds(capsys) -> None:
    """paper-table2 --seeds: eight rows (pid_ff beside the paper's three), each with today's index keys
    (the medians), min/max and per_seed;
    the text table prints median [min-max] and the ranking's seed count."""
    code, out, _ = _table2(capsys, "--seeds", "1-2", "--duration", "0.5", "--json")
    assert code == 0
    rows = json.loads(out)
    assert [(r["reference"], r["controller"]) for r in rows] == [
        (ref, c) for ref in ("paper-sine", "paper-multisine") for c in ("pid", "smc", "astsmc", "pid_ff")]
    for r in rows:
        assert [p["seed"] for p in r["per_seed"]] == [1, 2]
        for k in ("max_abs_error", "mean_abs_error", "std_error", "std_abs_error"):
            vals = [p[k] for p in r["per_seed"]]
            assert r["min"][k] == min(vals) <= r[k] <= r["max"][k] == max(vals)
    code, out, _ = _table2(capsys, "--seeds", "1-2", "--duration", "0.5")
    assert code == 0
    assert "median [min-max] over 2 seeds" in out and "/2 seeds" in out


def test_lost_sample_options_refuse_bad_input() -> None:
    rig = load_rig("bench")
    g = load_gains("bench", "pid")
    traj = load_trajectory("paper-sine")
    with pytest.raises(ValueError, match="lost_kind must be one of held, repeated"):
        simulate(rig, "pid", g, traj, duration=0.5, lost=[0.3], lost_kind="dropped")
    with pytest.raises(ValueError, match="must be >= one period"):
        simulate(rig, "pid", g, traj, duration=0.5, lost=[0.0])
    # one held sample: exactly one row with no measured error, marked by the cycle as lost
    r = simulate(rig, "pid", g, traj, duration=0.5, lost=[0.3])
    assert int(np.sum(np.isnan(r.data["e"][r.data["state"] >= 1]))) == 1
