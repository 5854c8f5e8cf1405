"""hsa-target's --zenoh-config (protocol/session.py): overrides and a file reach its session, a bad
item is exit 2 naming it, a TOML [target] zenoh_config adds to the command line's."""

from __future__ import annotations

import subprocess

import pytest
from hsa_rig.drivers.config import CONFIG_DIR
from hsa_rig.host.client import RigClient
from hsa_rig.host.launch import TargetStartError, start_target, target_command

pytestmark = pytest.mark.integration


def test_target_zenoh_config_items(tmp_path):
    with start_target(["--priority", "0", "--zenoh-config", str(CONFIG_DIR / "zenoh" / "target.json5"),
                       "--zenoh-config", "transport/link/tx/lease=3000"], log_path=tmp_path / "t.log") as tp:
        with RigClient(tp.endpoint, rig=tp.rig, timeout=3.0, operator=False) as c:
            assert c.status()["state"] == "IDLE"
        assert tp.stop() == 0
    with pytest.raises(TargetStartError, match=r"transport/link/tx/lease=soon: expected array, boolean"):
        start_target(["--zenoh-config", "transport/link/tx/lease=soon"], log_path=tmp_path / "t2.log")
    cfg = tmp_path / "t.toml"
    cfg.write_text('[target]\nzenoh_config = "scouting/gossip/enabled=true"\n')
    r = subprocess.run([*target_command(), "--config", str(cfg)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "scouting/gossip/enabled stays false" in r.stderr
