"""The one zenoh configuration builder (protocol/session.py): layers, KEY=VALUE overrides and their
refusals, the documented json5 files agreeing with it, and real sessions built by it on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from hsa_rig.drivers.config import CONFIG_DIR
from hsa_rig.host.launch import free_port
from hsa_rig.protocol.session import (
    KEEP_ALIVE,
    LEASE_MS,
    ZenohConfigError,
    config_from_items,
    session_config,
    split_items,
)

HOST = [str(Path(sys.executable).parent / "hsa-host")]
KEYS = ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled",
        "scouting/gossip/enabled", "transport/link/tx/lease", "transport/link/tx/keep_alive")


def values(conf: zenoh.Config) -> dict:
    return {k: json.loads(conf.get_json(k)) for k in KEYS}


def test_defaults_are_the_rigs():
    v = values(session_config(connect="tcp/127.0.0.1:7447"))
    assert v == {"mode": "peer", "listen/endpoints": [], "connect/endpoints": ["tcp/127.0.0.1:7447"],
                 "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
                 "transport/link/tx/lease": LEASE_MS, "transport/link/tx/keep_alive": KEEP_ALIVE}
    assert (LEASE_MS, KEEP_ALIVE) == (1000, 4)
    v = values(session_config(mode="client", listen=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]))
    assert v["mode"] == "client" and v["listen/endpoints"] == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


@pytest.mark.parametrize("name,side", [("host.json5", "connect"), ("target.json5", "listen")])
def test_documented_files_agree_with_the_builder(name: str, side: str):
    ep = "tcp/127.0.0.1:7447"
    from_file = values(session_config(file=CONFIG_DIR / "zenoh" / name))
    assert from_file == values(session_config(**{side: ep}))


def test_overrides_apply_last_and_parse_as_json5(tmp_path):
    conf = session_config(connect="tcp/127.0.0.1:1", overrides=[
        "transport/link/tx/lease=2500", ("connect/endpoints", "['tcp/127.0.0.1:2']"), "mode = 'client'"])
    v = values(conf)
    assert v["transport/link/tx/lease"] == 2500 and v["connect/endpoints"] == ["tcp/127.0.0.1:2"]
    assert v["mode"] == "client"
    # over a file, too; scouting the file does not mention (zenoh's default: on) is turned off
    f = tmp_path / "mine.json5"
    f.write_text("{ mode: 'peer', listen: { endpoints: [] } }")
    assert json.loads(zenoh.Config.from_file(str(f)).get_json("scouting/multicast/enabled")) is not False
    v = values(config_from_items([str(f), "transport/link/tx/keep_alive=8"]))
    assert v["transport/link/tx/keep_alive"] == 8 and v["transport/link/tx/lease"] != LEASE_MS  # the file's
    assert v["scouting/multicast/enabled"] is False and v["scouting/gossip/enabled"] is False


@pytest.mark.parametrize("item,words", [
    ("nosuch/key=1", "--zenoh-config nosuch/key=1: not a key of zenoh's configuration"),
    ('transport/link/tx/lease="abc"', 'transport/link/tx/lease="abc": error parsing number'),
    ("transport/link/tx/lease={bad", "transport/link/tx/lease={bad: expected array, boolean, null, number"),
    ("mode='bogus'", "mode='bogus': unknown variant `bogus`"),
    ("scouting/multicast/enabled=true", "scouting/multicast/enabled stays false"),
    ("scouting/gossip/enabled=true", "scouting/gossip/enabled stays false"),
    ("scouting={gossip:{enabled:false}}", "stays false"),  # the object replaced: multicast back on
    ("lease=", "expected KEY=VALUE"),
    ("=1", "expected KEY=VALUE"),
])
def test_bad_override_is_one_clear_error_naming_it(item: str, words: str):
    with pytest.raises(ZenohConfigError) as ei:
        session_config(overrides=[item])
    msg = str(ei.value)
    assert words in msg and "\n" not in msg and "Json5Err" not in msg and ".rs:" not in msg, msg


def test_items_split_into_one_file_and_overrides(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{mode: 'peer', bad")
    assert split_items([str(f), "a/b=1", "c=[1,2]"]) == (str(f), [("a/b", "1"), ("c", "[1,2]")])
    with pytest.raises(ZenohConfigError, match="a second file"):
        split_items([str(f), "other.json5"])
    with pytest.raises(ZenohConfigError, match=r"z.json5: expected boolean or null \(at line:column 1:8\)"):
        config_from_items([str(f)])
    with pytest.raises(ZenohConfigError, match="nope.json5"):
        config_from_items(["nope.json5"])
    with pytest.raises(ZenohConfigError, match="mode 'bogus'"):
        session_config(mode="bogus")  # peer and client for hosts and targets, router for hsa-router


def test_two_real_sessions_built_by_it_talk_on_loopback():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(session_config(listen=ep)) as a, \
            zenoh.open(session_config(connect=ep, overrides=["transport/link/tx/lease=3000"])) as b:
        got: list[str] = []
        sub = a.declare_subscriber("hsa/test/session", lambda s: got.append(s.payload.to_string()))
        deadline = time.monotonic() + 5
        while not list(b.info.peers_zid()) and time.monotonic() < deadline:
            time.sleep(0.01)
        while not got and time.monotonic() < deadline:
            b.put("hsa/test/session", "hello")
            time.sleep(0.05)
        sub.undeclare()
        assert got and got[0] == "hello"


def test_host_cli_refuses_a_bad_zenoh_setting_in_one_line():
    r = subprocess.run([*HOST, "--zenoh-config", "transport/link/tx/leese=5", "status"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "transport/link/tx/leese=5: not a key" in r.stderr and "Traceback" not in r.stderr
