"""Simulated rig: the true plant (paper Eqs. 1-3 plus unmodelled effects), its sensors, and the
in-process ``sim`` HAL backend."""

from hsa_rig.drivers.sim.backend import SimBackend
from hsa_rig.drivers.sim.plant import Plant
from hsa_rig.drivers.sim.sensors import SensorModel

__all__ = ["Plant", "SensorModel", "SimBackend"]
