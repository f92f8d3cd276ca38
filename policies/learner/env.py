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
        "render_modes": ["rgb_array", "human"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(self, mission: Mission, seed: int | None = None, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array", "human"):
            raise ValueError(f"render_mode must be None, 'rgb_array' or 'human', got {render_mode!r}")
        self.mission = mission
        self.world = World(mission, 1, seed=seed)
        self.possible_agents = [f"uav_{m}" for m in range(mission.uav.count)]
        self.agents: list[str] = []
        dim = local_state_dim(mission)
        self._obs_space = spaces.Box(-1.0, 2.0, (dim,), np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS + 1)  # the four moves, then HOLD
        self._rew_space = spaces.Box(0.0, 1.0, (2,), np.float32)
        self.render_mode = render_mode
        self._fig = None  # the render figure (made at the first render)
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
        """The world now, drawn with matplotlib: the grid north up, photographed cells green and
        the rest light grey, users coloured by the data they still hold (colour bar), each UAV
        in its own colour (a red outline: waiting in the launch queue), the launch cell, a
        legend and a title with the slot, C(t) and R(t) against the thresholds.

        ``render_mode="rgb_array"``: an (h, w, 3) uint8 picture, about 100 px per inch of a
        6.4 x 5.2 inch figure; ``"human"``: the same figure in a window, redrawn at
        ``metadata["render_fps"]`` (None returned, as Gymnasium's human mode does; on a display-
        less backend such as Agg nothing is shown). None without a render mode."""
        if self.render_mode is None:
            return None
        fig = self._draw()
        if self.render_mode == "rgb_array":
            fig.canvas.draw()
            return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt

        plt.pause(1.0 / self.metadata["render_fps"])  # shows the figure and runs its event loop
        return None

    def close(self) -> None:
        """Close the rendering window (PettingZoo's API)."""
        if self._fig is not None:
            if self.render_mode == "human":
                import matplotlib.pyplot as plt

                plt.close(self._fig)
            self._fig = None

    def _draw(self):
        """The render figure (made once, redrawn each call)."""
        from matplotlib.colors import ListedColormap
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        m, st = self.mission, self.world.state
        H, W, L = m.area.rows, m.area.cols, m.area.cell_m
        if self._fig is None:
            if self.render_mode == "human":
                import matplotlib.pyplot as plt

                self._fig = plt.figure(figsize=(6.4, 5.2), dpi=100)
            else:
                from matplotlib.backends.backend_agg import FigureCanvasAgg
                from matplotlib.figure import Figure

                self._fig = Figure(figsize=(6.4, 5.2), dpi=100)
                FigureCanvasAgg(self._fig)
        fig = self._fig
        fig.clf()
        ax = fig.add_axes((0.1, 0.1, 0.62, 0.8))
        cells = ListedColormap(["#e6e6e6", "#8fd19e"])
        ax.imshow(st.captured[0].astype(float), origin="lower", extent=(0, W * L, 0, H * L), cmap=cells,
                  vmin=0, vmax=1, interpolation="nearest")  # fmt: skip
        for k in range(W + 1):
            ax.axvline(k * L, color="white", lw=0.8)
        for k in range(H + 1):
            ax.axhline(k * L, color="white", lw=0.8)
        present = np.ones(st.gu_data.shape[1], bool) if st.present is None else st.present[0]
        left = st.gu_data[0] / (m.users.initial_data_mbit * 1e6)
        users = ax.scatter(st.gu_pos[0, present, 0], st.gu_pos[0, present, 1], c=left[present], cmap="RdYlGn_r",
                           vmin=0, vmax=1, s=14, edgecolors="k", linewidths=0.3, zorder=3)  # fmt: skip
        cax = fig.add_axes((0.75, 0.1, 0.025, 0.5))
        fig.colorbar(users, cax=cax).set_label("user data left")
        r0, c0 = m.uav.initial_cell
        ax.plot((c0 + 0.5) * L, (r0 + 0.5) * L, "k*", ms=12, zorder=4)
        for k, ((r, c), up) in enumerate(zip(st.cell[0], st.departed[0], strict=True)):
            ax.plot((c + 0.5) * L, (r + 0.5) * L, "o", ms=10, color=f"C{k % 10}", mec="k" if up else "red",
                    mew=0.8 if up else 2.0, zorder=5)  # fmt: skip
            ax.annotate(str(k + 1), ((c + 0.5) * L, (r + 0.5) * L), ha="center", va="center", fontsize=7,
                        color="white", zorder=6)  # fmt: skip
        ax.set(xlim=(0, W * L), ylim=(0, H * L), xlabel="east (m)", ylabel="north (m)", aspect="equal")
        c, r = float(st.coverage[0]), float(np.clip(st.comm_ratio[0], 0, 1))
        ax.set_title(f"slot {int(st.t[0])}: C {c:.3f} (needs {m.task.rho_c:g}), R {r:.3f} (needs {m.task.rho_r:g})",
                     fontsize=9)  # fmt: skip
        handles = [Patch(color="#8fd19e", label="photographed"), Patch(color="#e6e6e6", label="not yet"),
                   Line2D([], [], marker="o", ls="", color="C0", mec="k", label="UAV (number)"),
                   Line2D([], [], marker="o", ls="", color="C0", mec="red", mew=2, label="waiting to launch"),
                   Line2D([], [], marker="*", ls="", color="k", ms=10, label="launch cell"),
                   Line2D([], [], marker="o", ls="", color="#d73027", mec="k", ms=5, label="user")]  # fmt: skip
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.73, 0.92), fontsize=7, frameon=False)
        return fig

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
