"""Building the HAL backend of the real-time process by name, through the backend registry
(drivers/registry.py: entry points ``hsa_rig.backends``; built-ins ``sim``, ``can``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hsa_rig.drivers.registry import (
    BackendError,
    PluginError,
    UnknownNameError,
    backend_options_from,
)
from hsa_rig.drivers.registry import make_backend as _make_backend


def make_backend(name: str, rig: Any, options: Mapping[str, Any], seed: int) -> Any:
    """Backend ``name`` for ``rig``. ``options``: the daemon's option keys (``can_interface``,
    ``can_channel``, ...: ``<backend>_<option>``, None for unset; other backends' keys are ignored).
    Every refusal is BackendError with one line saying which backend and why."""
    try:
        return _make_backend(name, rig, backend_options_from(options, name), seed)
    except (UnknownNameError, PluginError) as exc:
        raise BackendError(f"--backend {name}: {exc}") from None


__all__ = ["BackendError", "make_backend"]
