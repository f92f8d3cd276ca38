"""Training environments over the world model: a PettingZoo ParallelEnv and a batched fast path.

Both return, per UAV, the paper's local state x_t as observation and a vector reward
[coverage, communication] (MOMAland style: ``reward_space(agent)`` is a 2-D Box). With
``reward = "increment"`` (the default) UAV m is credited with the cells it newly captured
(/ H W) and the data it received (/ sum D_n(0)), so the fleet's rewards sum to the gains of
C(t) and R(t); with ``"ratio"`` every UAV gets the paper's literal [C(t+1), R(t+1)].

The legal-move mask is in ``infos[agent]["action_mask"]``. In the parallel API all UAVs
answer at once, so that mask is the one at the start of the slot: a legal move can still
be refused (the UAV holds) if a higher-priority UAV takes the cell in the same slot.
:class:`CoverageCommEnv` has a fifth action, ``HOLD`` (4), legal exactly when none of the four
moves is, so a live agent never sees an all-zero mask (a UAV waiting in the launch queue, or
boxed in); whenever a move is legal the mask is the paper's four moves (docs/PAPER.md).
Learners that want the paper's sequential decisions use :meth:`VectorEnv.decide`.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from policies.learner.observation import local_state_dim, local_states
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import HOLD, N_ACTIONS, World


class CoverageCommEnv(ParallelEnv):
    """The paper's task as a PettingZoo ParallelEnv (one environment, M agents)."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "hdwdrl_coverage_comm_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(self, mission: Mission, seed: int | None = None, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.mission = mission
        self.world = World(mission, 1, seed=seed)
        self.possible_agents = [f"uav_{m}" for m in range(mission.uav.count)]
        self.agents: list[str] = []
        dim = local_state_dim(mission)
        self._obs_space = spaces.Box(-1.0, 2.0, (dim,), np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS + 1)  # the four moves, then HOLD
        self._rew_space = spaces.Box(0.0, 1.0, (2,), np.float32)
        self.render_mode = render_mode
        H, W, M, N = mission.area.rows, mission.area.cols, mission.uav.count, mission.users.count
        self.state_space = spaces.Box(0.0, 1.0, (H * W + 4 * M + 4 * N + 3,), np.float32)

    @functools.cache  # noqa: B019 - spaces must be the same object each call
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def reward_space(self, agent: str) -> spaces.Box:
        """MOMAland convention: the vector reward [coverage, communication]."""
        return self._rew_space

    @property
    def reward_spaces(self) -> dict[str, spaces.Box]:
        """MOMAland's ``MOParallelEnv`` attribute: the reward space of every agent, so its
        wrappers (``LinearizeReward``, ``NormalizeReward``, ``mo_parallel_to_aec``) accept the env."""
        return {a: self._rew_space for a in self.possible_agents}

    def state(self) -> np.ndarray:
        """The global state, for centralised critics (MAPPO, QMIX): the capture map, every UAV's
        cell, take-off flag and energy left, every user's position, data left and presence,
        then C(t), R(t) and the slot as a fraction of the energy budget; all in [0, 1]."""
        m, s = self.mission, self.world.state
        H, W = m.area.rows, m.area.cols
        size = np.array([H - 1, W - 1], np.float64).clip(min=1)
        area = np.array([m.area.width_m, m.area.height_m])
        present = np.ones(s.gu_data.shape[1], bool) if s.present is None else s.present[0]
        parts = [
            s.captured[0].ravel(),
            (s.cell[0] / size).ravel(),
            s.departed[0],
            s.energy_j[0] / m.uav.energy_budget_j,
            (s.gu_pos[0] / area).ravel(),
            s.gu_data[0] / (m.users.initial_data_mbit * 1e6),
            present,
            [s.coverage[0], np.clip(s.comm_ratio[0], 0, 1), min(s.t[0] / m.slots_per_budget, 1.0)],
        ]
        return np.clip(np.concatenate([np.asarray(x, np.float64).ravel() for x in parts]), 0, 1).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: an (H*16, W*16, 3) uint8 picture, north up: captured cells
        green, the rest grey, UAVs as blue squares (red: in the launch queue), users as dots from
        yellow (data left) to black (done). None without a render mode, as PettingZoo expects."""
        if self.render_mode is None:
            return None
        k, m, s = 16, self.mission, self.world.state
        H, W = m.area.rows, m.area.cols
        cells = np.where(s.captured[0][..., None], [[[120, 190, 120]]], [[[200, 200, 200]]]).astype(np.uint8)
        img = np.repeat(np.repeat(cells, k, axis=0), k, axis=1)
        img[::k, :] = img[:, ::k] = 255  # grid lines
        left = s.gu_data[0] / (m.users.initial_data_mbit * 1e6)
        px = (s.gu_pos[0] / m.area.cell_m * k).astype(int)
        for (x, y), f in zip(px, left, strict=True):
            x, y = min(max(x, 1), W * k - 2), min(max(y, 1), H * k - 2)
            img[y - 1 : y + 2, x - 1 : x + 2] = (np.array([255, 220, 0]) * f).astype(np.uint8)
        for (r, c), up in zip(s.cell[0], s.departed[0], strict=True):
            y, x = r * k + k // 2, c * k + k // 2
            img[y - 4 : y + 4, x - 4 : x + 4] = (40, 80, 220) if up else (220, 40, 40)
        return img[::-1].copy()  # row 0 is the south edge: flip so north is up

    def _observe(self) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        obs = local_states(self.world.state, self.mission)[0]
        moves = self.world.slot_start_masks()[0]
        masks = np.concatenate([moves, ~moves.any(axis=1, keepdims=True)], axis=1)  # HOLD: only when stuck
        cov = float(self.world.state.coverage[0])
        comm = float(self.world.state.comm_ratio[0])
        observations = {a: obs[i] for i, a in enumerate(self.possible_agents) if a in self.agents}
        infos = {
            a: {"action_mask": masks[i].astype(np.int8), "coverage": cov, "communication": comm}
            for i, a in enumerate(self.possible_agents)
            if a in self.agents
        }
        return observations, infos

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.world.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return self._observe()

    def step(self, actions: dict[str, int]):
        act = np.zeros((1, len(self.possible_agents)), np.int64)
        for i, a in enumerate(self.possible_agents):
            if a in actions and actions[a] is not None:
                act[0, i] = int(actions[a])
        w = self.world
        flying = w.active & ~w.done[:, None]
        if not 0 <= act.min() <= act.max() <= HOLD:
            raise ValueError(f"actions must be in [0, {HOLD}]")
        new_cell, moved = w._resolve(act, flying)  # World.step's priority rule, plus HOLD
        res = w.advance(new_cell, moved & (act != HOLD))
        done = bool(res.done[0])
        rewards = {
            a: res.reward[0, i].astype(np.float32) for i, a in enumerate(self.possible_agents) if a in self.agents
        }
        terminations = {a: done for a in self.agents}
        truncations = {a: False for a in self.agents}
        observations, infos = self._observe()
        if done:
            m = self.world.metrics()
            for a in infos:
                infos[a]["completion_slot"] = int(m["completion_slot"][0])
            self.agents = []
        return observations, rewards, terminations, truncations, infos


class VectorEnv:
    """B environments stepped as arrays, with automatic reset: the training fast path.

    ``step`` returns the observation of the *next* episode for environments that just
    finished, and their final metrics in ``info["final"]`` (CleanRL/Gymnasium convention).
    """

    def __init__(self, mission: Mission, n_envs: int, seed: int | None = None) -> None:
        self.mission = mission
        self.world = World(mission, n_envs, seed=seed)
        self.n_envs = n_envs
        self.n_agents = mission.uav.count
        self.obs_dim = local_state_dim(mission)

    def reset(self, seed: int | None = None) -> np.ndarray:
        self.world.reset(seed=seed)
        return self.observe()

    def observe(self) -> np.ndarray:
        return local_states(self.world.state, self.mission)

    def decide(self, choose) -> np.ndarray:
        """Sequential priority-ordered choice with masks (see ``World.decide``)."""
        return self.world.decide(choose)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        res = self.world.step(actions)
        info: dict[str, Any] = {"hovered": res.hovered}
        if res.done.any():
            m = self.world.metrics()
            info["final"] = {k: v[res.done] for k, v in m.items()}
            info["final_mask"] = res.done.copy()
            self.world.reset(envs=res.done)
        return self.observe(), res.reward, res.done, info


def parallel_env(mission: Mission | str = "paper-default", seed: int | None = None,
                 render_mode: str | None = None) -> CoverageCommEnv:  # fmt: skip
    """PettingZoo's factory convention (``from policies.learner.env import parallel_env``): a mission, its
    file or the name of a shipped one."""
    if not isinstance(mission, Mission):
        from sim_bridge.world.mission import load_mission, resolve_mission_path

        mission = load_mission(resolve_mission_path(mission))
    return CoverageCommEnv(mission, seed=seed, render_mode=render_mode)
