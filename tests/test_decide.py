"""The service's decision stage takes the same actions as the policy in training."""

from __future__ import annotations

import numpy as np

from planner.decide import Decider
from policies.learner import checkpoint
from policies.learner.hdwdrl import LearnedPlanner
from sim_bridge.world.geo import Grid
from sim_bridge.world.model import World


def test_service_decisions_equal_training_decisions(paper) -> None:
    """Fed the world's own state, the service picks the moves the evaluator picks, slot by slot."""
    agent, _ = checkpoint.load_policy(checkpoint.shipped(paper), paper)
    planner = LearnedPlanner(agent, paper)
    decider = Decider(paper, agent)
    w = World(paper, 1, seed=99)
    planner.reset(w)
    grid = Grid.from_mission(paper)
    for _ in range(30):
        if w.done[0]:
            break
        s = w.state
        can_fly = w.active & ~w.done[:, None]
        d = decider.decide(s, can_fly, s.departed & can_fly)
        acts = planner.act(w)
        legal = d.actions >= 0
        assert np.array_equal(d.actions[legal], acts[0][legal])
        w.step(acts)
        # every legal target is where the UAV really went, and its waypoint is that cell's centre
        assert np.array_equal(d.cells[legal], w.state.cell[0][legal])
        for (lat, lon, alt), (r, c) in zip(d.waypoints, d.cells, strict=True):
            assert grid.cell_of_wgs84(lat, lon) == (r, c)
            assert abs(alt - (paper.mission.origin.altitude_m + 50.0)) < 1e-6
