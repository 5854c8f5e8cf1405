"""Offline closed-loop simulation: the target's cycle on a virtual clock, as fast as it runs.

Same code as the rig (README.md, Architecture: one cycle, three clocks): ``target.cycle.Cycle``
stepping the controller against the HAL's ``sim`` backend, driven by the same commands
(target/commands.py) through the same ``Cycle.apply``. Only the clock differs: here the next cycle
starts as soon as the last one is done.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from hsa_rig.drivers.config import RigConfig, load_rig, reference_name
from hsa_rig.drivers.registry import make_backend
from hsa_rig.drivers.testing import FaultyHAL
from hsa_rig.host.analysis import indices_of_run, rest_ripple, window_indices
from hsa_rig.target.commands import Arm, Command, Result, SetTrajectory, Start, Stop
from hsa_rig.target.control import load_gains, make_controller
from hsa_rig.target.control.trajectory import MultiSine, Sine, load_trajectory
from hsa_rig.target.cycle import LANDING_S, Cycle, Mode
from hsa_rig.target.safety import Safety

# The paper's Table 2 (mm): (Me, mu_e, sigma_e) per reference and controller.
PAPER_TABLE2: dict[str, dict[str, tuple[float, float, float]]] = {
    "paper-sine": {"pid": (6.147, 1.682, 1.225), "smc": (5.023, 1.459, 1.111),
                   "astsmc": (3.145, 0.881, 0.595)},
    "paper-multisine": {"pid": (20.471, 3.909, 3.825), "smc": (14.237, 2.267, 2.463),
                        "astsmc": (8.690, 1.556, 1.435)},
}


HOLD_S = 0.5  # s ARMED at rest before the trajectory starts (observer and adaptation settle)
REST_S = 0.5  # s ARMED at rest after the landing when a run measures rest ripple (``rest=True``)
MAX_REST_S = 60.0  # s: the longest hold ``simulate(rest_s=...)`` takes
PERIODIC = (Sine, MultiSine)  # references that may run for any duration (issue 11 point 2)


def extended(trajectory, duration: float | None):
    """``trajectory`` running for ``duration`` s: a periodic one (sine, multi-sine) is continued
    beyond its nominal duration (a copy, the preset is unchanged); any other type keeps its own end
    (after it the rig lands and holds, as on the target)."""
    if duration is None or not isinstance(trajectory, PERIODIC) or duration <= trajectory.duration:
        return trajectory
    t = copy.copy(trajectory)
    t.duration = float(duration)
    return t


@dataclass
class SimResult:
    rig: str
    reference: str
    controller: str
    data: dict[str, np.ndarray]
    indices: dict[str, float]
    wall_s: float
    skip_s: float
    fault: str | None = None
    gains: dict[str, float] = field(default_factory=dict)
    windows: list[dict[str, float]] | None = None
    rest: list[dict[str, float]] | None = None

    def row(self) -> dict:
        """The ``sim --json`` row (metres)."""
        paper = PAPER_TABLE2.get(self.reference, {}).get(self.controller)
        return {
            "rig": self.rig,
            "reference": self.reference,
            "controller": self.controller,
            **self.indices,
            "paper": [v * 1e-3 for v in paper] if paper else None,
            **({"windows": self.windows} if self.windows is not None else {}),
            **({"rest": self.rest} if self.rest is not None else {}),
        }


def simulate(rig: RigConfig, controller: str, gains: Mapping[str, float], trajectory, *,
             reference_name: str = "", duration: float | None = None, seed: int = 0,
             settle: float = HOLD_S, backend: str = "sim",
             backend_options: Mapping[str, object] | None = None, windows: float | None = None,
             rest: bool = False, plant_rig: RigConfig | None = None, lost: Sequence[float] = (),
             lost_kind: str = "held", rest_s: float = REST_S) -> SimResult:
    """Run one closed loop: ``settle`` s ARMED at rest, then the trajectory to its end.

    The indices are taken over RUNNING samples after the trajectory's fade-in. A fault ends the
    run early; the result then carries it and infinite indices. A periodic reference runs for any
    ``duration`` (:func:`extended`). ``windows`` (s): also the indices per window of that length
    from the end of the fade-in (``SimResult.windows``, host/analysis.py ``window_indices``).
    ``rest``: after the trajectory, the landing and ``rest_s`` (default REST_S) s of hold are
    simulated too, and the ripple of every hold is measured (``SimResult.rest``, host/analysis.py
    ``rest_ripple``).

    ``plant_rig``: the rig the backend simulates (a perturbed plant, bench/bench_robustness.py); the
    controller, its nominal model and the safety limits stay those of ``rig``. ``lost``: times (s on
    the cycle clock) at which one A/D sample is lost, through drivers/testing.py's FaultyHAL around
    the backend: ``lost_kind`` "held" (marked not ok, the last good values held: a missing frame) or
    "repeated" (the previous sample again, marked ok: a stale reading no check can tell).
    """
    if lost_kind not in LOST_KINDS:
        raise ValueError(f"lost_kind must be one of {', '.join(LOST_KINDS)}, got {lost_kind!r}")
    if not (math.isfinite(rest_s) and 0.0 < rest_s <= MAX_REST_S):
        raise ValueError(f"rest_s must be in (0, {MAX_REST_S:g}] s, got {rest_s!r}")
    trajectory = extended(trajectory, duration)
    dt = rig.dt
    fade = float(getattr(trajectory, "fade_in", 0.0))
    hal = make_backend(backend, plant_rig or rig, backend_options or {}, seed)
    faults = _lost_schedule(lost, lost_kind, dt)
    if faults:
        hal = FaultyHAL(hal)
    # the same commands, through the same Cycle.apply, as the rig gets them over the wire
    cycle = Cycle(hal, make_controller(controller, rig, gains, dt), Safety(rig), dt)
    run_for = trajectory.duration if duration is None else duration
    if not math.isfinite(run_for):
        raise ValueError("an endless trajectory needs --duration")
    n_settle = max(1, round(settle / dt))
    n_run = round(run_for / dt)
    rows = []
    step = cycle.step if not faults else _faulty_step(cycle, hal, faults)
    t0 = time.perf_counter()
    rows.append(step())
    for cmd in (SetTrajectory(trajectory=trajectory, info={"name": reference_name}), Arm()):
        _must(cycle.apply(cmd), cmd)
    for _ in range(n_settle):
        rows.append(step())
        if cycle.mode == Mode.FAULT:  # the hold itself faulted (an unstable gain set): a failed run
            break
    if cycle.mode != Mode.FAULT:
        _must(cycle.apply(Start()), Start())
        for _ in range(n_run):
            rows.append(step())
            if cycle.mode == Mode.FAULT:
                break
    if rest and cycle.mode != Mode.FAULT:
        if cycle.mode == Mode.RUNNING:  # cut short by ``duration``: stopped as an operator would
            _must(cycle.apply(Stop()), Stop())
        # the landing (as long as the fade-in, else LANDING_S; target/cycle.py), then the hold
        for _ in range(round(((fade if fade > 0 else LANDING_S) + rest_s) / dt)):
            rows.append(step())
            if cycle.mode == Mode.FAULT:
                break
    wall = time.perf_counter() - t0
    arr = np.array(rows, dtype=float)
    data = {name: arr[:, i] for i, name in enumerate(cycle.layout.fields)}
    if cycle.fault is None:
        indices = indices_of_run(data, skip=fade)
    else:
        indices = dict.fromkeys(("max_abs_error", "mean_abs_error", "std_error", "std_abs_error"), math.inf)
    win = window_indices(data, windows, skip=fade) if windows and cycle.fault is None else None
    rip = rest_ripple(data, rig.dt) if rest else None
    return SimResult(rig.name, reference_name, controller, data, indices, wall, fade, cycle.fault,
                     dict(cycle.controller.gains), win, rip)


LOST_KINDS = ("held", "repeated")


def _lost_schedule(lost: Sequence[float], kind: str, dt: float) -> dict[int, str]:
    """Cycle index -> FaultyHAL action for one lost sample at each time in ``lost``."""
    out: dict[int, str] = {}
    for t in lost:
        if not (math.isfinite(t) and t >= dt):
            raise ValueError(f"lost: a lost sample's time must be >= one period ({dt:g} s), got {t!r}")
        k = round(t / dt)
        if kind == "held":
            out[k] = "bad"
        else:  # FaultyHAL.stick() freezes from the next reading on: stick at k-1, release after k
            out[k - 1] = "stick"
            out[k + 1] = "unstick"
    return out


def _faulty_step(cycle: Cycle, hal: FaultyHAL, faults: dict[int, str]):
    def step() -> tuple:
        act = faults.get(cycle.k)
        if act == "bad":
            hal.bad_readings(1)
        elif act == "stick":
            hal.stick()
        elif act == "unstick":
            hal.unstick()
        return cycle.step()

    return step


def _must(res: Result, cmd: Command) -> None:
    if not res.ok:
        raise RuntimeError(f"offline run: {cmd.verb} refused: {res.code}: {res.message}")


def simulate_named(rig: str, controller: str, trajectory: str, gains: str | None = None,
                   duration: float | None = None, seed: int = 0) -> SimResult:
    """Convenience: everything by preset name or path (as the CLI takes them)."""
    rc = load_rig(rig)
    g = load_gains(gains or rc.name, controller)
    traj = load_trajectory(trajectory)
    return simulate(rc, controller, g, traj, reference_name=reference_name(trajectory), duration=duration,
                    seed=seed)
