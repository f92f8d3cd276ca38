"""Learning from a teacher (DQfD): the reference planner's episodes, the choice of teacher,
and a pre-trained policy that flies like its teacher before any episode of its own."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.learner.hdwdrl import TEACHER_CANDIDATES, Config, Learner, best_reference
from policies.learner.policy import LearnedPlanner
from policies.planners.reference import make_planner
from policies.planners.rollout import run_episodes
from sim_bridge.world.model import World


def _teacher_learner(mission, **over) -> Learner:
    cfg = Config.from_mission(mission, "hdwdrl", seed=0, **{"teacher": "lawnmower", "teacher_episodes": 8, **over})
    return Learner(mission, cfg)


def _agreement(learner: Learner) -> float:
    """Share of the teacher's flown moves that the greedy scalarised Q also picks (legal moves only)."""
    t = learner.teacher
    d = torch.from_numpy(t.data[:, : t.size])
    f = t.fields
    with torch.no_grad():
        q = learner.agent.q(d[..., f["obs"]])
    s = torch.einsum("mnh,mnha->mna", d[..., f["w"]], q).masked_fill(d[..., f["mask"]] < 0.5, -1e9)
    same = (s.argmax(-1) == d[..., f["action"]][..., 0].long()).float()
    flown = d[..., f["flown"]][..., 0]
    return float((same * flown).sum() / flown.sum())


def test_teacher_replay_holds_the_teachers_own_episodes(small) -> None:
    """The stored moves are the ones the lawnmower flies on the teacher seed, slot by slot, and
    every flown move is legal under the mask that UAV was offered in the priority order."""
    learner = _teacher_learner(small)
    t = learner.teacher
    world = World(small, 8, seed=learner.cfg.teacher_seed, stop_at_completion=False)
    planner = make_planner("lawnmower")
    planner.reset(world)
    expected = []
    while not world.done.all():
        live = ~world.done
        a = planner.act(world)
        world.step(a)
        expected.append(a[live])
    expected = np.concatenate(expected)  # (rows, M)
    f = t.fields
    assert t.size == len(expected)
    stored = t.data[:, : t.size, f["action"]][..., 0].T  # (rows, M)
    np.testing.assert_array_equal(stored, expected)
    flown = t.data[:, : t.size, f["flown"]][..., 0] > 0.5
    legal = np.take_along_axis(t.data[:, : t.size, f["mask"]], stored.T[..., None].astype(np.int64), -1)[..., 0]
    assert flown.any()
    assert (legal[flown] > 0.5).all()


def test_pretraining_makes_the_policy_fly_like_its_teacher(small) -> None:
    """Before any episode of its own, the pre-trained fleet agrees with the lawnmower on almost
    every move it was shown, and completes the mission within a slot of it on unseen episodes."""
    learner = _teacher_learner(small, teacher_pretrain_updates=800)
    before = _agreement(learner)
    learner.pretrain()
    after = _agreement(learner)
    assert after >= 0.97 > before
    lawn = run_episodes(small, make_planner("lawnmower"), 20, seed=99).means()
    pupil = run_episodes(small, LearnedPlanner(learner.agent, small), 20, seed=99).means()
    assert pupil["success_rate"] == 1.0
    assert pupil["completion_slot"] <= lawn["completion_slot"] + 1.0


def test_auto_teacher_is_the_best_reference_planner(small) -> None:
    """'auto' picks the candidate with the most successes, then the shortest mean T."""
    seed = 31
    scores = {}
    for name in TEACHER_CANDIDATES:
        m = run_episodes(small, make_planner(name, seed=seed), 16, seed).means()
        t = m["completion_slot"]
        scores[name] = (m["success_rate"], -t if np.isfinite(t) else -np.inf)
    best = max(scores.values())
    chosen = best_reference(small, seed)
    assert scores[chosen] == best
    assert chosen == next(n for n in TEACHER_CANDIDATES if scores[n] == best)  # ties: the earlier name


@pytest.mark.parametrize(
    ("over", "expect"),
    [
        ({"teacher": "oracle"}, "unknown teacher 'oracle'"),
        ({"teacher": "auto", "n_step": 3}, "needs n_step = 1"),
        ({"teacher": "greedy", "teacher_episodes": 0}, "teacher_episodes must be positive"),
    ],
)
def test_bad_teacher_settings_are_refused(small, over: dict, expect: str) -> None:
    with pytest.raises(ValueError, match=expect):
        Config.from_mission(small, "hdwdrl", **over)


def test_teacher_replay_is_bounded_by_the_replay_size(small) -> None:
    """A long teacher run never holds more rows than the learner's own replay: memory stays bounded
    on large missions, and the rows kept are a random subset, not only the first slots."""
    learner = _teacher_learner(small, teacher_episodes=64, replay_size=300)
    t = learner.teacher
    assert t.size == t.capacity == 300
    slots_left = t.data[0, :, t.fields["done"]][:, 0]
    assert slots_left.sum() > 0  # some episode ends were kept: not just the first 300 rows
