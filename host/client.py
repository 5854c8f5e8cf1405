"""Python client of an hsa-rig target: everything the ``hsa-host`` CLI does, for scripts and notebooks.

>>> from hsa_rig.host.client import RigClient
>>> with RigClient("tcp/127.0.0.1:7447", rig="rig1") as rig:          # doctest: +SKIP
...     rig.status()["state"]
...     result = rig.run_experiment("astsmc", "bench", "exp-40mm-5hz", "out/run.mcap", plot_dir="out")
...     result["max_abs_error"]

The session (built by protocol/session.py) is a zenoh *peer* (or client) that connects to the one
endpoint given and listens on none, with multicast scouting and gossip off, and declares the
operator liveliness token ``hsa/<rig>/operator/<IDENTITY>_<session>`` for as long as it is open.
``IDENTITY`` is the operator identity (``operator=``; default :func:`default_operator`,
``user-at-host``); every request names it in the query attachment. The identity that arms holds
control while any of its sessions is open; the target trips ``operator_lost`` (valve to null) when
that identity's last session goes away while the rig is ARMED or RUNNING, and refuses other
identities' commands (``not_in_control``) unless they :meth:`RigClient.take_over`
(target/control_owner.py). Commands are zenoh queries on ``hsa/<rig>/cmd/<verb>``, the identity in
the attachment (protocol/__init__.py has the contract). Before each commanding verb the client asks
every queryable of the rig for its status: two answers (two targets with one rig id) raise
:class:`RigConflict` and nothing is sent.

On a secured lab network (``security=DIR, identity=NAME``: protocol/security.py, the directory made
by ``hsa-host pki``) the session speaks mutual TLS with NAME's certificate only, its operator token
is ``hsa/<rig>/operator/NAME_<session>`` (the only ones the target's access control lets NAME
declare) and every query goes to ``hsa/<rig>/cmd/<verb>/NAME`` (the only command keys it lets NAME
query), so the target knows who sent each command (a viewer holds no token: it must not keep a
rig's loop alive). ``client.identity`` is NAME
(the certificate's common name); unsecured, it is the ``identity`` given or the login name, an
unverified claim.

Errors: :class:`RigUnreachable` (no session, or no reply within ``timeout``: the message names the
endpoint and rig; on a secured link :class:`NoReply`, which says the query may have been denied),
:class:`CommandRefused` (the target's error reply: ``code`` and ``message``), :class:`WaitTimeout`
(a state was not reached in time), :class:`RigFault` (the rig faulted while we waited for something
else).
"""

from __future__ import annotations

import contextlib
import getpass
import json
import math
import os
import queue
import socket
import threading
import time
import tomllib
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import zenoh
from hsa_rig.drivers.config import reference_name
from hsa_rig.host.extras import require_plotting
from hsa_rig.protocol import keys, streams
from hsa_rig.protocol import security as security_mod
from hsa_rig.protocol.codec import decode
from hsa_rig.protocol.errors import ProtocolError
from hsa_rig.protocol.fields import STATE_NAMES, state_name
from hsa_rig.protocol.messages import decode_event, decode_status, decode_telemetry, make_request, parse_reply
from hsa_rig.protocol.security import check_name
from hsa_rig.protocol.session import DEFAULT_ENDPOINT, config_from_items

DEFAULT_CONNECT = DEFAULT_ENDPOINT


NO_ROUTE_S = 0.05  # a query that ends this soon without a reply reached no queryable (_query)
NO_ROUTE_RETRY_S = 0.1  # such a query is asked again after this long, until its timeout

class RigError(Exception):
    """Base of the client's errors; ``str()`` is one line for a person."""


class RigUnreachable(RigError):
    """No zenoh session to the endpoint, or no reply from the rig within the timeout."""


class NoReply(RigUnreachable):
    """No reply on a secured link: zenoh drops a denied query without a word, so it may be either."""


class CommandRefused(RigError):
    """The target refused a command (its error reply). Nothing was changed on the target."""

    def __init__(self, verb: str, code: str, message: str) -> None:
        super().__init__(f"{verb} refused: {code}: {message}")
        self.verb = verb
        self.code = code
        self.message = message


class RigConflict(RigError):
    """More than one target answers for this rig id: the client refuses to command either."""


class WaitTimeout(RigError):
    """A waited-for state was not reached in time."""


class RigFault(RigError):
    """The rig is in FAULT (reported while waiting for another state)."""

    def __init__(self, fault: str | None, detail: str) -> None:
        super().__init__(f"rig faulted: {fault}: {detail}")
        self.fault = fault
        self.detail = detail


def _operator_host_id(identity: str) -> str:
    """``IDENTITY_<pid>-<random>-<host>`` (protocol/security.py operator_host_id: the unique part
    first, the host name cut to fit): the target reads the identity in front of the token."""
    h = "".join(ch if ch.isalnum() or ch in "-." else "-" for ch in socket.gethostname()) or "host"
    return security_mod.operator_host_id(identity, f"{os.getpid()}-{uuid.uuid4().hex[:8]}-{h}")


def _chunk(text: str, most: int) -> str:
    """``text`` as letters, digits, '-' and '.' (others become '-'), at most ``most`` characters,
    starting and ending with a letter or digit (protocol/security.py check_name)."""
    s = "".join(ch if (ch.isascii() and ch.isalnum()) or ch in "-." else "-" for ch in text)[:most]
    return s.strip("-.").replace("..", ".")


def default_operator() -> str:
    """The operator identity of an unsecured host: ``USER-at-HOST`` (a zenoh key chunk and a
    certificate name allow no '@' and the token key no '_' in the identity: protocol/security.py
    check_name), e.g. ``alice-at-bench-pc``; ``operator`` if neither is known."""

    try:
        user = _chunk(getpass.getuser(), 24)
    except (KeyError, OSError):  # no user name for this uid (a container)
        user = ""
    host = _chunk(socket.gethostname().split(".")[0], 24)
    name = "-at-".join(p for p in (user, host) if p) or "operator"
    return check_name(name)


def read_trajectory_file(path: str | Path) -> dict[str, Any]:
    """A trajectory file as request arguments: ``.toml`` -> ``{"spec": table}``, ``.csv`` ->
    ``{"points": {"t": [s], "x": [m]}}``, read by the one points reader the offline commands use
    (target/control/trajectory.py ``read_points_csv``: header names in any order, units, line numbers
    in errors). A TOML points table's ``file = "..."`` (relative to the TOML) is read here the same
    way and sent as its ``t`` and ``x``: the target cannot see this machine's files."""
    from hsa_rig.target.control.trajectory import read_points_csv

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"trajectory file not found: {p}")
    if p.suffix == ".toml":
        try:
            with open(p, "rb") as f:
                spec = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{p}: not valid TOML: {exc}") from None
        if spec.get("type") == "points" and isinstance(spec.get("file"), str):
            if "t" in spec or "x" in spec:
                raise ValueError(f"{p}: file: give either file or t/x arrays, not both")
            f = Path(spec.pop("file"))
            t, x = read_points_csv(f if f.is_absolute() else p.parent / f)
            spec |= {"t": t.tolist(), "x": x.tolist()}
        return {"spec": spec}
    if p.suffix == ".csv":
        t, x = read_points_csv(p)
        return {"points": {"t": t.tolist(), "x": x.tolist()}}
    raise ValueError(f"trajectory file {p}: use .toml (a spec) or .csv (t, x points)")


def resolve_gains(gains: str | Path | Mapping[str, float] | None, controller: str) -> dict[str, float] | None:
    """A gain set: a mapping as is, or a preset name / TOML path (``configs/gains/``) read for
    ``controller`` with the same loader as the offline simulation."""
    if gains is None or isinstance(gains, Mapping):
        return None if gains is None else {k: float(v) for k, v in gains.items()}
    from hsa_rig.target.control import load_gains

    return dict(load_gains(str(gains), controller))


class Subscription:
    """A live subscription; :meth:`close` (or the context manager) undeclares it."""

    def __init__(self, sub: Any) -> None:
        self._sub = sub

    def close(self) -> None:
        if self._sub is not None:
            with contextlib.suppress(Exception):  # the session may be closed already
                self._sub.undeclare()
            self._sub = None

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _is_timeout(raw: bytes) -> bool:
    """zenoh answers a query nobody replied to in time with an error reply whose payload is
    ``Timeout``; the target's own error replies are msgpack maps."""
    return raw.strip().lower() == b"timeout"


_NEEDS_TOKEN = frozenset({"arm", "start", "jog", "take_over"})  # refused by the target without an operator


def _commands(verb: str, args: Mapping[str, Any]) -> bool:
    """True for a verb that commands the rig (target/control_owner.py GUARDED, and take_over)."""
    return verb not in ("status", "config", "estop") and not (verb == "gains" and not args)


def _sets_tls(zenoh_config: Iterable[str] | None) -> bool:
    """Whether ``--zenoh-config`` items (a json5 file's included, however they spell the keys) set a
    TLS certificate or key: zenoh's ``transport/link/tls`` section with a value of that kind."""
    if not zenoh_config:
        return False
    try:
        tls = json.loads(config_from_items(zenoh_config).get_json("transport/link/tls"))
    except Exception:  # noqa: BLE001 - a bad item: opening the session says what is wrong
        return True
    return any(v not in (None, "", [], {}) for k, v in (tls or {}).items()
               if "certificate" in k or "private_key" in k)


class RigClient:
    """One host session to one rig. Use as a context manager (or call :meth:`close`)."""

    def __init__(self, connect: str = DEFAULT_CONNECT, rig: str = keys.DEFAULT_RIG, timeout: float = 3.0,
                 mode: str = "peer", host_id: str | None = None, operator: bool | str = True,
                 zenoh_config: Iterable[str] = (), security: str | Path | None = None,
                 identity: str | None = None) -> None:
        """``operator``: True (declare an operator token: this session may command and its identity
        hold control), False for a watcher that holds none (it still names its identity in its
        requests), or an identity name (as ``identity``). ``identity``: who this host is (letters,
        digits, '-', '.'); default :func:`default_operator`; on a secured link the certificate's
        name, required. ``mode``: peer (default: when the target dies its liveliness token goes with
        the link at once, so a recording ends with "target went away" within milliseconds; in client mode the
        session only notices a stall) or client; a peer that finds a router at ``connect`` (hsa-router)
        reopens as its client (:attr:`mode` says which). ``zenoh_config``: ``--zenoh-config`` items
        (KEY=VALUE or one json5 file, protocol/session.py), applied over these settings.
        ``security``: a security directory (``hsa-host pki``) and ``identity`` the name of an
        operator or viewer certificate in it: mutual TLS, ``connect`` must be ``tls/HOST:PORT``.
        Raises ValueError (protocol/security.py SecurityError) for an unusable directory/identity."""
        self._token_seen = False  # the target has counted this session's operator token
        self.connect = connect
        self.rig = keys.check_id(rig)
        self.timeout = float(timeout)
        if not (self.timeout > 0 and math.isfinite(self.timeout)):
            raise ValueError(f"timeout {timeout!r}: must be a positive number of seconds")
        self.session = None
        self.mode = mode
        self.secured = security is not None
        self.role: str | None = None
        inserts: list[tuple[str, str]] = []
        if self.secured:
            if not identity:
                raise security_mod.SecurityError("--security needs --identity NAME (a certificate in "
                                                 f"{security})")
            self.role = security_mod.require_role(security, identity, ("operator", "viewer"), "a host")
            if not str(connect).startswith("tls/"):
                raise security_mod.SecurityError(f"--connect {connect}: a secured host connects to "
                                                 "tls/HOST:PORT")
            if isinstance(operator, str) and operator != identity:
                raise security_mod.SecurityError(f"operator {operator!r}: on a secured link the operator "
                                                 f"identity is the certificate's name ({identity})")
            inserts = security_mod.json5_inserts(security, identity, acl=False)
            operator = bool(operator) and self.role == "operator"
        elif str(connect).startswith("tls/") and not _sets_tls(zenoh_config):
            # zenoh would try for the whole timeout, then say nothing
            raise security_mod.SecurityError(f"--connect {connect}: a tls/ endpoint needs --security DIR "
                                             "--identity NAME (the lab's certificates: hsa-host pki), or "
                                             "a certificate or key of your own under transport/link/tls "
                                             "(--zenoh-config: an item, or in a json5 file)")
        name = identity or (operator if isinstance(operator, str) else None)
        if identity and isinstance(operator, str) and operator != identity:
            raise ValueError(f"identity {identity!r} and operator {operator!r}: give one name")
        self.identity: str = check_name(name) if name else default_operator()
        self.host_id = keys.check_id(host_id or _operator_host_id(self.identity), "host id")
        conf = config_from_items(zenoh_config, mode=mode, connect=connect, listen=(), security=inserts)
        self.session = self._open(conf)
        info = self.session.info
        if mode == "peer" and list(info.routers_zid()) and not list(info.peers_zid()):
            # a router at the endpoint (hsa-router): a zenoh router relays between its clients and a
            # peer, not between peers (they would mesh by gossip, which is off): be its client
            self.session.close()
            self.session = self._open(config_from_items(zenoh_config, mode="client", connect=connect,
                                                        listen=(), security=inserts))
            self.mode = "client"
        self._token = self.session.liveliness().declare_token(keys.operator(self.rig, self.host_id)) \
            if operator else None

    # --- session ---------------------------------------------------------------------------------

    def _open(self, conf: zenoh.Config) -> zenoh.Session:
        """A session on ``conf``, once it has a link (a peer session opens even when nobody listens:
        it keeps retrying). Raises RigUnreachable."""
        where = f"{self.connect} (rig {self.rig!r})"
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise RigUnreachable(f"cannot connect to {where}: {str(exc).split(' at ')[0]}") from None
        deadline = time.monotonic() + self.timeout
        while not (list(session.info.peers_zid()) or list(session.info.routers_zid())):
            if time.monotonic() > deadline:
                session.close()
                hint = ("; with TLS: is it this lab's CA, and is the address in the listener's certificate "
                        "(hsa-host pki list)?") if self.secured else ""
                raise RigUnreachable(f"cannot connect to {where} within {self.timeout:g} s "
                                     f"(is hsa-target running and listening there?{hint})")
            time.sleep(0.01)
        return session

    def close(self) -> None:
        if getattr(self, "session", None) is None:
            return
        try:
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        except Exception:  # noqa: BLE001 - closing twice / after the peer died
            pass
        self.session = None

    def __enter__(self) -> RigClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def where(self) -> str:
        return f"rig {self.rig!r} at {self.connect}"

    # --- commands --------------------------------------------------------------------------------

    def request(self, verb: str, timeout: float | None = None, **args: Any) -> dict[str, Any]:
        """Send one command and return the target's ok reply map (``v``, ``ok`` and fields).

        The request is validated before it leaves (a malformed one raises CommandRefused locally,
        code as the target would answer). Raises RigUnreachable, CommandRefused."""
        try:
            payload = make_request(verb, **args)
        except ProtocolError as exc:
            raise CommandRefused(verb, exc.code, exc.message + " (refused by the host, not sent)") from None
        if self.role == "viewer" and verb not in security_mod.VIEWER_VERBS:
            # the access control drops it without a word: the host would wait its whole timeout
            raise CommandRefused(verb, "not_permitted",
                                 f"{self.identity} is a viewer, which may send only "
                                 f"{' and '.join(security_mod.VIEWER_VERBS)} (an operator certificate sends "
                                 f"{verb}; refused by the host, not sent)")
        if _commands(verb, args):
            self.single_target()
        # arm/jog/take_over need a session of this identity at the target: wait (once) for the token
        if verb in _NEEDS_TOKEN and self._token is not None:
            self._await_own_token()
        return self._query(verb, payload, timeout, every=verb == "estop")

    def single_target(self, timeout: float | None = None) -> dict[str, Any]:
        """Ask every queryable of this rig id for its status (zenoh QueryTarget.ALL, no reply
        consolidation) and return the one status; raise :class:`RigConflict` if more than one
        target answers (two targets started with one rig id: a command would reach either)."""
        to = self.timeout if timeout is None else timeout
        try:
            replies = list(self.session.get(self._key("status"), payload=make_request("status"),
                                            attachment=self.identity.encode(), timeout=to,
                                            target=zenoh.QueryTarget.ALL,
                                            consolidation=zenoh.ConsolidationMode.NONE))
        except zenoh.ZError as exc:
            raise RigUnreachable(f"status: {self.where()}: {exc}") from None
        if len(replies) > 1:
            who = []
            for r in replies:
                with contextlib.suppress(Exception):  # replier_id is unstable API: a nicety only
                    who.append(str(r.replier_id.zid))
            raise RigConflict(f"{len(replies)} targets answer for rig {self.rig!r} at {self.connect}"
                              + (f" (zenoh ids {', '.join(who)})" if who else "")
                              + ": refusing to command either; stop one, or give each its own --rig")
        if not replies:
            raise RigUnreachable(f"status: no reply from {self.where()} within {to:g} s "
                                 f"(is hsa-target running with --rig {self.rig}?)")
        r = replies[0]
        try:
            return parse_reply(r.ok.payload.to_bytes()) if r.ok is not None else \
                parse_reply(r.err.payload.to_bytes(), is_error=True)
        except ProtocolError as exc:
            raise CommandRefused("status", exc.code, exc.message) from None

    def _await_own_token(self, timeout: float = 1.0) -> None:
        """The target refuses arm/start/jog while it sees no operator session of this identity; a
        session just opened may send before its own token has reached the target: wait (at most
        ``timeout``) until the target lists this session's token (status ``operator_identities``;
        a target without that key: until it counts at least one operator)."""
        if self._token_seen or self._token is None:
            return
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                st = self._query("status", make_request("status"), None)
            except RigError:
                return  # the command itself will say why
            ids = st.get("operator_identities")
            if (self.host_id in ids.get(self.identity, ())) if isinstance(ids, Mapping) \
                    else int(st.get("operators", 0)) >= 1:
                self._token_seen = True
                return
            time.sleep(0.02)

    def sessions_of_identity(self, st: Mapping[str, Any] | None = None) -> int:
        """Operator sessions of this identity the target counts (``st``: a status, else asked now);
        -1 if the target does not say."""
        st = self.status() if st is None else st
        ids = st.get("operator_identities")
        return len(ids.get(self.identity, ())) if isinstance(ids, Mapping) else -1

    def take_over(self) -> dict[str, Any]:
        """Take control of the rig for this identity (``control`` and ``previous`` in the reply;
        the target logs an event naming both)."""
        return self.request("take_over")

    def _key(self, verb: str) -> str:
        """Where a request goes: secured, ``hsa/<rig>/cmd/<verb>/<identity>`` (only this certificate
        may query it, so the target can trust the name: protocol/security.py command_key_exprs);
        unsecured ``hsa/<rig>/cmd/<verb>``, the identity in the attachment only."""
        return keys.cmd(self.rig, verb, self.identity if self.secured else None)

    def _query(self, verb: str, payload: bytes, timeout: float | None, every: bool = False) -> dict[str, Any]:
        """One query; ``every``: to every queryable of the rig (estop: every target that answers
        for this rig id stops), the first reply returned."""
        to = self.timeout if timeout is None else timeout
        key = self._key(verb)
        t0 = time.monotonic()
        extra = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE} \
            if every else {}
        while True:
            t_try = time.monotonic()
            try:
                replies = self.session.get(key, payload=payload, attachment=self.identity.encode(),
                                           timeout=max(0.01, to - (t_try - t0)), **extra)
                reply = next(iter(replies), None)
            except zenoh.ZError as exc:
                raise RigUnreachable(f"{verb}: {self.where()}: {exc}") from None
            if reply is not None and reply.ok is None and _is_timeout(reply.err.payload.to_bytes()):
                reply = None  # zenoh's own "Timeout" error reply: nobody answered
            # no reply at once: the session knows no queryable for the key (none reached the
            # request), e.g. while its link to the target is being re-established after a lease
            # ran out on a loaded machine; asked again until the timeout
            now = time.monotonic()
            if reply is not None or now - t_try > NO_ROUTE_S or now - t0 + NO_ROUTE_RETRY_S >= to:
                break
            time.sleep(NO_ROUTE_RETRY_S)
        if reply is None:
            waited = time.monotonic() - t0
            if self.secured:
                raise NoReply(f"{verb}: {security_mod.no_reply_message(self.identity)} ({self.where()}; "
                              f"waited {waited:.2f} s of {to:g})")
            raise RigUnreachable(f"{verb}: no reply from {self.where()} within {to:g} s "
                                 f"(waited {waited:.2f} s; is hsa-target running with --rig {self.rig}?)")
        try:
            if reply.ok is not None:
                return parse_reply(reply.ok.payload.to_bytes())
            return parse_reply(reply.err.payload.to_bytes(), is_error=True)
        except ProtocolError as exc:
            raise CommandRefused(verb, exc.code, exc.message) from None

    def status(self) -> dict[str, Any]:
        return self.request("status")

    def config(self) -> dict[str, Any]:
        return self.request("config")

    def gains(self) -> dict[str, Any]:
        return self.request("gains")

    def set_gains(self, gains: Mapping[str, float]) -> dict[str, Any]:
        """Applied at the next cycle boundary; reply has ``gains_version`` and ``applied_at_seq``."""
        return self.request("gains", gains={k: float(v) for k, v in gains.items()})

    def set_controller(self, name: str, gains: Mapping[str, float] | str | None = None) -> dict[str, Any]:
        args: dict[str, Any] = {"name": name}
        g = resolve_gains(gains, name)
        if g is not None:
            args["gains"] = g
        return self.request("controller", **args)

    def set_trajectory(self, preset: str | None = None, *, spec: Mapping | None = None,
                       points: Mapping[str, list] | None = None, path: str | Path | None = None,
                       force: bool = False) -> dict[str, Any]:
        """Exactly one of preset / spec / points / path (a .toml or .csv read here and sent as spec
        or points). A name that is an existing file is taken as a path."""
        given = [a for a in (preset, spec, points, path) if a is not None]
        if len(given) != 1:
            raise ValueError("set_trajectory: give exactly one of preset, spec, points, path")
        if preset is not None and (Path(preset).is_file() or Path(preset).suffix in (".toml", ".csv")):
            path, preset = preset, None
        if path is not None:
            args = read_trajectory_file(path)
        elif preset is not None:
            args = {"preset": preset}
        elif spec is not None:
            args = {"spec": dict(spec)}
        else:
            args = {"points": {"t": [float(v) for v in points["t"]], "x": [float(v) for v in points["x"]]}}
        if force:
            args["force"] = True
        return self.request("trajectory", **args)

    def arm(self) -> dict[str, Any]:
        return self.request("arm")

    def start(self) -> dict[str, Any]:
        return self.request("start")

    def stop(self) -> dict[str, Any]:
        return self.request("stop")

    def disarm(self) -> dict[str, Any]:
        return self.request("disarm")

    def estop(self, reason: str | None = None) -> dict[str, Any]:
        return self.request("estop", **({"reason": reason} if reason else {}))

    def reset(self) -> dict[str, Any]:
        return self.request("reset")

    def wait_state(self, state: str, timeout: float = 10.0, poll: float = 0.02,
                   fault_ok: bool = False) -> dict[str, Any]:
        """Poll status until ``state``; return that status. Raises WaitTimeout, or RigFault if the
        rig faults while waiting for another state (unless ``fault_ok``)."""
        if state not in STATE_NAMES:
            raise ValueError(f"state {state!r}: one of {', '.join(STATE_NAMES)}")
        deadline = time.monotonic() + timeout
        while True:
            st = self.status()
            if st["state"] == state:
                return st
            if st["state"] == "FAULT" and not fault_ok:
                raise RigFault(st.get("fault"), st.get("fault_detail", ""))
            if time.monotonic() > deadline:
                raise WaitTimeout(f"{self.where()}: state {st['state']} after {timeout:g} s, "
                                  f"waited for {state}")
            time.sleep(poll)

    def wait_alive(self, timeout: float | None = None) -> bool:
        """True if the target's ``alive`` token is visible within ``timeout``."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            for r in self.session.liveliness().get(keys.alive(self.rig), timeout=0.5):
                if r.ok is not None:
                    return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)

    # --- subscriptions ---------------------------------------------------------------------------

    def subscribe_telemetry(self, callback: Callable[[Any], None],
                            on_error: Callable[[Exception], None] | None = None,
                            complete: bool = False) -> Subscription:
        """``callback(batch)`` for each telemetry batch (protocol.messages.TelemetryBatch), in a zenoh
        thread. A batch that fails to decode goes to ``on_error`` (default: dropped). ``complete``:
        batches this host missed are recovered from the target's cache and delivered in order
        (``batch.recovered`` True), as the recorder needs (protocol/streams.py); otherwise a slow
        callback loses batches."""
        def cb(sample: zenoh.Sample) -> None:
            try:
                b = decode_telemetry(sample.payload.to_bytes())
            except ProtocolError as exc:
                if on_error:
                    on_error(exc)
                return
            b.recovered = complete and streams.is_recovered(sample)
            callback(b)

        return Subscription(streams.subscribe(self.session, keys.telemetry(self.rig), cb, complete=complete))

    def iter_telemetry(self, timeout: float = 1.0) -> Iterator[Any]:
        """Yield telemetry batches; stops when none arrives for ``timeout`` s."""
        q: queue.Queue = queue.Queue()
        with self.subscribe_telemetry(q.put):
            while True:
                try:
                    yield q.get(timeout=timeout)
                except queue.Empty:
                    return

    def subscribe_status(self, callback: Callable[[dict], None]) -> Subscription:
        def cb(sample: zenoh.Sample) -> None:
            with contextlib.suppress(ProtocolError):
                callback(decode_status(sample.payload.to_bytes()))

        return Subscription(self.session.declare_subscriber(keys.status(self.rig), cb))

    def subscribe_events(self, callback: Callable[[dict], None], complete: bool = False) -> Subscription:
        """``callback(event)``; ``complete``: missed events are recovered from the target's cache."""
        def cb(sample: zenoh.Sample) -> None:
            with contextlib.suppress(ProtocolError):
                callback(decode_event(sample.payload.to_bytes()))

        return Subscription(streams.subscribe(self.session, keys.events(self.rig), cb, complete=complete))

    def subscribe_alive(self, callback: Callable[[bool], None]) -> Subscription:
        """``callback(True)`` when the target's token appears, ``callback(False)`` when it goes."""
        def cb(sample: zenoh.Sample) -> None:
            callback(sample.kind == zenoh.SampleKind.PUT)

        return Subscription(self.session.liveliness().declare_subscriber(keys.alive(self.rig), cb))

    # --- recording -------------------------------------------------------------------------------

    def record(self, path: str | Path, duration: float | None = None, until_state: str | None = None,
               metadata: Mapping[str, Any] | None = None,
               progress: Callable[[float, str], None] | None = None,
               stall: float = 2.0, started: threading.Event | None = None,
               max_duration: float | None = None, after_state: str | None = None,
               overwrite: bool = False, linger: float = 0.0,
               cancel: threading.Event | None = None, stopped: threading.Event | None = None,
               interrupt_ends: bool = False) -> dict[str, Any]:
        """Record telemetry, status and events to an MCAP file until the first of:

        - ``duration`` seconds of samples (target time) have been recorded;
        - ``until_state``: a sample in that state follows a sample in another state (or, with
          ``after_state``, in that state: "ARMED" after "RUNNING" is the trajectory's end); with
          ``until_state`` given, also a FAULT sample after a sample in another state;
        - the target's liveliness token goes (target gone) or no telemetry for ``stall`` s;
        - ``max_duration`` wall seconds;
        - a write to the file fails (a full disk): within 0.05 s, the file readable up to its last
          flushed chunk.

        ``linger``: once ``until_state`` is reached, go on for this many seconds of samples (target
        time), e.g. over the landing that follows a trajectory's end. ``cancel``: set it to end the
        recording now (``end`` "interrupted"); the file is closed with its index either way.
        ``stopped``: set it once the rig's stop short of the trajectory's end is accepted (Ctrl-C in
        :meth:`run_experiment`; at the latest before the linger ends): ``until_state`` reached then
        ends the recording as "stopped", which
        the file's ``hsa-run-end`` says and :func:`analyze_file` reports as not complete.
        ``interrupt_ends``: a KeyboardInterrupt in this call ends the recording and the result is
        returned (``hsa-host record``), instead of the KeyboardInterrupt going on after the file is
        closed: as "ended" where neither ``duration`` nor ``until_state`` bounds it (Ctrl-C is then
        its normal end), else as "interrupted".
        An existing ``path`` is refused (FileExistsError) unless ``overwrite``. ``started`` is set
        once the recorder is subscribed (so a caller can then start the rig).
        Returns ``{"path", "samples", "lost", "gaps", "recovered", "end", "message", "first_seq",
        "last_seq"}`` (``recovered``: samples the target's cache delivered, protocol/streams.py);
        ``end`` is "duration" | "state" | "stopped" | "fault" | "target_lost" | "stalled" |
        "max_duration" | "write_error" | "interrupted" | "ended"; after "fault" also ``fault`` and
        ``fault_detail``.
        """
        from hsa_rig.host.record import Recorder

        if duration is None and until_state is None and max_duration is None:
            raise ValueError("record: give duration, until_state or max_duration")
        for name, v in (("duration", duration), ("max_duration", max_duration)):
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"record: {name} {v!r}: must be a positive, finite number of seconds")
        if Path(path).exists() and not overwrite:
            raise FileExistsError(f"{path} exists (not overwritten)")
        if until_state is not None and until_state not in STATE_NAMES:
            raise ValueError(f"until_state {until_state!r}: one of {', '.join(STATE_NAMES)}")
        if after_state is not None and after_state not in STATE_NAMES:
            raise ValueError(f"after_state {after_state!r}: one of {', '.join(STATE_NAMES)}")
        st = self.status()
        wall0 = float(st["wall"]) - float(st["t"])
        t_begin = float(st["t"])  # the first recovery may replay the caches from before it: not recorded
        meta = {"rig_id": self.rig, "endpoint": self.connect, "recorded_by": self.identity,
                "secured": self.secured, "controller": st.get("controller"),
                "gains": st.get("gains"), "gains_version": st.get("gains_version"),
                "trajectory": st.get("trajectory")}
        with contextlib.suppress(RigError):
            meta["rig_config"] = self.config().get("rig")
        meta.update(metadata or {})
        rec = Recorder(path, self.rig, wall0=wall0, metadata=meta, overwrite=overwrite)
        done = threading.Event()
        end: dict[str, str] = {}
        want = STATE_NAMES.index(until_state) if until_state else None
        after = STATE_NAMES.index(after_state) if after_state else None
        info = {"t0": None, "last_rx": time.monotonic(), "prev_state": None, "end_at": None}

        def finish(kind: str, message: str) -> None:
            if not end:
                if kind == "state" and stopped is not None and stopped.is_set():
                    kind, message = "stopped", f"the rig was stopped before the trajectory's end; {message}"
                end["end"], end["message"] = kind, message
                done.set()

        def on_tel(b) -> None:
            if done.is_set() or b.fields["t"][-1] < t_begin:  # older: the cache's, from before the start
                return
            info["last_rx"] = time.monotonic()
            rec.add_telemetry({"n": b.n, "fields": b.fields}, recovered=b.recovered)
            if rec.error is not None:
                return  # the main loop ends the recording, saying why
            ts, states = b.fields["t"], b.fields["state"]
            if info["t0"] is None:
                info["t0"] = ts[0]
            if progress is not None and duration:
                progress(min(1.0, (ts[-1] - info["t0"]) / duration), "recording")
            for s in states:
                if want is not None and s == 3 and info["prev_state"] is not None and info["prev_state"] != 3:
                    finish("fault", "the rig went to FAULT")
                prev = info["prev_state"]
                if want is not None and s == want and prev is not None and prev != want \
                        and (after is None or prev == after) and info["end_at"] is None:
                    if linger > 0:
                        info["end_at"] = ts[-1] + linger
                    else:
                        finish("state", f"state {until_state} reached")
                info["prev_state"] = s
            if info["end_at"] is not None and ts[-1] >= info["end_at"]:
                finish("state", f"state {until_state} reached, and {linger:g} s after it recorded")
            if duration is not None and ts[-1] - info["t0"] >= duration:
                finish("duration", f"{duration:g} s recorded")

        def on_alive(up: bool) -> None:
            if not up:
                finish("target_lost", f"target {self.where()} went away (liveliness token lost): "
                                      "recording ends here, the file is complete up to the last sample")

        def on_event(ev: dict) -> None:
            if float(ev["t"]) >= t_begin:  # older: the cache's, from before the start
                rec.add_event(ev)

        # complete: what this host's link drops (it fell behind) comes back from the target's caches
        subs = [self.subscribe_telemetry(on_tel, complete=True), self.subscribe_status(rec.add_status),
                self.subscribe_events(on_event, complete=True), self.subscribe_alive(on_alive)]
        if started is not None:
            started.set()
        t_start = time.monotonic()
        try:
            while not _interruptible_wait(done, 0.05, interrupt_ends, finish,
                                          open_ended=duration is None and until_state is None):
                now = time.monotonic()
                if cancel is not None and cancel.is_set():
                    finish("interrupted", "recording interrupted")
                elif rec.error is not None:
                    finish("write_error", f"writing {rec.path} failed ({rec.error.strerror or rec.error}): "
                                          f"recording stopped; the file is readable up to its last complete "
                                          f"chunk (at least {rec.flushed_samples} samples)")
                elif now - info["last_rx"] > stall:
                    finish("stalled", f"no telemetry from {self.where()} for {stall:g} s")
                elif max_duration is not None and now - t_start > max_duration:
                    finish("max_duration", f"stopped after {max_duration:g} s wall time")
        finally:
            for s in subs:
                s.close()
            if end.get("end") == "fault":
                with contextlib.suppress(RigError):
                    st = self.status()
                    end["fault"], end["fault_detail"] = st.get("fault"), st.get("fault_detail")
                    end["message"] += f": {st.get('fault')}: {st.get('fault_detail')}"
                    rec.add_status(st)
            rec.close(end.get("end", "interrupted"))
        res = {"path": str(rec.path), "samples": rec.samples, "lost": rec.lost, "gaps": rec.gaps,
               "recovered": rec.recovered,
               "end": end.get("end", "interrupted"), "message": end.get("message", ""),
               "first_seq": rec.first_seq, "last_seq": rec.last_seq}
        if end.get("end") == "fault":
            res["fault"], res["fault_detail"] = end.get("fault"), end.get("fault_detail")
        return res

    # --- experiment ------------------------------------------------------------------------------

    def _gentle_end(self, rec_done: threading.Event, cancel: threading.Event, linger: float,
                    stopped: threading.Event | None = None, ran: bool = False) -> None:
        """End a run gently: a RUNNING rig is stopped (it lands), the recorder (``rec_done`` set at
        its end) goes on over the landing (its ``linger``) and closes the file; then an ARMED rig is
        disarmed. Not RUNNING (an interrupt before the start): the recorder is cancelled. A second
        KeyboardInterrupt aborts the wait for the landing; the recording is still cancelled and
        closed and the rig disarmed. ``stopped`` is set once a RUNNING rig's stop is accepted (the
        recording then ends as "stopped": :meth:`record`). ``ran``: the trajectory was started, so
        an ARMED rig is in its landing, which the recorder records to its end."""
        try:
            try:
                st = self.status()
                if st.get("state") == "RUNNING":
                    try:
                        self.stop()
                    except CommandRefused:
                        pass  # the trajectory ended meanwhile: a natural end, not a stop
                    else:
                        if stopped is not None:  # before the recorder's linger ends: it says "stopped"
                            stopped.set()
                elif not rec_done.is_set() and not (ran and st.get("state") == "ARMED"):
                    cancel.set()  # before the start; after it, ARMED is the landing: recorded to its end
            except RigError:
                cancel.set()
            rec_done.wait(linger + 5.0)
        except KeyboardInterrupt:
            cancel.set()
            rec_done.wait(2.0)
            with contextlib.suppress(RigError):
                self.disarm()
            raise
        if not rec_done.is_set():
            cancel.set()
            rec_done.wait(2.0)
        try:
            st = self.status()
            # ARMED at rest after the landing; still RUNNING: the stop did not land (refused, lost)
            if st["state"] in ("ARMED", "RUNNING"):
                self.disarm()
        except RigError:
            pass

    def jog(self, target: float, speed: float | None = None, stay_armed: bool = False) -> dict[str, Any]:
        """Move the piston to ``target`` (m) under closed loop at a peak speed ``speed`` (m/s; None:
        the rig's limits.jog_speed); from IDLE (back to IDLE at the end unless ``stay_armed``) or ARMED
        at rest. Returns at once with ``move_s``, the move's duration."""
        args: dict[str, Any] = {"target": float(target)}
        if speed is not None:
            args["speed"] = float(speed)
        if stay_armed:
            args["stay_armed"] = True
        return self.request("jog", **args)

    def run_experiment(self, controller: str, gains: Mapping[str, float] | str | None,
                       trajectory: str | Mapping,
                       out_mcap: str | Path, plot_dir: str | Path | None = None,
                       progress: Callable[[float, str], None] | None = None, force: bool = False,
                       settle: float = 0.2, overwrite: bool = False) -> dict[str, Any]:
        """One experiment: controller (+ gains) and trajectory pushed, arm, ``settle`` s holding,
        start, record until the trajectory ends and its landing is over (ARMED at rest), disarm (valve
        to null), indices of the recording.

        Every end is gentle: at the trajectory's end, on an error on our side and on Ctrl-C
        (KeyboardInterrupt) the rig goes RUNNING -> stop -> landing -> ARMED at rest -> disarm, the
        recording covers the landing and is closed with its index; a second Ctrl-C while waiting for
        the landing aborts the wait (the recording is still closed, the rig disarmed if it can be).

        ``trajectory``: preset name, .toml/.csv path, or a spec mapping. The rig must be IDLE or
        ARMED (disarmed first). Returns the ``analyze --json`` row plus ``samples``, ``lost``,
        ``mcap``, ``plots``, ``end``, ``trajectory`` (the target's reply), ``gains``; a run that
        faulted has ``fault`` and ``fault_detail`` set (the :func:`analyze_file` keys). An existing
        ``out_mcap`` is refused (FileExistsError) before anything is sent, unless ``overwrite``.
        """
        from hsa_rig.host.analysis import plot_run

        if plot_dir is not None:  # refused before the rig moves, not after the recording
            require_plotting("run_experiment(plot_dir=...)")
        if Path(out_mcap).exists() and not overwrite:
            raise FileExistsError(f"{out_mcap} exists (not overwritten)")

        def step(frac: float, text: str) -> None:
            if progress is not None:
                progress(frac, text)

        st = self.status()
        if st["state"] == "RUNNING":
            raise CommandRefused("run", "bad_state", "the rig is RUNNING another trajectory; stop it first")
        if st["state"] == "FAULT":
            raise CommandRefused("run", "bad_state",
                                 f"the rig is in FAULT ({st.get('fault')}); reset it first")
        if st["state"] == "ARMED":
            self.disarm()
        step(0.0, "controller")
        ctl = self.set_controller(controller, gains)
        step(0.0, "trajectory")
        if isinstance(trajectory, Mapping):
            tr = self.set_trajectory(spec=trajectory, force=force)
            ref_name = str(tr["trajectory"].get("name", "spec"))
        else:
            tr = self.set_trajectory(str(trajectory), force=force)
            ref_name = reference_name(trajectory)
        info = tr["trajectory"]
        duration = float(info["duration"])
        fade = fade_in_of(info, trajectory)
        # the landing after the trajectory's end (or a stop) lasts the fade-in (target/cycle.py)
        linger = max(fade, MIN_LANDING_S) + LANDING_MARGIN_S
        cancel = threading.Event()
        stopped = threading.Event()  # the rig stopped before the trajectory's end: the recording says so
        started = threading.Event()
        result: dict[str, Any] = {}
        errors: list[BaseException] = []

        meta = {"controller": controller, "gains": ctl.get("gains"), "trajectory": info,
                "reference": ref_name,
                "fade_in": fade, "feasibility": tr.get("feasibility")}
        running = {"t0": None}

        # the recorder's end is an Event, not Thread.join/is_alive: a KeyboardInterrupt inside
        # Thread.join can leave a live thread marked as stopped (CPython before 3.13)
        rec_done = threading.Event()

        def recorder() -> None:
            try:
                result.update(self.record(out_mcap, until_state="ARMED", after_state="RUNNING",
                                          metadata=meta, started=started, overwrite=overwrite,
                                          max_duration=duration + settle + linger + 30.0,
                                          linger=linger, cancel=cancel, stopped=stopped))
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                errors.append(exc)
                started.set()
            finally:
                rec_done.set()

        th = threading.Thread(target=recorder, name="hsa-record", daemon=True)
        th.start()
        interrupted = False
        try:
            started.wait(self.timeout)
            if errors:
                raise errors[0]
            step(0.0, "arm")
            self.arm()
            time.sleep(settle)
            step(0.0, "start")
            try:
                self.start()
            except CommandRefused:  # faulted while holding: name the fault, not the refused start
                st = self.status()
                if st.get("state") == "FAULT":
                    raise RigFault(st.get("fault"), st.get("fault_detail", "")) from None
                raise
            running["t0"] = time.monotonic()
            while not rec_done.wait(0.1):
                el = time.monotonic() - running["t0"]
                step(min(1.0, el / duration) if duration > 0 else 1.0, "running")
        except KeyboardInterrupt:
            interrupted = True
        finally:
            self._gentle_end(rec_done, cancel, linger, stopped, ran=running["t0"] is not None)
        if interrupted:
            raise KeyboardInterrupt
        if errors:
            raise errors[0]
        step(1.0, "analysis")
        row = analyze_file(out_mcap, skip=fade)
        data = row.pop("_data")
        plots = [str(p) for p in plot_run(data, plot_dir, rig=row["rig"], reference=row["reference"],
                                          controller=row["controller"], skip=fade,
                                          source=f"recording {Path(out_mcap).name}",
                                          fault=row.get("fault") or result.get("fault"))] \
            if plot_dir is not None else []
        row.update({"samples": result["samples"], "lost": result["lost"], "end": result["end"],
                    "end_message": result["message"], "mcap": str(out_mcap), "plots": plots,
                    "trajectory": info, "gains": ctl.get("gains")})
        if result["end"] == "fault" and row.get("fault") is None:  # the file shows none: say the status's
            row["fault"], row["fault_detail"] = result.get("fault") or "unknown", result.get("fault_detail")
            row["complete"] = False
        if result["end"] != "state":
            row["warning"] = f"recording ended early: {result['message']}"
        return row


def _interruptible_wait(done: threading.Event, timeout: float, interrupt_ends: bool,
                        finish: Callable[[str, str], None], open_ended: bool) -> bool:
    """``done.wait(timeout)``; with ``interrupt_ends`` a KeyboardInterrupt ends the recording
    instead of going on (RigClient.record): "ended" if ``open_ended``, else "interrupted"."""
    try:
        return done.wait(timeout)
    except KeyboardInterrupt:
        if not interrupt_ends:
            raise
        finish(*(("ended", "ended by Ctrl-C") if open_ended else ("interrupted", "interrupted by Ctrl-C")))
        return True


# recorder ends (RigClient.record) that cut what was being recorded short
EARLY_ENDS = frozenset({"stopped", "interrupted", "target_lost", "stalled", "max_duration", "write_error",
                        "exception"})
MIN_LANDING_S = 0.2  # target/cycle.py MIN_FADE_S: the shortest landing the target makes
LANDING_MARGIN_S = 0.1  # recorded after the landing's end: the rig at rest


def fade_in_of(info: Mapping[str, Any], trajectory: Any) -> float:
    """The trajectory's fade-in (s): from the target's reply if it says, else from loading the same
    preset/file on the host (same loader), else 0."""
    v = info.get("fade_in")
    if isinstance(v, int | float) and math.isfinite(v):
        return float(v)
    if isinstance(trajectory, str | Path):
        try:
            from hsa_rig.target.control.trajectory import load_trajectory

            return float(getattr(load_trajectory(str(trajectory)), "fade_in", 0.0))
        except Exception:  # noqa: BLE001 - not loadable here: no fade-in known
            return 0.0
    if isinstance(trajectory, Mapping):
        f = trajectory.get("fade_in")
        return float(f) if isinstance(f, int | float) else 0.0
    return 0.0


def analyze_file(path: str | Path, skip: float | None = None, *,
                 allow_no_run: bool = False) -> dict[str, Any]:
    """The indices of a recording (``sim --json`` row keys) over its RUNNING samples after the
    fade-in (``skip``; default: the ``fade_in`` of the run metadata, else 0). The row also has
    ``samples``, ``evaluated``, ``lost``, ``skip_s``, ``_data`` (the columns), ``fault`` and
    ``fault_detail`` (None unless the recording shows a fault; the indices are NaN if it came before
    the evaluation window), ``ended`` (the recorder's end, ``hsa-run-end`` reason: None in a file
    without it), ``stopped`` (the event of a stop before the trajectory's end, by an operator or a
    detector, else None), ``file_complete`` (the file has its footer) and ``complete`` (that, no
    fault, not ended early, EARLY_ENDS, and not stopped). A recording with no sample to evaluate
    (no RUNNING sample, or none after the fade-in with a measured error) and no fault raises
    ValueError, unless ``allow_no_run``: then its indices are NaN and ``no_run`` says why, with
    the states the telemetry shows (a recorded hold, to be plotted); else ``no_run`` is None."""
    from hsa_rig.host.analysis import INDEX_KEYS, evaluation_mask, indices_of_run
    from hsa_rig.host.record import read_recording

    rec = read_recording(path)
    run = rec.run
    if skip is None:
        f = run.get("fade_in")
        skip = float(f) if isinstance(f, int | float) else 0.0
    if rec.samples == 0:
        raise ValueError(f"{path}: no telemetry samples")
    fault, fault_detail = rec.fault()
    ended = rec.metadata.get("hsa-run-end", {}).get("reason")
    # the cycle's state event when a run leaves RUNNING before its end (target/cycle.py): an
    # operator's stop, "ARMED (stopped)", or a detector's, "ARMED (stop: ...)"; "ARMED (trajectory
    # done)" is the natural end
    stop = next((str(e.get("text")) for e in rec.events
                 if e.get("kind") == "state" and str(e.get("text", "")).startswith("ARMED (stop")), None)
    no_run = None
    try:
        idx = indices_of_run(rec.data, skip=skip)
    except ValueError as exc:
        if fault is None and not allow_no_run:
            raise
        idx = dict.fromkeys(INDEX_KEYS, math.nan)  # faulted before the window: no indices (null)
        if fault is None:
            st = [float(v) for v in rec.data["state"]]
            seen = sorted({int(v) for v in st if math.isfinite(v)})
            states = ", ".join(state_name(v) for v in seen) or "none"
            # RUNNING samples, but none after the fade-in with a measured error
            no_run = (f"{exc} (its states: {states})" if 2 not in seen else
                      f"no RUNNING sample to evaluate after the fade-in ({skip:g} s) with a measured error "
                      f"(its states: {states})")
    rig_cfg = run.get("rig_config")
    rig_name = rig_cfg.get("name") if isinstance(rig_cfg, Mapping) else run.get("rig")
    return {"rig": rig_name, "reference": run.get("reference") or _traj_name(run.get("trajectory")),
            "controller": run.get("controller"), **idx, "paper": None,
            "rig_id": run.get("rig_id", run.get("rig")), "samples": rec.samples,
            "evaluated": int(evaluation_mask(rec.data, skip).sum()), "skip_s": skip, "lost": rec.lost,
            "gaps": len(rec.gaps), "ended": ended, "stopped": stop,
            "complete": rec.complete and fault is None and ended not in EARLY_ENDS and stop is None,
            "file_complete": rec.complete,
            "truncated_reason": rec.truncated_reason, "fault": fault, "fault_detail": fault_detail,
            "no_run": no_run, "_data": rec.data}


def _traj_name(t: Any) -> str | None:
    return t.get("name") if isinstance(t, Mapping) else None


def decode_any(payload: bytes) -> dict[str, Any]:
    """Decode a msgpack map (for tools that inspect raw replies)."""
    return decode(payload)
