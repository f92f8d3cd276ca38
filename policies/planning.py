"""Deprecated: the old home of the planner protocol, kept so that planners written against it run.

The protocol (:class:`Planner`, :class:`PlanningView`, :class:`FleetView`, :func:`move_toward`,
:class:`StallGuard`) is now :mod:`policies.planners.protocol`, and names become planners in
:mod:`policies.registry` (:func:`make_planner`, :func:`as_planner`, :func:`guarded`). Importing
this module says so once (a DeprecationWarning); nothing of the project imports it.
"""

from __future__ import annotations

import warnings

from policies.planners.protocol import FleetView, Planner, PlanningView, StallGuard, move_toward
from policies.registry import PlannerError, as_planner, guarded, make_planner, planner_names

__all__ = [
    "FleetView", "Planner", "PlannerError", "PlanningView", "StallGuard", "as_planner", "guarded", "make_planner",
    "move_toward", "planner_names",
]  # fmt: skip

warnings.warn(
    "policies.planning is now policies.planners.protocol (the planner protocol) and policies.registry "
    "(make_planner and friends); import from there",
    DeprecationWarning,
    stacklevel=2,
)
