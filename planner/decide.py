"""The decision stage: observation -> hierarchical weights -> policy -> masked action -> target cell.

Everything here is the training code path: the observation builder of ``policies``, the
agent's weights and Q-values, and the priority-ordered masking of ``policies.actions``. Only
the source of the fleet state differs (zenoh instead of the world model). Waypoints are looked
up in a table of cell centres computed once, so a decision costs no geodesy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from policies.actions import MOVES, decide_sequential
from policies.observation import local_states
from policies.policy import PolicyMixin
from policies.weighting import DynamicWeights
from sim_bridge.geo import Grid
from sim_bridge.mission import Mission
from sim_bridge.world import FleetState


@dataclass
class Decision:
    actions: np.ndarray  # (M,) chosen move, -1 where the UAV holds (no legal move or not flying)
    cells: np.ndarray  # (M, 2) target cell (current cell when holding)
    waypoints: np.ndarray  # (M, 3) lat, lon, alt AMSL of the target cell centre
    weights: np.ndarray  # (M, 2) w_t = [w_cov, w_comm] used
    latency_s: float  # observation + weights + policy + masking + waypoint lookup


class Decider:
    def __init__(self, mission: Mission, agent: PolicyMixin) -> None:
        """``agent``: the numpy policy the service flies, or a torch agent (same decisions)."""
        self.mission = mission
        self.agent = agent
        self.alpha = agent.episode_alpha(np.asarray(agent.episode_state, np.float32))
        self.dyn = DynamicWeights(1, agent.cfg.ema_alpha)
        self.grid = Grid.from_mission(mission)
        rows, cols = np.meshgrid(np.arange(self.grid.rows), np.arange(self.grid.cols), indexing="ij")
        lat, lon, alt = self.grid.cell_center_wgs84(rows, cols, mission.uav.altitude_m)
        self._table = np.stack([lat, lon, alt], axis=-1)  # (H, W, 3)

    def waypoint(self, row: int, col: int) -> tuple[float, float, float]:
        lat, lon, alt = self._table[row, col]
        return float(lat), float(lon), float(alt)

    def decide(self, fs: FleetState, can_fly: np.ndarray, blocking: np.ndarray) -> Decision:
        t0 = time.perf_counter()
        x = local_states(fs, self.mission)
        cov, comm = fs.coverage, np.clip(fs.comm_ratio, 0.0, 1.0)
        dyn = self.dyn.weights(cov, comm) if self.agent.cfg.method == "dynamic" else None
        w = self.agent.weights(x, cov, comm, self.alpha, dyn)
        masks: dict[int, np.ndarray] = {}

        def run(choose):
            def recording(m, mask):
                masks[m] = mask[0].copy()
                return choose(m, mask)

            shape = (self.grid.rows, self.grid.cols)
            return decide_sequential(fs.cell, blocking, can_fly, shape, recording, self.mission.uav.initial_cell)

        acts = self.agent.decide(run, x, w)[0]
        legal = np.array([masks[m][a] for m, a in enumerate(acts)])
        actions = np.where(legal, acts, -1)
        cells = np.where(legal[:, None], fs.cell[0] + MOVES[acts], fs.cell[0])
        waypoints = self._table[cells[:, 0], cells[:, 1]]
        return Decision(actions, cells, waypoints, w[0], time.perf_counter() - t0)
