"""The sim HAL backend (drivers/sim/backend.py): D/A rule, sensors, plant stepping, truth, counters."""

from __future__ import annotations

import dataclasses
import math

import cycles
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.hal import HAL, HALError, Reading
from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.sim.plant import Plant
from hsa_rig.protocol.fields import FIELD_INDEX
from hsa_rig.target.control.base import Controller, GainSpec, Measurement, Reference
from hsa_rig.target.cycle import Cycle, Mode
from hsa_rig.target.safety import Safety

BENCH = load_rig("bench")
DT = BENCH.dt


def test_implements_hal_with_channel_specs():
    b = SimBackend(BENCH)
    assert isinstance(b, HAL)
    assert (b.valve.lo, b.valve.hi, b.valve.resolution) == (-10.0, 10.0, BENCH.valve.resolution)
    s = BENCH.sensors
    assert (b.position.lo, b.position.hi, b.position.unit) == (-s.position_range, s.position_range, "m")
    assert (b.p_load.lo, b.p_load.hi, b.p_load.unit) == (-s.pressure_range, s.pressure_range, "Pa")
    assert (b.p_supply.lo, b.p_supply.hi) == (0.0, s.pressure_range)
    assert isinstance(b.plant, Plant)


def test_write_clamps_quantises_and_counts():
    b = SimBackend(BENCH)
    res = BENCH.valve.resolution
    assert b.write(25.0, 0.0) == pytest.approx(10.0, abs=res)
    assert b.write(25.0, 0.0) <= 10.0
    assert b.write(-1e9, 0.0) >= -10.0
    assert b.stats.clamped_writes == 3
    w = b.write(1.00001, 0.0)
    assert abs(w - 1.00001) <= res / 2 + 1e-15
    assert abs(w / res - round(w / res)) < 1e-9
    assert b.stats.clamped_writes == 3  # in range: quantised, not counted as clamped
    assert b.stats.writes == 4


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_command_writes_null(bad):
    b = SimBackend(BENCH)
    b.write(2.0, 0.0)
    assert b.write(bad, 0.0) == 0.0
    assert b.u == 0.0
    assert b.stats.nonfinite_writes == 1
    b.advance(DT)
    assert b.plant.u_cmd == 0.0


def test_advance_steps_plant_with_held_command():
    # the bench rig's valve.command_delay d: the last command holds for d, the new one for dt - d
    d = BENCH.valve.command_delay
    assert 0.0 < d < DT
    b = SimBackend(BENCH, seed=0, y0=0.02)
    ref = Plant(BENCH, seed=0)
    ref.reset(0.02)
    u_prev = 0.0
    for k in range(200):
        u = b.write(0.3 * math.sin(k * 0.05), k * DT)
        b.advance(DT)
        ref.step(u_prev, d)
        ref.step(u, DT - d)
        u_prev = u
    assert (b.plant.y, b.plant.v, b.plant.p_L) == (ref.y, ref.v, ref.p_L)
    y, v, a, d = b.truth()
    assert (y, v) == (ref.y, ref.v)
    assert all(isinstance(x, float) and math.isfinite(x) for x in (y, v, a, d))


def test_read_goes_through_sensors_and_is_seeded():
    a, b, c = SimBackend(BENCH, seed=7), SimBackend(BENCH, seed=7), SimBackend(BENCH, seed=8)
    ra = [a.read(k * DT) for k in range(50)]
    rb = [b.read(k * DT) for k in range(50)]
    rc = [c.read(k * DT) for k in range(50)]
    assert ra == rb != rc
    r = ra[0]
    assert isinstance(r, Reading) and r.ok and r.t == 0.0
    assert abs(r.position - 0.0) < 5 * BENCH.sensors.position_noise + BENCH.sensors.position_resolution
    assert abs(r.p_supply - BENCH.plant.supply_pressure) < 5 * BENCH.sensors.pressure_noise + 1e4
    assert a.stats.reads == 50 and a.stats.bad_reads == 0


def test_pressure_beyond_sensor_range_is_a_bad_reading():
    rig = dataclasses.replace(BENCH, sensors=dataclasses.replace(BENCH.sensors, pressure_range=20e6))
    b = SimBackend(rig)
    r = b.read(0.0)  # p_s = 28 MPa > 20 MPa range
    assert not r.ok and "range" in r.fault
    assert r.p_supply == 20e6
    assert b.stats.bad_reads == 1


def test_null_and_close():
    b = SimBackend(BENCH)
    b.write(3.0, 0.0)
    b.null()
    assert b.u == 0.0
    b.close()
    with pytest.raises(HALError):
        b.read(0.0)
    with pytest.raises(HALError):
        b.write(1.0, 0.0)
    with pytest.raises(HALError):
        b.advance(DT)


def test_bad_initial_position_refused():
    with pytest.raises(ValueError, match="stroke"):
        SimBackend(BENCH, y0=0.5)


class _P(Controller):
    """Proportional position loop, only for exercising the real Cycle against the backend."""

    name = "p_test"
    GAINS = {"kp": GainSpec(0.0, 1e4, "V/m")}

    def reset(self, m: Measurement) -> None:
        pass

    def step(self, m: Measurement, r: Reference) -> float:
        return self.gains["kp"] * (r.x - m.y)


class _Step:
    duration = 0.5

    def eval(self, t: float) -> Reference:
        return Reference(0.01, 0.0, 0.0, 0.0)


def test_closed_loop_through_the_real_cycle():
    """The backend under target/cycle.py: arm, track a 10 mm step with a P loop, telemetry has truth."""
    b = SimBackend(BENCH, seed=1)
    cyc = Cycle(b, _P({"kp": 100.0}, DT, BENCH.valve.u_max), Safety(BENCH), DT)
    cyc.step()
    cycles.arm(cyc)
    cycles.start(cyc, _Step())
    rows = [cyc.step() for _ in range(400)]
    assert cyc.mode == Mode.RUNNING
    assert b.plant.y == pytest.approx(0.01, abs=1e-3)  # P loop + load force: a small offset remains
    last = rows[-1]
    fi = FIELD_INDEX
    # truth columns are the plant at the sampling instant: y_true within sensor noise of the reading
    assert last[fi["y_true"]] == pytest.approx(last[fi["y"]], abs=1e-5)
    assert all(math.isfinite(last[fi[k]]) for k in ("v_true", "a_true", "d_true"))
    assert b.stats.writes == 401 and b.stats.reads == 401
