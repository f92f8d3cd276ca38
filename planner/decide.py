"""The decision stage: fleet state -> planner -> masked action -> target cell -> waypoint.

The planner is any :class:`~policies.planners.protocol.Planner` — the learned policy, a reference
planner, a user's own — and it runs exactly as offline: it reads a
:class:`~policies.planners.protocol.FleetView` of the service's fleet state (the structure the world
model produces) and decides through the same priority-ordered masking. Only the source of the
fleet state differs (zenoh instead of the world model). Waypoints are looked up in a table of
cell centres computed once, so a decision costs no geodesy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from policies.learner.policy import PolicyMixin
from policies.planners.actions import MOVES
from policies.planners.protocol import FleetView, Planner
from policies.registry import as_planner
from sim_bridge.world.geo import Grid
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import FleetState, warm_kernels

#: Reported as w_t by a planner that keeps no task weighting of its own.
NEUTRAL_WEIGHTS = (0.5, 0.5)


@dataclass
class Decision:
    actions: np.ndarray  # (M,) chosen move, -1 where the UAV holds (no legal move or not flying)
    cells: np.ndarray  # (M, 2) target cell (current cell when holding)
    waypoints: np.ndarray  # (M, 3) lat, lon, alt AMSL of the target cell centre
    weights: np.ndarray  # (M, 2) w_t = [w_cov, w_comm] used (NEUTRAL_WEIGHTS for a planner without)
    latency_s: float  # the planner's decision (observation, policy, masking) + waypoint lookup


class Decider:
    def __init__(self, mission: Mission, planner: Planner | PolicyMixin) -> None:
        """``planner``: any planner; a trained agent (numpy or torch) flies as its greedy policy."""
        self.mission = mission
        self.planner = as_planner(planner, mission)
        self._reset = False
        warm_kernels(mission)  # numba's loading (~0.6 s) here, not in the first decision
        self.grid = Grid.from_mission(mission)
        rows, cols = np.meshgrid(np.arange(self.grid.rows), np.arange(self.grid.cols), indexing="ij")
        lat, lon, alt = self.grid.cell_center_wgs84(rows, cols, mission.uav.altitude_m)
        self._table = np.stack([lat, lon, alt], axis=-1)  # (H, W, 3)

    def waypoint(self, row: int, col: int) -> tuple[float, float, float]:
        lat, lon, alt = self._table[row, col]
        return float(lat), float(lon), float(alt)

    def decide(self, fs: FleetState, can_fly: np.ndarray, blocking: np.ndarray) -> Decision:
        t0 = time.perf_counter()
        view = FleetView(self.mission, fs, can_fly, blocking)
        if not self._reset:  # once per mission, with the first fleet state
            self.planner.reset(view)
            self._reset = True
        self.planner.weights = None
        acts = np.asarray(self.planner.act(view), np.int64).reshape(view.B, view.M)[0]
        ok = (acts >= 0) & (acts < len(MOVES))
        move = np.where(ok, acts, 0)  # any move: only a legal one is flown
        legal = ok & view.masks[0, np.arange(view.M), move]
        actions = np.where(legal, acts, -1)
        cells = np.where(legal[:, None], fs.cell[0] + MOVES[move], fs.cell[0])
        waypoints = self._table[cells[:, 0], cells[:, 1]]
        w = self.planner.weights
        weights = np.broadcast_to(NEUTRAL_WEIGHTS, (view.M, 2)) if w is None else np.asarray(w)[0]
        return Decision(actions, cells, waypoints, weights, time.perf_counter() - t0)
