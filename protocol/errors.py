"""Error codes of the wire contract and the exception that carries them.

Every refused request is answered with an error reply ``{"v": 1, "ok": false, "error": code,
"message": text}`` sent through zenoh's error reply (``query.reply_err``). ``code`` is one of
:data:`ERROR_CODES`; ``message`` is for a person and names the offending key or value.
"""

from __future__ import annotations

ERROR_CODES: dict[str, str] = {
    "bad_payload": "the payload is not msgpack, or not a map with string keys",
    "bad_version": "the schema version 'v' is missing or not the one this side speaks",
    "unknown_key": "the request has a key this verb does not take",
    "bad_value": "a value has the wrong type, is not finite, or is out of range",
    "bad_state": "the command is not allowed in the current state (e.g. start while IDLE)",
    "not_in_control": "another operator identity holds control of the rig (the message names it): watch "
                      "and estop only, or take control explicitly (take_over)",
    "infeasible": "the trajectory exceeds the rig's capacity (numbers in the message)",
    "unknown_verb": "no such command verb",
    "timeout": "the target did not answer in time (raised by clients, never sent by the target)",
    "not_permitted": "the roles file does not let this identity send the verb (raised by clients, never "
                     "sent: a secured target's access control drops such a query unanswered)",
    "internal": "the target failed while handling the command; nothing was changed",
}


class ProtocolError(Exception):
    """A request (or reply) refused with a contract error code; nothing was changed."""

    def __init__(self, code: str, message: str) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown protocol error code {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def __reduce__(self):  # picklable across processes (the loop may run in a child process)
        return (ProtocolError, (self.code, self.message))
