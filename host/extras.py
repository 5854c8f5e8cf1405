"""The ``host`` extra: what only an operator's PC needs (pyproject.toml ``[project.optional-dependencies]``).

The core install (``pip install hsa-rig``, what a rig PC runs) has the target, the wire protocol, the
drivers and every ``hsa-host`` command that prints text or JSON. Plotting (matplotlib: ``--plot``,
``demo``) and the live terminal view (rich: ``monitor``) come with ``pip install 'hsa-rig[host]'``.
Their imports are lazy; :func:`require` turns a missing one into one clear error before any work.
"""

from __future__ import annotations

import importlib.util

INSTALL_HOST = "pip install 'hsa-rig[host]'"


class MissingExtra(RuntimeError):
    """A feature of the ``host`` extra was asked for where that extra is not installed."""


def available(module: str) -> bool:
    """Whether the top-level ``module`` can be imported here (without importing it)."""
    return importlib.util.find_spec(module) is not None


def require(module: str, feature: str) -> None:
    """Raise :class:`MissingExtra` naming ``feature``, ``module`` and the install command when the
    top-level ``module`` (``matplotlib``, ``rich``) is not installed."""
    if not available(module):
        raise MissingExtra(f"{feature} needs {module}, which the core install leaves out: {INSTALL_HOST}")


def require_plotting(feature: str = "plotting") -> None:
    """:func:`require` for matplotlib (every PNG the host writes)."""
    require("matplotlib", feature)
