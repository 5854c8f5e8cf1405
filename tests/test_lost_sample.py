"""A single lost A/D sample must not drive any controller into ringing (issue 11 point 3).

The rig: configs/rig/bench.toml (its spool, noise, disturbances and mismatch) with its command delay
set to 0 and kept at 0.4 ms. One sample is lost (host/sim.py ``lost``, through drivers/testing.py's
FaultyHAL around the sim backend) in one of two ways: ``held`` (the frame is missing: marked not ok,
the last good values held, as the target's cycle sees a late CAN frame) or ``repeated`` (the last
sample again, marked ok: a stale reading no frame check can tell). It is lost in the hold after arm
(0.3 s), at paper-sine's peak velocity (3.8 m/s, where a repeated sample is 3.8 mm off) and in the
hold after the landing.

The bound, against the same run without the miss (same seed, so the same noise and disturbances),
on the true position of the simulated plant (the measured error of a stale row is the sensor's, not
the piston's):

* no fault;
* Me (max |x_d - y_true| over the RUNNING samples after the fade-in) within 10 % of the no-miss run's
  (issue 11's criterion);
* from 50 ms after the miss to the end of the run, the true error within LATE_TOL = 0.25 mm of the
  no-miss run's (it does not ring on: a loop in a new limit cycle or a worse mode departs by mm);
* at rest at the end of the run (the last REST_WINDOW_S of the hold after the landing, at least
  LATE_S after every miss), the command's rms about its mean and its step-to-step rms each under
  the tuner's limit for a hold (host/tune.py HOLD_CHATTER_V = 0.1 V) or at most REST_REL = 25 %
  above the no-miss run's (ringing as issue 11 found it was +-5 V, some 30x the limit). The second
  arm is for bench-rest's ASTSMC at delay 0, whose hold chatters at the limit without any miss
  (step rms 0.0998 V; it was tuned at 0.4 ms) and 0.108-0.112 V (+12 %) after a miss in the hold
  after arm: its rest is not quiet at that delay, miss or not (README, lost samples).

The gain sets: bench-rest (tuned with the rest check: every controller is quiet at rest there) and
bench-spool's SMC and ASTSMC (the spool-aware ESO), at both delays; the rig's default set bench at
0.4 ms for PID-FF, SMC and ASTSMC. Not tested, because they limit-cycle at rest without any miss
(0.5-1 V rms; README, lost samples): bench's PID at both delays, its SMC and ASTSMC at delay 0.
"""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.host.analysis import evaluation_mask
from hsa_rig.host.sim import SimResult, simulate
from hsa_rig.host.tune import HOLD_CHATTER_V
from hsa_rig.target.control import load_gains
from hsa_rig.target.control.trajectory import load_trajectory

LATE_S = 0.05  # s after the miss from which the error must be back on the no-miss run's
LATE_TOL = 0.25e-3  # m
ME_REL = 0.10
REST_REL = 0.25
DURATION = 1.0  # s of paper-sine after the 0.5 s hold
# in the hold after arm; at the peak velocity (t = 0.5 + 0.25 fade-in + 0.15: sin(20 pi t) at a zero
# crossing, v = 3.8 m/s); in the hold after the landing (0.5 + 1.0 + 0.25 landing, + 0.3)
LOST_AT = (0.3, 0.9003, 2.05)
REST_WINDOW_S = 0.15  # s: the end of the hold after the landing (2.10-2.25 s)
DELAYS = (0.0, 0.4e-3)

# (gain set, controller, delay)
CASES = [(g, c, d) for d in DELAYS for g, c in (("bench-rest", "pid"), ("bench-rest", "pid_ff"),
                                                ("bench-rest", "smc"), ("bench-rest", "astsmc"),
                                                ("bench-spool", "smc"), ("bench-spool", "astsmc"))]
CASES += [("bench", c, 0.4e-3) for c in ("pid_ff", "smc", "astsmc")]


@cache
def _rig(delay: float):
    base = load_rig("bench")
    return dataclasses.replace(base, valve=dataclasses.replace(base.valve, command_delay=delay))


def _run(gains: str, controller: str, delay: float, lost: tuple[float, ...] = (),
         kind: str = "held") -> SimResult:
    return simulate(_rig(delay), controller, load_gains(gains, controller), load_trajectory("paper-sine"),
                    seed=1, duration=DURATION, rest=True, lost=lost, lost_kind=kind)


def _true_error(r: SimResult) -> np.ndarray:
    return r.data["x_d"] - r.data["y_true"]


def _me_true(r: SimResult) -> float:
    return float(np.max(np.abs(_true_error(r)[evaluation_mask(r.data, r.skip_s)])))


def _end_rest(r: SimResult) -> tuple[float, float]:
    """(rms about the mean, step-to-step rms) of u over the last REST_WINDOW_S, V."""
    u = r.data["u"][r.data["t"] >= r.data["t"][-1] - REST_WINDOW_S]
    return float(np.sqrt(np.mean((u - u.mean()) ** 2))), float(np.sqrt(np.mean(np.diff(u) ** 2)))


def lost_sample_effect(gains: str, controller: str, delay: float, kind: str,
                       t_lost: float | tuple[float, ...]) -> dict:
    """The figures the bound is on: Me with and without the miss (or misses), the largest departure
    of the true error from the no-miss run's (over the run and from LATE_S after the last miss), the
    command ripple at rest at the end of both runs."""
    lost = t_lost if isinstance(t_lost, tuple) else (t_lost,)
    r0 = _run(gains, controller, delay)
    r1 = _run(gains, controller, delay, lost, kind)
    e0, e1 = _true_error(r0), _true_error(r1)
    n = min(len(e0), len(e1))
    late = slice(round((max(lost) + LATE_S) / r0.data["t"][1]), n)
    dev = np.abs(np.nan_to_num(e1[:n] - e0[:n]))
    t = r1.data["t"]
    near = (t >= min(lost)) & (t <= max(lost) + LATE_S)
    return {"fault": r1.fault, "me0": _me_true(r0), "me1": _me_true(r1) if r1.fault is None else np.inf,
            "dev": float(dev.max()), "late": float(dev[late].max()) if r1.fault is None else np.inf,
            "u_peak": float(np.max(np.abs(r1.data["u"][near]))),
            "rest0": _end_rest(r0), "rest1": _end_rest(r1) if r1.fault is None else (np.inf, np.inf)}


def _check(f: dict) -> None:
    assert f["fault"] is None, f
    assert abs(f["me1"] - f["me0"]) <= ME_REL * f["me0"], f
    assert f["late"] <= LATE_TOL, f
    for a, b in zip(f["rest1"], f["rest0"], strict=True):
        assert a < HOLD_CHATTER_V or a <= (1 + REST_REL) * b, f


@pytest.mark.parametrize("gains,controller,delay", CASES)
def test_one_lost_sample_does_not_ring(gains: str, controller: str, delay: float) -> None:
    for kind in ("held", "repeated"):
        for t in LOST_AT:
            _check(lost_sample_effect(gains, controller, delay, kind, t))


def test_the_check_fails_on_a_ringing_loop() -> None:
    """The bound can fail: with the stale-sample check off (a repeated sample taken as fresh, as
    before), ASTSMC rings after the repeated sample at the peak velocity."""
    from hsa_rig.target.control import smc

    old = smc.STALE_DY
    smc.STALE_DY = float("inf")
    try:
        f = lost_sample_effect("bench-rest", "astsmc", 0.4e-3, "repeated", LOST_AT[1])
    finally:
        smc.STALE_DY = old
    with pytest.raises(AssertionError):
        _check(f)


# every other reading missing for 20 ms, as the CAN path showed it (issue 8): in the hold after arm
# and through paper-sine's peak velocity
BURSTS = tuple(tuple(t0 + 2e-3 * i for i in range(10)) for t0 in LOST_AT[:2])
ESO_CASES = [c for c in CASES if c[1] in ("smc", "astsmc")]
BURST_ME_MAX = 3.0  # Me through the peak velocity with a burst, at most this many times without


def _check_burst(f: dict, in_motion: bool) -> None:
    """No fault and a quiet rest at the end; in the hold, Me within ME_REL and the command off the
    valve's rail (under half of u_max from the first miss to LATE_S after the last). Through the
    peak velocity half the samples of 20 ms are gone and Me may grow, at most BURST_ME_MAX times: up
    to 2.6x (0.64 -> 1.68 mm) for bench's ASTSMC. The pointwise ``late`` bound is not applied: the
    bench SMC's error pattern shifts by up to 0.7 mm after a burst at an unchanged Me, and its
    command reaches 1.4 V in the hold (0.13 V without the burst); with the one-period gain every
    case but two railed at 10 V."""
    assert f["fault"] is None, f
    if in_motion:
        assert f["me1"] <= BURST_ME_MAX * f["me0"], f
    else:
        assert abs(f["me1"] - f["me0"]) <= ME_REL * f["me0"], f
        assert f["u_peak"] < 0.5 * _rig(0.0).valve.u_max, f
    for a, b in zip(f["rest1"], f["rest0"], strict=True):
        assert a < HOLD_CHATTER_V or a <= (1 + REST_REL) * b, f


@pytest.mark.parametrize("gains,controller,delay", ESO_CASES)
def test_alternate_lost_samples_do_not_diverge_the_observer(gains: str, controller: str,
                                                            delay: float) -> None:
    """Ten samples lost, each after one good one. (With the one-period gain after a lost sample
    the observer's error map is unstable for that pattern: target/control/eso.py
    ESO.update_after_loss.)"""
    for burst, in_motion in zip(BURSTS, (False, True), strict=True):
        _check_burst(lost_sample_effect(gains, controller, delay, "held", burst), in_motion)


def test_alternate_lost_samples_diverge_with_the_one_period_gain(monkeypatch) -> None:
    """The check above can fail: with the one-period gain after every lost sample (as before), bench's
    ASTSMC drives the valve to its rail in the hold after arm (2.3 mm off the no-miss run)."""
    from hsa_rig.target.control.eso import ESO

    monkeypatch.setattr(ESO, "update_after_loss", ESO.update)
    f = lost_sample_effect("bench", "astsmc", 0.4e-3, "held", BURSTS[0])
    assert f["u_peak"] >= 0.5 * _rig(0.0).valve.u_max, f  # the check's rail bound is what catches it


if __name__ == "__main__":  # the figures of the README's lost-sample table
    for g, c in [(g, c) for g in ("bench-rest", "bench") for c in ("pid", "pid_ff", "smc", "astsmc")] + [
            ("bench-spool", "smc"), ("bench-spool", "astsmc")]:
        for d in DELAYS:
            for kind in ("held", "repeated"):
                for t in LOST_AT:
                    f = lost_sample_effect(g, c, d, kind, t)
                    print(f"{g:11s} {c:7s} delay {d * 1e3:.1f} ms {kind:8s} t {t:.3f} s: Me "
                          f"{f['me0'] * 1e3:.3f} -> {f['me1'] * 1e3:.3f} mm, departure max "
                          f"{f['dev'] * 1e3:.3f} mm, after 50 ms "
                          f"{f['late'] * 1e3:.3f} mm, rest u {f['rest1'][0]:.4f} V rms, step "
                          f"{f['rest1'][1]:.4f} V rms "
                          f"(no miss {f['rest0'][0]:.4f}, {f['rest0'][1]:.4f}) fault {f['fault']}")
    for g, c, d in ESO_CASES:  # the README's burst figures
        for burst in BURSTS:
            f = lost_sample_effect(g, c, d, "held", burst)
            print(f"{g:11s} {c:7s} delay {d * 1e3:.1f} ms burst at {burst[0]:.3f} s: Me "
                  f"{f['me0'] * 1e3:.3f} -> {f['me1'] * 1e3:.3f} mm, after 50 ms {f['late'] * 1e3:.3f} mm, "
                  f"|u| peak {f['u_peak']:.3f} V, rest u {f['rest1'][0]:.4f} V rms (no miss "
                  f"{f['rest0'][0]:.4f}) fault {f['fault']}")


@pytest.mark.parametrize("controller", ["pid", "pid_ff"])
def test_a_pid_keeps_its_last_error_over_a_lost_sample(controller: str) -> None:
    """target/control/pid.py: on a missing (held) sample the PID keeps the last error and its
    derivative. The held y lags paper-sine's peak velocity by 3.8 mm; with it the true error
    departed 0.57 mm (PID) and 0.74 mm (PID-FF) from the no-miss run's, now 0.08 and 0.03 mm."""
    f = lost_sample_effect("bench-rest", controller, 0.4e-3, "held", LOST_AT[1])
    assert f["fault"] is None and f["dev"] < 0.15e-3, f
