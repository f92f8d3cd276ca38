"""The mission-agnostic HDWDRL policy as it flies (issue 25): one network, any mission.

:class:`GeneralPolicy` holds the shared networks of :mod:`policies.learner.general_net` and the
parts of HDWDRL that sit around them: the episode-level weight alpha_k (here a function of the
mission's parameters, the size-free part of the paper's episode state: the thresholds, the
band, the fleet and user densities), the step-level weights w_t^st from the network, their
fusion ``w_t = Normalize((1 - delta_t) w_ep + delta_t w_st)`` with the paper's delta_t, and the
priority-ordered masked argmax of ``<w_t, Q(x)>``. :class:`GeneralPlanner` flies it through any
planning view (the world model offline, the service's fleet view in flight), as
:class:`policies.learner.policy.LearnedPlanner` flies a per-mission policy.

Nothing here depends on the mission's sizes: the same object flies 2 UAVs on 6 x 6 cells and
100 on 20 x 20. A mission outside the ranges the checkpoint was
trained on (its ``ranges``) still flies; the planner logs once that it is outside them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from policies.learner.general_obs import LAYOUT, episode_features, observe
from policies.learner.weighting import fuse
from policies.planners.protocol import Planner, PlanningView
from sim_bridge.world.mission import Mission

log = logging.getLogger("planner")


@dataclass(frozen=True)
class Fusion:
    """The paper's delta_t = clip(delta_0 + beta |(1 - C) - (1 - R)|, delta_min, delta_max)."""

    delta_0: float = 0.45  # the paper's mission's (missions/paper-default.toml [training])
    beta: float = 0.20
    delta_min: float = 0.15
    delta_max: float = 0.45

    def delta(self, coverage: np.ndarray, comm: np.ndarray) -> np.ndarray:
        d = np.abs((1 - coverage) - (1 - comm))
        return np.minimum(np.maximum(self.delta_0 + self.beta * d, self.delta_min), self.delta_max)


def outside_ranges(mission: Mission, ranges: dict | None) -> list[str]:
    """What of ``mission`` lies outside ``ranges`` (a general checkpoint's ``ranges``: name ->
    [low, high] of side, fleet, users, rho_c, rho_r, cell_m; None: nothing to compare with)."""
    if not ranges:
        return []
    a, out = mission.area, []
    checks = (
        ("grid rows", a.rows, "side"), ("grid columns", a.cols, "side"), ("fleet", mission.uav.count, "fleet"),
        ("users", mission.users.count, "users"), ("rho_c", mission.task.rho_c, "rho_c"),
        ("rho_r", mission.task.rho_r, "rho_r"), ("cell", a.cell_m, "cell_m"),
    )  # fmt: skip
    for name, value, key in checks:
        if key in ranges:
            lo, hi = ranges[key]
            if not lo <= value <= hi:
                out.append(f"{name} {value:g} (trained {lo:g}-{hi:g})")
    return out


@dataclass
class GeneralPolicy:
    """The shared networks (a :class:`~policies.learner.general_net.GeneralAgentNets`), the
    episode-level actor on :func:`episode_features` (``actor``: a torch module to one logit, or
    None for alpha_k = 0.5) and the fusion."""

    nets: object
    actor: object | None = None
    fusion: Fusion = field(default_factory=Fusion)
    layout: str = LAYOUT
    ranges: dict | None = None  # what it was trained on (outside_ranges)

    def alpha(self, mission: Mission) -> float:
        """alpha_k, the episode-level coverage weight, for this mission."""
        if self.actor is None:
            return 0.5
        import torch

        with torch.no_grad():
            z = self.actor(torch.from_numpy(episode_features(mission))[None])
        return float(torch.sigmoid(z).reshape(-1)[0])

    def q_and_weights(self, state, mission: Mission, alpha: float) -> tuple[np.ndarray, np.ndarray]:
        """(B, M, 2, 4) task Q-values and (B, M, 2) fused weights w_t for every UAV."""
        import torch

        from policies.learner.general_net import as_tensors

        with torch.no_grad():
            q, w_st = self.nets(as_tensors(observe(state, mission)))
        cov, comm = state.coverage, np.clip(state.comm_ratio, 0.0, 1.0)
        w_ep = np.array([alpha, 1.0 - alpha])[None, None, :]
        w = fuse(w_ep, w_st.numpy().astype(np.float64), self.fusion.delta(cov, comm)[:, None])
        return q.numpy().astype(np.float64), w


class GeneralPlanner(Planner):
    """A :class:`GeneralPolicy` as a planner: the greedy masked choice on ``<w_t, Q>``, in the
    view's priority order (so collision-free as every planner); ``weights`` keeps the last w_t."""

    def __init__(self, policy: GeneralPolicy, mission: Mission, name: str = "hdwdrl-general") -> None:
        self.policy, self.mission, self.name = policy, mission, name
        self.alpha = policy.alpha(mission)
        outside = outside_ranges(mission, policy.ranges)
        if outside:
            log.warning("mission '%s' lies outside what the general policy was trained on: %s; it flies all the same",
                        mission.mission.name, ", ".join(outside))  # fmt: skip

    def scores(self, view: PlanningView) -> np.ndarray:
        """(B, M, 4) the scalarised Q of every move of every UAV (and sets ``weights``)."""
        q, w = self.policy.q_and_weights(view.state, self.mission, self.alpha)
        self.weights = w
        return np.einsum("bmh,bmha->bma", w, q)

    def act(self, view: PlanningView) -> np.ndarray:
        scalar = self.scores(view)
        return view.decide(lambda m, mask: np.where(mask, scalar[:, m], -np.inf).argmax(axis=1))
