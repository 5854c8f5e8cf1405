"""One HAL conformance class (python-can's test/back2back_test.py pattern): :class:`HALConformance`
states what every backend must do, and one subclass per backend says only how to build it, how to
see the voltage its D/A applies, and how to make its next reading bad.

* ``sim``: drivers/sim/backend.py, the D/A read off the backend (``u``).
* ``can``: drivers/can/backend.py on a real python-can ``virtual`` bus with the real emulator's
  I/O nodes in-process on a VirtualClock (tests/canvirtual.py); the D/A voltage is what the
  emulator's D/A node applies from the frames it received.
* ``faulty``: drivers/testing.py's fault-injecting wrapper around the sim backend, which tests
  use in place of ad-hoc stubs: it must behave as a backend when nothing is injected.

What every backend shows: valve to null on a fault trip (through the real Cycle), clamp to the D/A
range, a non-finite command gives 0 V, a bad reading is marked not ok and counted, a closed backend
raises HALError (null, deactivate and close do not), and the lifecycle order configure -> activate
-> deactivate -> close with its refusals.
"""

from __future__ import annotations

import math

import cycles  # tests/cycles.py
import pytest
from canvirtual import VirtualCanRig  # tests/canvirtual.py
from hsa_rig.drivers.can.emulator import Faults
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.hal import HAL, HALBase, HALError, MonotonicClock, State, VirtualClock
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.testing import FaultyHAL
from hsa_rig.target.commands import Estop
from hsa_rig.target.control.base import Controller, GainSpec, Measurement, Reference
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.safety import Safety

RIG = load_rig("bench")
U = 2.0  # V, the command of the test controller


class _Constant(Controller):
    """Commands ``u`` volts whatever it measures: a non-zero valve to watch go to null."""

    name = "constant_test"
    GAINS = {"u": GainSpec(-10.0, 10.0, "V")}

    def reset(self, m: Measurement) -> None:
        pass

    def step(self, m: Measurement, r: Reference) -> float:
        return self.gains["u"]


class HALConformance:
    """Subclasses implement :meth:`make` (-> backend), :meth:`applied` (the D/A output now, V),
    :meth:`make_bad` (the next reading is bad) and may extend :meth:`teardown`."""

    lsb = RIG.valve.resolution  # the LSB a write is quantised to (V)
    tol = RIG.valve.resolution  # how far the applied voltage may be from the one written (V)

    def make(self) -> HAL:
        raise NotImplementedError

    def applied(self, hal: HAL) -> float:
        raise NotImplementedError

    def make_bad(self, hal: HAL) -> None:
        raise NotImplementedError

    def teardown(self, hal: HAL) -> None:
        hal.close()

    @pytest.fixture
    def hal(self):
        h = self.make()
        yield h
        self.teardown(h)

    def test_is_a_hal_on_a_monotonic_clock(self, hal) -> None:
        assert isinstance(hal, HAL) and isinstance(hal, HALBase)
        assert hal.state is State.INACTIVE
        fresh = self.make()  # an unconfigured backend times itself with the machine's clock
        try:
            assert isinstance(fresh.clock, MonotonicClock)
        finally:
            self.teardown(fresh)

    def test_null_on_trip(self, hal) -> None:
        cyc = Cycle(hal, _Constant({"u": U}, RIG.dt, RIG.valve.u_max), Safety(RIG), RIG.dt)
        cyc.step()
        cycles.arm(cyc)
        for _ in range(3):
            cyc.step()
        assert cyc.mode == Mode.ARMED
        assert self.applied(hal) == pytest.approx(U, abs=self.lsb + self.tol)
        cycles.must(cyc, Estop("conformance"))
        assert self.applied(hal) == 0.0  # in the trip itself, not at the next cycle
        cyc.step()
        assert cyc.mode == Mode.FAULT and self.applied(hal) == 0.0

    def test_clamp(self, hal) -> None:
        hal.read(0.0)
        u_max = hal.valve.hi
        for big in (2 * u_max, 1e9, 1e300):
            w = hal.write(big, 0.0)
            assert u_max - self.lsb <= w <= u_max and self.applied(hal) == pytest.approx(w, abs=self.tol)
        w = hal.write(-1e9, 0.0)
        assert -u_max <= w <= -u_max + self.lsb and self.applied(hal) == pytest.approx(w, abs=self.tol)
        w = hal.write(1.2345, 0.0)
        assert abs(w - 1.2345) <= self.lsb / 2 + 1e-12 and self.applied(hal) == pytest.approx(w, abs=self.tol)
        assert hal.stats.clamped_writes == 4 and hal.stats.writes == 5

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_nonfinite_command_gives_0V(self, hal, bad: float) -> None:
        hal.read(0.0)
        hal.write(3.0, 0.0)
        assert self.applied(hal) == pytest.approx(3.0, abs=self.lsb + self.tol)
        assert hal.write(bad, 0.0) == 0.0
        assert self.applied(hal) == 0.0
        assert hal.stats.nonfinite_writes == 1 and hal.stats.clamped_writes == 0

    def test_bad_reading_is_marked_not_ok(self, hal) -> None:
        good = hal.read(0.0)
        assert good.ok and good.fault is None and good.finite()
        self.make_bad(hal)
        bad = hal.read(RIG.dt)
        assert not bad.ok and bad.fault
        assert hal.stats.bad_reads == 1 and hal.stats.reads == 2

    def test_closed_backend_raises(self, hal) -> None:
        hal.read(0.0)
        hal.activate()
        hal.write(3.0, 0.0)
        hal.close()
        assert hal.state is State.CLOSED and self.applied(hal) == 0.0  # close nulls first
        for call in (lambda: hal.read(0.0), lambda: hal.write(1.0, 0.0), lambda: hal.advance(RIG.dt),
                     hal.activate, lambda: hal.configure(VirtualClock())):
            with pytest.raises(HALError, match="closed"):
                call()
        hal.null()  # never raise: what a fault trip calls
        hal.deactivate()
        hal.close()  # idempotent
        assert hal.state is State.CLOSED

    def test_lifecycle_order(self, hal) -> None:
        clock = VirtualClock(5.0)
        hal.configure(clock)
        assert hal.clock is clock and hal.state is State.INACTIVE
        with pytest.raises(TypeError, match="now"):
            hal.configure(object())
        assert hal.clock is clock  # a refused configure changes nothing
        hal.read(0.0)
        hal.activate()
        hal.activate()  # idempotent
        assert hal.state is State.ACTIVE
        hal.write(1.0, 0.0)
        assert self.applied(hal) == pytest.approx(1.0, abs=self.lsb + self.tol)
        with pytest.raises(HALError, match="deactivate first"):
            hal.configure(VirtualClock())
        assert hal.clock is clock
        hal.deactivate()
        assert hal.state is State.INACTIVE and self.applied(hal) == 0.0  # deactivate nulls
        hal.deactivate()  # idempotent
        hal.configure(VirtualClock(9.0))  # inactive again: a new clock is allowed
        hal.activate()
        hal.write(-1.0, 0.0)
        hal.close()
        assert hal.state is State.CLOSED and self.applied(hal) == 0.0


class TestSim(HALConformance):
    def make(self) -> SimBackend:
        return SimBackend(RIG, seed=0)

    def applied(self, hal: SimBackend) -> float:
        return hal.u

    def make_bad(self, hal: SimBackend) -> None:
        hal.plant.y = 1.5 * hal.position.hi  # beyond the position sensor's range: saturated sample


class TestCan(HALConformance):
    lsb = 1e-3  # the command frame carries 1 mV; the D/A node then quantises to its own LSB (tol)

    def make(self):
        vr = VirtualCanRig(RIG)  # the backend on the rig's VirtualClock: no real-time deadline
        be = vr.backend
        be.virtual_rig = vr
        return be

    def applied(self, hal) -> float:
        return hal.virtual_rig.applied

    def make_bad(self, hal) -> None:
        hal.virtual_rig.emulator.faults = Faults(drop_rate=1.0)  # the A/D nodes' frames are lost

    def teardown(self, hal) -> None:
        hal.virtual_rig.close()

    def test_is_a_hal_on_a_monotonic_clock(self, hal) -> None:
        # VirtualCanRig configures a VirtualClock; the CAN backend's own default is the real clock
        from hsa_rig.drivers.can.backend import CanBackend

        assert isinstance(hal, HAL) and isinstance(hal, HALBase) and hal.state is State.INACTIVE
        be = CanBackend(RIG, {"interface": "virtual", "channel": "conformance-default"})
        try:
            assert isinstance(be.clock, MonotonicClock)
        finally:
            be.close()


class TestFaulty(HALConformance):
    def make(self) -> FaultyHAL:
        return FaultyHAL(SimBackend(RIG, seed=0))

    def applied(self, hal: FaultyHAL) -> float:
        return hal.u

    def make_bad(self, hal: FaultyHAL) -> None:
        hal.bad_readings(1)
