"""The planner service and the ``planner`` command line, stage by stage of the data path.

intake (zenoh in, validated and queued) -> state (the mission as the service knows it) ->
decide (planner -> masked move -> target cell) -> mavlink_out (waypoints to each vehicle),
with ``store`` (SQLite, for resume), ``web`` (the live view), ``airspace`` (separation, launch
and homecoming) and ``service`` (the slot loop that drives them). ``demo``, ``evaluate``,
``export``, ``fidelity`` and ``bench`` serve the commands in ``cli``. The top floor: it may
import :mod:`policies` and :mod:`sim_bridge`, and nothing imports it.
"""
