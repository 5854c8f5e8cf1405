"""The one JSON writer: strict JSON (RFC 8259) for every ``--json`` output and the MCAP JSON channels.

Python's ``json.dumps`` writes ``NaN``, ``Infinity`` and ``-Infinity`` by default, which no strict
parser (JavaScript's ``JSON.parse``, jq, Foxglove) accepts. Here a non-finite float is written as
``null``, and ``null`` for a number means "no finite value": NaN where a signal is not available
(x_d while IDLE, e of a lost A/D sample, a gain another controller has) and +-inf where a quantity is
unbounded (the indices of a run that faulted, a feasibility margin with no limit). Nothing else is
ever turned into null. The encoder runs with ``allow_nan=False``, so a non-finite value that slipped
past :func:`plain` raises instead of writing a token.

:func:`plain` also serves msgpack (``nonfinite="keep"``: msgpack carries NaN and inf as doubles).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from enum import Enum
from pathlib import PurePath
from typing import Any, Literal

__all__ = ["plain", "dumps"]


def plain(obj: Any, *, nonfinite: Literal["null", "keep"] = "null", drop_null: bool = False,
          default: Callable[[Any], Any] | None = None) -> Any:
    """A copy of ``obj`` made of dict (str keys), list, str, int, float, bool and None only.

    numpy scalars and arrays become Python numbers and lists; tuples and sets lists; dataclasses
    dicts; paths and enums their string / value; bytes hex. ``nonfinite="null"``: NaN and +-inf
    become None. ``drop_null``: a map key whose value is None is left out (absent = null, so a JSON
    schema needs no type unions). Anything else goes to ``default`` (e.g. ``str``), or raises
    TypeError naming its type.
    """
    kw = {"nonfinite": nonfinite, "drop_null": drop_null, "default": default}
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if nonfinite == "keep" or math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            c = plain(v, **kw)
            if c is not None or not drop_null:
                out[str(k)] = c
        return out
    if isinstance(obj, list | tuple | set | frozenset):
        return [plain(v, **kw) for v in obj]
    if isinstance(obj, bytes | bytearray | memoryview):
        return bytes(obj).hex()
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, Enum):
        return plain(obj.value, **kw)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return plain(dataclasses.asdict(obj), **kw)
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy array or scalar
        return plain(obj.tolist(), **kw)
    if default is not None:
        return plain(default(obj), **(kw | {"default": None}))
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


_COMPACT = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def dumps(obj: Any, *, indent: int | None = None, drop_null: bool = False, compact: bool = False,
          clean: bool = True) -> str:
    """Strict JSON text of ``obj`` (see the module docstring: non-finite numbers are ``null``).

    ``compact``: no spaces (MCAP messages). ``clean=False`` skips :func:`plain` for a value the caller
    built from plain finite numbers already (the 1 kHz telemetry rows); a NaN there raises ValueError.
    """
    value = plain(obj, drop_null=drop_null) if clean else obj
    if compact and indent is None:
        return _COMPACT.encode(value)
    return json.dumps(value, indent=indent, allow_nan=False)
