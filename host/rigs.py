"""``hsa-host rigs``: every rig on the lab network, seen through its ``hsa/<rig>/alive`` token.

One liveliness query on ``hsa/*/alive`` (a router answers it from the tokens it holds), then one
``cmd/status`` query per rig, all sent before any reply is awaited, so the whole listing takes at
most :data:`LIST_S` seconds however many rigs there are. A rig that is gone is not listed: its
token goes with its link (at once when its process dies, after its lease, protocol/session.py
``LEASE_MS``, when it hangs). The session holds no operator token (listing must not keep a rig's
loop alive); on a secured network a viewer may list (its role may query ``cmd/status/NAME``, the
key a secured host asks on).

Each row: ``rig``, ``state``, ``controller``, ``fault``, ``fault_detail``, ``operators`` (tokens the
target counts), ``control`` (who holds control, when the target's status says: None otherwise),
``security`` (the target's ``security`` status entry, if any), ``targets`` (how many answered its
status: 2 or more is two targets under one rig id, and the row then says so in ``error`` and no
more) and ``error`` (None, or why its status did not come: a rig whose status is not permitted to
this identity still shows as alive). ``hsa-host rigs`` exits 4 when a rig id has two targets.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import zenoh
from hsa_rig.protocol import keys
from hsa_rig.protocol import security as security_mod
from hsa_rig.protocol.errors import ProtocolError
from hsa_rig.protocol.exitcodes import EXIT_REFUSED
from hsa_rig.protocol.messages import make_request, parse_reply

LIST_S = 1.0  # s: the whole listing (liveliness, then every status), from an open session
_ALIVE_SHARE = 0.4  # of LIST_S for the liveliness query; the rest for the statuses


def list_rigs(session: Any, identity: str | None = None, secured: bool = False,
              within: float = LIST_S) -> list[dict[str, Any]]:
    """The rigs alive on ``session``'s network and their status rows (module docstring), sorted by
    rig id, within ``within`` seconds. ``identity`` goes with each query (host/client.py)."""
    t0 = time.monotonic()
    found: set[str] = set()
    for r in session.liveliness().get(f"{keys.PREFIX}/*/alive", timeout=within * _ALIVE_SHARE):
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            if len(parts) == 3 and parts[2] == "alive":
                found.add(parts[1])
    left = max(0.05, within - (time.monotonic() - t0) - 0.02)
    attachment = identity.encode() if identity else None
    named = identity if secured else None  # a secured host names itself in the key (host/client.py)
    # every queryable of the rig id answers (two targets under one id: both are counted)
    pending = {rig: session.get(keys.cmd(rig, "status", named), payload=make_request("status"), timeout=left,
                                attachment=attachment, target=zenoh.QueryTarget.ALL,
                                consolidation=zenoh.ConsolidationMode.NONE)
               for rig in sorted(found) if _valid(rig)}
    rows = []
    for rig, replies in pending.items():
        row: dict[str, Any] = {"rig": rig, "state": None, "controller": None, "fault": None,
                               "fault_detail": None, "operators": None, "control": None, "security": None,
                               "targets": 0, "error": None}
        got = list(replies)
        row["targets"] = sum(r.ok is not None for r in got)
        reply = next((r for r in got if r.ok is not None), got[0] if got else None)  # an ok one first
        if row["targets"] > 1:
            row["error"] = (f"{row['targets']} targets answer for this rig id: a command would reach either "
                            "(host commands refuse it); stop one, or give each its own --rig")
            rows.append(row)
            continue
        try:
            raw = None if reply is None else (reply.ok or reply.err).payload.to_bytes()
            if raw is None or (reply.ok is None and raw.strip().lower() == b"timeout"):
                row["error"] = (security_mod.no_reply_message(identity or "this host") if secured
                                else f"no status reply within {left:.2f} s")
            else:
                st = parse_reply(raw, is_error=reply.ok is None)
                row.update({k: st.get(k) for k in ("state", "controller", "fault", "fault_detail",
                                                   "operators", "control", "security")})
                row["fault_detail"] = row["fault_detail"] or None
        except ProtocolError as exc:
            row["error"] = f"status: {exc.code}: {exc.message}"
        rows.append(row)
    return rows


def _valid(rig: str) -> bool:
    try:
        keys.check_id(rig)
    except ValueError:
        return False
    return True


def _control_text(c: Any) -> str:
    if c is None:
        return "-"
    if isinstance(c, dict):  # issue 9's control holder: show its name, whatever the map's shape
        for k in ("identity", "operator", "holder", "host_id", "name"):
            if c.get(k):
                return str(c[k])
        return ",".join(f"{k}={v}" for k, v in c.items()) or "-"
    return str(c)


def _link_text(sec: Any) -> str:
    """``tls``, ``INSECURE`` (reachable beyond its machine without TLS: --insecure) or ``tcp``."""
    if not isinstance(sec, dict):
        return "-"
    return "tls" if sec.get("tls") else "INSECURE" if sec.get("warning") else "tcp"


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The listing as a table for a person, one line per rig."""
    head = ("RIG", "STATE", "CONTROLLER", "FAULT", "OPERATORS", "CONTROL", "LINK")
    lines = [head]
    notes = []
    for r in rows:
        if r["error"]:
            lines.append((r["rig"], "?", "?", "?", "?", "?", "?"))
            notes.append(f"{r['rig']}: {r['error']}")
            continue
        lines.append((r["rig"], str(r["state"]), str(r["controller"]), r["fault"] or "-",
                      str(r["operators"]), _control_text(r.get("control")), _link_text(r.get("security"))))
    width = [max(len(x[i]) for x in lines) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) for c, w in zip(line, width, strict=True)).rstrip() for line in lines]
    return "\n".join(out + notes)


def cmd_rigs(args) -> int:
    from hsa_rig.host.cli import _out
    from hsa_rig.host.client import RigClient

    with RigClient(args.connect, timeout=args.timeout, mode=args.zenoh_mode, operator=False,
                   zenoh_config=args.zenoh_config or (), security=args.security,
                   identity=args.identity) as c:
        rows = list_rigs(c.session, c.identity, c.secured)
    _out(args, rows, lambda: format_rows(rows) if rows else
         f"no rig alive through {args.connect} (within {LIST_S:g} s)")
    return EXIT_REFUSED if any(r["targets"] > 1 for r in rows) else 0


def register(add: Callable[..., Any]) -> None:
    """``hsa-host rigs [--json]`` (``add`` is host/cli.py's subcommand adder)."""
    add("rigs", cmd_rigs, f"every rig alive on the network (hsa/*/alive) with its state, controller, fault, "
                          f"operators and who holds control, within {LIST_S:g} s")
