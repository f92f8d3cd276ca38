"""The simulated world the planner flies in, and the wires that reach it: three packages.

* :mod:`sim_bridge.bus`: the wires. The zenoh contract (keys, messages, sessions), the
  credentials of an authenticated zenoh, MAVLink connections and signing, and the telemetry
  bridge (any MAVLink vehicle -> zenoh). Imports nothing else of the project.
* :mod:`sim_bridge.world`: the paper's system model. Mission files, the grid and geodesy, the
  camera rule, the vectorised world model and its compiled kernels, and the ground users and
  channel served on zenoh. Imports the bus only.
* :mod:`sim_bridge.vehicles`: the aircraft. The software airframe, the autopilot-neutral MAVLink
  vehicle and its PX4 and ArduCopter personalities, the vehicle side of the mission protocol,
  the fleet builder, and real SITL firmware in their place. Imports the world and the bus.

:mod:`sim_bridge.simulator` puts the three together (``planner sim``). Nothing here imports
``policies`` or ``planner``: tests/test_architecture.py keeps it so.
"""
