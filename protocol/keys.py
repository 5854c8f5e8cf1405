"""Zenoh key expressions of the contract, all under ``hsa/<rig>/``.

``<rig>`` is the rig id (default ``rig1``): one zenoh chunk of letters, digits, ``_``, ``-`` and
``.``, at most 64 characters, so it can never contain key-expression syntax (``/``, ``*``, ``$``,
``?``, ``#``).
"""

from __future__ import annotations

import re

PREFIX = "hsa"
DEFAULT_RIG = "rig1"
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
# an operator identity: a certificate common name and DNS name (protocol/security.py check_name)
IDENTITY = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9.\-]{0,62}[A-Za-z0-9])?$")


def check_id(value: str, what: str = "rig id") -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ValueError naming it."""
    if not isinstance(value, str) or not _ID.match(value) or value in (".", ".."):
        raise ValueError(f"{what} {value!r}: use 1-64 of letters, digits, '_', '-', '.'")
    return value


def root(rig: str) -> str:
    return f"{PREFIX}/{check_id(rig)}"


def cmd(rig: str, verb: str, identity: str | None = None) -> str:
    """``hsa/<rig>/cmd/<verb>``, or with ``identity`` ``hsa/<rig>/cmd/<verb>/<identity>``: the key a
    request is sent on. The identity form is what a secured host sends: the target's access control
    lets only the certificate named ``<identity>`` query it (protocol/security.py), so the target can
    trust the name in the key. ``identity`` is checked as a certificate name (protocol/security.py
    check_name: letters, digits, '-', '.'); ValueError naming it otherwise."""
    key = f"{root(rig)}/cmd/{check_id(verb, 'verb')}"
    return key if identity is None else f"{key}/{check_identity(identity)}"


def cmd_all(rig: str) -> str:
    """``hsa/<rig>/cmd/**``: what the target declares its (single) queryable on, so both
    ``cmd/<verb>`` and ``cmd/<verb>/<identity>`` reach it."""
    return f"{root(rig)}/cmd/**"


def check_identity(value: str) -> str:
    """Return ``value`` if it can be an operator identity (a certificate name: 1-64 of letters,
    digits, '-', '.', starting and ending with a letter or digit, no ``..``), else ValueError."""
    if not isinstance(value, str) or not IDENTITY.match(value) or ".." in value:
        raise ValueError(f"identity {value!r}: use 1-64 of letters, digits, '-', '.' "
                         "(starting and ending with a letter or digit)")
    return value


def command_of(rig: str, key: str) -> tuple[str, str | None] | None:
    """``(verb, identity)`` of a ``cmd`` key of this rig: ``cmd/<verb>`` gives ``(verb, None)``,
    ``cmd/<verb>/<identity>`` ``(verb, identity)``. None if the key is not one (another rig, more
    chunks, an identity that is not a valid name, a wildcard chunk)."""
    head = f"{root(rig)}/cmd/"
    key = str(key)
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) > 2 or not _ID.match(parts[0]) or parts[0] in (".", ".."):
        return None
    if len(parts) == 1:
        return parts[0], None
    name = parts[1]
    return (parts[0], name) if IDENTITY.match(name) and ".." not in name else None


def verb_of(rig: str, key: str) -> str | None:
    """The verb of a ``cmd`` key of this rig (either form, :func:`command_of`), or None."""
    got = command_of(rig, key)
    return None if got is None else got[0]


def telemetry(rig: str) -> str:
    return f"{root(rig)}/telemetry"


def status(rig: str) -> str:
    return f"{root(rig)}/status"


def events(rig: str) -> str:
    return f"{root(rig)}/events"


def alive(rig: str) -> str:
    """Liveliness token the target holds while it runs."""
    return f"{root(rig)}/alive"


def operator(rig: str, host_id: str) -> str:
    """Liveliness token one host session holds (``host_id`` unique per session)."""
    return f"{root(rig)}/operator/{check_id(host_id, 'host id')}"


def operator_all(rig: str) -> str:
    """``hsa/<rig>/operator/**``: what the target watches for operators."""
    return f"{root(rig)}/operator/**"


def operator_id(rig: str, key: str) -> str | None:
    head = f"{root(rig)}/operator/"
    key = str(key)
    return key[len(head):] if key.startswith(head) and len(key) > len(head) else None
