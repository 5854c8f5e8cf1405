"""Fair gain tuning: one procedure, the same budget for every controller.

Procedure (``hsa-host tune``), identical for PID, SMC and ASTSMC:

1. Start from the controller's gains in a start set (default: the rig's own gain file).
2. Search the tunable gains (those the controller's ``GAINS`` mark ``tunable``, in their order) in
   log space with a (1+1) evolution strategy: a candidate multiplies each gain by
   ``exp(sigma * N(0, 1))`` (clipped to the gain's admissible range); it replaces the incumbent if
   its cost is lower. Step size by the 1/5 success rule (x1.5 on success, x0.904 on failure),
   sigma0 = 0.5, seeded.
3. Cost of a candidate: closed-loop simulations (host.sim.simulate, the rig's stated disturbances
   and mismatch) on *training* trajectories that are not evaluated references (``--trajectory``
   repeated; one alone let the search fit gains to its spectrum that failed on another), each
   under the seeds of ``--seeds K`` (base .. base+K-1; a seed other than 0 draws other phases of the
   load force, flow disturbance and bulk-modulus drift, and other sensor noise). Each run holds
   ARMED for 0.5 s (host.sim.HOLD_S, as every offline run), then runs the trajectory. Per run
   ``J = mean|e| + 0.2 max|e|`` over the RUNNING samples after the fade-in, in metres. The cost is
   the mean over the trajectories of the worst run over the seeds (a gain set tuned on one
   disturbance phase alone proved fragile on others). A run costs infinity if it faults, keeps the
   valve saturated (|u| >= 0.99 u_max) on more than 2 % of its samples, or chatters while holding
   still (rms of the step-to-step change of u over the hold above 0.1 V, 1 % of the range), or has
   an adaptive gain that grows over the hold by more than 2 % (ASTSMC with mu below the noise of s:
   alpha then climbs for as long as the rig runs, until the loop rings): gains that track only by
   bang-bang control, hum at rest or drift to instability are not gains a lab would run.
   Quiet at rest (issue 11 point 3), on every seed evaluated: each run also lands and holds
   host.sim.REST_S s after the trajectory, and in both holds (after arm, after the landing) the
   command ripple (rms of u about its mean) and the true position's peak to peak are measured
   (host/analysis.py ``rest_ripple``) against the goals 0.05 V rms and 20 um. Over a goal, J is
   multiplied by 1 + the sum of the relative excesses over the holds, (u_rms - 0.05 V) / 0.05 V and
   (y_pp - 20 um) / 20 um: a penalty, not a refusal, so the search can still move when no gain set
   in reach meets the goals.
   The search seed (``--seed``: the candidates' random steps) is separate from the disturbance
   seeds (``--disturbance-seeds``, default 100..100+K-1 with K = ``--seeds``).
4. ``--budget N`` candidates in all (the start point included), each costing K simulations. When
   the step size has collapsed (sigma < 0.02) the search restarts around the incumbent with sigma0.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hsa_rig.drivers.config import RigConfig
from hsa_rig.host.analysis import REST_U_RMS, REST_Y_PP, evaluation_mask
from hsa_rig.host.sim import HOLD_S, simulate
from hsa_rig.target.control import CONTROLLERS, controller_class

SIGMA0 = 0.5
SIGMA_MIN = 0.02
SAT_LIMIT = 0.02  # fraction of RUNNING samples with a saturated valve
HOLD_CHATTER_V = 0.1  # rms step-to-step change of u while holding
ALPHA_HOLD_GROWTH = 1.02  # the most an adaptive gain may grow over the hold


@dataclass
class TuneResult:
    controller: str
    gains: dict[str, float]
    cost: float
    start_cost: float
    evaluations: int
    history: list[float]


def rest_penalty(holds: Sequence[Mapping]) -> float:
    """Sum over the holds of the relative excess of the command ripple and the position peak to peak
    over their goals (0 when every hold meets both)."""
    return sum(max(0.0, h["u_rms"] / REST_U_RMS - 1.0) + max(0.0, h["y_pp"] / REST_Y_PP - 1.0) for h in holds)


def cost_of(rig: RigConfig, controller: str, gains: Mapping[str, float], trajs: Sequence,
            seeds: Sequence[int]) -> float:
    """Mean over ``trajs`` of the worst J over ``seeds`` (inf for a fault, saturation or chatter)."""
    total = 0.0
    for traj in trajs:
        worst = 0.0
        for s in seeds:
            worst = max(worst, _cost_one(rig, controller, gains, traj, s))
            if worst == math.inf:
                return math.inf
        total += worst
    return total / len(trajs)


def _cost_one(rig: RigConfig, controller: str, gains: Mapping[str, float], traj, seed: int) -> float:
    try:
        r = simulate(rig, controller, gains, traj, seed=seed, settle=HOLD_S, rest=True)
    except (ValueError, ArithmeticError):
        return math.inf
    if r.fault is not None:
        return math.inf
    m = evaluation_mask(r.data, r.skip_s)
    u = r.data["u"][m]
    if np.mean(np.abs(u) >= 0.99 * rig.valve.u_max) > SAT_LIMIT:
        return math.inf
    held = r.data["state"] == 1
    hold = np.diff(r.data["u"][held][: round(HOLD_S / rig.dt)])
    if hold.size and math.sqrt(float(np.mean(hold * hold))) > HOLD_CHATTER_V:
        return math.inf
    # an adaptive gain that grows while the rig holds still (|s| above mu on noise alone) grows
    # without end over a long run, until the loop rings at the Nyquist rate: refuse it
    alpha = r.data["alpha"][held][: round(HOLD_S / rig.dt)]
    if alpha.size and np.isfinite(alpha).all() and alpha[-1] > ALPHA_HOLD_GROWTH * alpha[0]:
        return math.inf
    j = r.indices["mean_abs_error"] + 0.2 * r.indices["max_abs_error"]
    return j * (1.0 + rest_penalty(r.rest or []))


def tune(rig: RigConfig, controller: str, start: Mapping[str, float], trajs: Sequence, budget: int,
         seed: int = 100, n_seeds: int = 3,
         progress: Callable[[int, float, float], None] | None = None,
         disturbance_seeds: Sequence[int] | None = None) -> TuneResult:
    """The search of the module docstring: ``seed`` seeds the search's steps; each candidate runs on
    ``disturbance_seeds`` (default ``seed .. seed + n_seeds - 1``)."""
    if budget < 1:
        raise ValueError("budget must be >= 1 evaluation")
    cls = controller_class(controller)
    # the gains the search moves, in declaration order; the others (filter constants, bounds) stay
    names = list(cls.tunable_gains())
    if not names:
        raise ValueError(f"tune: controller {controller!r} declares no tunable gain")
    rng = random.Random(seed)
    seeds = list(disturbance_seeds) if disturbance_seeds is not None else list(range(seed, seed + n_seeds))
    if not seeds:
        raise ValueError("tune: no disturbance seed")
    best = dict(start)
    best_cost = cost_of(rig, controller, best, trajs, seeds)
    start_cost = best_cost
    history = [best_cost]
    sigma = SIGMA0
    for i in range(1, budget):
        cand = dict(best)
        for g in names:
            spec = cls.GAINS[g]
            x = best[g] * math.exp(sigma * rng.gauss(0.0, 1.0)) if best[g] > 0 else spec.lo
            cand[g] = min(max(x, spec.lo if spec.lo > 0 else 1e-12), spec.hi)
        c = cost_of(rig, controller, cand, trajs, seeds)
        if c < best_cost:
            best, best_cost = cand, c
            sigma *= 1.5
        else:
            sigma *= 1.5 ** -0.25
        if sigma < SIGMA_MIN:
            sigma = SIGMA0
        history.append(best_cost)
        if progress:
            progress(i + 1, best_cost, sigma)
    return TuneResult(controller, best, best_cost, start_cost, budget, history)


def write_gain_section(path: Path, controller: str, gains: Mapping[str, float], comment: str) -> None:
    """Replace (or add) the ``[controller]`` table of a gain-set TOML, keeping the other tables.

    Comment lines ``# <name>: ...`` belong to the table ``<name>`` they introduce: the old ones of
    ``controller`` go with its old table, the others stay where they are.
    """
    lines = path.read_text().splitlines() if path.exists() else []
    own = f"# {controller}:"
    others = tuple(f"# {c}:" for c in CONTROLLERS if c != controller)
    out: list[str] = []
    skip = False
    for ln in lines:
        s = ln.strip()
        if s.startswith("[") and s.endswith("]"):
            skip = s == f"[{controller}]"
            if skip:
                continue
        elif s.startswith(others):
            skip = False  # the next table's introduction
        if not skip and not s.startswith(own):
            out.append(ln)
    while out and not out[-1].strip():
        out.pop()
    if out:
        out.append("")
    out.extend(f"{own} {c}" for c in comment.splitlines())
    out.append(f"[{controller}]")
    out.extend(f"{k} = {float(v)!r}" for k, v in gains.items())
    path.write_text("\n".join(out) + "\n")
