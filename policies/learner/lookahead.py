"""Look-ahead by rollout: a base planner improved by simulating its alternatives in the world model.

Rollout (Bertsekas, "Rollout, Policy Iteration, and Distributed Reinforcement Learning",
2020) is the classic way to improve a planner one already has: at each slot, for every
candidate joint move, fly the candidate now and the base planner afterwards in a copy of the
world, and take the candidate whose simulated mission ends soonest. The candidates here are
the base planner's own joint move and every single deviation from it (one UAV, another of its
four moves): 1 + 3 M of them, so the cost grows linearly with the fleet, not as 4^M.

The future is unknown (the users' motion, the fading), so each candidate is flown over
``samples`` futures drawn from the world model, and all candidates see the *same* futures
(common random numbers): one World of B x samples environments, reseeded with the same seed
before each candidate. The users' motion and the fading do not depend on what the UAVs do
(sim_bridge/world/model.py draws a fixed shape each slot), so the candidates differ only by their
moves, and the comparison's noise is the moves' effect, not the draws'. A deviation must beat
the base move by ``margin`` slots on average to be taken, so where nothing is clearly better
the base planner flies unchanged.

Score of a simulated future: its completion slot T; one that does not complete within the
horizon scores the horizon's end plus ten slots per unit of the unmet thresholds' deficits.

What it costs: per slot, (1 + 3 M) rollouts of up to ``horizon`` slots over B x samples
environments: on the paper's mission about 3.5 s per slot for 100 episodes (docs/RESULTS.md),
far above the paper's decision time t_d = 10 ms. So it is an offline planner: a stronger
reference than the hand-written sweeps (what is achievable on a mission) and a teacher for
the learned policy (``Config.teacher = "lookahead"``), whose decision then costs what any
policy's does. It also flies in the service (B = 1: about 0.1-0.2 s a slot), from the
positions only: the users' Gauss-Markov speed and heading are not reported, so their mean is
assumed.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from policies.planners.protocol import Planner, PlanningView
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import N_ACTIONS, World

#: Slots of penalty per unit of unmet deficit (1 - C / rho_c ...) of a future that never completes.
DEFICIT_PENALTY = 10.0


def default_base(mission: Mission) -> Callable[[], Planner]:
    """The mission's shipped HDWDRL policy where one exists, else the lawnmower sweep."""
    from policies.learner import checkpoint
    from policies.learner.policy import LearnedPlanner
    from policies.planners.reference import make_planner

    path = checkpoint.shipped(mission)
    if checkpoint.paths(path)[0].exists():
        agent, _ = checkpoint.load_policy(path, mission)
        return lambda: LearnedPlanner(agent, mission)
    return lambda: make_planner("lawnmower")


def base_from(mission: Mission, policy: str | Path) -> Callable[[], Planner]:
    """A base of trained policy ``policy`` (a checkpoint for ``mission``)."""
    from policies.learner import checkpoint
    from policies.learner.policy import LearnedPlanner

    agent, _ = checkpoint.load_policy(policy, mission)
    return lambda: LearnedPlanner(agent, mission)


class LookaheadPlanner(Planner):
    """The base planner's moves, each slot replaced by a single-UAV deviation where rollouts
    in the world model say it finishes the mission sooner (module docstring).

    ``base``: a factory of fresh base planners (one per rollout, so a planner with memory
    starts clean); default :func:`default_base`. ``samples``: futures per candidate.
    ``horizon``: slots simulated after the current one (default: to the energy budget).
    ``margin``: the average gain, in slots, a deviation needs to be taken.
    """

    name = "lookahead"

    def __init__(
        self,
        mission: Mission,
        base: Callable[[], Planner] | None = None,
        samples: int = 4,
        horizon: int | None = None,
        margin: float = 0.25,
        seed: int = 0,
    ) -> None:
        if samples < 1:
            raise ValueError("samples must be at least 1")
        self.mission = mission
        self.make_base = base or default_base(mission)
        self.samples, self.margin = samples, margin
        self.horizon = horizon or mission.slots_per_budget
        self.rng = np.random.default_rng(seed)
        self.base = self.make_base()
        self._world: World | None = None
        self.deviations = 0  # slots x environments where a deviation was flown

    def reset(self, view: PlanningView) -> None:
        self.base = self.make_base()
        self.base.reset(view)
        self.deviations = 0

    def _clone(self, n: int) -> World:
        if self._world is None or n != self._world.B:
            self._world = World(self.mission, n, seed=0, stop_at_completion=True)
        return self._world

    def candidates(self, base_acts: np.ndarray) -> np.ndarray:
        """(B, 1 + 3 M, M) joint moves: the base's, then UAV m's three other moves for each m."""
        M = base_acts.shape[1]
        cand = np.repeat(base_acts[:, None, :], 1 + 3 * M, axis=1)
        for m in range(M):
            for j in range(3):
                cand[:, 1 + 3 * m + j, m] = (base_acts[:, m] + 1 + j) % N_ACTIONS
        return cand

    def scores(self, view: PlanningView, cand: np.ndarray) -> np.ndarray:
        """(B, C) mean simulated completion slot of each candidate joint move."""
        B, C, _ = cand.shape
        K = self.samples
        w = self._clone(B * K)
        rows = np.repeat(np.arange(B), K)
        # A World (offline) knows its users' motion state; the service's view has positions only.
        speed, heading = (view.gu_speed, view.gu_heading) if isinstance(view, World) else (None, None)
        seed = int(self.rng.integers(2**63))
        task = self.mission.task
        out = np.empty((B, C))
        for c in range(C):
            w.load(view.state, rows, speed, heading)
            w.rng = np.random.default_rng(seed)  # the same futures for every candidate
            base = self.make_base()
            base.reset(w)
            t_end = w.state.t + self.horizon
            w.step(np.repeat(cand[:, c], K, axis=0))
            for _ in range(self.horizon - 1):
                if w.done.all():
                    break
                w.step(base.act(w))
            s = w.state
            deficit = np.maximum(0.0, 1.0 - s.coverage / task.rho_c) + np.maximum(0.0, 1.0 - s.comm_ratio / task.rho_r)
            score = np.where(w.completion_slot >= 0, w.completion_slot, t_end + 1 + DEFICIT_PENALTY * deficit)
            out[:, c] = score.reshape(B, K).mean(axis=1)
        return out

    def act(self, view: PlanningView) -> np.ndarray:
        base_acts = np.asarray(self.base.act(view), np.int64).reshape(view.B, view.M)
        self.weights = self.base.weights
        cand = self.candidates(base_acts)
        sc = self.scores(view, cand)
        # what this slot's choice was made from (policies/experiments/improve.py learns from the scores)
        self.base_acts, self.candidate_scores = base_acts, sc
        best = sc.argmin(axis=1)
        take = sc[np.arange(view.B), best] < sc[:, 0] - self.margin
        chosen = np.where(take[:, None], cand[np.arange(view.B), best], base_acts)
        done = getattr(view, "done", None)
        if done is not None:
            take &= ~done
        self.deviations += int(take.sum())
        # Through the view's masked decision, so the priority rule (and a FleetView's record of
        # the masks offered) is applied exactly as for any planner.
        return view.decide(lambda m, mask: chosen[:, m])
