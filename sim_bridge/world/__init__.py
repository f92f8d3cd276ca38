"""The paper's system model (section II): what the mission is and how the world answers a move.

``mission`` (the TOML mission file, every parameter), ``geo`` (grid cells, the local plane and
WGS84), ``camera`` (the one rule of which cells a photo covers), ``model`` (the world model,
vectorised over environments, UAVs and users; what training and evaluation run), ``_kernels``
(its compiled hot parts, optional) and ``gu_sim`` (the ground users and channel of a flown
mission, answering on zenoh). May import :mod:`sim_bridge.bus`, never the vehicles.
"""
