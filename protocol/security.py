"""A secured lab network: who may do what, as zenoh's own TLS and access control settings.

Zenoh authenticates and authorises; this module only says how. A security directory (made by
``hsa-host pki``, see host/pki.py) holds the CA certificate ``ca.crt``, one ``NAME.crt`` /
``NAME.key`` pair per identity, and ``roles.toml`` mapping each certificate common name to a role:

- ``operator``: queries every verb under its own name, ``hsa/<rig>/cmd/<verb>/NAME``
  (:func:`command_key_exprs`; without a name only ``cmd/status``, ``cmd/config`` and
  ``cmd/estop``), holds operator liveliness tokens (only ``operator/NAME_...``, its own name in
  front: :func:`operator_host_id`), watches telemetry, status, events and the rig's liveliness;
- ``viewer``: watches telemetry, status, events and liveliness, queries ``cmd/status`` and
  ``cmd/config`` only (without a name, or under its own: ``cmd/status/NAME``), holds no operator
  token (it must not keep a rig's loop alive);
- ``target``: publishes what a target publishes and answers ``cmd/**`` for its own rig;
- ``router``: a zenoh router that relays for the others (it enforces the roles of the nodes
  connected to it, so a node behind it sees only the router's name).

Zenoh tells a queryable nothing of who sent a query, and its access control sees key expressions
only (not attachments), so the identity of a request is bound to its key: only the certificate NAME
may query ``cmd/*/NAME``, and a secured target takes the name in the key as the sender
(target/comms.py). Everything else is denied (``default_permission: deny``): a certificate of our CA
whose name is not in roles.toml gets nothing, a certificate of another CA or none at all gets no
link (mutual TLS).

The functions return plain json5-able dicts; a session config takes them with
``conf.insert_json5("access_control", json.dumps(acl))`` and
``conf.insert_json5("transport/link/tls", json.dumps(tls))`` (:func:`json5_inserts` lists them).
A denied query gets no reply at all, so a client on a secured link says so with
:func:`no_reply_message`.
"""

from __future__ import annotations

import ipaddress
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hsa_rig.protocol import keys

ROLES = ("target", "operator", "viewer", "router")
ROLES_FILE = "roles.toml"
CA_CERT = "ca.crt"
CA_KEY = "ca.key"

# a certificate common name and DNS subject alternative name: letters, digits, '-', '.'
_NAME = keys.IDENTITY

# zenoh 1.x ACL message kinds (zenoh-config AclMessage)
# read-only verbs a viewer may send; the verbs a request may name no identity in its key for
# (status and config carry nothing to attribute, and an estop is never refused for who sent it)
VIEWER_VERBS = ("status", "config")
ANONYMOUS_VERBS = {"operator": ("status", "config", "estop"), "viewer": VIEWER_VERBS}

_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
             "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class SecurityError(ValueError):
    """A security directory, identity or role that cannot be used; the message names it."""


def check_name(name: str) -> str:
    """Return ``name`` if it can be a certificate common name and a DNS name, else raise."""
    if not isinstance(name, str) or not _NAME.match(name) or ".." in name:
        raise SecurityError(f"identity {name!r}: use 1-64 of letters, digits, '-', '.' "
                            "(starting and ending with a letter or digit)")
    return name


def cert_path(directory: str | Path, name: str) -> Path:
    return Path(directory) / f"{check_name(name)}.crt"


def key_path(directory: str | Path, name: str) -> Path:
    return Path(directory) / f"{check_name(name)}.key"


def load_roles(directory: str | Path) -> dict[str, dict[str, Any]]:
    """``roles.toml`` of a security directory: ``{name: {"role": ..., "rig": ...?, ...}}``.

    Raises SecurityError naming the file and the entry when it is missing or malformed."""
    path = Path(directory) / ROLES_FILE
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SecurityError(f"{path}: no roles file (make the directory with 'hsa-host pki init')") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SecurityError(f"{path}: {exc}") from None
    table = raw.get("identities", {})
    if not isinstance(table, dict) or set(raw) - {"identities"}:
        extra = sorted(set(raw) - {"identities"})
        raise SecurityError(f"{path}: expected only an [identities.NAME] table per identity"
                            + (f", got {', '.join(map(repr, extra))}" if extra else
                               f", got identities = {table!r}"))
    out: dict[str, dict[str, Any]] = {}
    for name, entry in table.items():
        try:
            check_name(name)
        except SecurityError as exc:
            raise SecurityError(f"{path}: {exc}") from None
        if not isinstance(entry, dict):
            raise SecurityError(f"{path}: identities.{name}: expected a table with a role, got {entry!r}")
        if entry.get("role") not in ROLES:
            got = f"got {entry['role']!r}" if "role" in entry else "it has none"
            raise SecurityError(f"{path}: identities.{name}: role must be one of {', '.join(ROLES)}, {got}")
        if "rig" in entry:
            try:
                keys.check_id(entry["rig"])
            except ValueError as exc:
                raise SecurityError(f"{path}: identities.{name}: {exc}") from None
        out[name] = dict(entry)
    return out


def identity_role(directory: str | Path, name: str) -> str:
    """The role of ``name`` in the directory's roles.toml, after checking its certificate and key
    files are there. Raises SecurityError naming what is missing."""
    roles = load_roles(directory)
    if check_name(name) not in roles:
        raise SecurityError(f"identity {name!r} is not in {Path(directory) / ROLES_FILE} "
                            f"(issue it with 'hsa-host pki issue {directory} {name} --role ROLE')")
    for p in (Path(directory) / CA_CERT, cert_path(directory, name), key_path(directory, name)):
        if not p.is_file():
            raise SecurityError(f"identity {name!r}: {p} is missing")
    return str(roles[name]["role"])


# --- TLS -------------------------------------------------------------------------------------------


# OpenSSL's X509_V_ERR_* codes the hints of check_own_certificate tell apart
_NOT_YET_VALID, _EXPIRED, _PURPOSE = 9, 10, 26
_OTHER_CA = frozenset({2, 7, 18, 19, 20, 21})  # no issuer here, bad signature, self-signed


def _handshake(server, client) -> None:
    """A TLS handshake between two contexts in memory; raises what either side raises."""
    import ssl

    to_server, from_server, to_client, from_client = (ssl.MemoryBIO() for _ in range(4))
    srv = server.wrap_bio(to_server, from_server, server_side=True)
    cli = client.wrap_bio(to_client, from_client)
    for _ in range(8):  # TLS 1.3 takes two rounds, 1.2 three
        done = 0
        for end, out, to_peer in ((cli, from_client, to_server), (srv, from_server, to_client)):
            try:
                end.do_handshake()
                done += 1
            except ssl.SSLWantReadError:
                pass
            to_peer.write(out.read())
        if done == 2:
            return
    raise ssl.SSLError("the handshake did not complete")


def check_own_certificate(directory: str | Path, identity: str, role: str | None = None) -> None:
    """Check, before any link is tried, that ``NAME.key`` is the key of ``NAME.crt`` and that the
    certificate verifies against the directory's ``ca.crt`` now (signed by it, within its dates),
    as a server's certificate and as a client's: otherwise zenoh fails every handshake, and a host
    waits its whole timeout to say only that the rig is unreachable. A purpose the certificate
    lacks (made elsewhere, without serverAuth or clientAuth) is refused only where the role needs
    it: a target or router listens (serverAuth); every node connects (clientAuth) unless it only
    listens. Two TLS handshakes with itself in memory (stdlib :mod:`ssl`: a rig PC has no
    ``cryptography``): 5 ms on this VM. Raises SecurityError naming the file and the reason."""
    import ssl

    d = Path(directory)
    ca, crt, key = d / CA_CERT, cert_path(d, identity), key_path(d, identity)
    who = f"identity {identity!r}"

    def contexts(side: str):  # the certificate presented by ``side``, verified by the other
        me = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER if side == "server" else ssl.PROTOCOL_TLS_CLIENT)
        peer = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT if side == "server" else ssl.PROTOCOL_TLS_SERVER)
        try:
            me.load_cert_chain(str(crt), str(key))
        except ssl.SSLError as exc:
            raise SecurityError(f"{who}: {key} is not the key of {crt}, or either is not PEM "
                                f"({exc.reason or exc})") from None
        except OSError as exc:
            raise SecurityError(f"{who}: cannot read {crt} or {key}: {exc.strerror or exc}") from None
        try:
            peer.load_verify_locations(cafile=str(ca))
        except ssl.SSLError as exc:
            raise SecurityError(f"{ca}: not a PEM CA certificate ({exc.reason or exc})") from None
        except OSError as exc:
            raise SecurityError(f"cannot read {ca}: {exc.strerror or exc}") from None
        peer.check_hostname = False  # the name is zenoh's check at connect (verify_name_on_connect)
        if side == "client":
            peer.verify_mode = ssl.CERT_REQUIRED
            me.check_hostname, me.verify_mode = False, ssl.CERT_NONE  # only its certificate is judged
            peer.load_cert_chain(str(crt), str(key))  # a server must show one: the same, not judged
        else:
            me.verify_mode = ssl.CERT_NONE
        return (me, peer) if side == "server" else (peer, me)

    needs = {"server": role in ("target", "router"), "client": role != "router"}
    lacking = []
    for side in ("server", "client"):
        try:
            _handshake(*contexts(side))
        except ssl.SSLCertVerificationError as exc:
            code, why = exc.verify_code, str(exc.verify_message)
            if code == _PURPOSE:
                lacking.append(side)
                continue
            hint = (f"re-issue it: hsa-host pki issue {directory} {identity} --role {role or 'ROLE'} "
                    f"--replace (or, if {ca} itself expired, make a new CA)" if code == _EXPIRED else
                    "check this PC's clock" if code == _NOT_YET_VALID else
                    f"it is not signed by {ca} (another lab's CA, or made by hand?)" if code in _OTHER_CA
                    else "")
            raise SecurityError(f"{who}: {crt} does not verify against {ca}: {why}"
                                + (f"; {hint}" if hint else "")) from None
        except ssl.SSLError as exc:
            raise SecurityError(f"{who}: a TLS handshake with {crt} against {ca} failed: "
                                f"{exc.reason or exc}") from None
    bad = [side for side in lacking if needs[side]] or (lacking if len(lacking) == 2 else [])
    if bad:
        use = " and ".join({"server": "serverAuth", "client": "clientAuth"}[b] for b in bad)
        raise SecurityError(f"{who}: {crt} is not for {use}, which a {role or 'node'} needs "
                            "(issue it with hsa-host pki issue)")


def tls_settings(directory: str | Path, identity: str) -> dict[str, Any]:
    """zenoh's ``transport/link/tls`` block for ``identity``: our CA as the only root, the identity's
    certificate and key on both the listening and the connecting side, mutual TLS, and the server
    name checked against the listener's certificate (SAN) when connecting.

    The same block serves a listener (target, router) and a connecting client (host): zenoh reads
    ``listen_*`` when it accepts and ``connect_*`` when it opens a link. Raises SecurityError when
    the identity is unknown, a file is missing, or its certificate is not good now
    (:func:`check_own_certificate`)."""
    role = identity_role(directory, identity)
    check_own_certificate(directory, identity, role)
    d = Path(directory).resolve()
    crt, key = str(cert_path(d, identity)), str(key_path(d, identity))
    return {
        "root_ca_certificate": str(d / CA_CERT),
        "listen_certificate": crt,
        "listen_private_key": key,
        "connect_certificate": crt,
        "connect_private_key": key,
        "enable_mtls": True,
        "verify_name_on_connect": True,
        # a certificate past its date ends the link (not only new ones): the lab's re-issue bites
        "close_link_on_expiration": True,
    }


def secured_config(directory: str | Path, identity: str, rig: str | None = None,
                   acl: bool = True) -> dict[str, Any]:
    """The security part of a session config as one json5-able dict to merge into it: TLS as the
    only link protocol (a plain TCP endpoint fails to open), :func:`tls_settings`, and, for a node
    that others connect to (target, router: ``acl=True``), :func:`access_control` from roles.toml
    for ``rig`` (None: every rig, for a router)."""
    tls = tls_settings(directory, identity)
    out: dict[str, Any] = {"transport": {"link": {"protocols": ["tls"], "tls": tls}}}
    if acl:
        out["access_control"] = access_control(load_roles(directory), rig)
    return out


def json5_inserts(directory: str | Path, identity: str, rig: str | None = None,
                  acl: bool = True) -> list[tuple[str, str]]:
    """:func:`secured_config` as ``(path, json)`` pairs for ``zenoh.Config.insert_json5``, one per
    leaf section, so the rest of ``transport`` (lease, keep-alive) keeps what the config had."""
    sec = secured_config(directory, identity, rig, acl)
    link = sec["transport"]["link"]
    out = [("transport/link/protocols", json.dumps(link["protocols"])),
           ("transport/link/tls", json.dumps(link["tls"]))]
    if "access_control" in sec:
        out.append(("access_control", json.dumps(sec["access_control"])))
    return out


# --- access control --------------------------------------------------------------------------------


def _rule(rid: str, flow: str, messages: tuple[str, ...], key_exprs: list[str]) -> dict[str, Any]:
    assert all(m in _MESSAGES for m in messages), messages
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": key_exprs}


def _recovery_rules(role: str, r: str, watcher: bool) -> list[dict[str, Any]]:
    """zenoh.ext's advanced publisher and subscriber (protocol/streams.py) talk on
    ``<stream>/@adv/**`` (the cache's queryable and liveliness token, its heartbeat, the recovery
    queries and their replies, which carry the stream's own key). A verbatim ``@adv`` chunk is
    matched by no ``**``: it is named. ``watcher``: the rules of a host that subscribes (as seen by
    the target or router: ingress from it), else of the target that publishes."""
    adv = [f"{r}/telemetry/@adv/**", f"{r}/events/@adv/**"]
    data = [f"{r}/telemetry", f"{r}/events", *adv]
    asks = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
    tells = ("put", "reply", "liveliness_token", "declare_queryable")
    ours, theirs = ("ingress", "egress") if watcher else ("egress", "ingress")
    return [_rule(f"{role}-recovery-asks", ours, asks, adv),
            _rule(f"{role}-recovery-answers", theirs, tells, data)]


def _watch_rules(role: str, r: str) -> list[dict[str, Any]]:
    """What an operator and a viewer both get: telemetry, status, events and the liveliness of the
    rig and its operators (seen from the node that applies the rules: ingress = from them)."""
    streams = [f"{r}/telemetry", f"{r}/status", f"{r}/events"]
    lively = [f"{r}/alive", f"{r}/operator/**"]
    return [
        _rule(f"{role}-subscribe", "ingress", ("declare_subscriber",), streams),
        _rule(f"{role}-streams", "egress", ("put",), streams),
        *_recovery_rules(role, r, watcher=True),
        _rule(f"{role}-watch-liveliness", "ingress", ("declare_liveliness_subscriber", "liveliness_query"),
              lively),
        _rule(f"{role}-liveliness", "egress", ("liveliness_token",), [f"{r}/alive", f"{r}/operator/*"]),
        _rule(f"{role}-cmd-routes", "egress", ("declare_queryable",), [f"{r}/cmd/**"]),
        _rule(f"{role}-operator-watch", "egress", ("declare_liveliness_subscriber",), [f"{r}/operator/**"]),
    ]


def role_rules(role: str, rig: str | None = None) -> list[dict[str, Any]]:
    """The allow rules of one role for ``rig`` (None: every rig, ``hsa/*``), as seen by the node
    that applies them (a target or a router): ``ingress`` is what the remote sends, ``egress`` what
    it receives."""
    r = keys.root(rig) if rig is not None else f"{keys.PREFIX}/*"
    if role == "operator":  # its named commands: identity_rules
        anonymous = [f"{r}/cmd/{v}" for v in ANONYMOUS_VERBS["operator"]]
        return [
            _rule("operator-cmd", "ingress", ("query",), anonymous),
            _rule("operator-cmd-reply", "egress", ("reply",), anonymous),
            *_watch_rules("operator", r),
        ]
    if role == "viewer":  # its named reads: identity_rules
        anonymous = [f"{r}/cmd/{v}" for v in ANONYMOUS_VERBS["viewer"]]
        return [
            _rule("viewer-cmd", "ingress", ("query",), anonymous),
            _rule("viewer-cmd-reply", "egress", ("reply",), anonymous),
            *_watch_rules("viewer", r),
        ]
    if role == "target":
        streams = [f"{r}/telemetry", f"{r}/status", f"{r}/events"]
        return [
            _rule("target-publish", "ingress", ("put",), streams),
            _rule("target-serve", "ingress", ("declare_queryable", "reply"), [f"{r}/cmd/**"]),
            _rule("target-alive", "ingress", ("liveliness_token",), [f"{r}/alive"]),
            _rule("target-watch-operators", "ingress", ("declare_liveliness_subscriber", "liveliness_query"),
                  [f"{r}/operator/**"]),
            _rule("target-commands", "egress", ("query",), [f"{r}/cmd/**"]),
            _rule("target-subscribers", "egress", ("declare_subscriber",), streams),
            _rule("target-operators", "egress", ("liveliness_token",), [f"{r}/operator/*"]),
            _rule("target-alive-watch", "egress", ("declare_liveliness_subscriber",), [f"{r}/alive"]),
            # its start's duplicate check (target/daemon.py duplicate_refusal): is the rig id taken?
            _rule("target-alive-ask", "ingress", ("liveliness_query",), [f"{r}/alive"]),
            _rule("target-alive-answer", "egress", ("liveliness_token",), [f"{r}/alive"]),
            *_recovery_rules("target", r, watcher=False),
        ]
    if role == "router":
        # a verbatim @adv chunk is matched by no ** (_recovery_rules): named for recovery through it
        everything = [f"{keys.PREFIX}/**", f"{keys.PREFIX}/*/telemetry/@adv/**",
                      f"{keys.PREFIX}/*/events/@adv/**"]
        return [_rule(f"router-{flow}", flow, _MESSAGES, everything) for flow in ("ingress", "egress")]
    raise SecurityError(f"role {role!r}: use one of {', '.join(ROLES)}")


def operator_host_id(identity: str, session: str) -> str:
    """The operator liveliness token's host id on a secured link: ``IDENTITY_SESSION`` (an identity
    has no ``_``, so the prefix is unambiguous). The ACL lets an operator declare only tokens with
    its own certificate's name in front, so the target can trust :func:`token_identity`. The session
    part is cut to fit a key chunk (64 characters); keep its unique part (pid, random) in front."""
    room = 64 - len(check_name(identity)) - 1
    if room < 4:
        raise SecurityError(f"identity {identity!r}: too long to name an operator session (at most 59)")
    return keys.check_id(f"{identity}_{session[:room]}", "host id")


def token_identity(host_id: str) -> str | None:
    """The identity in front of an operator token's host id (``alice_pc-1-ab`` -> ``alice``), or
    None for a token without one (an unsecured host)."""
    name, sep, _ = str(host_id).partition("_")
    return name if sep and _NAME.match(name) else None


def command_key_exprs(identity: str, role: str, rig: str | None = None) -> list[str]:
    """The request keys ``identity`` may query (and get replies on) under its own name: an operator
    ``hsa/<rig>/cmd/*/IDENTITY`` (every verb), a viewer ``cmd/status/IDENTITY`` and
    ``cmd/config/IDENTITY``. Only that certificate gets them, so the name in a request's key
    (protocol/keys.py cmd) is who sent it. Zenoh's access control matches a message's key only if a
    rule's key expression includes it: a query on ``cmd/gains/*`` by another name is denied."""
    r = keys.root(rig) if rig is not None else f"{keys.PREFIX}/*"
    name = check_name(identity)
    if role == "operator":
        return [f"{r}/cmd/*/{name}"]
    if role == "viewer":
        return [f"{r}/cmd/{v}/{name}" for v in VIEWER_VERBS]
    raise SecurityError(f"role {role!r}: only an operator or a viewer sends named requests")


def token_key_expr(identity: str, rig: str | None = None) -> str:
    """The operator tokens ``identity`` may declare: ``hsa/<rig>/operator/IDENTITY_$*``."""
    r = keys.root(rig) if rig is not None else f"{keys.PREFIX}/*"
    return f"{r}/operator/{check_name(identity)}_$*"


def access_control(roles: Mapping[str, Mapping[str, Any] | str], rig: str | None = None) -> dict[str, Any]:
    """zenoh's ``access_control`` block from roles.toml entries (:func:`load_roles`), default deny.

    ``rig``: the rig this node serves (a target: only its own keys are open), or None for a router
    (every rig; a target identity is then confined to ``hsa/<its rig>/...``, its ``rig`` entry or,
    without one, its own name). Subjects match by certificate common name. A role with no identity
    gets no subject (zenoh refuses an empty list)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    by_role: dict[str, list[str]] = {}
    for name, entry in sorted(roles.items()):
        role = entry if isinstance(entry, str) else entry.get("role")
        if role not in ROLES:
            raise SecurityError(f"identity {name!r}: role {role!r}: use one of {', '.join(ROLES)}")
        by_role.setdefault(str(role), []).append(check_name(name))
    for role in ("operator", "viewer", "router"):
        if role not in by_role:
            continue
        role_r = role_rules(role, rig)
        rules += role_r
        subjects.append({"id": f"{role}s", "cert_common_names": by_role[role]})
        policies.append({"id": f"{role}s", "rules": [x["id"] for x in role_r], "subjects": [f"{role}s"]})
    for role in ("operator", "viewer"):  # each sends requests (and holds tokens) under its own name only
        for name in by_role.get(role, []):
            own = command_key_exprs(name, role, rig)
            mine = [_rule(f"{role}-cmd:{name}", "ingress", ("query",), own),
                    _rule(f"{role}-cmd-reply:{name}", "egress", ("reply",), own)]
            if role == "operator":
                mine.append(_rule(f"operator-token:{name}", "ingress", ("liveliness_token",),
                                  [token_key_expr(name, rig)]))
            rules += mine
            subjects.append({"id": f"{role}:{name}", "cert_common_names": [name]})
            policies.append({"id": f"{role}:{name}", "rules": [x["id"] for x in mine],
                             "subjects": [f"{role}:{name}"]})
    for name in by_role.get("target", []):
        entry = roles[name]
        own = entry.get("rig", name) if isinstance(entry, Mapping) else name
        if rig is not None and own != rig:
            continue  # another rig's target: nothing to do with this one
        tr = role_rules("target", rig if rig is not None else keys.check_id(own))
        for x in tr:
            x["id"] = f"{x['id']}:{name}"
        rules += tr
        subjects.append({"id": f"target:{name}", "cert_common_names": [name]})
        policies.append({"id": f"target:{name}", "rules": [x["id"] for x in tr],
                         "subjects": [f"target:{name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def require_role(directory: str | Path, identity: str, roles: tuple[str, ...], program: str) -> str:
    """:func:`identity_role`, refused (SecurityError naming both) unless it is one of ``roles``."""
    role = identity_role(directory, identity)
    if role not in roles:
        raise SecurityError(f"--identity {identity} has role {role} in {Path(directory) / ROLES_FILE}; "
                            f"{program} needs a {' or '.join(roles)} identity")
    return role


def served_rig(directory: str | Path, identity: str) -> str:
    """The rig a target identity serves: its roles.toml ``rig`` entry, else its own name."""
    entry = load_roles(directory).get(check_name(identity), {})
    return str(entry.get("rig", identity))


# --- refusals --------------------------------------------------------------------------------------


def no_reply_message(identity: str) -> str:
    """What a host says when a query on a secured link gets no reply: zenoh drops a denied query
    without a word, so silence may mean either."""
    return f"no reply: not permitted for {identity}, or the rig is unreachable"


def listen_refusal(endpoints: list[str], secured: bool, insecure: bool = False) -> str | None:
    """Why a target must not listen on ``endpoints``, as its one line (exit 2), or None if it may.

    Secured: every endpoint must be ``tls/...`` (the link protocols are TLS only). Unsecured: only
    loopback endpoints, unless ``insecure`` (then :func:`insecure_warning` is to be logged at start
    and shown in status)."""
    for ep in endpoints:
        wide = not is_loopback_endpoint(ep)
        if secured and not str(ep).startswith("tls/"):
            return f"--listen {ep}: a secured target listens on tls/HOST:PORT only"
        if not secured and wide and not insecure:
            return (f"--listen {ep} is reachable beyond this machine and nothing authenticates it "
                    "(anyone there could arm the rig): give --security DIR --identity NAME, or "
                    "--insecure to accept that")
    return None


def connect_refusal(connect: list[str], secured: bool, insecure: bool) -> str | None:
    """As :func:`listen_refusal`, for the endpoints a node connects to (a router beyond this
    machine relays commands from whoever reaches it)."""
    for ep in connect:
        if secured and not ep.startswith("tls/"):
            return f"--connect {ep}: a secured node connects to tls/HOST:PORT only"
        if not secured and not insecure and not is_loopback_endpoint(ep):
            return (f"--connect {ep} is beyond this machine and nothing authenticates the link (anyone "
                    "reaching that router could arm the rig): give --security DIR --identity NAME, or "
                    "--insecure to accept that")
    return None


def insecure_warning(endpoints: list[str]) -> str | None:
    """The warning of an unsecured target reachable beyond this machine, or None when it is not."""
    wide = [ep for ep in endpoints if not is_loopback_endpoint(ep)]
    if not wide:
        return None
    return f"INSECURE: {', '.join(wide)} accepts commands from anyone who reaches it (--insecure)"


def is_loopback_endpoint(endpoint: str) -> bool:
    """True if a zenoh endpoint (``proto/host:port``, optional ``#...``/``?...``) only reaches this
    machine: ``127.0.0.0/8``, ``::1`` or ``localhost``. ``0.0.0.0`` and ``[::]`` are not."""
    addr = str(endpoint).split("#", 1)[0].split("?", 1)[0]
    proto, _, rest = addr.partition("/")
    if not rest:
        raise ValueError(f"endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT")
    if proto in ("unixsock-stream", "unixpipe", "vsock"):
        return True
    host = rest.rsplit(":", 1)[0] if not rest.startswith("[") else rest[1:].split("]", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name other than localhost: may resolve anywhere
