"""What every ``hsa-host`` command shares: the one refusal type and the one ``--json`` printer."""

from __future__ import annotations

from typing import Any

from hsa_rig.protocol.strictjson import dumps


class CliError(Exception):
    """A refused request: printed as one line ``hsa-host: <message>``, exit status ``code``
    (default 2: bad input or infeasible; host/cli.py's EXIT_CODES lists them all)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def print_json(obj: Any, indent: int | None = None) -> None:
    """``obj`` as strict JSON on stdout (protocol/strictjson.py: non-finite numbers are null)."""
    print(dumps(obj, indent=indent), flush=True)
