"""CAN I/O of the rig: the ``can`` HAL backend and the rig emulator.

- ``configs/rig.dbc``: the bus (CANopen-style ids, scalings 1 um / 10 kPa / 1 mV, SYNC echo, rolling
  counter, CRC-8); :mod:`drivers.can.codec` encodes and decodes it (cantools, with a checked fast path).
- :mod:`drivers.can.bus`: the ``[can]`` config section and opening a python-can bus from it.
- :mod:`drivers.can.backend`: :class:`~drivers.can.backend.CanBackend`, the HAL over CAN
  (``hsa-target --backend can``).
- :mod:`drivers.can.emulator`: ``hsa-rig-emulator``, the I/O nodes played by the simulated plant, with
  fault injection.
"""
