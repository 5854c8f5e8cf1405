"""Registries (drivers/registry.py, target/control/registry.py): every built-in backend and controller
loads through its entry point; unknown names are refused listing the known ones; what derives from
the declarations (CLI choices, tuner gains, wire check, telemetry layout, rig-file sections) does."""

from __future__ import annotations

import json
import math
from importlib import metadata

import pytest
from hsa_rig import protocol as P
from hsa_rig.drivers.config import ConfigError, load_rig, load_toml, resolve_preset, rig_from_dict
from hsa_rig.drivers.hal import HAL
from hsa_rig.drivers.registry import (
    BACKEND_GROUP,
    CONTROLLER_GROUP,
    BackendError,
    PluginError,
    Registry,
    UnknownNameError,
    add_backend_arguments,
    backend_class,
    backend_names,
    backend_option_keys,
    backend_options_from,
    make_backend,
)
from hsa_rig.protocol.fields import SIGNAL_FIELDS, TELEMETRY_FIELDS
from hsa_rig.target.control import CONTROLLERS, make_controller
from hsa_rig.target.control.base import Controller, GainSpec, Measurement, Reference, Signal
from hsa_rig.target.control.registry import (
    UnknownControllerError,
    catalog,
    controller_class,
    controller_names,
    layout_of,
    telemetry_layout,
)

RIG = load_rig("bench")


def _entry_point(group: str, name: str) -> metadata.EntryPoint:
    (ep,) = [e for e in metadata.entry_points(group=group) if e.name == name]
    return ep


# --- test_load_*: each built-in through its entry point ----------------------------------------------


def _check_backend_loads(name: str, module: str, cls_name: str) -> type:
    ep = _entry_point(BACKEND_GROUP, name)
    assert ep.value == f"{module}:{cls_name}" and ep.dist.metadata["Name"] == "hsa-rig"
    cls = backend_class(name)
    assert cls.__module__ == module and cls.__name__ == cls_name and cls.name == name
    return cls


def test_load_sim_backend() -> None:
    cls = _check_backend_loads("sim", "hsa_rig.drivers.sim.backend", "SimBackend")
    hal = make_backend("sim", RIG, {}, seed=3)
    try:
        assert isinstance(hal, cls) and isinstance(hal, HAL)
        assert hal.read(0.0).ok and abs(hal.write(20.0, 0.0) - RIG.valve.u_max) <= RIG.valve.resolution
    finally:
        hal.close()


def test_load_can_backend() -> None:
    """Built from the rig's [can] section with the options on top, on python-can's in-process
    ``virtual`` bus (no network, no other process)."""
    cls = _check_backend_loads("can", "hsa_rig.drivers.can.backend", "CanBackend")
    assert cls.SECTION == "can" and [o.name for o in cls.OPTIONS] == ["interface", "channel"]
    hal = make_backend("can", RIG, {"interface": "virtual", "channel": "registry-test"}, seed=0)
    try:
        assert isinstance(hal, cls) and isinstance(hal, HAL)
        assert (hal.cfg.interface, hal.cfg.channel) == ("virtual", "registry-test")
    finally:
        hal.close()


def _check_controller_loads(name: str, module: str, cls_name: str) -> None:
    ep = _entry_point(CONTROLLER_GROUP, name)
    assert ep.value == f"{module}:{cls_name}" and ep.dist.metadata["Name"] == "hsa-rig"
    cls = controller_class(name)
    assert cls.__module__ == module and cls.__name__ == cls_name and cls.name == name
    assert CONTROLLERS[name] is cls and CONTROLLERS.provider(name) == "hsa-rig"
    c = make_controller(name, RIG, "bench")
    assert isinstance(c, cls) and isinstance(c, Controller)
    c.reset(Measurement(0.0, 0.0, 0.0, RIG.plant.supply_pressure))
    u = c.step(Measurement(0.0, 0.0, 0.0, RIG.plant.supply_pressure), Reference(0.001, 0.0, 0.0, 0.0))
    assert math.isfinite(u) and u > 0  # 1 mm below the reference: open the valve forward
    assert len(c.signal_values()) == len(cls.SIGNALS)


def test_load_pid_controller() -> None:
    _check_controller_loads("pid", "hsa_rig.target.control.pid", "PID")


def test_load_pid_ff_controller() -> None:
    _check_controller_loads("pid_ff", "hsa_rig.target.control.pidff", "PIDFF")


def test_load_smc_controller() -> None:
    _check_controller_loads("smc", "hsa_rig.target.control.smc", "SMC")


def test_load_astsmc_controller() -> None:
    _check_controller_loads("astsmc", "hsa_rig.target.control.astsmc", "ASTSMC")


# --- names and errors ----------------------------------------------------------------------------


def test_names_core_first_sorted() -> None:
    assert backend_names() == ("can", "sim")
    assert controller_names() == ("astsmc", "pid", "pid_ff", "smc") == tuple(CONTROLLERS)


def test_unknown_names_list_the_known_ones() -> None:
    with pytest.raises(UnknownNameError, match=r"unknown backend 'ethercat' \(backends: can, sim\)"):
        make_backend("ethercat", RIG, {}, 0)
    with pytest.raises(UnknownControllerError,
                       match=r"unknown controller 'lqr' \(controllers: astsmc, pid, pid_ff, smc\)"):
        controller_class("lqr")
    assert issubclass(UnknownControllerError, ConfigError) and issubclass(UnknownControllerError, ValueError)


def test_unknown_controller_over_the_wire_is_bad_value() -> None:
    """The protocol passes a well-formed name; the target's factory refuses it and target/comms.py
    answers bad_value (not internal) listing the names. The real communication classes against a
    real-time loop on shared memory (tests/rtharness.py)."""
    from rtharness import Harness

    h = Harness(controller="pid")
    try:
        ok, reply = h.req("controller", name="lqr")
        assert not ok and reply["error"] == "bad_value", reply
        assert "unknown controller 'lqr' (controllers: astsmc, pid, pid_ff, smc)" in reply["message"]
        ok, st = h.req("status")  # the status contract: the active controller's declared gains
        assert ok and st["controller"] in controller_names()
        assert list(st["gains"]) == list(controller_class(st["controller"]).GAINS)
    finally:
        h.close()


def test_pid_ff_over_the_wire() -> None:
    """pid_ff is chosen by name like the built-ins: the target builds it with the rig's gain set and
    reports its declared gains (feedforward included)."""
    from rtharness import Harness

    h = Harness(controller="pid")
    try:
        ok, reply = h.req("controller", name="pid_ff")
        assert ok and reply["controller"] == "pid_ff", reply
        ok, st = h.req("status")
        assert ok and st["controller"] == "pid_ff"
        assert list(st["gains"]) == list(controller_class("pid_ff").GAINS) and st["gains"]["kv"] > 0.0
    finally:
        h.close()


def test_backend_errors_name_the_backend() -> None:
    with pytest.raises(BackendError,
                       match=r"backend 'can': unknown option 'bitrate' \(options: channel, interface\)"):
        make_backend("can", RIG, {"bitrate": 500000}, 0)
    with pytest.raises(BackendError, match=r"backend 'can': .*nosuchinterface"):
        make_backend("can", RIG, {"interface": "nosuchinterface", "channel": "x"}, 0)


def test_a_broken_plugin_stays_out_of_the_layout_until_chosen() -> None:
    saved = CONTROLLERS._eps
    try:
        eps = dict(CONTROLLERS._entry_points())
        eps["zz_broken"] = [metadata.EntryPoint("zz_broken", "hsa_rig_no_such_module:X", CONTROLLER_GROUP)]
        CONTROLLERS._eps = eps
        assert controller_names()[-1] == "zz_broken"
        assert telemetry_layout().fields == TELEMETRY_FIELDS
        with pytest.raises(PluginError, match="zz_broken"):
            make_controller("zz_broken", RIG, {})
    finally:
        CONTROLLERS._eps = saved


def test_the_real_time_process_builds_its_backend_through_the_registry() -> None:
    """target/backends.py (what target/rtproc.py calls) takes the daemon's option keys."""
    from hsa_rig.target.backends import make_backend as rt_make_backend

    hal = rt_make_backend("can", RIG, {"can_interface": "virtual", "can_channel": "rt", "other_x": None}, 0)
    try:
        assert (hal.cfg.interface, hal.cfg.channel) == ("virtual", "rt")
    finally:
        hal.close()
    with pytest.raises(BackendError, match=r"--backend ethercat: unknown backend .*\(backends: can, sim\)"):
        rt_make_backend("ethercat", RIG, {}, 0)


def test_broken_plugin_is_plugin_error() -> None:
    reg: Registry = Registry("hsa_rig.test_nothing", "backend")
    reg._eps = {"broken": [metadata.EntryPoint("broken", "hsa_rig_no_such_module:X", "hsa_rig.test_nothing")]}
    assert reg.names() == ("broken",)  # listed without importing
    with pytest.raises(PluginError, match=r"'broken' \(hsa_rig_no_such_module:X.*ModuleNotFoundError"):
        reg.get("broken")


def test_a_controller_must_declare_what_it_is() -> None:
    class NotAController:
        name = "nac"

    class Misnamed(Controller):
        name = "other"
        GAINS: dict = {}

        def reset(self, m): ...

        def step(self, m, r):
            return 0.0

    class Clash(Misnamed):
        name = "clash"
        SIGNALS = (Signal("u", "V"),)  # a base telemetry column

    for name, cls, why in (("nac", NotAController, "not a target.control.base.Controller"),
                           ("misnamed", Misnamed, "name = 'other'"), ("clash", Clash, "signal 'u' clashes")):
        with pytest.raises(PluginError, match=why):
            CONTROLLERS.add(name, cls)
    assert "clash" not in CONTROLLERS


# --- what derives from the declarations ----------------------------------------------------------


def test_layout_of_the_builtins_is_the_wire_contract() -> None:
    lay = telemetry_layout()
    assert lay.fields == TELEMETRY_FIELDS and lay.signals == SIGNAL_FIELDS
    assert lay.units == {"x1_hat": "m", "x2_hat": "m/s", "x3_hat": "m/s^2", "x4_hat": "m/s^3", "s": "m/s^2",
                         "alpha": "m^0.5/s^2"}
    assert TELEMETRY_FIELDS[lay.signal_slice] == SIGNAL_FIELDS
    assert lay.index == P.FIELD_INDEX


def test_layout_signal_row_places_each_value_by_name() -> None:
    lay = telemetry_layout()
    for name in CONTROLLERS:
        c = make_controller(name, RIG, "bench")
        c.reset(Measurement(0.0, 0.0, 0.0, RIG.plant.supply_pressure))
        m = Measurement(0.0, 1e-5, 0.0, RIG.plant.supply_pressure)
        c.applied(c.step(m, Reference(0.001, 0.1, 0.0, 0.0)))
        block = lay.signal_row(type(c))(c.signal_values())
        vals = dict(zip(c.signal_names(), c.signal_values(), strict=True))
        assert len(block) == len(lay.signals)
        for n, v in zip(lay.signals, block, strict=True):
            assert v == vals[n] if n in vals else math.isnan(v), (name, n)


def test_layout_adds_a_new_signal_after_the_contract_and_refuses_a_unit_clash() -> None:
    ast, pid = controller_class("astsmc"), controller_class("pid")

    class WithRate(pid):
        name = "with_rate"
        SIGNALS = (Signal("e_dot", "m/s"), Signal("s", "m/s^2"))

    lay = layout_of([ast, pid, WithRate])
    assert lay.fields == TELEMETRY_FIELDS[:15] + ("e_dot",) + TELEMETRY_FIELDS[15:]
    row = lay.signal_row(WithRate)((0.5, 2.0))
    assert row[lay.signals.index("e_dot")] == 0.5 and row[lay.signals.index("s")] == 2.0
    assert sum(math.isnan(x) for x in row) == 5

    class OtherUnit(pid):
        name = "other_unit"
        SIGNALS = (Signal("s", "m/s"),)

    with pytest.raises(PluginError, match=r"signal 's': astsmc declares unit 'm/s\^2', other_unit 'm/s'"):
        layout_of([ast, OtherUnit])


def test_tunable_gains_are_the_tuners_historical_lists() -> None:
    """The seeded search draws one number per tunable gain in this order: the same lists, in the same
    order, as host/tune.py's former TUNABLE table (configs/gains/bench.toml was made with it)."""
    assert {n: controller_class(n).tunable_gains() for n in CONTROLLERS} == {
        "pid": ("kp", "ki", "kd"),
        "pid_ff": ("kp", "ki", "kd", "kv", "ka"),
        "smc": ("k1", "k2", "k3", "phi", "w0"),
        "astsmc": ("k1", "k2", "w0", "alpha0", "epsilon", "omega1", "mu", "phi"),
    }


def test_cli_choices_follow_the_registry() -> None:
    from hsa_rig.host.cli import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if a.dest == "command").choices
    for cmd, dest in (("controller", "name"), ("run", "controller"), ("sim", "controller"),
                      ("tune", "controller")):
        (act,) = [a for a in sub[cmd]._actions if a.dest == dest]
        assert tuple(act.choices) == controller_names(), cmd


def test_backend_options_for_a_parser_and_a_config_table() -> None:
    import argparse

    ap = argparse.ArgumentParser()
    add_backend_arguments(ap)
    ns = ap.parse_args(["--can-interface", "virtual", "--can-channel", "vcan9"])
    assert backend_options_from(ns, "can") == {"interface": "virtual", "channel": "vcan9"}
    assert backend_options_from(ns, "sim") == {}
    assert backend_option_keys() == {"can_interface": ("can", "interface"), "can_channel": ("can", "channel")}


def test_rig_files_take_the_sections_of_registered_backends() -> None:
    raw = load_toml(resolve_preset("rig", "bench"))
    rig = rig_from_dict({**raw, "can": {"interface": "virtual", "channel": "c"}}, "x.toml")
    assert rig.extra["can"] == {"interface": "virtual", "channel": "c"}
    with pytest.raises(ConfigError, match=r"\[pump\]: unknown section .*backends' own: can\)"):
        rig_from_dict({**raw, "pump": {}}, "x.toml")


def test_catalog_declares_units_ranges_and_signals() -> None:
    cat = catalog()
    assert list(cat) == list(controller_names())
    json.dumps(cat, allow_nan=False)  # plain data for the config reply
    assert cat["pid"]["gains"]["kp"] == {"unit": "V/m", "lo": 0.0, "hi": 1e4, "tunable": True,
                                         "doc": controller_class("pid").GAINS["kp"].doc}
    assert cat["pid"]["signals"] == {} and list(cat["astsmc"]["signals"]) == list(SIGNAL_FIELDS)
    assert all(isinstance(g, GainSpec) for g in controller_class("smc").GAINS.values())
