"""Training the general policy (issue 25): the rows the rollouts give are what the fit needs, the
fit lowers its loss, and a whole (tiny) run writes a general checkpoint that flies any mission."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import ROOT, variant

from policies.experiments.general import (
    GeneralConfig,
    PricedLookahead,
    _tensors,
    fit_step,
    rollout_rows,
    train_general,
)
from policies.experiments.generator import draw
from policies.learner import checkpoint
from policies.learner.general_net import GeneralAgentNets
from policies.learner.general_obs import NEAREST_UAVS, NEAREST_USERS
from policies.learner.general_policy import GeneralPlanner, GeneralPolicy
from policies.planners.reference import make_planner
from sim_bridge.world.model import World

TINY = dict(rounds=1, missions=2, first_seed=16, episodes=1, samples=1, deviators=2, steps=6, eval_every=3,
            batch_missions=2, batch_rows=16, val_missions=1, val_first_seed=900_002, val_episodes=1,
            hidden=32)  # fmt: skip


def test_the_priced_lookahead_deviates_only_the_drawn_uavs() -> None:
    """Each slot the look-ahead's candidates are the base's joint move and three other moves of
    each drawn UAV, no other UAV's move changed."""
    m = draw(18)
    la = PricedLookahead(m, lambda: make_planner("lawnmower"), deviators=3, samples=1)
    base = np.zeros((2, m.uav.count), np.int64)
    cand = la.candidates(base)
    assert cand.shape == (2, 1 + 3 * 3, m.uav.count) and len(set(la.priced)) == 3
    changed = np.nonzero((cand != base[:, None, :]).any(axis=(0, 1)))[0]
    assert set(changed) == set(la.priced)
    assert (cand[:, 0] == base).all()


def test_rollout_rows_price_every_offered_move() -> None:
    """One mission's rows: every row's offered moves have finite costs (mean completion slots
    within the budget's reach), at least two moves are offered, and the observation arrays are
    the nearest sets' lengths, with the anchor's (the base's) move of each row."""
    m = draw(18)
    cfg = GeneralConfig(**TINY)
    rows = rollout_rows(m, lambda: make_planner("lawnmower"), cfg, seed=3)
    n = len(rows["cost"])
    assert n > 0 and rows["users"].shape == (n, NEAREST_USERS, 4) and rows["others"].shape == (n, NEAREST_UAVS, 4)
    assert rows["anchor"].shape == (n,) and set(np.unique(rows["anchor"])) <= {0, 1, 2, 3}  # the lawnmower's moves
    offered = rows["mask"]
    assert (offered.sum(-1) >= 2).all()
    c = rows["cost"][offered]
    assert np.isfinite(c).all() and (c >= 1).all() and (c <= m.slots_per_budget + 1 + 20).all()


def test_the_fit_lowers_its_loss_on_fixed_rows() -> None:
    """Fifty updates on the same rows of one mission lower the hinge (the cheapest moves come to
    lead) and the step head's error."""
    m = draw(18)
    cfg = GeneralConfig(**(TINY | {"lr": 3e-3}))
    rows = rollout_rows(m, lambda: make_planner("lawnmower"), cfg, seed=4)
    torch.manual_seed(0)
    policy = GeneralPolicy(GeneralAgentNets(hidden=32))
    opt = torch.optim.Adam(policy.nets.parameters(), lr=cfg.lr)
    batch = [_tensors(rows, np.arange(len(rows["cost"])))]
    first = fit_step(policy, batch, cfg, opt)
    for _ in range(50):
        last = fit_step(policy, batch, cfg, opt)
    assert last["hinge"] < first["hinge"] and last["step_weight"] < first["step_weight"]


def test_a_tiny_training_writes_a_general_checkpoint_that_flies_unseen_missions(tmp_path) -> None:
    """`train_general` with tiny settings: its checkpoint loads as a general policy, names the
    seeds it was trained and validated on, and flies a held-out mission of another size."""
    summary = train_general(tmp_path, GeneralConfig(**TINY), jobs=1, progress=False)
    policy, info = checkpoint.load_general(summary["best"])
    report = summary["rows_report"]  # what the policy makes of its own rows, from rows0.npz
    assert report["moves"] > 0 and 0 <= report["save_one_slot"] <= report["save_half_slot"] <= 1
    assert info["trained"]["generator_seeds"] == [16, 17] and info["trained"]["validation_seeds"] == [900_002] * 2
    assert json.loads((tmp_path / "train-general.json").read_text())["rounds"][0]["bases"][0] in (
        "lawnmower", "greedy", "coverage", "comm")  # fmt: skip
    held_out = draw(1_000_005)
    world = World(held_out, 1, seed=0)
    planner = GeneralPlanner(policy, held_out)
    planner.reset(world)
    acts = planner.act(world)
    assert acts.shape == (1, held_out.uav.count)


def test_the_deviation_loss_reads_a_score_lead_as_slots_saved() -> None:
    """Anchored, a move's score over the anchor's must equal the slots it saves (clipped to the
    cap, 0 inside the noise band): zero loss there; a move no better than the anchor's that
    leads it, or a saving move that does not lead, costs; a move not offered costs nothing."""
    from policies.experiments.general import _deviation_loss

    cfg = GeneralConfig(cost_cap_slots=1.0, min_gap_slots=0.05)
    base = torch.tensor([[0]])
    cost = torch.tensor([[10.0, 9.5, 12.0, 9.98]])  # saves 0.5, loses 2 (capped at 1), within the noise
    mask = torch.tensor([[True, True, True, True]])
    exact = torch.tensor([[3.0, 3.5, 2.0, 3.0]])
    assert float(_deviation_loss(exact, mask, cost, base, cfg)) == pytest.approx(0.0, abs=1e-7)
    for wrong in ([[3.0, 3.5, 3.5, 3.0]], [[3.0, 3.0, 2.0, 3.0]], [[3.0, 3.5, 2.0, 4.0]]):
        assert float(_deviation_loss(torch.tensor(wrong), mask, cost, base, cfg)) > 0.01
    hidden = torch.tensor([[True, True, False, True]])
    assert float(_deviation_loss(torch.tensor([[3.0, 3.5, 9.0, 3.0]]), hidden, cost, base, cfg)) == pytest.approx(0.0)


def test_zero_shot_compares_with_the_best_reference_in_hindsight(tmp_path) -> None:
    """`zero_shot` on a held-out generated mission and a shipped one: every reference planner and
    the general policy fly the same episodes; the best reference is the lowest of the four, the
    margin the general T minus it, and the files (csv, json, png) hold those rows."""
    from policies.experiments.general import write_zero_shot, zero_shot
    from policies.learner.general_policy import ANCHORS

    torch.manual_seed(0)
    path = checkpoint.save_general(tmp_path / "g.pt", GeneralPolicy(GeneralAgentNets(hidden=32).eval(),
                                                                    anchor_margin=100.0))  # fmt: skip
    small = tmp_path / "small.toml"
    small.write_text((ROOT / "missions" / "small.toml").read_text())
    rows = zero_shot(path, ["gen:1000003", str(small)], episodes=2, seed=1000, jobs=1, progress=False)
    assert [r["name"] for r in rows] == ["gen-1000003", variant("small").mission.name]
    for r in rows:
        best = min(r[f"{n}_T"] for n in ANCHORS)
        assert r["best_reference_T"] == best and r["margin"] == pytest.approx(r["general_T"] - best)
        assert r["deviations"] == 0 and r["general_T"] == r[f"{r['anchor']}_T"]  # a margin nothing reaches
    s = write_zero_shot(rows, tmp_path / "out")
    assert s["missions"] == 2 and s["strictly_below"] == 0.0
    assert (tmp_path / "out" / "zero-shot.png").stat().st_size > 1000
    assert len(json.loads((tmp_path / "out" / "zero-shot.json").read_text())["missions"]) == 2


def test_zero_shot_refuses_a_per_mission_checkpoint_in_one_line(capsys) -> None:
    """`planner zero-shot --policy` of a per-mission checkpoint: one line, exit 2, nothing flown."""
    from planner.cli import main

    assert main(["zero-shot", "--policy", str(ROOT / "policies" / "checkpoints" / "small-hdwdrl.pt"),
                 "--held-out", "1"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a general policy" in err[0]


def test_a_fine_tune_trains_the_heads_and_keeps_what_validates_best(tmp_path) -> None:
    """`planner train --init` on one mission: rows priced on the mission, the heads fitted on the
    frozen encoder, and the kept policy validates at or below the policy as it came (which is
    kept, weights and all, when no fit beats it); the checkpoint is a general one that says what
    it was fine-tuned for, and flies any mission still."""
    from policies.experiments.general import FineTuneConfig, fine_tune

    torch.manual_seed(0)
    init = checkpoint.save_general(tmp_path / "g.pt", GeneralPolicy(GeneralAgentNets(hidden=32).eval(),
                                                                    anchor_margin=0.5))  # fmt: skip
    small = variant("small")
    cfg = FineTuneConfig(episodes=4, chunk=2, deviators=2, samples=1, steps=30, batch_rows=32, val_episodes=4)
    s = fine_tune(small, init, tmp_path / "ft", cfg, jobs=1, progress=False)
    assert s["rows"] > 0 and s["best_T"] <= s["start_T"] + 1e-9
    assert set(s["by_anchor_margin"]) == {f"{a:g}" for a in cfg.anchor_margins}
    before, _ = checkpoint.load_general(init)
    after, info = checkpoint.load_general(s["best"])
    assert info["fine_tuned"]["mission"] == small.mission.name and info["fine_tuned"]["anchor"] == s["anchor"]
    old, new = before.nets.state_dict(), after.nets.state_dict()
    assert all(torch.equal(old[k], new[k]) for k in old if k.startswith("encoder."))  # frozen
    heads_moved = any(not torch.equal(old[k], new[k]) for k in old if not k.startswith("encoder."))
    assert heads_moved == s["fine_tuned"]  # kept a fit, or the policy exactly as it came
    assert s["anchor_margin"] == (after.anchor_margin if s["fine_tuned"] else 0.5)
    held_out = draw(1_000_005)
    world = World(held_out, 1, seed=0)
    planner = GeneralPlanner(after, held_out)
    planner.reset(world)
    assert planner.act(world).shape == (1, held_out.uav.count)


@pytest.mark.parametrize("extra,says", [
    (["--method", "static"], "--method static cannot start from it"),
    (["--set", "lr_dqn=1e-3"], "a setting of the per-mission learner"),
    (["--resume", "somewhere"], "takes no --resume"),
])  # fmt: skip
def test_train_init_refuses_what_a_fine_tune_cannot_take_in_one_line(extra, says, capsys, tmp_path) -> None:
    """`planner train --init general` with a per-mission option: one line naming it, exit 2."""
    from planner.cli import main

    argv = ["train", "--init", "general", "--mission", "small", "--out", str(tmp_path / "o"), *extra]
    if "--resume" in extra:
        argv = ["train", "--init", "general", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0]


def test_train_init_refuses_a_per_mission_checkpoint_in_one_line(capsys, tmp_path) -> None:
    """`--init FILE` of a per-mission checkpoint: one line, exit 2, before any rollout."""
    from planner.cli import main

    pt = ROOT / "policies" / "checkpoints" / "small-hdwdrl.pt"
    assert main(["train", "--init", str(pt), "--mission", "small", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a general policy" in err[0]
