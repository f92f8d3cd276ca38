"""The wires: what travels over zenoh and MAVLink between the vehicles, the world and the planner.

``contract`` (zenoh keys, wire messages, sessions), ``auth`` (passwords, access control and
TLS for a mission's zenoh), ``mavlink`` (opening a MAVLink connection, MAVLink 2 signing) and
``bridge`` (a MAVLink vehicle's telemetry and photos republished on zenoh). The bottom of
``sim_bridge``: it imports no other package of the project, so the planner can speak the
contract without loading the simulated world.
"""
