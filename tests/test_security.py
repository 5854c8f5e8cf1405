"""Secured lab network: the PKI (host/pki.py) and zenoh's mutual TLS + access control built by
protocol/security.py, with real zenoh sessions on 127.0.0.1 (no daemon: a peer stands in for the
target with a queryable on ``hsa/rig1/cmd/**``, a telemetry publisher and the alive token).

Never skipped: a security property that is not checked does not hold. A denied query gets no reply
at all, so "denied" is asserted as no reply within 1 s beside a positive control in the same run.
"""

from __future__ import annotations

import json
import os
import re
import stat
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port  # tests/conftest.py
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from hsa_rig.host import pki
from hsa_rig.host.cli import main as host_main
from hsa_rig.protocol import keys, security

RIG = "rig1"
DENIED_WAIT = 1.0  # s: a denied query or sample never comes; a granted one comes within ms


# --- PKI round trip --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """A CA with one identity per role, made through the CLI as an operator would."""
    d = tmp_path_factory.mktemp("lab") / "sec"
    assert host_main(["pki", "init", str(d)]) == 0
    for name, role in (("rig1", "target"), ("alice", "operator"), ("vic", "viewer"), ("mallory", "operator"),
                       ("hub", "router")):
        assert host_main(["pki", "issue", str(d), name, "--role", role]) == 0
    return d


def test_pki_files_modes_and_roles(lab: Path, capsys) -> None:
    assert stat.S_IMODE(lab.stat().st_mode) == 0o700
    for key in ("ca.key", "rig1.key", "alice.key", "vic.key"):
        assert stat.S_IMODE((lab / key).stat().st_mode) == 0o600, key
    assert stat.S_IMODE((lab / "alice.crt").stat().st_mode) & 0o077 == 0o044  # certificates are public
    roles = security.load_roles(lab)
    assert {n: e["role"] for n, e in roles.items()} == {
        "rig1": "target", "alice": "operator", "vic": "viewer", "mallory": "operator", "hub": "router"}
    capsys.readouterr()
    assert host_main(["pki", "list", str(lab), "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == set(roles) and rows["vic"]["role"] == "viewer" and rows["vic"]["key"]
    assert host_main(["pki", "list", str(lab)]) == 0
    assert "alice" in capsys.readouterr().out


def test_certificates_are_v3_with_san_and_chain_to_the_ca(lab: Path) -> None:
    ca = x509.load_pem_x509_certificate((lab / "ca.crt").read_bytes())
    assert ca.version == x509.Version.v3
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, want in (("rig1", {"DNS:rig1", "DNS:localhost", "IP:127.0.0.1"}), ("alice", {"DNS:alice"})):
        cert = x509.load_pem_x509_certificate((lab / f"{name}.crt").read_bytes())
        assert cert.version == x509.Version.v3
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        got = {f"DNS:{v}" for v in san.get_values_for_type(x509.DNSName)} | \
              {f"IP:{v}" for v in san.get_values_for_type(x509.IPAddress)}
        assert got == want
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        cert.verify_directly_issued_by(ca)  # raises if not signed by our CA


def test_pki_refusals_change_nothing(lab: Path, tmp_path: Path, capsys) -> None:
    before = (lab / "roles.toml").read_text()
    assert host_main(["pki", "issue", str(lab), "alice", "--role", "viewer"]) == 2  # exists
    assert host_main(["pki", "issue", str(lab), "bad_name!", "--role", "viewer"]) == 2
    assert host_main(["pki", "issue", str(lab), "eve", "--role", "viewer", "--san", "URI:x"]) == 2
    assert host_main(["pki", "init", str(lab)]) == 2  # a CA is there already
    err = capsys.readouterr().err
    assert "exists" in err and "bad_name!" in err and "URI:x" in err
    assert (lab / "roles.toml").read_text() == before
    assert not (lab / "eve.key").exists() and not (lab / "eve.crt").exists()


def test_ca_key_kept_elsewhere(tmp_path: Path) -> None:
    d, offline = tmp_path / "sec", tmp_path / "usb" / "ca.key"
    offline.parent.mkdir()
    pki.init_ca(d, ca_key=offline)
    assert not (d / "ca.key").exists() and stat.S_IMODE(offline.stat().st_mode) == 0o600
    with pytest.raises(security.SecurityError, match="pass --ca-key"):
        pki.issue(d, "bob", "operator")
    assert not (d / "bob.key").exists() and "bob" not in security.load_roles(d)
    assert host_main(["pki", "issue", str(d), "bob", "--role", "operator", "--ca-key", str(offline)]) == 0
    assert security.identity_role(d, "bob") == "operator"


def test_pki_replace_reissues_a_name_and_its_roles_entry(tmp_path: Path, capsys) -> None:
    """``pki issue --replace``: a new key and certificate for an existing name, its roles.toml entry
    rewritten, every other entry as it was. The old certificate still chains to the CA (no
    revocation list: the output says so)."""
    d = tmp_path / "sec"
    pki.init_ca(d)
    for name, role in (("rig1", "target"), ("alice", "operator"), ("bob", "viewer")):
        pki.issue(d, name, role)
    old_key, old_crt = (d / "alice.key").read_bytes(), (d / "alice.crt").read_bytes()
    before = security.load_roles(d)
    capsys.readouterr()
    assert host_main(["pki", "issue", str(d), "alice", "--role", "operator", "--replace",
                      "--days", "30"]) == 0
    out = capsys.readouterr().out
    assert f"replaced serial {before['alice']['serial']}" in out and "no revocation list" in out, out
    after = security.load_roles(d)
    assert (d / "roles.toml").read_text().count('[identities."alice"]') == 1
    assert after["alice"]["serial"] != before["alice"]["serial"] and after["alice"]["role"] == "operator"
    assert {n: e for n, e in after.items() if n != "alice"} == \
        {n: e for n, e in before.items() if n != "alice"}
    assert (d / "alice.key").read_bytes() != old_key
    assert stat.S_IMODE((d / "alice.key").stat().st_mode) == 0o600
    ca = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    new = x509.load_pem_x509_certificate((d / "alice.crt").read_bytes())
    assert f"{new.serial_number:x}" == after["alice"]["serial"]
    new.verify_directly_issued_by(ca)
    x509.load_pem_x509_certificate(old_crt).verify_directly_issued_by(ca)  # still valid: said so above
    assert not list(d.glob(".*.new"))

    # a listener keeps its address SAN and a target its rig unless told otherwise; a dotted name
    # (a host name) is one key of roles.toml, and a comment above the next entry stays
    pki.issue(d, "hub.lab", "router", sans=["IP:10.0.0.2"])
    pki.issue(d, "bench2", "target", rig="rig2")
    with open(d / "roles.toml", "a") as f:
        f.write("# the last one\n")
    text = (d / "roles.toml").read_text()
    (d / "roles.toml").write_text(text.replace('\n[identities."bench2"]',
                                               '\n# bench 2, room 4\n[identities."bench2"]'))
    os.chmod(d / "roles.toml", 0o640)
    hub = pki.issue(d, "hub.lab", "router", replace=True)
    assert "IP:10.0.0.2" in hub.sans and "DNS:hub.lab" in hub.sans
    pki.issue(d, "bench2", "target", replace=True)
    roles = security.load_roles(d)
    assert roles["bench2"]["rig"] == "rig2" and roles["hub.lab"]["role"] == "router"
    assert "# bench 2, room 4\n" in (d / "roles.toml").read_text()
    assert stat.S_IMODE((d / "roles.toml").stat().st_mode) == 0o640

    # the new certificate opens a secured session to a target of this CA
    t = FakeTarget(d)
    try:
        s = _open_linked(_secured(d, "alice", connect=t.endpoint))
        try:
            assert _ask(s, "status", "alice") == [b"ok status"]
        finally:
            s.close()
    finally:
        t.close()

    # refused, nothing changed: a name not issued; an entry in a form it cannot take out alone
    roles_before = (d / "roles.toml").read_text()
    assert host_main(["pki", "issue", str(d), "carol", "--role", "viewer", "--replace"]) == 2
    assert "nothing to replace" in capsys.readouterr().err and not (d / "carol.crt").exists()
    (d / "roles.toml").write_text(roles_before + '\n[identities]\ndave = {role = "viewer"}\n')
    assert security.load_roles(d)["dave"] == {"role": "viewer"}
    pki_before = {p.name: p.read_bytes() for p in d.iterdir()}
    assert host_main(["pki", "issue", str(d), "dave", "--role", "viewer", "--replace"]) == 2
    assert "edit the file by hand" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in d.iterdir()} == pki_before


def test_roles_file_errors_name_the_bad_value(tmp_path: Path) -> None:
    d = tmp_path / "sec"
    pki.init_ca(d)
    for text, words in (('[identities.a]\nrole = "admin"\n', "got 'admin'"),
                        ('[identities.a]\nrig = "r1"\n', "it has none"),
                        ('[identities]\na = "operator"\n', "got 'operator'"),
                        ('[other]\nx = 1\n', "other")):
        (d / "roles.toml").write_text(text)
        with pytest.raises(security.SecurityError, match=re.escape(words)):
            security.load_roles(d)


# --- the access control block ----------------------------------------------------------------------


def test_acl_is_default_deny_and_names_every_identity(lab: Path) -> None:
    acl = security.access_control(security.load_roles(lab), RIG)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    cns = {cn for s in acl["subjects"] for cn in s["cert_common_names"]}
    assert cns == {"rig1", "alice", "vic", "mallory", "hub"}
    ids = {r["id"] for r in acl["rules"]}
    assert all(set(p["rules"]) <= ids for p in acl["policies"])
    viewer_queries = {k for r in acl["rules"] if r["id"] == "viewer-cmd" for k in r["key_exprs"]}
    assert viewer_queries == {"hsa/rig1/cmd/status", "hsa/rig1/cmd/config"}
    by_id = {r["id"]: r for r in acl["rules"]}
    policy_of = {p["id"]: p for p in acl["policies"]}
    subject_of = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    # the shared operator rules name no verb beyond the unnamed reads and estop: no cmd/* any more
    assert by_id["operator-cmd"]["key_exprs"] == [f"hsa/{RIG}/cmd/{v}" for v in ("status", "config", "estop")]
    assert by_id["operator-cmd-reply"]["key_exprs"] == by_id["operator-cmd"]["key_exprs"]
    for name, role, own in (("alice", "operator", [f"hsa/{RIG}/cmd/*/alice"]),
                            ("mallory", "operator", [f"hsa/{RIG}/cmd/*/mallory"]),
                            ("vic", "viewer", [f"hsa/{RIG}/cmd/status/vic", f"hsa/{RIG}/cmd/config/vic"])):
        q, rep = by_id[f"{role}-cmd:{name}"], by_id[f"{role}-cmd-reply:{name}"]
        assert (q["flows"], q["messages"], q["key_exprs"]) == (["ingress"], ["query"], own)
        assert (rep["flows"], rep["messages"], rep["key_exprs"]) == (["egress"], ["reply"], own)
        pol = policy_of[f"{role}:{name}"]
        assert subject_of[pol["subjects"][0]] == [name] and f"{role}-cmd:{name}" in pol["rules"]
    assert f"hsa/{RIG}/operator/alice_$*" in by_id["operator-token:alice"]["key_exprs"]
    assert "operator-token:vic" not in by_id  # a viewer holds no token
    # no rule lets a host query (or get replies on) every verb or every name
    for r in acl["rules"]:
        if r["id"].startswith(("operator", "viewer")) and {"query", "reply"} & set(r["messages"]):
            assert not any(k.endswith(("/cmd/*", "/cmd/**")) or k.startswith(f"hsa/{RIG}/cmd/*/*")
                           for k in r["key_exprs"]), r
    assert by_id["target-serve:rig1"]["key_exprs"] == [f"hsa/{RIG}/cmd/**"]
    assert by_id["target-commands:rig1"]["key_exprs"] == [f"hsa/{RIG}/cmd/**"]
    assert by_id["operator-cmd-routes"]["key_exprs"] == [f"hsa/{RIG}/cmd/**"]
    every = {r["id"]: r for r in security.access_control(security.load_roles(lab), None)["rules"]}
    assert every["operator-cmd:alice"]["key_exprs"] == ["hsa/*/cmd/*/alice"]  # a router: every rig
    assert security.command_key_exprs("vic", "viewer", "r2") == ["hsa/r2/cmd/status/vic",
                                                                 "hsa/r2/cmd/config/vic"]
    for bad in (("al ice", "operator"), ("a*", "operator"), ("al_ice", "viewer"), ("alice", "target")):
        with pytest.raises(security.SecurityError):
            security.command_key_exprs(*bad, RIG)
    with pytest.raises(security.SecurityError, match="role 'admin'"):
        security.access_control({"x": "admin"}, RIG)


def test_listen_refusals_and_token_identities() -> None:
    assert security.listen_refusal(["tcp/127.0.0.1:7447"], secured=False) is None
    line = security.listen_refusal(["tcp/0.0.0.0:7447"], secured=False)
    assert line and "--security DIR" in line and "--insecure" in line and "\n" not in line
    assert security.listen_refusal(["tcp/0.0.0.0:7447"], secured=False, insecure=True) is None
    assert "tcp/0.0.0.0:7447" in security.insecure_warning(["tcp/0.0.0.0:7447"])
    assert security.insecure_warning(["tcp/127.0.0.1:7447"]) is None
    assert security.listen_refusal(["tls/0.0.0.0:7447"], secured=True) is None
    assert "tls/HOST:PORT" in security.listen_refusal(["tcp/127.0.0.1:7447"], secured=True)
    held = {security.operator_host_id("alice", "pc-1-ab"), "pc-2-cd"}
    assert {security.token_identity(h) for h in held} == {"alice", None}
    with pytest.raises(ValueError):
        security.operator_host_id("al_ice", "x")
    long = security.operator_host_id("a" * 50, "1234-abcdef12-workstation")
    assert len(long) == 64 and security.token_identity(long) == "a" * 50


def test_a_tls_endpoint_without_security_is_refused_at_once(capsys, tmp_path: Path) -> None:
    """Not a connect that waits its whole timeout and then says the rig is unreachable."""
    from hsa_rig.host.client import RigClient

    with pytest.raises(ValueError, match=r"a tls/ endpoint needs --security DIR --identity NAME"):
        RigClient("tls/127.0.0.1:1", "rig1")
    assert host_main(["--connect", "tls/127.0.0.1:1", "--rig", "rig1", "status"]) == 2
    assert "needs --security" in capsys.readouterr().err
    # TLS settings of one's own are not refused: zenoh gets to try them (nobody listens there)
    from hsa_rig.host.client import RigUnreachable

    ca = tmp_path / "ca.pem"
    ca.write_text("not a certificate\n")
    own = tmp_path / "own.json5"
    own.write_text("{transport: {link: {tls: {root_ca_certificate: " + json.dumps(str(ca)) + "}}}}\n")
    tuning = tmp_path / "tuning.json5"
    tuning.write_text("{transport: {link: {tx: {lease: 2000}}}}\n")
    for items in ([f'transport/link/tls/root_ca_certificate="{ca}"'],
                  [f'transport/link={{tls: {{root_ca_certificate: "{ca}"}}}}'], [str(own)]):
        with pytest.raises(RigUnreachable) as exc:
            RigClient("tls/127.0.0.1:1", "rig1", zenoh_config=items, timeout=0.3)
        assert "needs --security" not in str(exc.value), exc.value
    # settings without a certificate are no TLS of one's own: refused at once, as with none
    for items in (["transport/link/tls/enable_mtls=false"], [str(tuning)]):
        with pytest.raises(ValueError, match=r"a tls/ endpoint needs --security"):
            RigClient("tls/127.0.0.1:1", "rig1", zenoh_config=items, timeout=0.3)


def test_loopback_endpoints() -> None:
    for ep in ("tcp/127.0.0.1:7447", "tls/localhost:7447", "tcp/[::1]:7447", "tls/127.0.0.2:1#iface=lo"):
        assert security.is_loopback_endpoint(ep), ep
    for ep in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tls/10.0.0.5:7447", "tls/rig1.lab:7447"):
        assert not security.is_loopback_endpoint(ep), ep


# --- real zenoh sessions ---------------------------------------------------------------------------


def _conf(mode: str = "peer", listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    c.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return c


def _secured(directory: Path, identity: str, acl_rig: str | None = None, **kw) -> zenoh.Config:
    """A session config secured the way the target (``acl_rig`` given) or a host will be."""
    c = _conf(**kw)
    for path, value in security.json5_inserts(directory, identity, rig=acl_rig, acl=acl_rig is not None):
        c.insert_json5(path, value)
    return c


class FakeTarget:
    """A peer doing what a target does on the wire: answers ``cmd/*``, publishes telemetry, holds
    ``alive`` and watches operator tokens; secured with the lab's ACL minus ``mallory``."""

    def __init__(self, lab: Path, host: str = "127.0.0.1", router: str | None = None) -> None:
        self.endpoint = f"tls/{host}:{free_port()}"
        roles = {n: e for n, e in security.load_roles(lab).items() if n != "mallory"}  # ours, not listed
        c = _conf(listen=self.endpoint, connect=router)
        for path, value in security.json5_inserts(lab, "rig1", acl=False):
            c.insert_json5(path, value)
        c.insert_json5("access_control", json.dumps(security.access_control(roles, RIG)))
        self.session = zenoh.open(c)
        self.verbs: list[str] = []
        self.claims: list[str | None] = []
        self.operators: set[str] = set()
        self.named: list[str | None] = []  # the identity in each query's key
        self._q = self.session.declare_queryable(keys.cmd_all(RIG), self._on_query)
        self.pub = self.session.declare_publisher(f"hsa/{RIG}/telemetry")
        self._token = self.session.liveliness().declare_token(f"hsa/{RIG}/alive")
        self._ops = self.session.liveliness().declare_subscriber(f"hsa/{RIG}/operator/**", self._on_op)

    def _on_query(self, q: zenoh.Query) -> None:
        verb, named = keys.command_of(RIG, str(q.key_expr)) or (str(q.key_expr), None)
        self.verbs.append(verb)
        self.named.append(named)
        self.claims.append(q.attachment.to_bytes().decode() if q.attachment is not None else None)
        q.reply(q.key_expr, f"ok {verb}".encode())

    def _on_op(self, s: zenoh.Sample) -> None:
        (self.operators.add if s.kind == zenoh.SampleKind.PUT else self.operators.discard)(str(s.key_expr))

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def target(lab: Path):
    t = FakeTarget(lab)
    yield t
    t.close()


def _open_linked(conf: zenoh.Config, within: float = 3.0, to: str = "peer") -> zenoh.Session:
    """A session opened with ``conf``, once it has a link to a ``to`` ("peer" or "router")."""
    s = zenoh.open(conf)
    linked = s.info.peers_zid if to == "peer" else s.info.routers_zid
    deadline = time.monotonic() + within
    while not list(linked()):
        if time.monotonic() > deadline:
            s.close()
            raise AssertionError(f"no {'link' if to == 'peer' else 'router'} within {within:g} s")
        time.sleep(0.01)
    return s


def _ask(s: zenoh.Session, verb: str, name: str | None = None) -> list[bytes]:
    """The replies to ``cmd/<verb>`` (``name``: ``cmd/<verb>/<name>``, a key chunk as given, even
    a wildcard)."""
    key = f"hsa/{RIG}/cmd/{verb}" + (f"/{name}" if name else "")
    return [r.ok.payload.to_bytes() for r in s.get(key, timeout=DENIED_WAIT) if r.ok]


def _telemetry(s: zenoh.Session, target: FakeTarget) -> list[bytes]:
    got: list[bytes] = []
    sub = s.declare_subscriber(f"hsa/{RIG}/telemetry", lambda x: got.append(x.payload.to_bytes()))
    time.sleep(0.3)  # the subscription reaches the target
    for i in range(5):
        target.pub.put(b"t%d" % i)
    deadline = time.monotonic() + DENIED_WAIT
    while len(got) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    sub.undeclare()
    return got


def test_operator_is_answered_and_holds_a_token(lab: Path, target: FakeTarget) -> None:
    s = _open_linked(_secured(lab, "alice", connect=target.endpoint))
    try:
        n = len(target.verbs)
        assert _ask(s, "arm", "alice") == [b"ok arm"]  # a commanding verb under its own name only
        assert _ask(s, "status", "alice") == [b"ok status"]
        assert _ask(s, "status") == [b"ok status"] and _ask(s, "config") == [b"ok config"]
        assert _ask(s, "estop") == [b"ok estop"]  # an estop needs no name
        assert list(zip(target.verbs[n:], target.named[n:], strict=True)) == [
            ("arm", "alice"), ("status", "alice"), ("status", None), ("config", None), ("estop", None)]
        # another's name, no name, or a wildcard for the name (it includes others'): denied
        for verb, name in (("arm", None), ("gains", None), ("arm", "vic"), ("gains", "mallory"),
                           ("arm", "*"), ("arm", "al$*"), ("**", None)):
            assert _ask(s, verb, name) == [], (verb, name)
        assert len(target.verbs) == n + 5  # the target never saw them
        assert _telemetry(s, target) == [b"t0", b"t1", b"t2", b"t3", b"t4"]
        mine = f"hsa/{RIG}/operator/{security.operator_host_id('alice', 'pc-1-ab')}"
        tok = s.liveliness().declare_token(mine)
        forged = s.liveliness().declare_token(f"hsa/{RIG}/operator/vic_pc-1-ab")  # another's name
        bare = s.liveliness().declare_token(f"hsa/{RIG}/operator/pc-1-ab")  # no name at all
        deadline = time.monotonic() + DENIED_WAIT
        while mine not in target.operators and time.monotonic() < deadline:
            time.sleep(0.01)
        assert mine in target.operators
        time.sleep(0.2)
        assert target.operators == {mine}
        assert security.token_identity(mine.rsplit("/", 1)[1]) == "alice"
        start = keys.cmd(RIG, "start", "alice")
        assert [r.ok for r in s.get(start, attachment=b"alice", timeout=DENIED_WAIT)]
        assert (target.named[-1], target.claims[-1]) == ("alice", "alice")
        forged.undeclare()
        bare.undeclare()
        replies = s.liveliness().get(f"hsa/{RIG}/alive", timeout=DENIED_WAIT)
        alive = [str(r.ok.key_expr) for r in replies if r.ok]
        assert alive == [f"hsa/{RIG}/alive"]
        tok.undeclare()
    finally:
        s.close()


def test_viewer_watches_but_cannot_arm(lab: Path, target: FakeTarget) -> None:
    s = _open_linked(_secured(lab, "vic", connect=target.endpoint))
    try:
        assert _ask(s, "status") == [b"ok status"]
        assert _ask(s, "config") == [b"ok config"]
        assert _ask(s, "status", "vic") == [b"ok status"] and _ask(s, "config", "vic") == [b"ok config"]
        assert target.named[-2:] == ["vic", "vic"]
        assert _telemetry(s, target) == [b"t0", b"t1", b"t2", b"t3", b"t4"]
        n = len(target.verbs)
        t0 = time.monotonic()
        asks = [("arm", None), ("start", None), ("gains", None), ("estop", None), ("arm", "vic"),
                ("gains", "vic"), ("estop", "vic"), ("status", "alice")]
        for verb, name in asks:
            assert _ask(s, verb, name) == [], (verb, name)
        assert time.monotonic() - t0 < len(asks) * DENIED_WAIT + 1.0  # no hang: each within its timeout
        assert target.verbs[n:] == []  # the target never saw them
        # kept in a name: a dropped token object is undeclared at once
        tok = s.liveliness().declare_token(f"hsa/{RIG}/operator/{security.operator_host_id('vic', 'pc-2')}")
        time.sleep(DENIED_WAIT)  # a viewer cannot hold the rig
        assert not any("vic" in k for k in target.operators)
        tok.undeclare()
    finally:
        s.close()


def test_a_viewers_host_refuses_its_commands_at_once(lab: Path, target: FakeTarget, capsys) -> None:
    """The access control drops a viewer's arm or estop without a reply: its host refuses them
    itself (not_permitted, exit 4), naming the role, instead of waiting out its timeout."""
    from hsa_rig.host.client import CommandRefused, RigClient

    with RigClient(target.endpoint, RIG, security=lab, identity="vic", timeout=3.0) as c:
        n = len(target.verbs)
        for verb in ("estop", "arm", "reset"):
            with pytest.raises(CommandRefused, match="vic is a viewer, which may send only status and") as ei:
                c.request(verb)
            assert ei.value.code == "not_permitted" and "not sent" in ei.value.message
        assert target.verbs[n:] == []  # refused before anything was sent: no wait for a reply
    assert host_main(["--connect", target.endpoint, "--rig", RIG, "--security", str(lab), "--identity", "vic",
                      "estop"]) == 4
    assert "not_permitted: vic is a viewer" in capsys.readouterr().err


def test_our_ca_but_no_role_gets_nothing(lab: Path, target: FakeTarget) -> None:
    s = _open_linked(_secured(lab, "mallory", connect=target.endpoint))  # TLS accepts it: same CA
    try:
        assert _ask(s, "status") == [] and _ask(s, "arm") == [] and _ask(s, "arm", "mallory") == []
        assert _telemetry(s, target) == []
    finally:
        s.close()


def _refused(conf: zenoh.Config, target: FakeTarget) -> None:
    """No link: a client-mode session fails to open, a peer-mode one opens alone and gets nothing."""
    conf.insert_json5("mode", '"client"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    conf.insert_json5("mode", '"peer"')
    s = zenoh.open(conf)
    try:
        time.sleep(0.5)
        assert list(s.info.peers_zid()) == []
        assert _ask(s, "status") == []
    finally:
        s.close()


def test_client_without_certificate_is_refused(lab: Path, target: FakeTarget) -> None:
    c = _conf(connect=target.endpoint)
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(lab / "ca.crt")))
    _refused(c, target)
    _open_linked(_secured(lab, "alice", connect=target.endpoint)).close()  # same target, with one


def test_plain_tcp_to_the_tls_port_is_refused(lab: Path, target: FakeTarget) -> None:
    _refused(_conf(connect=target.endpoint.replace("tls/", "tcp/")), target)


def test_certificate_of_another_ca_is_refused(lab: Path, target: FakeTarget, tmp_path: Path) -> None:
    other = tmp_path / "other"
    pki.init_ca(other)
    pki.issue(other, "alice", "operator")  # same name, other CA
    tls = security.tls_settings(other, "alice")
    tls["root_ca_certificate"] = str(lab / "ca.crt")  # it even trusts our CA: the target must refuse it
    c = _conf(connect=target.endpoint)
    c.insert_json5("transport/link/tls", json.dumps(tls))
    _refused(c, target)


def test_server_name_is_checked_and_localhost_works(lab: Path) -> None:
    """A listener must hold a certificate for the address it is reached at: the target's has
    localhost and 127.0.0.1; alice's (no loopback SAN) listening on 127.0.0.1 is refused."""
    t = FakeTarget(lab, host="localhost")
    try:
        s = _open_linked(_secured(lab, "alice", connect=t.endpoint))
        assert _ask(s, "arm", "alice") == [b"ok arm"]
        s.close()
    finally:
        t.close()
    ep = f"tls/127.0.0.1:{free_port()}"
    impostor = zenoh.open(_secured(lab, "alice", acl_rig=RIG, listen=ep))
    try:
        c = _secured(lab, "vic", connect=ep)
        c.insert_json5("mode", '"client"')
        with pytest.raises(zenoh.ZError):
            zenoh.open(c).close()
    finally:
        impostor.close()


def test_through_a_router_the_roles_hold(lab: Path) -> None:
    """A zenoh router applies the same roles (access_control for every rig) to the nodes connected
    to it; the target behind it trusts the router's certificate and sees only the router."""
    ep = f"tls/127.0.0.1:{free_port()}"
    c = _conf(mode="router", listen=ep)
    for path, value in security.json5_inserts(lab, "hub", rig=None):
        c.insert_json5(path, value)
    router = zenoh.open(c)
    t = FakeTarget(lab, router=ep)
    try:
        time.sleep(0.3)  # the target's declarations reach the router
        alice = _open_linked(_secured(lab, "alice", connect=ep, mode="client"), to="router")
        vic = _open_linked(_secured(lab, "vic", connect=ep, mode="client"), to="router")
        assert _ask(alice, "arm", "alice") == [b"ok arm"]
        assert _ask(vic, "status", "vic") == [b"ok status"]
        assert _ask(vic, "arm", "vic") == [] and _ask(alice, "arm") == []
        assert _ask(alice, "gains", "vic") == []
        assert list(zip(t.verbs, t.named, strict=True)) == [("arm", "alice"), ("status", "vic")]
        assert _telemetry(vic, t) == [b"t0", b"t1", b"t2", b"t3", b"t4"]
        mine = f"hsa/{RIG}/operator/{security.operator_host_id('alice', 'pc-9')}"
        theirs = f"hsa/{RIG}/operator/{security.operator_host_id('vic', 'pc-9')}"
        held = [alice.liveliness().declare_token(mine), vic.liveliness().declare_token(theirs)]  # kept:
        # a dropped token object is undeclared at once
        deadline = time.monotonic() + DENIED_WAIT
        while mine not in t.operators and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        assert t.operators == {mine}
        for tok in held:
            tok.undeclare()
        alice.close()
        vic.close()
    finally:
        t.close()
        router.close()


def test_secured_session_opens_no_plain_tcp(lab: Path) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(_secured(lab, "rig1", acl_rig=RIG, listen=f"tcp/127.0.0.1:{free_port()}")).close()


def test_identity_errors_name_the_problem(lab: Path) -> None:
    with pytest.raises(security.SecurityError, match="'nobody' is not in"):
        security.tls_settings(lab, "nobody")
    with pytest.raises(security.SecurityError, match="no roles file"):
        security.load_roles(lab.parent)
    assert security.no_reply_message("vic") == "no reply: not permitted for vic, or the rig is unreachable"


def test_a_bad_own_certificate_is_refused_before_any_link(lab: Path, tmp_path: Path, capsys) -> None:
    """protocol/security.py check_own_certificate: a certificate of another CA, a key that is not its
    certificate's, or an expired certificate is refused at once, naming the file and the reason
    (zenoh would fail every handshake, and a host would wait its whole timeout to say only that
    the rig is unreachable)."""
    import datetime as dt
    import shutil

    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    d = tmp_path / "sec"
    shutil.copytree(lab, d)
    security.check_own_certificate(d, "alice")  # as issued: good
    t0 = time.perf_counter()
    security.check_own_certificate(d, "vic")
    took = time.perf_counter() - t0
    other = tmp_path / "other"
    pki.init_ca(other)
    pki.issue(other, "alice", "operator")
    for f in ("alice.crt", "alice.key"):
        shutil.copy(other / f, d / f)
    with pytest.raises(security.SecurityError, match=r"alice.crt does not verify against .*ca.crt: unable "
                                                     r"to get local issuer certificate; it is not signed"):
        security.tls_settings(d, "alice")
    t1 = time.monotonic()
    assert host_main(["--security", str(d), "--identity", "alice", "--connect", "tls/127.0.0.1:1",
                      "--rig", "rig1", "--timeout", "5", "status"]) == 2
    assert time.monotonic() - t1 < 2.0 and "does not verify" in capsys.readouterr().err  # not the timeout
    shutil.copy(lab / "alice.crt", d / "alice.crt")
    shutil.copy(lab / "vic.key", d / "alice.key")
    with pytest.raises(security.SecurityError, match=r"alice.key is not the key of .*alice.crt"):
        security.tls_settings(d, "alice")

    # signed by our CA, made by hand: dates and purposes (ExtendedKeyUsage) as given
    ca_cert = x509.load_pem_x509_certificate((lab / "ca.crt").read_bytes())
    ca_key = serialization.load_pem_private_key((lab / "ca.key").read_bytes(), password=None)
    now = dt.datetime.now(dt.UTC)

    def forge(name: str, days: tuple[int, int], eku: list | None) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
             .issuer_name(ca_cert.subject).public_key(key.public_key())
             .serial_number(x509.random_serial_number())
             .not_valid_before(now + dt.timedelta(days=days[0]))
             .not_valid_after(now + dt.timedelta(days=days[1]))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True))
        if eku is not None:
            b = b.add_extension(x509.ExtendedKeyUsage(eku), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        (d / f"{name}.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (d / f"{name}.key").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                          serialization.PrivateFormat.PKCS8,
                                                          serialization.NoEncryption()))

    client_only = [ExtendedKeyUsageOID.CLIENT_AUTH]
    for eku in (None, client_only):  # expired, whatever its purposes
        forge("alice", (-10, -1), eku)
        with pytest.raises(security.SecurityError, match=r"certificate has expired; re-issue it: hsa-host "
                                                         r"pki issue .* alice --role operator --replace"):
            security.tls_settings(d, "alice")
    forge("alice", (-1, 10), None)
    security.tls_settings(d, "alice")  # no ExtendedKeyUsage at all: every purpose
    forge("alice", (1, 10), None)
    with pytest.raises(security.SecurityError, match=r"not yet valid; check this PC's clock"):
        security.tls_settings(d, "alice")
    # clientAuth only: an operator connects, so it may; a target listens, so it may not
    forge("alice", (-1, 10), client_only)
    security.tls_settings(d, "alice")
    forge("rig1", (-1, 10), client_only)
    with pytest.raises(security.SecurityError, match=r"rig1.crt is not for serverAuth, which a target needs"):
        security.tls_settings(d, "rig1")
    print(f"\ncheck_own_certificate took {took * 1e3:.1f} ms")


# --- the target's side (target/access.py) and the session builder -------------------------------


def test_target_access_setup_and_refusals(lab: Path) -> None:
    from hsa_rig.target import access

    a = access.setup(["tls/127.0.0.1:7447"], [], RIG, lab, "rig1")
    assert a.secured and a.identity == "rig1"
    assert a.status() == {"tls": True, "identity": "rig1", "warning": None}
    acl = security.access_control(security.load_roles(lab), RIG)
    assert dict(a.inserts)["access_control"] == json.dumps(acl)
    plain = access.setup(["tcp/127.0.0.1:7447"], [], RIG)
    assert plain.inserts == [] and not plain.secured
    wide = access.setup(["tcp/0.0.0.0:7447"], [], RIG, insecure=True)
    assert "INSECURE" in wide.status()["warning"]
    for kw, says in (
        ({"listen": ["tcp/0.0.0.0:7447"]}, "--security DIR"),
        ({"connect": ["tcp/10.0.0.2:7447"]}, "--connect tcp/10.0.0.2:7447"),
        ({"directory": lab, "identity": "rig1", "connect": ["tcp/127.0.0.1:1"]}, "tls/HOST:PORT"),
        ({"directory": lab, "identity": "alice"}, "needs a target identity"),
        ({"directory": lab, "identity": "rig1", "rig": "rig2"}, "not --rig rig2"),
        ({"directory": lab}, "give --identity"),
        ({"identity": "rig1"}, "--identity needs --security"),
        ({"directory": lab, "identity": "rig1", "insecure": True}, "give one"),
        ({"listen": ["nonsense"]}, "PROTOCOL/HOST:PORT"),
    ):
        args = {"listen": ["tls/127.0.0.1:7447"] if "directory" in kw else ["tcp/127.0.0.1:7447"],
                "connect": [], "rig": RIG, **kw}
        with pytest.raises(security.SecurityError, match=re.escape(says)):
            access.setup(args.pop("listen"), args.pop("connect"), args.pop("rig"), **args)


def test_session_builder_takes_the_security_settings(lab: Path) -> None:
    from hsa_rig.protocol.session import session_config

    c = session_config(listen="tls/127.0.0.1:1", security=security.json5_inserts(lab, "rig1", rig=RIG))
    assert json.loads(c.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(c.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(c.get_json("access_control/default_permission")) == "deny"
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000  # the rest of transport kept
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    r = session_config(mode="router", listen="tcp/127.0.0.1:1")
    assert json.loads(r.get_json("mode")) == "router"


def test_a_query_nobody_answers_is_no_reply_not_a_bad_payload() -> None:
    """zenoh ends a query whose queryable does not answer in time with an error reply whose payload
    is ``Timeout``: the client says no reply (RigUnreachable, exit 3), not a refusal."""
    from hsa_rig.host.client import RigClient, RigUnreachable
    from hsa_rig.protocol.session import session_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    silent = zenoh.open(session_config(listen=ep))
    held: list = []  # queries kept unanswered (a dropped one would be finalised at once)
    q = silent.declare_queryable(f"hsa/{RIG}/cmd/*", held.append)
    try:
        with RigClient(ep, rig=RIG, timeout=0.5, operator=False) as c:
            replies = list(c.session.get(f"hsa/{RIG}/cmd/status", timeout=0.5))
            assert [r.err.payload.to_bytes() for r in replies if r.err is not None] == [b"Timeout"]
            t0 = time.monotonic()
            with pytest.raises(RigUnreachable, match="no reply") as exc:
                c.status()
            assert "Timeout" not in str(exc.value) and time.monotonic() - t0 < 0.5 + DENIED_WAIT
    finally:
        held.clear()
        q.undeclare()
        silent.close()


def test_recovery_traffic_passes_a_secured_router(lab: Path) -> None:
    """zenoh.ext's recovery (protocol/streams.py: the cache's heartbeat and replies on
    ``<stream>/@adv/**``, a verbatim chunk no ``**`` matches) reaches an operator through a secured
    router as it does straight from the target: the router's and the target's rules name those keys."""
    from hsa_rig.protocol import streams

    ep = f"tls/127.0.0.1:{free_port()}"
    c = _conf(mode="router", listen=ep)
    for path, value in security.json5_inserts(lab, "hub", rig=None):
        c.insert_json5(path, value)
    router = zenoh.open(c)
    tep = f"tls/127.0.0.1:{free_port()}"
    tgt = zenoh.open(_secured(lab, "rig1", acl_rig=RIG, listen=tep, connect=ep))
    pub = streams.declare_publisher(tgt, f"hsa/{RIG}/telemetry", cache=10)
    got = {}
    try:
        time.sleep(0.3)
        for i in range(3):
            pub.put(b"x%d" % i)
        for how, conf in (("direct", _secured(lab, "alice", connect=tep)),
                          ("router", _secured(lab, "alice", connect=ep, mode="client"))):
            s = _open_linked(conf, to="peer" if how == "direct" else "router")
            beats: list[int] = []
            sub = s.declare_subscriber(f"hsa/{RIG}/telemetry/@adv/pub/**",
                                       lambda _s, beats=beats: beats.append(1))
            time.sleep(1.5)  # the heartbeat comes every 0.5 s
            sub.undeclare()
            cached = [r for r in s.get(f"hsa/{RIG}/telemetry/@adv/**", timeout=1.0,
                                       accept_replies=zenoh.ReplyKeyExpr.ANY) if r.ok is not None]
            got[how] = (len(beats), len(cached))
            s.close()
    finally:
        tgt.close()
        router.close()
    assert all(b > 0 and n > 0 for b, n in got.values()), f"(heartbeats, cache replies): {got}"
