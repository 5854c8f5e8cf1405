"""msgpack codec: bytes <-> map, strict.

Encoding uses msgpack's bin type for bytes and str for strings; floats are 64-bit. Decoding accepts
only a top-level map whose keys are all strings, refuses trailing bytes, and caps the size, so a
malformed payload raises :class:`~protocol.errors.ProtocolError` ``bad_payload`` and never a
library exception.
"""

from __future__ import annotations

from typing import Any

import msgpack
from hsa_rig.protocol.errors import ProtocolError

MAX_PAYLOAD = 8 << 20  # bytes of one payload, checked before decoding (100k points fit in 2 MB)
MAX_NESTING = 16  # maps and lists inside each other


def encode(obj: dict[str, Any]) -> bytes:
    """Pack a map. Raises TypeError for values msgpack cannot represent (a programming error)."""
    return msgpack.packb(obj, use_bin_type=True, strict_types=False)


def _check_keys(obj: Any, path: str, depth: int = 0) -> None:
    if depth > MAX_NESTING:
        raise ProtocolError("bad_value", f"{path or 'payload'}: nests deeper than {MAX_NESTING} levels")
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ProtocolError("bad_payload", f"{path or 'payload'}: map key {k!r} is not a string")
            _check_keys(v, f"{path}.{k}" if path else k, depth + 1)
    elif isinstance(obj, list):
        for v in obj:
            if isinstance(v, dict | list):
                _check_keys(v, path, depth + 1)


def decode(data: bytes | bytearray | memoryview | None) -> dict[str, Any]:
    """Unpack a payload into a map with string keys, or raise ProtocolError('bad_payload')."""
    if data is None or len(data) == 0:
        raise ProtocolError("bad_payload", "empty payload (expected a msgpack map, at least {\"v\": 1})")
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError("bad_value",
                            f"payload of {len(data)} bytes exceeds the limit of {MAX_PAYLOAD} bytes")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)
    except msgpack.ExtraData:
        raise ProtocolError("bad_payload", "trailing bytes after the msgpack map") from None
    except (ValueError, msgpack.UnpackException, TypeError) as exc:  # includes UnicodeDecodeError
        detail = f": {exc}" if str(exc) else ""
        raise ProtocolError("bad_payload", f"not valid msgpack ({type(exc).__name__}{detail})") from None
    if not isinstance(obj, dict):
        raise ProtocolError("bad_payload", f"expected a msgpack map, got {type(obj).__name__}")
    _check_keys(obj, "")
    return obj
