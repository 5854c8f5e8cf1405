"""Sensor model (drivers/sim/sensors.py): noise statistics, quantisation, range, delay, seeding."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hsa_rig.drivers.config import load_rig
from hsa_rig.drivers.sim.sensors import SensorModel

BENCH = load_rig("bench")


def rig_with(**sensors):
    return dataclasses.replace(BENCH, sensors=dataclasses.replace(BENCH.sensors, **sensors))


def test_noise_statistics_match_config():
    rig = rig_with(position_resolution=0.0, pressure_resolution=0.0, position_noise=5e-6, pressure_noise=3e4)
    sm = SensorModel(rig, seed=11)
    n = 20000
    rows = np.array([sm.measure(0.01, 2e6, 20e6) for _ in range(n)])
    err = rows - np.array([0.01, 2e6, 20e6])
    sig = np.array([5e-6, 3e4, 3e4])
    # std within 3 % (its standard error is 0.5 % at n = 20000), mean within 4 standard errors
    assert np.allclose(err.std(axis=0), sig, rtol=0.03)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sig / math.sqrt(n))
    # channels are independent
    c = np.corrcoef(err.T)
    assert np.all(np.abs(c[np.triu_indices(3, 1)]) < 0.05)


def test_same_seed_same_sequence_other_seed_differs():
    a, b, c = SensorModel(BENCH, 3), SensorModel(BENCH, 3), SensorModel(BENCH, 4)
    sa = [a.measure(0.0, 1e6, 28e6) for _ in range(5000)]  # spans more than one noise block
    sb = [b.measure(0.0, 1e6, 28e6) for _ in range(5000)]
    sc = [c.measure(0.0, 1e6, 28e6) for _ in range(5000)]
    assert sa == sb
    assert sa != sc


def test_quantisation_to_resolution():
    rig = rig_with(position_noise=0.0, pressure_noise=0.0, position_resolution=1e-6, pressure_resolution=1e4)
    sm = SensorModel(rig)
    y, pl, ps = sm.measure(0.0123456, 1234567.0, 27_996_000.0)
    assert y == pytest.approx(0.012346, abs=1e-12)
    assert pl == pytest.approx(1.23e6, abs=1e-6)
    assert ps == pytest.approx(28.0e6, abs=1e-6)
    # with noise the outputs are still on the grid
    sm = SensorModel(BENCH, seed=2)
    for _ in range(200):
        y, pl, ps = sm.measure(0.003, 5e6, 28e6)
        assert abs(y / 1e-6 - round(y / 1e-6)) < 1e-6
        assert abs(pl / 1e4 - round(pl / 1e4)) < 1e-6


def test_clamped_to_converter_range():
    rig = rig_with(position_noise=0.0, pressure_noise=0.0)
    sm = SensorModel(rig)
    s = rig.sensors
    assert sm.measure(0.5, 90e6, 90e6) == (s.position_range, s.pressure_range, s.pressure_range)
    assert sm.measure(-0.5, -90e6, -1e6) == (-s.position_range, -s.pressure_range, 0.0)
    # noise around p_s = 0 never reads negative
    sm = SensorModel(BENCH, seed=1)
    assert min(sm.measure(0.0, 0.0, 0.0)[2] for _ in range(500)) == 0.0


def test_transport_delay_in_whole_samples():
    rig = rig_with(position_noise=0.0, pressure_noise=0.0, position_resolution=0.0, pressure_resolution=0.0,
                   delay_cycles=3)
    sm = SensorModel(rig)
    out = [sm.measure(k * 1e-3, k * 1e5, 1e6 + k) for k in range(10)]
    assert [o[0] for o in out[:4]] == [0.0, 0.0, 0.0, 0.0]  # the first sample until the line fills
    assert out[3:] == [(k * 1e-3, k * 1e5, 1e6 + k) for k in range(7)]
    sm0 = SensorModel(rig_with(position_noise=0.0, position_resolution=0.0, delay_cycles=0))
    assert sm0.measure(0.01, 0.0, 0.0)[0] == 0.01


def test_bad_input_refused():
    sm = SensorModel(BENCH)
    with pytest.raises(ValueError, match="finite"):
        sm.measure(math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        sm.measure(0.0, math.inf, 0.0)
    with pytest.raises(ValueError, match="seed"):
        SensorModel(BENCH, seed=-1)
