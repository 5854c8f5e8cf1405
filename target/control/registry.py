"""The controller registry (entry point group ``hsa_rig.controllers``) and what derives from it.

Each controller class declares its ``name``, ``GAINS`` and ``SIGNALS`` (target/control/base.py);
from those alone follow: the names the CLI offers and the target accepts (:func:`controller_names`,
:func:`controller_class`), the tuner's gains (``Controller.tunable_gains``), a catalog for the
``config`` reply (:func:`catalog`), and the telemetry columns (:func:`telemetry_layout`): the
contract's base fields, the union of the declared signals, the contract's tail fields.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from hsa_rig.drivers.registry import CONTROLLER_GROUP, PluginError, Registry, UnknownNameError
from hsa_rig.protocol.fields import BASE_FIELDS, SIGNAL_FIELDS, TAIL_FIELDS, is_extra_field
from hsa_rig.protocol.messages import CONTROLLER_NAME
from hsa_rig.target.control.base import Controller, GainSpec, Signal, scatter


class UnknownControllerError(UnknownNameError):
    """No installed distribution registers this controller name; the message lists the names.

    A ``ConfigError`` (so a ``ValueError``): target/commands.py answers it with ``bad_value``.
    """


def _check_controller(name: str, obj: Any) -> None:
    if not (isinstance(obj, type) and issubclass(obj, Controller)):
        raise PluginError(f"controller {name!r}: {obj!r} is not a target.control.base.Controller subclass")
    if getattr(obj, "name", None) != name:
        raise PluginError(f"controller {name!r}: its class says name = {getattr(obj, 'name', None)!r}; "
                          f"they must agree")
    if not CONTROLLER_NAME.match(name):
        raise PluginError(f"controller {name!r}: not a wire name ({CONTROLLER_NAME.pattern})")
    gains = getattr(obj, "GAINS", None)
    if not isinstance(gains, dict) or not all(isinstance(v, GainSpec) for v in gains.values()):
        raise PluginError(f"controller {name!r}: GAINS must be a dict of name -> GainSpec")
    for k, spec in gains.items():
        if not (isinstance(k, str) and k.isidentifier()) or not spec.lo <= spec.hi:
            raise PluginError(f"controller {name!r}: gain {k!r}: a name needs letters/digits/'_' and "
                              f"lo <= hi")
    sigs = obj.SIGNALS
    if not isinstance(sigs, tuple) or not all(isinstance(s, Signal) for s in sigs):
        raise PluginError(f"controller {name!r}: SIGNALS must be a tuple of Signal")
    names = [s.name for s in sigs]
    if len(set(names)) != len(names):
        raise PluginError(f"controller {name!r}: a signal is declared twice in {names}")
    for s in sigs:
        if not (s.name in SIGNAL_FIELDS or is_extra_field(s.name)):
            raise PluginError(f"controller {name!r}: signal {s.name!r} clashes with a telemetry field "
                              f"or is not a column name")


class _ControllerRegistry(Registry[type[Controller]]):
    def unknown(self, name: object) -> UnknownNameError:
        e = super().unknown(name)
        return UnknownControllerError(str(e))

    def __getitem__(self, name: str) -> type[Controller]:
        """``CONTROLLERS[name]`` as the dict it replaces (UnknownControllerError, not KeyError)."""
        return self.get(name)


CONTROLLERS = _ControllerRegistry(CONTROLLER_GROUP, "controller", _check_controller)


def controller_names() -> tuple[str, ...]:
    """Registered controller names, stable order (no import): CLI choices, the tuner's list."""
    return CONTROLLERS.names()


def controller_class(name: str) -> type[Controller]:
    """The class registered as ``name``. Raises :class:`UnknownControllerError` listing the names
    (a ConfigError: the target's ``bad_value``), PluginError if the plug-in cannot be loaded."""
    return CONTROLLERS.get(name)


def describe(cls: type[Controller]) -> dict[str, Any]:
    """A controller's declarations as plain data (msgpack/JSON-safe): gains with unit, range,
    tunable and meaning; signals with unit and meaning."""
    return {
        "gains": {k: {"unit": g.unit, "lo": g.lo, "hi": g.hi, "tunable": g.tunable, "doc": g.doc}
                  for k, g in cls.GAINS.items()},
        "signals": {s.name: {"unit": s.unit, "doc": s.doc} for s in cls.SIGNALS},
    }


def catalog(names: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
    """:func:`describe` of every registered controller (a broken plug-in is left out)."""
    out: dict[str, dict[str, Any]] = {}
    for n in controller_names() if names is None else names:
        try:
            out[n] = describe(controller_class(n))
        except PluginError:
            continue
    return out


# --- telemetry layout ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TelemetryLayout:
    """The columns of a telemetry row: BASE_FIELDS + ``signals`` + TAIL_FIELDS (protocol/fields.py).

    ``signals``: the union of the registered controllers' declared signals, in registry order then
    declaration order; ``units``: each signal's unit. :meth:`signal_row` maps a controller's
    ``signal_values()`` onto the signal block (NaN where it has no such signal).
    """

    signals: tuple[str, ...]
    units: dict[str, str] = field(default_factory=dict)

    @property
    def fields(self) -> tuple[str, ...]:
        return BASE_FIELDS + self.signals + TAIL_FIELDS

    @functools.cached_property
    def index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.fields)}

    @property
    def signal_slice(self) -> slice:
        return slice(len(BASE_FIELDS), len(BASE_FIELDS) + len(self.signals))

    @property
    def nan_signals(self) -> tuple[float, ...]:
        return (math.nan,) * len(self.signals)

    def signal_row(self, cls: type[Controller]) -> Callable[[tuple[float, ...]], tuple[float, ...]]:
        """``f(controller.signal_values()) -> the signal block`` for controllers of class ``cls``."""
        unknown = [n for n in cls.signal_names() if n not in self.signals]
        if unknown:
            raise PluginError(f"controller {cls.name!r}: signal {unknown[0]!r} is not in this telemetry "
                              f"layout (a controller registered after the layout was made?)")
        return scatter(cls.signal_names(), self.signals)


def layout_of(classes: Iterable[type[Controller]]) -> TelemetryLayout:
    """The layout for these controller classes, in the order given (see :class:`TelemetryLayout`).
    A signal declared by two controllers with different units is PluginError."""
    sigs: list[str] = []
    units: dict[str, str] = {}
    owner: dict[str, str] = {}
    for cls in classes:
        for s in cls.SIGNALS:
            if s.name in units:
                if units[s.name] != s.unit:
                    raise PluginError(f"signal {s.name!r}: {owner[s.name]} declares unit {units[s.name]!r}, "
                                      f"{cls.name} {s.unit!r}")
                continue
            sigs.append(s.name)
            units[s.name] = s.unit
            owner[s.name] = cls.name
    return TelemetryLayout(tuple(sigs), units)


@functools.lru_cache(maxsize=8)
def _layout(names: tuple[str, ...], skip_broken: bool) -> TelemetryLayout:
    classes = []
    for n in names:
        try:
            classes.append(controller_class(n))
        except PluginError:
            if not skip_broken:
                raise
    return layout_of(classes)


def telemetry_layout(names: Iterable[str] | None = None) -> TelemetryLayout:
    """The telemetry layout of the registered controllers (or of ``names``, in that order). For the
    built-ins its ``fields`` equal protocol.fields.TELEMETRY_FIELDS (tests/test_registry.py).

    Every registered controller is imported here; one that cannot be loaded is left out (choosing it
    reports why), so a broken plug-in does not stop a target that does not use it.
    """
    if names is None:
        return _layout(controller_names(), True)
    return _layout(tuple(names), False)


__all__ = ["CONTROLLERS", "TelemetryLayout", "UnknownControllerError", "catalog", "controller_class",
           "controller_names", "describe", "layout_of", "telemetry_layout"]
