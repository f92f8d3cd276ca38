"""The mission-agnostic policy as it flies (issue 25): one set of weights on any mission, its
checkpoint written and read back exactly, and everything else refused with one line."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
from conftest import variant

from policies import registry
from policies.experiments.general import trained_ranges
from policies.experiments.generator import draw
from policies.learner import checkpoint
from policies.learner.errors import CheckpointError
from policies.learner.general_net import GeneralAgentNets, episode_actor
from policies.learner.general_policy import GeneralPlanner, GeneralPolicy, outside_ranges
from policies.planners.rollout import run_episodes
from sim_bridge.world.mission import mission_from_dict, mission_to_dict
from sim_bridge.world.model import World


def _policy(seed: int = 0) -> GeneralPolicy:
    torch.manual_seed(seed)
    return GeneralPolicy(GeneralAgentNets(hidden=64).eval(), episode_actor(16))


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[GeneralPolicy, object]:
    policy = _policy()
    path = checkpoint.save_general(tmp_path_factory.mktemp("general") / "general.pt", policy, {"trained": "test"})
    return policy, path


def test_one_network_flies_missions_of_every_size() -> None:
    """The same weights fly the small mission (2 UAVs, 5 x 5) and two generated ones to the end
    of their budgets in the world model: every slot a move per UAV, and the weights w_t each
    UAV decided with are a distribution over the two tasks."""
    policy = _policy()
    for m in (variant("small"), draw(3), draw(11)):
        planner = GeneralPlanner(policy, m)
        world = World(m, 2, seed=1)
        planner.reset(world)
        for _ in range(4):
            acts = planner.act(world)
            assert acts.shape == (2, m.uav.count) and set(np.unique(acts)) <= {0, 1, 2, 3}
            w = planner.weights
            assert w.shape == (2, m.uav.count, 2) and np.allclose(w.sum(-1), 1.0) and (w >= 0).all()
            world.step(acts)
        r = run_episodes(m, planner, 2, seed=5)
        assert r.completion_slot.shape == (2,)


def test_the_move_is_the_best_legal_one_on_the_fused_scores() -> None:
    """What the planner flies is, UAV by UAV in priority order, the legal move with the highest
    <w_t, Q>: recomputed from the scores and the masks the view offered."""
    m = draw(7)
    planner = GeneralPlanner(_policy(2), m)
    world = World(m, 3, seed=2)
    planner.reset(world)
    world.step(planner.act(world))
    scores = planner.scores(world)
    offered: list[np.ndarray] = []

    def record(k: int, mask: np.ndarray) -> np.ndarray:
        offered.append(mask.copy())
        return np.where(mask, scores[:, k], -np.inf).argmax(axis=1)

    expected = world.decide(record)
    assert np.array_equal(planner.act(world), expected)
    for k, mask in enumerate(offered):
        can = mask.any(axis=1)  # a UAV waiting on the ground is offered nothing (it holds)
        assert mask[np.arange(3), expected[:, k]][can].all()  # never a move the mask forbids


def test_a_saved_general_policy_reads_back_the_same(saved) -> None:
    """save_general then load_general: the same Q-values, step weights and alpha_k."""
    policy, path = saved
    back, info = checkpoint.load_general(path)
    assert info["kind"] == "general" and info["trained"] == "test" and checkpoint.is_general(path)
    m = draw(5)
    world = World(m, 2, seed=0)
    alpha = policy.alpha(m)
    assert back.alpha(m) == pytest.approx(alpha, abs=1e-7)
    for a, b in zip(policy.q_and_weights(world.state, m, alpha), back.q_and_weights(world.state, m, alpha),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)


def test_a_checkpoint_of_another_layout_is_refused_by_name(saved, tmp_path) -> None:
    """A general checkpoint written for another observation layout: one line naming its layout
    and the one this version reads."""
    _, path = saved
    pt, meta = checkpoint.paths(path)
    old = tmp_path / "old.pt"
    old.write_bytes(pt.read_bytes())
    info = json.loads(meta.read_text()) | {"layout": "general-2"}
    old.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match=r"layout 'general-2', but this version reads 'general-3'") as exc:
        checkpoint.load_general(old)
    assert "\n" not in str(exc.value)


def test_general_and_per_mission_checkpoints_are_never_mixed_up(saved) -> None:
    """A general checkpoint given where a per-mission one is read, and the other way round: one
    line each saying which it is."""
    _, path = saved
    small = variant("small")
    with pytest.raises(CheckpointError, match="the general policy"):
        checkpoint.load_policy(path, small)
    with pytest.raises(CheckpointError, match="not a general policy"):
        checkpoint.load_general(checkpoint.shipped(small))


def test_corrupt_general_weights_are_refused(saved, tmp_path) -> None:
    """Weights that do not match their metadata's digest: refused, one line."""
    _, path = saved
    pt, meta = checkpoint.paths(path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(pt.read_bytes()[:-10] + b"0123456789")
    bad.with_suffix(".json").write_text(meta.read_text())
    with pytest.raises(CheckpointError, match="do not match"):
        checkpoint.load_general(bad)


def test_a_mission_without_a_policy_flies_the_general_one(saved, monkeypatch, caplog) -> None:
    """`--method hdwdrl` on a mission no policy was shipped for: the general policy, and one log
    line saying so; `--policy general.pt` on any mission: the same planner."""
    _, path = saved
    monkeypatch.setattr(checkpoint, "shipped_general", lambda: path)
    m = draw(21)
    with caplog.at_level(logging.INFO, logger="planner"):
        planner, info = registry.make_planner(m, "hdwdrl")
    assert isinstance(planner, GeneralPlanner) and info["general"] and info["policy"] == str(path)
    assert sum("flying the general policy" in r.getMessage() for r in caplog.records) == 1
    planner, info = registry.make_planner(variant("small"), policy=str(path))
    assert isinstance(planner, GeneralPlanner)
    with pytest.raises(registry.PlannerError, match="not static"):
        registry.make_planner(m, "static", policy=str(path))


def test_a_mission_outside_the_trained_ranges_flies_and_says_so_once(caplog) -> None:
    """A 30 x 30 grid with 40 UAVs is outside the generator's ranges: the planner names what is
    outside, once, and flies it all the same."""
    d = mission_to_dict(draw(2))
    d["area"] |= {"width_m": 3000.0, "height_m": 3000.0}
    d["uav"]["count"] = 40
    m = mission_from_dict(d)
    ranges = trained_ranges()
    assert {s.split(" ")[0] for s in outside_ranges(m, ranges)} >= {"grid", "fleet"}
    assert outside_ranges(draw(2), ranges) == [] and outside_ranges(m, None) == []
    policy = _policy()
    policy.ranges = ranges
    with caplog.at_level(logging.WARNING, logger="planner"):
        planner = GeneralPlanner(policy, m)
        world = World(m, 1, seed=0)
        planner.reset(world)
        for _ in range(2):
            world.step(planner.act(world))
    lines = [r.getMessage() for r in caplog.records if "outside what the general policy" in r.getMessage()]
    assert len(lines) == 1 and "fleet 40 (trained 2-24)" in lines[0]


def test_an_anchored_policy_flies_its_anchor_until_a_move_leads_it_by_the_margin() -> None:
    """Anchored on the lawnmower with a margin no score reaches, the policy flies the lawnmower's
    episodes slot for slot (the same T, no deviation); with a margin of 0 an untrained network
    leaves it somewhere, and each move it flew instead led the lawnmower's by more than 0."""
    from policies.planners.reference import make_planner

    m = draw(7)
    ref = run_episodes(m, make_planner("lawnmower", 0), 3, seed=2).completion_slot
    never = GeneralPlanner(GeneralPolicy(_policy().nets, anchor_margin=1e6), m, anchor="lawnmower")
    np.testing.assert_array_equal(run_episodes(m, never, 3, seed=2).completion_slot, ref)
    assert never.anchor_name == "lawnmower" and never.deviations == 0
    eager = GeneralPlanner(GeneralPolicy(_policy().nets, anchor_margin=0.0), m, anchor="lawnmower")
    world = World(m, 2, seed=1)
    masks = np.zeros((2, m.uav.count, 4), bool)
    decide = world.decide

    def recording(scores):  # the policy's own decision, as the loop it stands for, with its masks
        def c(k, mask):
            masks[:, k] = mask
            return np.where(mask, scores[:, k], -np.inf).argmax(axis=1)

        return decide(c)

    world.decide_greedy = recording
    eager.reset(world)
    deviated = 0
    for _ in range(6):
        acts = eager.act(world)
        base = eager.last_anchor
        scores = eager.scores(world, base)
        lead = scores - np.take_along_axis(scores, base[..., None], -1)
        flown = np.take_along_axis(lead, acts[..., None], -1)[..., 0]
        legal = np.take_along_axis(masks, base[..., None], -1)[..., 0]
        moved = (acts != base) & legal  # where the anchor's move was offered and not flown
        assert (flown[moved] > 0).all()
        deviated += int(moved.sum())
        world.step(acts)
    assert deviated > 0 and eager.deviations >= deviated


def test_the_anchor_is_the_best_reference_on_the_mission() -> None:
    """`choose_anchor` flies each reference planner in the world model and picks the lowest mean T:
    its scores are those of the planners flown here on the same episodes (a miss counts as the
    budget's end + 1)."""
    from policies.learner.general_policy import ANCHORS, choose_anchor
    from policies.planners.reference import make_planner

    m = draw(7)
    name, scores = choose_anchor(m, episodes=2)
    for n in ANCHORS:
        t = run_episodes(m, make_planner(n, 0), 2, seed=0).completion_slot
        assert scores[n] == pytest.approx(np.where(t >= 0, t, m.slots_per_budget + 1).mean())
    assert set(scores) == set(ANCHORS) and scores[name] == min(scores.values())


def test_a_general_checkpoint_keeps_its_anchor_margin_and_refuses_a_bad_one(tmp_path) -> None:
    """The margin validated in training is written and read back; a negative one is refused."""
    policy = GeneralPolicy(_policy().nets, anchor_margin=0.5)
    path = checkpoint.save_general(tmp_path / "anchored.pt", policy)
    assert checkpoint.load_general(path)[0].anchor_margin == 0.5
    meta = checkpoint.paths(path)[1]
    meta.write_text(json.dumps(json.loads(meta.read_text()) | {"anchor_margin": -1}))
    with pytest.raises(CheckpointError, match="anchor_margin -1"):
        checkpoint.load_general(path)


def test_the_shipped_general_policy_flies_a_mission_without_its_own(tmp_path, capsys, caplog) -> None:
    """What an operator sees with a mission of their own (a generated one: no policy was shipped
    for it): `planner evaluate --method hdwdrl` flies the shipped general policy to completion,
    with one log line saying so and naming the reference planner it flies on; `export-plan`
    plans it the same way. The shipped checkpoint reads this version's layout and is <= 5 MB."""
    from planner.cli import main

    pt, _ = checkpoint.paths(checkpoint.shipped_general())
    assert pt.stat().st_size <= 5 * 2**20
    checkpoint.load_general(pt)
    assert main(["generate", "--seed", "1000030", "--out", str(tmp_path)]) == 0
    mission = next(tmp_path.glob("gen-1000030.toml"))
    capsys.readouterr()
    with caplog.at_level(logging.INFO, logger="planner"):
        code = main(["evaluate", "--mission", str(mission), "--method", "hdwdrl", "--episodes", "2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["success_rate"] == 1.0
    said = [r.getMessage() for r in caplog.records]
    assert sum("flying the general policy" in s for s in said) == 1
    assert sum("flies on the" in s for s in said) == 1
    plans = tmp_path / "plans"
    assert main(["export-plan", "--mission", str(mission), "--method", "hdwdrl", "--out", str(plans)]) == 0
    assert len(list(plans.glob("*.plan"))) == draw(1_000_030).uav.count
