"""Driving a Cycle in tests the way every clock does: typed commands through ``Cycle.apply``."""

from __future__ import annotations

from hsa_rig.target.commands import Arm, Command, Reset, SetTrajectory, Start, Stop
from hsa_rig.target.cycle import Cycle


def must(c: Cycle, cmd: Command) -> dict:
    """Apply ``cmd``; fail the test (naming the refusal) unless it was applied."""
    r = c.apply(cmd)
    assert r.ok, f"{cmd.verb} refused: {r.code}: {r.message}"
    return r.fields


def arm(c: Cycle) -> dict:
    return must(c, Arm())


def start(c: Cycle, traj, fade_in: float | None = None) -> dict:
    """Load ``traj`` (with ``fade_in`` s if given) and start it."""
    if fade_in is not None:
        traj.fade_in = float(fade_in)
    must(c, SetTrajectory(trajectory=traj, info={"name": getattr(traj, "name", "")}))
    return must(c, Start())


def stop(c: Cycle) -> dict:
    return must(c, Stop())


def reset(c: Cycle) -> dict:
    return must(c, Reset())
