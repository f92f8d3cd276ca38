"""The mission-agnostic HDWDRL policy as it flies (issue 25): one network, any mission.

:class:`GeneralPolicy` holds the shared networks of :mod:`policies.learner.general_net` and the
parts of HDWDRL that sit around them: the episode-level weight alpha_k (here a function of the
mission's parameters, the size-free part of the paper's episode state: the thresholds, the
band, the fleet and user densities), the step-level weights w_t^st from the network, their
fusion ``w_t = Normalize((1 - delta_t) w_ep + delta_t w_st)`` with the paper's delta_t, and the
priority-ordered masked argmax of ``<w_t, Q(x)>``. :class:`GeneralPlanner` flies it through any
planning view (the world model offline, the service's fleet view in flight), as
:class:`policies.learner.policy.LearnedPlanner` flies a per-mission policy.

**The anchor** (the project's extension, docs/PAPER.md): a policy with ``anchor_margin`` set
flies on top of a reference planner, the one of ``ANCHORS`` with the lowest mean T on this
mission in a short world-model check at start (:func:`choose_anchor`). The networks read the
anchor's move of each UAV, and a UAV flies another move only where its fused score leads the
anchor's by more than ``anchor_margin`` (in the fit's units: about one per slot saved). Residual
policy learning (Silver, Allen, Tenenbaum and Kaelbling, 2018; Johannink et al., ICRA 2019): a
network that has never seen a mission falls back on a planner that completes it, and
deviates where it has learned that a move saves slots.

Nothing here depends on the mission's sizes: the same object flies 2 UAVs on 6 x 6 cells and
100 on 20 x 20. A mission outside the ranges the checkpoint was
trained on (its ``ranges``) still flies; the planner logs once that it is outside them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from policies.learner.general_obs import LAYOUT, episode_features, observe
from policies.learner.methods import TEACHER_CANDIDATES
from policies.learner.weighting import fuse
from policies.planners.protocol import Planner, PlanningView
from sim_bridge.world.mission import Mission

log = logging.getLogger("planner")

#: The reference planners an anchored policy may fly on (those a per-mission teacher is chosen from).
ANCHORS = TEACHER_CANDIDATES
#: World-model episodes of the start-up check that picks the anchor (seeded: reproducible): 64,
#: since the lawnmower, greedy and coverage planners often lie within a fraction of a slot of
#: each other and decide compiled (a second for 64 episodes of 24 UAVs); the comm planner, whose
#: target choice is an (cells x users) sum per UAV in numpy (~50x their time), flies 16.
ANCHOR_EPISODES = 64
SLOW_ANCHORS = {"comm": 16}


def mean_T(mission: Mission, planner: Planner, episodes: int, seed: int) -> float:
    """Mean completion slot over ``episodes`` world-model episodes; a miss: budget + 1."""
    from policies.planners.rollout import run_episodes

    r = run_episodes(mission, planner, episodes, seed)
    return float(np.where(r.completion_slot >= 0, r.completion_slot, mission.slots_per_budget + 1).mean())


def choose_anchor(mission: Mission, episodes: int | None = None, seed: int = 0) -> tuple[str, dict[str, float]]:
    """The reference planner of ``ANCHORS`` with the lowest mean T on ``mission`` (ties: the
    first), and every one's mean T; ``episodes`` each (None: ``ANCHOR_EPISODES``, fewer for
    ``SLOW_ANCHORS``)."""
    from policies.planners.reference import make_planner

    n = {name: episodes or SLOW_ANCHORS.get(name, ANCHOR_EPISODES) for name in ANCHORS}
    scores = {name: mean_T(mission, make_planner(name, seed), n[name], seed) for name in ANCHORS}
    return min(scores, key=scores.get), scores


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
    anchor_margin: float | None = None  # None: the networks alone; else fly on the anchor (module docstring)

    def alpha(self, mission: Mission) -> float:
        """alpha_k, the episode-level coverage weight, for this mission."""
        if self.actor is None:
            return 0.5
        import torch

        with torch.no_grad():
            z = self.actor(torch.from_numpy(episode_features(mission))[None])
        return float(torch.sigmoid(z).reshape(-1)[0])

    def q_and_weights(
        self, state, mission: Mission, alpha: float, anchor: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(B, M, 2, 4) task Q-values and (B, M, 2) fused weights w_t for every UAV; ``anchor``
        (B, M): the anchor planner's moves, when it flies on one."""
        import torch

        from policies.learner.general_net import as_tensors

        with torch.no_grad():
            q, w_st = self.nets(as_tensors(observe(state, mission), anchor))
        cov, comm = state.coverage, np.clip(state.comm_ratio, 0.0, 1.0)
        w_ep = np.array([alpha, 1.0 - alpha])[None, None, :]
        w = fuse(w_ep, w_st.numpy().astype(np.float64), self.fusion.delta(cov, comm)[:, None])
        return q.numpy().astype(np.float64), w


class GeneralPlanner(Planner):
    """A :class:`GeneralPolicy` as a planner: the greedy masked choice on ``<w_t, Q>`` (plus
    ``anchor_margin`` on the anchor's move, when it flies on one), in the view's priority order
    (so collision-free as every planner); ``weights`` keeps the last w_t, ``deviations`` counts
    the moves that differed from the anchor's.

    ``anchor``: the reference planner's name to fly on (default: :func:`choose_anchor`'s pick,
    a second or two of world-model episodes at start; given, none are flown)."""

    def __init__(self, policy: GeneralPolicy, mission: Mission, name: str = "hdwdrl-general",
                 anchor: str | None = None) -> None:  # fmt: skip
        from policies.planners.reference import make_planner

        self.policy, self.mission, self.name = policy, mission, name
        self.alpha = policy.alpha(mission)
        outside = outside_ranges(mission, policy.ranges)
        if outside:
            log.warning("mission '%s' lies outside what the general policy was trained on: %s; it flies all the same",
                        mission.mission.name, ", ".join(outside))  # fmt: skip
        self.anchor_name, self.anchor = None, None
        if policy.anchor_margin is not None:
            if anchor is None:
                anchor, scores = choose_anchor(mission)
                t = ", ".join(f"{k} {v:.2f}" for k, v in scores.items())
                log.info("general policy on mission '%s' flies on the %s planner (world-model T: %s)",
                         mission.mission.name, anchor, t)  # fmt: skip
            self.anchor_name, self.anchor = anchor, make_planner(anchor, 0)
        self.deviations = 0
        self.last_anchor: np.ndarray | None = None  # the anchor's moves the networks were last shown

    def reset(self, view: PlanningView) -> None:
        if self.anchor is not None:
            self.anchor.reset(view)
        self.deviations = 0

    def scores(self, view: PlanningView, anchor: np.ndarray | None = None) -> np.ndarray:
        """(B, M, 4) the scalarised Q of every move of every UAV (and sets ``weights``)."""
        q, w = self.policy.q_and_weights(view.state, self.mission, self.alpha, anchor)
        self.weights = w
        return np.einsum("bmh,bmha->bma", w, q)

    def act(self, view: PlanningView) -> np.ndarray:
        base = None if self.anchor is None else np.asarray(self.anchor.act(view), np.int64)
        scalar = self.scores(view, base)
        if base is not None:
            scalar = scalar + self.policy.anchor_margin * np.eye(scalar.shape[-1])[base]
        greedy = getattr(view, "decide_greedy", None)  # the same choice without M rounds of Python
        if greedy is not None:
            acts = greedy(scalar)
        else:
            acts = view.decide(lambda m, mask: np.where(mask, scalar[:, m], -np.inf).argmax(axis=1))
        if base is not None:
            self.deviations += int((acts != base).sum())
        self.last_anchor = base  # (the trainer's rows record it)
        return acts
