"""Who may reach a target and who sent each command: the target's side of protocol/security.py.

:func:`setup` checks ``--listen`` / ``--connect`` / ``--security`` / ``--identity`` / ``--insecure``
before anything starts (a refusal is one line, exit 2, target/daemon.py) and returns a
:class:`TargetAccess`: the zenoh settings (mutual TLS, TLS only, the default-deny access control
from the directory's roles.toml for this rig), the ``security`` entry of the status map and the
warning of an unsecured target reachable beyond this machine.

Attribution (target/comms.py ``Verbs._identity``, ``verified`` when ``secured``): zenoh tells a
queryable nothing of the querier and its access control sees keys, not attachments, so a secured
host sends each request on ``hsa/<rig>/cmd/<verb>/<its certificate's name>`` (host/client.py) and
the access control lets only that certificate query that key (protocol/security.py
``command_key_exprs``). A secured target therefore takes the name in the key as the sender
(``verified``: sent by that certificate); a commanding verb on a key without a name is refused, an
attachment naming someone else refuses a commanding verb and is ignored otherwise. Unsecured, the
name in the key or else the attachment is recorded as given, ``verified`` false.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hsa_rig.protocol import security
from hsa_rig.protocol.security import SecurityError


@dataclass(frozen=True)
class TargetAccess:
    """A target's security settings (see :func:`setup`)."""

    secured: bool
    identity: str | None = None  # the target's certificate common name
    directory: str | None = None
    warning: str | None = None  # unsecured and reachable beyond this machine (--insecure)
    inserts: list[tuple[str, str]] = field(default_factory=list)  # session.py's ``security``

    def status(self) -> dict[str, Any]:
        """The status map's ``security`` entry: ``{"tls", "identity" (CN or None), "warning"}``."""
        return {"tls": self.secured, "identity": self.identity, "warning": self.warning}



def setup(listen: Sequence[str], connect: Sequence[str], rig: str, directory: str | Path | None = None,
          identity: str | None = None, insecure: bool = False) -> TargetAccess:
    """Check the options and build the target's :class:`TargetAccess`. Raises SecurityError (a
    ValueError) with the one line to print: an endpoint reachable beyond this machine without
    ``--security`` (unless ``insecure``), a plain endpoint on a secured target, an identity that is
    not a target's or serves another rig, a directory without its files."""
    listen, connect = [str(e) for e in listen], [str(e) for e in connect]
    secured = directory is not None
    if identity is not None and not secured:
        raise SecurityError("--identity needs --security DIR (the directory its certificate is in)")
    if secured and identity is None:
        raise SecurityError(f"--security {directory}: give --identity NAME, the rig's certificate in it")
    if secured and insecure:
        raise SecurityError("--insecure and --security: a secured target is not insecure; give one")
    try:
        refusal = security.listen_refusal(listen, secured, insecure)
        if refusal is None:
            refusal = security.connect_refusal(connect, secured, insecure)
    except ValueError as exc:  # an endpoint without PROTOCOL/HOST:PORT
        raise SecurityError(str(exc)) from None
    if refusal is not None:
        raise SecurityError(refusal)
    if not secured:
        return TargetAccess(secured=False, warning=security.insecure_warning([*listen, *connect]))
    security.require_role(directory, identity, ("target",), "hsa-target")
    serves = security.served_rig(directory, identity)
    if serves != rig:
        where = Path(directory) / security.ROLES_FILE
        raise SecurityError(f"--identity {identity} serves rig {serves!r} ({where}), not --rig {rig}")
    inserts = security.json5_inserts(directory, identity, rig=rig, acl=True)
    return TargetAccess(secured=True, identity=identity, directory=str(directory), inserts=inserts)

