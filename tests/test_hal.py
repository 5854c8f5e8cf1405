"""drivers/hal.py's shared rules (clocks, HALBase lifecycle) and drivers/testing.py's FaultyHAL,
each fault it injects seen through the real Cycle and Safety on the sim backend."""

from __future__ import annotations

import math

import cycles  # tests/cycles.py
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.hal import HALError, MonotonicClock, State, VirtualClock
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.testing import FaultyHAL
from hsa_rig.target.commands import Estop
from hsa_rig.target.control import make_controller
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.safety import Safety

RIG = load_rig("bench")


def test_clocks() -> None:
    m = MonotonicClock()
    a = m.now()
    assert m.now() >= a
    v = VirtualClock(2.0)
    assert v.now() == 2.0 and v.advance(0.5) == 2.5 and v.now() == 2.5
    v.set(3.0)
    assert v.now() == 3.0
    for bad in (-1e-3, math.nan, math.inf):
        with pytest.raises(ValueError, match="advance"):
            v.advance(bad)
    with pytest.raises(ValueError, match="before now"):
        v.set(2.9)
    with pytest.raises(ValueError, match="finite"):
        VirtualClock(math.nan)
    assert v.now() == 3.0  # refusals changed nothing


def _armed(hal) -> Cycle:
    c = Cycle(hal, make_controller("pid", RIG, "bench", RIG.dt), Safety(RIG), RIG.dt)
    c.step()
    cycles.arm(c)
    c.step()
    assert c.mode == Mode.ARMED
    return c


def test_lifecycle_hooks_reach_the_backend_in_order() -> None:
    f = FaultyHAL(SimBackend(RIG))
    f.configure(VirtualClock())
    f.activate()
    f.activate()  # idempotent: the hook runs once
    f.deactivate()
    f.deactivate()  # not active: nulls again, no second deactivate hook
    f.close()
    f.close()
    assert f.calls == ["configure", "activate", "null", "deactivate", "null", "null", "close"]
    assert f.inner.state is State.CLOSED


def test_refused_activate_stays_inactive() -> None:
    f = FaultyHAL(SimBackend(RIG))
    f.write(3.0, 0.0)
    f.fail_activate("drive did not enable")
    with pytest.raises(HALError, match="drive did not enable"):
        f.activate()
    assert f.state is State.INACTIVE and f.inner.state is State.INACTIVE and f.u == 0.0 and f.nulled
    f.fail_activate(None)
    f.activate()
    assert f.state is State.ACTIVE and f.inner.state is State.ACTIVE


def test_nonfinite_reading_is_not_ok_and_trips_at_stale_max() -> None:
    f = FaultyHAL(SimBackend(RIG))
    c = _armed(f)
    f.nonfinite_readings(int(RIG.loop.stale_max))
    for _ in range(int(RIG.loop.stale_max) - 1):
        c.step()
        assert not c._last.ok and c._last.fault == "a reading is not finite"
        assert c.mode == Mode.ARMED
    c.step()
    assert c.mode == Mode.FAULT and c.fault in ("stale_sensor", "nonfinite_sensor") and f.u == 0.0
    assert f.stats.bad_reads == int(RIG.loop.stale_max)


def test_read_and_write_errors_fault_an_armed_cycle() -> None:
    for inject in ("read", "write"):
        f = FaultyHAL(SimBackend(RIG))
        c = _armed(f)
        (f.fail_reads if inject == "read" else f.fail_writes)(1, f"injected {inject} error")
        c.step()
        assert c.mode == Mode.FAULT and c.fault == "hal_error"
        assert c.fault_detail == f"injected {inject} error"
        assert f.u == 0.0


def test_failed_null_is_counted_never_raised() -> None:
    f = FaultyHAL(SimBackend(RIG))
    c = _armed(f)
    f.write(4.0, c.t)
    f.fail_null("null frame not sent")
    cycles.must(c, Estop())  # the trip latches although the null failed
    assert c.mode == Mode.FAULT and not f.nulled
    assert f.stats.extra["null_failed"] == 1 and f.stats.extra["last_error"] == "null frame not sent"
    f.fail_null(None)
    f.null()
    assert f.nulled and f.u == 0.0


def test_lost_reading_before_any_good_one_is_nan() -> None:
    f = FaultyHAL(SimBackend(RIG))
    f.bad_readings(2, "injected: node silent")
    r = f.read(0.0)
    assert not r.ok and r.fault == "injected: node silent" and math.isnan(r.position)
    r = f.read(RIG.dt)
    assert not r.ok and math.isnan(r.p_load)  # the second of the two
    r = f.read(2 * RIG.dt)
    assert r.ok and f.dropped == 2 and f.stats.bad_reads == 2


def test_stuck_values_stay_ok() -> None:
    f = FaultyHAL(SimBackend(RIG))
    f.write(3.0, 0.0)
    f.stick()
    first = f.read(0.0)
    for k in range(1, 50):
        f.advance(RIG.dt)
        r = f.read(k * RIG.dt)
        assert r.ok and (r.position, r.p_load, r.p_supply) == (first.position, first.p_load, first.p_supply)
    assert f.inner.plant.y > first.position + 1e-4  # the piston moved meanwhile
    f.unstick()
    assert f.read(1.0).position == pytest.approx(f.inner.plant.y, abs=1e-5)


def test_bad_arguments_refused() -> None:
    with pytest.raises(ValueError, match="drop_every"):
        FaultyHAL(SimBackend(RIG), drop_every=1)
    with pytest.raises(TypeError, match="now"):
        SimBackend(RIG).configure(lambda: 0.0)
