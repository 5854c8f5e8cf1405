"""The one zenoh session configuration of every program: target, host, tests and benchmarks.

:func:`session_config` builds it from what a program knows (mode, endpoints) plus what an operator
adds on the command line (``--zenoh-config KEY=VALUE``, repeatable, the way zenoh-python's examples
take ``--cfg KEY:VALUE``; or ``--zenoh-config FILE.json5``). Layers, each over the one before:

1. a json5 file if one is given (configs/zenoh/target.json5 and host.json5 are the documented
   examples and hold these same values), else the rig's defaults: mode ``peer``, no endpoints,
   link lease :data:`LEASE_MS` with a keep-alive every lease / :data:`KEEP_ALIVE`;
2. the program's own ``mode``, ``listen``, ``connect``, ``lease_ms``, ``keep_alive`` when given,
   and on a secured lab network its TLS and access control settings (``security``: the
   ``(path, json)`` pairs of protocol/security.py ``json5_inserts``);
3. the ``KEY=VALUE`` overrides in order: KEY a path in zenoh's configuration
   (``transport/link/tx/lease``), VALUE a JSON5 value (``2000``, ``"client"``, ``["tcp/..."]``);
4. multicast scouting and gossip off, always: every session reaches its peer through a named
   endpoint, and nothing is announced on the network. An override that turns either on is refused.

Why this lease: a peer that hears nothing for a lease drops the link, and the target drops that
host's operator liveliness token with it and trips ``operator_lost`` (target/daemon.py). 1000 ms
(zenoh's default is 10 s) bounds how long a HUNG host holds the rig; a killed one closes its TCP link
and is noticed at once.

zenoh is imported only when a configuration is built, so this module costs nothing to import.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LEASE_MS = 1000
KEEP_ALIVE = 4  # keep-alives per lease: one every 250 ms
MODES = ("peer", "client")  # a target's and a host's; hsa-router (host/router.py) also takes "router"
_ALL_MODES = (*MODES, "router")
_ALWAYS_OFF = ("scouting/multicast/enabled", "scouting/gossip/enabled")


class ZenohConfigError(ValueError):
    """A zenoh configuration item was refused; the message names the item (one line)."""


def parse_override(item: str) -> tuple[str, str]:
    """``"KEY=VALUE"`` -> ``(KEY, VALUE)`` (split at the first ``=``; VALUE may contain ``=``)."""
    key, sep, value = item.partition("=")
    key, value = key.strip().strip("/"), value.strip()
    if not sep or not key or not value:
        raise ZenohConfigError(f"--zenoh-config {item!r}: expected KEY=VALUE (a zenoh config path and a "
                               "JSON5 value, e.g. transport/link/tx/lease=2000) or a json5 file")
    return key, value


def split_items(items: Iterable[str] | None) -> tuple[str | None, list[tuple[str, str]]]:
    """``--zenoh-config`` items -> (json5 file or None, overrides). An item that names an existing
    file, or has no ``=``, is the file (at most one); every other item is a KEY=VALUE override."""
    path: str | None = None
    overrides: list[tuple[str, str]] = []
    for item in items or ():
        if Path(item).is_file() or "=" not in item:
            if path is not None:
                raise ZenohConfigError(f"--zenoh-config {item!r}: a second file (already {path!r}); give "
                                       "one json5 file and KEY=VALUE items")
            path = item
        else:
            overrides.append(parse_override(item))
    return path, overrides


def zerror_text(exc: Exception) -> str:
    """zenoh's message without its Rust wrapping: a Json5Err's ``msg``, a parser's "expected ..."
    with its line:column, or the plain text."""
    s = str(exc).split(" at /", 1)[0]
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', s)
    if m:
        s = m.group(1).encode().decode("unicode_escape")
    m = re.fullmatch(r'Str\("(.*)"\)', s.strip())
    if m:
        return m.group(1)
    if "\n" in s:  # a pest parser report: " --> 1:8 | ... = expected boolean or null"
        where = re.search(r"-->\s*(\d+:\d+)", s)
        said = [ln.split("=", 1)[1].strip() for ln in s.splitlines() if ln.strip().startswith("=")]
        if said:
            return said[0] + (f" (at line:column {where.group(1)})" if where else "")
    return " ".join(s.split())


def _insert(conf: zenoh.Config, key: str, value: str, what: str) -> None:
    try:
        conf.insert_json5(key, value)
    except Exception as exc:  # zenoh.ZError; its text is a Rust debug dump
        text = zerror_text(exc)
        if text == "unknown key":
            text = "not a key of zenoh's configuration (keys are paths: mode, transport/link/tx/lease, ...)"
        raise ZenohConfigError(f"{what} {key}={value}: {text}") from None


_IP_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")  # endpoints of the form PROTOCOL/HOST:PORT


def check_endpoint(ep: str, what: str) -> None:
    """Refuse (ZenohConfigError, naming ``what``) an endpoint that is not PROTOCOL/ADDRESS, or an
    IP protocol's whose port is not 1-65535 (zenoh's own refusal is a Rust debug dump, and an
    out-of-range port passes it and only fails to connect)."""
    proto, sep, rest = str(ep).partition("/")
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or not proto or not addr:
        raise ZenohConfigError(f"{what} {ep!r}: not a zenoh endpoint: expected PROTOCOL/ADDRESS, "
                               "e.g. tcp/127.0.0.1:7447")
    if proto in _IP_PROTOCOLS:
        host, colon, port = addr.rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ZenohConfigError(f"{what} {ep!r}: expected {proto}/HOST:PORT with a port 0-65535 "
                                   "(0: any free port, to listen), e.g. tcp/127.0.0.1:7447")


def _endpoints(v: str | Sequence[str], what: str) -> str:
    eps = [v] if isinstance(v, str) else list(v)
    for ep in eps:
        check_endpoint(ep, what)
    return json.dumps(eps)


def session_config(*, mode: str | None = None, listen: str | Sequence[str] | None = None,
                   connect: str | Sequence[str] | None = None, lease_ms: int | None = None,
                   keep_alive: int | None = None, file: str | Path | None = None,
                   overrides: Iterable[str | tuple[str, str]] = (),
                   security: Iterable[tuple[str, str]] = ()) -> zenoh.Config:
    """The zenoh configuration (layers in the module docstring). ``listen`` / ``connect``: one endpoint
    or a list; None leaves the layer below (the file's, or none). ``overrides``: ``"KEY=VALUE"``
    strings or ``(KEY, VALUE)`` pairs. ``security``: ``(path, json)`` pairs from
    protocol/security.py ``json5_inserts`` (TLS only, mutual, and the access control of a node that
    others connect to). Raises ZenohConfigError naming the refused item."""
    import zenoh

    if mode is not None and mode not in _ALL_MODES:
        raise ZenohConfigError(f"zenoh mode {mode!r}: use one of {', '.join(MODES)}")
    if file is not None:
        try:
            conf = zenoh.Config.from_file(str(file))
        except Exception as exc:
            raise ZenohConfigError(f"zenoh config file {file}: {zerror_text(exc)}") from None
    else:
        conf = zenoh.Config()
        mode = mode or "peer"
        listen = () if listen is None else listen  # zenoh's own default listens on every interface
        connect = () if connect is None else connect
        lease_ms = LEASE_MS if lease_ms is None else lease_ms
        keep_alive = KEEP_ALIVE if keep_alive is None else keep_alive
    if mode is not None:
        _insert(conf, "mode", json.dumps(mode), "zenoh")
    if listen is not None:
        _insert(conf, "listen/endpoints", _endpoints(listen, "listen endpoint"), "zenoh")
    if connect is not None:
        _insert(conf, "connect/endpoints", _endpoints(connect, "connect endpoint"), "zenoh")
    if lease_ms is not None:
        _insert(conf, "transport/link/tx/lease", json.dumps(int(lease_ms)), "zenoh")
    if keep_alive is not None:
        _insert(conf, "transport/link/tx/keep_alive", json.dumps(int(keep_alive)), "zenoh")
    for key, value in security:
        _insert(conf, key, value, "security")
    for off in _ALWAYS_OFF:  # a file that does not say gets zenoh's default (on): off here
        conf.insert_json5(off, "false")
    for item in overrides:
        key, value = parse_override(item) if isinstance(item, str) else item
        _insert(conf, key, value, "--zenoh-config")
        for off in _ALWAYS_OFF:
            if json.loads(conf.get_json(off)) is not False:
                raise ZenohConfigError(f"--zenoh-config {key}={value}: {off} stays false (every session "
                                       "connects to named endpoints; nothing is announced)")
    return conf


def config_from_items(items: Iterable[str] | None, **kw) -> zenoh.Config:
    """:func:`session_config` from ``--zenoh-config`` items (:func:`split_items`) and the program's
    own settings ``kw`` (mode, listen, connect)."""
    path, overrides = split_items(items)
    return session_config(file=path, overrides=overrides, **kw)


def add_zenoh_argument(parser: argparse.ArgumentParser) -> None:
    """``--zenoh-config KEY=VALUE|FILE``, repeatable: the same option on hsa-target and hsa-host."""
    parser.add_argument(
        "--zenoh-config", action="append", default=None, metavar="KEY=VALUE|FILE",
        help="zenoh setting KEY=VALUE (KEY a zenoh config path, VALUE JSON5, e.g. "
             "transport/link/tx/lease=2000), repeatable and applied last; or a json5 file "
             "(configs/zenoh/*.json5) as the base. Multicast scouting and gossip stay off.")
