"""Building the HAL backend of the real-time process by name (``sim``, ``can``)."""

from __future__ import annotations

from typing import Any


class BackendError(RuntimeError):
    """A backend could not be built; the message says which and why."""


def make_backend(name: str, rig: Any, options: dict[str, Any], seed: int) -> Any:
    if name == "sim":
        from hsa_rig.drivers.sim.backend import SimBackend

        return SimBackend(rig, seed=seed)
    if name == "can":
        try:
            from hsa_rig.drivers.can.backend import CanBackend
        except ImportError as exc:
            raise BackendError(f"--backend can: the CAN backend is not available ({exc})") from None
        section = dict(rig.extra.get("can", {}))
        if options.get("can_interface"):
            section["interface"] = options["can_interface"]
        if options.get("can_channel"):
            section["channel"] = options["can_channel"]
        try:
            return CanBackend(rig, section)
        except Exception as exc:  # no such interface, bus error, bad [can] section: say which
            raise BackendError(f"--backend can: {type(exc).__name__}: {exc}") from None
    raise BackendError(f"--backend {name!r}: use sim or can")
