"""Batched greedy rollouts of any planner: the one episode runner behind every evaluation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policies.planners.bound import episode_estimates
from policies.planners.reference import Planner
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import World, kernel_for


@dataclass
class EpisodeResults:
    coverage: np.ndarray  # C(T), or at the end for failures
    communication: np.ndarray  # R(T), or at the end for failures
    completion_slot: np.ndarray  # T, -1 for failures
    coverage_slot: np.ndarray  # first slot with C >= rho_c, -1 if never
    communication_slot: np.ndarray  # first slot with R >= rho_r, -1 if never
    episode_slots: np.ndarray  # slots until the episode ended
    final_coverage: np.ndarray | None  # at the paper's termination; None unless run with full=True
    final_communication: np.ndarray | None
    collisions: np.ndarray
    hovers: np.ndarray
    episode_estimate: np.ndarray  # mean-gain estimate of T per episode (users' start positions); not a bound

    def means(self) -> dict[str, float]:
        """Success rate, mean C(T), R(T), T over successes (NaN if none), total collisions."""
        ok = self.completion_slot > 0
        return {
            "success_rate": float(ok.mean()),
            "coverage": float(self.coverage.mean()),
            "communication": float(self.communication.mean()),
            "completion_slot": float(self.completion_slot[ok].mean()) if ok.any() else float("nan"),
            "collisions": int(self.collisions.sum()),
        }


def run_episodes(
    mission: Mission, planner: Planner, episodes: int, seed: int, progress: bool = False, full: bool = False
) -> EpisodeResults:
    """All episodes at once, as one batched world seeded with ``seed``.

    Each episode stops at its completion slot T (C(T), R(T) and T are all the paper reports);
    ``full=True`` flies on to the mission's termination and also fills the final C and R.
    T, C(T) and R(T) are the same either way for the same seed.
    """
    world = World(mission, episodes, seed=seed, stop_at_completion=not full, kernel=kernel_for(mission, episodes))
    planner.reset(world)
    estimates = episode_estimates(mission, world.state.gu_pos)
    limit = mission.slots_per_budget + 1
    if progress:  # tqdm's import is about 5 % of a short evaluation: only when a bar is shown
        from tqdm import tqdm

        with tqdm(total=limit, desc=f"{planner.name}", unit="slot", leave=False) as bar:
            while not world.done.all():
                world.step(planner.act(world))
                bar.update(1)
    else:
        while not world.done.all():
            world.step(planner.act(world))
    m = world.metrics()
    ok = m["completion_slot"] >= 0
    return EpisodeResults(
        coverage=np.where(ok, world.at_completion[:, 0], m["coverage"]),
        communication=np.where(ok, world.at_completion[:, 1], m["communication"]),
        completion_slot=m["completion_slot"],
        coverage_slot=m["coverage_slot"],
        communication_slot=m["communication_slot"],
        episode_slots=m["slots"],
        final_coverage=m["coverage"] if full else None,
        final_communication=m["communication"] if full else None,
        collisions=m["collisions"],
        hovers=m["hovers"],
        episode_estimate=estimates,
    )
