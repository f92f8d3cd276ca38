"""The aircraft: software multicopters a MAVLink client takes for PX4 or ArduCopter, or real SITL.

``airframe`` (point-mass flight, energy, camera, battery), ``vehicle`` (the autopilot-neutral
MAVLink vehicle), ``px4`` and ``ardupilot`` (one module per autopilot personality), ``link``
(a vehicle's UDP MAVLink endpoint), ``mission_protocol`` (the vehicle side of the MAVLink
mission protocol), ``fleet`` (a mission's vehicles, each with its personality) and
``firmware`` (real ArduCopter and PX4 SITL processes in their place). May import
:mod:`sim_bridge.world` and :mod:`sim_bridge.bus`; the personalities import the neutral
vehicle, never each other, and only ``fleet`` knows them all.
"""
