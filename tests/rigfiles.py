"""Rig files the integration tests need beside the presets."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tolerant_rig(tmp: Path) -> Path:
    """The bench rig with a lenient overrun policy, for tests about the host, not loop timing.

    On this 2-core VM, with other processes busy (each hsa-host process costs ~0.2 s of CPU), the
    target's loop has been seen to start 5-15 ms late a few times a second (another target thread
    holding the GIL is preempted); the bench policy (50 missed in 1000 cycles) would then trip
    `overrun` while ARMED or RUNNING. Loop timing is measured in bench/.
    """
    src = (ROOT / "configs" / "rig" / "bench.toml").read_text()
    assert "overrun_max = 50" in src
    p = tmp / "bench-tolerant.toml"
    p.write_text(src.replace("overrun_max = 50", "overrun_max = 900"))
    return p
