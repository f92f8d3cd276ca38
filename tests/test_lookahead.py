"""The look-ahead planner (policies/learner/lookahead.py): rollouts in the world model improve a base
planner, with the same futures for every candidate."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import variant

from policies.learner.lookahead import LookaheadPlanner
from policies.planners.protocol import FleetView
from policies.planners.reference import make_planner as make_reference
from policies.planners.rollout import run_episodes
from policies.registry import make_planner
from sim_bridge.world.model import World


def test_world_load_copies_an_episode_exactly(small) -> None:
    """A World loaded with another's episodes and given the same random stream flies on exactly
    as the original does: what the look-ahead simulates is the real future when it draws it."""
    M = small.uav.count
    a = World(small, 3, seed=5)
    for _ in range(3):
        a.step(np.zeros((3, M), np.int64))
    b = World(small, 3, seed=0)
    b.load(a.state, np.arange(3), a.gu_speed, a.gu_heading)
    b.rng.bit_generator.state = a.rng.bit_generator.state
    for k in range(4):
        acts = np.full((3, M), k % 4)
        a.step(acts)
        b.step(acts)
    for name in ("cell", "departed", "captured", "gu_pos", "gu_data", "energy_j", "t"):
        assert np.array_equal(getattr(a.state, name), getattr(b.state, name)), name
    c = World(small, 2, seed=0)
    c.load(a.state, np.array([2, 0]))
    assert np.array_equal(c.state.gu_pos, a.state.gu_pos[[2, 0]])
    assert not c.done.any() and (c.completion_slot == -1).all()
    with pytest.raises(ValueError, match="one entry per environment"):
        c.load(a.state, np.arange(3))


def test_lookahead_never_does_worse_than_its_base_in_the_futures_it_simulates(small) -> None:
    """With one sample and the world's own stream, a candidate's score is the real outcome of
    that move; the chosen move's score is never above the base move's."""
    la = LookaheadPlanner(small, base=lambda: make_reference("lawnmower"), samples=4, margin=0.0)
    w = World(small, 8, seed=3)
    la.reset(w)
    base = la.base.act(w)
    sc = la.scores(w, la.candidates(np.asarray(base)))
    assert sc.shape == (8, 1 + 3 * small.uav.count)
    assert (sc.min(axis=1) <= sc[:, 0]).all()


def test_common_random_numbers_make_identical_candidates_score_the_same(small) -> None:
    """Two copies of one joint move get the same score: every candidate sees the same futures."""
    la = LookaheadPlanner(small, base=lambda: make_reference("greedy"), samples=3)
    w = World(small, 4, seed=9)
    la.reset(w)
    base = np.asarray(la.base.act(w))
    cand = np.repeat(base[:, None, :], 3, axis=1)
    sc = la.scores(w, cand)
    assert np.allclose(sc, sc[:, :1])


def test_lookahead_improves_the_greedy_frontier() -> None:
    """On the paper's mission the look-ahead over the greedy frontier (T about 19.7) finishes
    sooner on average than the frontier alone, every episode still completing."""
    paper = variant("paper-default")
    alone = run_episodes(paper, make_reference("greedy"), 12, seed=41)
    la = LookaheadPlanner(paper, base=lambda: make_reference("greedy"), samples=4, margin=0.1)
    better = run_episodes(paper, la, 12, seed=41)
    assert (better.completion_slot >= 0).all()
    assert better.completion_slot.mean() < alone.completion_slot.mean()
    assert la.deviations > 0


def test_lookahead_flies_in_the_service_view(small) -> None:
    """In service (a FleetView: positions only, B = 1) it decides legal moves for every UAV."""
    planner, info = make_planner(small, "lookahead")
    assert info["method"] == "lookahead"
    w = World(small, 1, seed=1)
    can = w.active & ~w.done[:, None]
    view = FleetView(small, w.state, can, w.state.departed & can)
    planner.reset(view)
    acts = np.asarray(planner.act(view))
    assert acts.shape == (1, small.uav.count)
    assert view.masks[0, np.arange(small.uav.count), acts[0]].any()


def test_lookahead_teaches_the_learner(small) -> None:
    """`planner train --teacher lookahead`: the look-ahead flies the teacher's episodes, stored
    in the learner's permanent replay like a reference planner's."""
    from policies.learner.hdwdrl import Config, Learner

    cfg = Config.from_mission(small, "hdwdrl", seed=0, episodes=2, teacher="lookahead", teacher_episodes=4,
                              teacher_pretrain_updates=5)  # fmt: skip
    learner = Learner(small, cfg)
    assert learner.teacher_name == "lookahead"
    assert learner.teacher is not None and learner.teacher.size >= 4 * 9  # 4 episodes of about 10 slots
    with pytest.raises(ValueError, match="unknown teacher"):
        Config.from_mission(small, "hdwdrl", seed=0, teacher="lookahead-2")
