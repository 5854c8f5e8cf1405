"""Presets shipped with hsa-rig as package data (read through importlib.resources, never by a path
relative to the source tree): ``rig/`` rig configs, ``gains/`` gain sets, ``trajectories/`` reference
trajectories, ``zenoh/`` session configs, ``can/`` ``[can]`` sections, ``rig.dbc`` the CAN frames."""
