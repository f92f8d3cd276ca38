"""Training environments over the world model: a PettingZoo ParallelEnv and a batched fast path.

Both return, per UAV, the paper's local state x_t as observation and a vector reward
[coverage, communication] (MOMAland style: ``reward_space(agent)`` is a 2-D Box). With
``reward = "increment"`` (the default) UAV m is credited with the cells it newly captured
(/ H W) and the data it received (/ sum D_n(0)), so the fleet's rewards sum to the gains of
C(t) and R(t); with ``"ratio"`` every UAV gets the paper's literal [C(t+1), R(t+1)].

The legal-move mask is in ``infos[agent]["action_mask"]``. In the parallel API all UAVs
answer at once, so that mask is the one at the start of the slot: a legal move can still
be refused (the UAV holds) if a higher-priority UAV takes the cell in the same slot.
Learners that want the paper's sequential decisions use :meth:`VectorEnv.decide`.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from policies.observation import local_state_dim, local_states
from sim_bridge.mission import Mission
from sim_bridge.world import N_ACTIONS, World


class CoverageCommEnv(ParallelEnv):
    """The paper's task as a PettingZoo ParallelEnv (one environment, M agents)."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "hdwdrl_coverage_comm_v0",
        "render_modes": [],
        "is_parallelizable": True,
    }

    def __init__(self, mission: Mission, seed: int | None = None) -> None:
        self.mission = mission
        self.world = World(mission, 1, seed=seed)
        self.possible_agents = [f"uav_{m}" for m in range(mission.uav.count)]
        self.agents: list[str] = []
        dim = local_state_dim(mission)
        self._obs_space = spaces.Box(-1.0, 2.0, (dim,), np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS)
        self._rew_space = spaces.Box(0.0, 1.0, (2,), np.float32)
        self.render_mode = None

    @functools.cache  # noqa: B019 - spaces must be the same object each call
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def reward_space(self, agent: str) -> spaces.Box:
        """MOMAland convention: the vector reward [coverage, communication]."""
        return self._rew_space

    def _observe(self) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        obs = local_states(self.world.state, self.mission)[0]
        masks = self.world.slot_start_masks()[0]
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
        res = self.world.step(act)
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
