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


def check_id(value: str, what: str = "rig id") -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ValueError naming it."""
    if not isinstance(value, str) or not _ID.match(value) or value in (".", ".."):
        raise ValueError(f"{what} {value!r}: use 1-64 of letters, digits, '_', '-', '.'")
    return value


def root(rig: str) -> str:
    return f"{PREFIX}/{check_id(rig)}"


def cmd(rig: str, verb: str) -> str:
    """``hsa/<rig>/cmd/<verb>``: the target's queryable for one verb."""
    return f"{root(rig)}/cmd/{check_id(verb, 'verb')}"


def cmd_all(rig: str) -> str:
    """``hsa/<rig>/cmd/*``: what the target declares its (single) queryable on."""
    return f"{root(rig)}/cmd/*"


def verb_of(rig: str, key: str) -> str | None:
    """The verb of a ``cmd`` key of this rig, or None if the key is not one."""
    head = f"{root(rig)}/cmd/"
    key = str(key)
    if not key.startswith(head):
        return None
    verb = key[len(head):]
    return verb if verb and "/" not in verb else None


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
