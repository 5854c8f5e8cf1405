"""Who holds control of a rig: one operator identity at a time (issue 9, point 4).

Inputs are plain strings, so the unsecured and the secured link share this module:

- a **session** is one operator liveliness token ``hsa/<rig>/operator/<host_id>``; its identity is
  the name in front of ``host_id`` (``IDENTITY_SESSION``, protocol/security.py
  :func:`~hsa_rig.protocol.security.operator_host_id` / :func:`~hsa_rig.protocol.security.token_identity`).
  On a secured link the ACL lets a certificate declare only tokens with its own name in front; on an
  unsecured one the name is what the host says (``--operator``, default ``user-at-host``).
  A token without a name in front (an older host, a raw zenoh tool) belongs to :data:`UNNAMED`;
- a **request** names its identity in its key, ``cmd/<verb>/<identity>`` (on a secured link the
  only way: the access control lets only that certificate query it), or unsecured in the zenoh
  query attachment (UTF-8 bytes of the name); a request without one is :data:`UNNAMED`'s
  (target/comms.py ``Verbs._identity`` decides).

Rules (all under one lock, so a token event and a request never interleave inside a decision):

- ``arm``, ``jog`` and ``start`` (:data:`PRESENT`) are refused while no operator session is present
  at all, and ``arm`` and ``jog`` give control to the identity that sends them when nobody holds it,
  provided it holds at least one session (neither check while ``require_session`` is off:
  ``--no-operator-check``). This is the one place that decides presence (target/comms.py asks it);
- while one identity holds control, every other identity's commanding verbs (:data:`GUARDED`) are
  refused with ``not_in_control`` naming the holder; ``status``, ``config``, ``gains`` without
  arguments and ``estop`` are open to everyone;
- ``take_over`` gives control to the requester explicitly (the caller logs both names);
- control is released when the holder's last session goes: :meth:`ControlOwner.left` then returns
  a :class:`Loss`, and the daemon trips ``operator_lost`` if the rig is ARMED or RUNNING, whatever
  other identities are present.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from hsa_rig.protocol.errors import ProtocolError
from hsa_rig.protocol.security import SecurityError, check_name, token_identity

UNNAMED = "(unnamed)"  # sessions and requests that state no identity; not a valid name, so never a claim
ACQUIRE = frozenset({"arm", "jog"})  # give control to the sender when nobody holds it
PRESENT = frozenset({"arm", "jog", "start"})  # refused while no operator session is present
GUARDED = frozenset({"gains", "controller", "trajectory", "arm", "disarm", "start", "stop", "reset", "jog"})
MAX_CLAIM = 64  # bytes of an attachment read as an identity


@dataclass(frozen=True)
class Loss:
    """The holder's last session went: control is released."""

    identity: str
    others: dict[str, int] = field(default_factory=dict)  # identity -> sessions still present

    def detail(self) -> str:
        rest = ", ".join(f"{k} ({n})" for k, n in sorted(self.others.items())) or "none"
        return (f"the last operator session of {self.identity}, which held control, went away "
                f"(other operators present: {rest})")


def claim_of(attachment: bytes | None) -> str | None:
    """The identity a request's attachment names, None if none. A claim that is not a valid
    identity (protocol/security.py check_name) raises ``bad_value`` naming it."""
    if attachment is None or len(attachment) == 0:
        return None
    if len(attachment) > MAX_CLAIM:
        raise ProtocolError("bad_value", f"attachment: an operator identity of {len(attachment)} bytes "
                                         f"(at most {MAX_CLAIM})")
    try:
        return check_name(bytes(attachment).decode("utf-8"))
    except (UnicodeDecodeError, SecurityError) as exc:
        raise ProtocolError("bad_value", f"attachment: operator identity {bytes(attachment)!r}: "
                                         f"{exc}") from None


def is_guarded(verb: str, has_args: bool = True) -> bool:
    """True for a verb that commands the rig (``gains`` only when it sets gains)."""
    if verb == "gains":
        return has_args
    return verb in GUARDED


class ControlOwner:
    """The operator sessions present and the identity holding control of one rig."""

    def __init__(self, require_session: bool = True, verified: bool = False, rig: str = "<rig>") -> None:
        """``rig``: the rig id the refusals name in the token key (``hsa/<rig>/operator/...``).
        ``verified``: a secured target, whose access control vouches for the name in a request's key
        (target/comms.py ``Verbs._identity`` reads it)."""
        self.require_session = require_session
        self.verified = verified
        self.rig = rig
        self._lock = threading.Lock()
        self._sessions: dict[str, str] = {}  # host_id -> identity
        self._holder: str | None = None

    # --- sessions (liveliness tokens) -------------------------------------------------------------

    @staticmethod
    def identity_of_token(host_id: str) -> str:
        return token_identity(host_id) or UNNAMED

    def joined(self, host_id: str) -> str:
        """A token appeared; returns its identity."""
        ident = self.identity_of_token(host_id)
        with self._lock:
            self._sessions[host_id] = ident
        return ident

    def left(self, host_id: str) -> Loss | None:
        """A token went. A :class:`Loss` if it was the holder's last session (control released)."""
        with self._lock:
            ident = self._sessions.pop(host_id, None)
            if ident is None or ident != self._holder or ident in self._sessions.values():
                return None
            self._holder = None
            return Loss(ident, self._counts())

    def _counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for ident in self._sessions.values():
            out[ident] = out.get(ident, 0) + 1
        return out

    def count(self) -> int:
        """Sessions present, every identity."""
        return len(self._sessions)

    @property
    def holder(self) -> str | None:
        return self._holder

    def present(self) -> dict[str, list[str]]:
        """The operators present: identity -> its sessions' host ids (sorted), for the status map."""
        with self._lock:
            out: dict[str, list[str]] = {}
            for h, ident in sorted(self._sessions.items()):
                out.setdefault(ident, []).append(h)
            return out

    # --- requests ---------------------------------------------------------------------------------

    def identity(self, claim: str | None) -> str:
        """The identity an unsecured request counts as: the name it states (its key's, else its
        attachment's: :func:`claim_of`), or :data:`UNNAMED`. A ``verified`` (secured) target takes
        only the name in the key, which the access control vouches for (target/comms.py
        ``Verbs._identity``), and never asks this."""
        return UNNAMED if claim is None else claim

    def authorize(self, verb: str, identity: str, has_args: bool = True) -> tuple[bool, str | None]:
        """Check one request before it is applied. Returns ``(acquired, previous)``: ``acquired`` is
        True if this request gave ``identity`` control (undo with :meth:`undo` if the command then
        fails). Raises ProtocolError ``not_in_control`` (another identity holds control) or
        ``bad_state`` (arm, jog or start while no session is present, or arm/jog acquiring control
        for an identity with no session, while sessions are required)."""
        if not is_guarded(verb, has_args):
            return False, None
        with self._lock:
            holder = self._holder
            if holder is not None and holder != identity:
                raise ProtocolError("not_in_control", f"{verb}: {holder} holds control of the rig "
                                                      f"(you are {identity}): you may watch and estop; "
                                                      "take control explicitly with --take-over")
            if verb in PRESENT:
                self._need_present(verb)
            if verb not in ACQUIRE or holder == identity:
                return False, holder
            self._need_session(verb, identity)
            self._holder = identity
            return True, None

    def _need_present(self, verb: str) -> None:
        if self.require_session and not self._sessions:
            raise ProtocolError("bad_state", f"{verb}: no operator present (a host must hold a liveliness "
                                             f"token on hsa/{self.rig}/operator/<id>)")

    def _need_session(self, verb: str, identity: str) -> None:
        if not self.require_session:
            return
        self._need_present(verb)
        if identity not in self._sessions.values():
            raise ProtocolError("bad_state", f"{verb}: {identity} holds no operator session on this rig "
                                             f"(its liveliness token hsa/{self.rig}/operator/"
                                             f"{identity if identity != UNNAMED else ''}_...), so control "
                                             "would be lost at once")

    def still_holds(self, identity: str) -> bool:
        """True if ``identity`` holds control and has a session (or sessions are not required):
        asked after an arm, jog or start was applied, since its last session may have gone while
        the command was on its way to the loop. (A ``take_over`` cannot slip in between: it,
        arm, jog and start are served one at a time by the daemon's commands worker.)"""
        if not self.require_session:
            return True
        with self._lock:
            return self._holder == identity and identity in self._sessions.values()

    def undo(self, identity: str, previous: str | None) -> None:
        """The command that gave ``identity`` control failed: give it back to ``previous``."""
        with self._lock:
            if self._holder == identity:
                self._holder = previous

    def take_over(self, identity: str) -> str | None:
        """``identity`` takes control; returns who held it (None: nobody). Needs a session of
        ``identity`` (unless ``require_session`` is off)."""
        with self._lock:
            if identity == UNNAMED:
                raise ProtocolError("bad_value", "take_over: the request names no operator identity "
                                                 "(the query attachment)")
            self._need_session("take_over", identity)
            previous, self._holder = self._holder, identity
            return previous
