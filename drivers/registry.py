"""Plug-in registries: backends and controllers found by name through entry points, loaded lazily.

As python-can finds its interfaces (``can.interface`` entry points), every backend and every
controller, the built-in ones included, is an entry point of a distribution: group
``hsa_rig.backends`` (``name = "module:Class"``, a :class:`BackendDecl`) and group
``hsa_rig.controllers`` (a ``target.control.base.Controller`` subclass; its registry is
``target.control.registry``). pyproject.toml declares the built-ins; a separate package adds one by
declaring an entry point in its own metadata, and nothing in hsa-rig changes.

Listing the names reads only the installed metadata; a class is imported the first time its name is
asked for, so a broken or slow plug-in costs nothing until it is chosen. An unknown name is
:class:`UnknownNameError` (a ``ConfigError``, so a ``ValueError``) listing the known names; a plug-in
that fails to import or does not declare what its group needs is :class:`PluginError`.

Backends (:class:`BackendDecl`): a backend class carries its name, the rig-config section it owns
(``[can]`` for ``can``: ``RigConfig.extra[section]``, validated by the backend itself), and its
command-line options (:class:`BackendOption`, e.g. ``--can-interface``), and builds itself with
``from_config(rig, section, options, seed)``. :func:`make_backend` is the one way to build one.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import TYPE_CHECKING, Any, ClassVar, Generic, Protocol, TypeVar, runtime_checkable

from hsa_rig.drivers.config import ConfigError

if TYPE_CHECKING:
    from hsa_rig.drivers.config import RigConfig
    from hsa_rig.drivers.hal import HAL

BACKEND_GROUP = "hsa_rig.backends"
CONTROLLER_GROUP = "hsa_rig.controllers"
CORE_DISTRIBUTION = "hsa-rig"  # the built-ins' distribution: its entries come first in every listing

# a registered name: it becomes a CLI choice, a wire value, an option prefix and a TOML table name
NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


class UnknownNameError(ConfigError):
    """A backend or controller name no installed distribution registers. Nothing was changed.

    A ``ConfigError`` (hence a ``ValueError``): the target answers it with ``bad_value``.
    """


class PluginError(RuntimeError):
    """A registered entry point cannot be used: it fails to import, or it is not what its group
    needs (no ``from_config``, a name that differs from the entry point's, ...)."""


class BackendError(RuntimeError):
    """A backend refused to build (bad config section or option, no such interface, bus error)."""


T = TypeVar("T")


class Registry(Generic[T]):
    """Names -> objects of one entry-point group, imported on first use and then kept.

    Order of :meth:`names`: the core distribution's entries (sorted), then every other
    distribution's (sorted); a listing the user sees, and the telemetry layout, are stable whatever
    is installed. ``check(name, obj)`` raises PluginError if a loaded object does not fit the group.
    ``extra`` adds entries by hand (tests), taking precedence over entry points of the same name.
    """

    def __init__(self, group: str, kind: str, check: Callable[[str, Any], None] | None = None) -> None:
        self.group = group
        self.kind = kind  # "backend" / "controller", for messages
        self._check = check
        self._loaded: dict[str, T] = {}
        self._extra: dict[str, T] = {}
        self._eps: dict[str, list[metadata.EntryPoint]] | None = None

    # --- discovery -------------------------------------------------------------------------------

    def _entry_points(self) -> dict[str, list[metadata.EntryPoint]]:
        if self._eps is None:
            found: dict[str, list[metadata.EntryPoint]] = {}
            for ep in metadata.entry_points(group=self.group):
                same = found.setdefault(ep.name, [])
                if all(e.value != ep.value for e in same):  # one dist seen twice on sys.path: once
                    same.append(ep)
            self._eps = found
        return self._eps

    def refresh(self) -> None:
        """Forget what was discovered (not what was loaded): re-read the installed metadata."""
        self._eps = None

    @staticmethod
    def _dist(ep: metadata.EntryPoint) -> str:
        dist = getattr(ep, "dist", None)
        return dist.metadata["Name"] if dist is not None else ""

    def provider(self, name: str) -> str:
        """The distribution that registers ``name`` ('' for one added by hand)."""
        eps = self._entry_points().get(name)
        return self._dist(eps[0]) if eps and name not in self._extra else ""

    def names(self) -> tuple[str, ...]:
        eps = self._entry_points()
        core = sorted(n for n, e in eps.items() if self._dist(e[0]) == CORE_DISTRIBUTION)
        rest = sorted(n for n in set(eps) | set(self._extra) if n not in core)
        return tuple(core + rest)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and (name in self._extra or name in self._entry_points())

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

    # --- lookup ----------------------------------------------------------------------------------

    def unknown(self, name: object) -> UnknownNameError:
        known = ", ".join(self.names()) or (
            f"none: no installed distribution declares entry points in group {self.group!r} "
            f"(an install older than its entry points: reinstall hsa-rig)")
        return UnknownNameError(f"unknown {self.kind} {name!r} ({self.kind}s: {known})")

    def get(self, name: str) -> T:
        """The object registered as ``name``, imported now if it was not yet."""
        if name in self._extra:
            return self._extra[name]
        if name in self._loaded:
            return self._loaded[name]
        eps = self._entry_points().get(name) if isinstance(name, str) else None
        if not eps:
            raise self.unknown(name)
        if len(eps) > 1:
            who = "; ".join(f"{e.value} ({self._dist(e) or '?'})" for e in eps)
            raise PluginError(f"{self.kind} {name!r} is registered more than once: {who}")
        ep = eps[0]
        try:
            obj = ep.load()
        except Exception as exc:  # any failure of a plug-in's import: name the entry point and why
            raise PluginError(f"{self.kind} {name!r} ({ep.value}, from {self._dist(ep) or '?'}) "
                              f"cannot be loaded: {type(exc).__name__}: {exc}") from exc
        if not NAME.match(name):
            raise PluginError(f"{self.kind} {name!r} ({ep.value}): a name must match {NAME.pattern}")
        if self._check is not None:
            self._check(name, obj)
        self._loaded[name] = obj
        return obj

    def load_all(self) -> dict[str, T]:
        return {n: self.get(n) for n in self.names()}

    def add(self, name: str, obj: T) -> None:
        """Register ``obj`` by hand (tests); checked as an entry point's object would be."""
        if not NAME.match(name):
            raise PluginError(f"{self.kind} {name!r}: a name must match {NAME.pattern}")
        if self._check is not None:
            self._check(name, obj)
        self._extra[name] = obj

    def remove(self, name: str) -> None:
        self._extra.pop(name, None)


# --- backends ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BackendOption:
    """One command-line option of a backend: ``--<backend>-<name>`` (dashes for underscores), the
    daemon's config-file key ``<backend>_<name>``, and ``options[name]`` in ``from_config``."""

    name: str
    help: str
    type: Callable[[str], Any] = str
    metavar: str | None = None

    def flag(self, backend: str) -> str:
        return f"--{backend}-{self.name}".replace("_", "-")

    def dest(self, backend: str) -> str:
        return f"{backend}_{self.name}"


@runtime_checkable
class BackendDecl(Protocol):
    """What a backend class declares (besides implementing ``drivers.hal.HAL``).

    ``name``: the registered name; ``SECTION``: the rig-config section it owns, or None;
    ``OPTIONS``: its command-line options. ``from_config`` gets the rig, its section (a dict, empty
    if the rig file has none), the options given (only those set, by ``BackendOption.name``) and the
    seed, and returns the ready backend or raises (ConfigError for a bad section or option).
    """

    name: ClassVar[str]
    SECTION: ClassVar[str | None]
    OPTIONS: ClassVar[tuple[BackendOption, ...]]

    @classmethod
    def from_config(cls, rig: RigConfig, section: Mapping[str, Any], options: Mapping[str, Any],
                    seed: int) -> HAL: ...


def _check_backend(name: str, obj: Any) -> None:
    missing = [a for a in ("name", "SECTION", "OPTIONS", "from_config") if not hasattr(obj, a)]
    if missing:
        raise PluginError(f"backend {name!r} ({getattr(obj, '__qualname__', obj)!r}) does not declare "
                          f"{', '.join(missing)} (see drivers.registry.BackendDecl)")
    if obj.name != name:
        raise PluginError(f"backend {name!r}: its class says name = {obj.name!r}; they must agree")
    for opt in obj.OPTIONS:
        if not isinstance(opt, BackendOption) or not re.match(r"^[a-z][a-z0-9_]*$", opt.name):
            raise PluginError(f"backend {name!r}: OPTIONS must be BackendOption with snake_case names, "
                              f"got {opt!r}")


BACKENDS: Registry[type[BackendDecl]] = Registry(BACKEND_GROUP, "backend", _check_backend)


def backend_names() -> tuple[str, ...]:
    """Registered backend names (no import): for ``--backend`` choices and the ``config`` reply."""
    return BACKENDS.names()


def backend_class(name: str) -> type[BackendDecl]:
    """The class of backend ``name``; UnknownNameError listing the names, PluginError if broken."""
    return BACKENDS.get(name)


def backend_sections() -> tuple[str, ...]:
    """Rig-config sections owned by backends. By convention a backend's section is its name (so this
    needs no import); a backend whose SECTION differs is checked against it when built."""
    return backend_names()


def make_backend(name: str, rig: RigConfig, options: Mapping[str, Any] | None = None,
                 seed: int = 0) -> HAL:
    """Build backend ``name`` for ``rig`` from its section (``rig.extra[SECTION]``), its options
    (``BackendOption.name`` -> value; None values are left out) and ``seed``.

    Raises UnknownNameError (names the known backends), PluginError (broken plug-in) or BackendError
    (the backend refused: its message says ``backend '<name>': <why>``). Nothing is left open.
    """
    cls = backend_class(name)
    known = {o.name for o in cls.OPTIONS}
    given = {k: v for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(given) - known)
    if unknown:
        raise BackendError(f"backend {name!r}: unknown option {unknown[0]!r} "
                           f"(options: {', '.join(sorted(known)) or 'none'})")
    section = dict(rig.extra.get(cls.SECTION, {})) if cls.SECTION else {}
    try:
        return cls.from_config(rig, section, given, int(seed))
    except (UnknownNameError, PluginError, BackendError):
        raise
    except Exception as exc:  # a bad [section], no such interface, bus error: say which backend
        raise BackendError(f"backend {name!r}: {type(exc).__name__}: {exc}") from exc


def _loadable(names: Iterable[str] | None) -> list[tuple[str, type]]:
    """(name, class) of the backends ``names`` (default: all) that import; a broken plug-in is left
    out (choosing it reports why)."""
    out = []
    for name in backend_names() if names is None else names:
        try:
            out.append((name, backend_class(name)))
        except PluginError:
            continue
    return out


def add_backend_arguments(parser: argparse.ArgumentParser, names: Iterable[str] | None = None) -> None:
    """Add every registered backend's options (``--can-interface`` ...) to ``parser``, default None.

    A plug-in that fails to import is left out here (choosing it reports why).
    """
    for name, cls in _loadable(names):
        for opt in cls.OPTIONS:
            parser.add_argument(opt.flag(name), dest=opt.dest(name), type=opt.type, metavar=opt.metavar,
                                default=None, help=f"{opt.help} (--backend {name})")


def backend_option_keys(names: Iterable[str] | None = None) -> dict[str, tuple[str, str]]:
    """Config-file / argparse dest keys of every backend option: ``{"can_interface": ("can",
    "interface"), ...}`` (for the daemon's ``--config`` [target] table)."""
    out: dict[str, tuple[str, str]] = {}
    for name, cls in _loadable(names):
        for opt in cls.OPTIONS:
            out[opt.dest(name)] = (name, opt.name)
    return out


def backend_options_from(values: Mapping[str, Any] | argparse.Namespace, name: str) -> dict[str, Any]:
    """The options of backend ``name`` out of parsed arguments or a merged config map (dest keys
    ``<name>_<option>``), None values left out: the ``options`` argument of :func:`make_backend`."""
    src = vars(values) if isinstance(values, argparse.Namespace) else values
    cls = backend_class(name)
    return {o.name: src[o.dest(name)] for o in cls.OPTIONS if src.get(o.dest(name)) is not None}


__all__ = ["BACKENDS", "BACKEND_GROUP", "CONTROLLER_GROUP", "BackendDecl", "BackendError", "BackendOption",
           "PluginError", "Registry", "UnknownNameError", "add_backend_arguments", "backend_class",
           "backend_names", "backend_option_keys", "backend_options_from", "backend_sections",
           "make_backend"]
