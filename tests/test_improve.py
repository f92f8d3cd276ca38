"""Rollout policy iteration (policies/experiments/improve.py): the costs it measures, the fit, the selection.

On the ``small`` mission (2 UAVs, 5 x 5 cells) so that rollouts take seconds.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from planner.cli import main
from policies.experiments.improve import ImproveConfig, fit, improve, rollout_costs, validation_T
from policies.learner import checkpoint
from policies.learner.lookahead import DEFICIT_PENALTY
from sim_bridge.world.mission import load_mission

MISSION = "missions/small.toml"


@pytest.fixture(scope="module")
def small():
    return load_mission(MISSION)


@pytest.fixture(scope="module")
def rows(small):
    return rollout_costs(small, checkpoint.shipped(small), episodes=6, seed=11, samples=2)


def test_every_row_prices_the_moves_a_uav_was_offered(small, rows):
    """Each row is one UAV's decision with a choice: at least two legal moves, each priced by a
    simulated completion slot no earlier than the next slot and no later than the budget's end
    plus the penalty of a mission that never completes."""
    n = len(rows["uav"])
    assert n > 0
    assert rows["x"].shape == (n, checkpoint.load_policy(checkpoint.shipped(small), small)[0].obs_dim)
    assert rows["w"].shape == (n, 2) and np.allclose(rows["w"].sum(-1), 1.0, atol=1e-5)
    assert (rows["mask"].sum(-1) >= 2).all()
    legal = rows["cost"][rows["mask"]]
    assert np.isfinite(legal).all()
    # a future that never completes scores the end of its horizon (at most two budgets from the
    # start) plus the penalty of both thresholds' deficits (each at most 1)
    assert legal.min() >= 1 and legal.max() <= 2 * small.slots_per_budget + 1 + 2 * DEFICIT_PENALTY
    assert set(np.unique(rows["uav"])) <= set(range(small.uav.count))


def test_moves_differ_in_cost(rows):
    """The rollouts tell moves apart: in some decisions one legal move costs a slot or more
    than another (a table of ties would teach nothing)."""
    c = np.where(rows["mask"], rows["cost"], np.nan)
    spread = np.nanmax(c, -1) - np.nanmin(c, -1)
    assert (spread >= 1).any()


def test_the_fit_teaches_the_cheapest_move(small, rows):
    """Given costs that make one random legal move per decision a slot cheaper than the others,
    the fitted policy picks that move in (nearly) every decision it was fitted on; before the
    fit it agrees about as often as chance."""
    agent, _ = checkpoint.load(checkpoint.shipped(small), small)
    rng = np.random.default_rng(0)
    mask = rows["mask"]
    target = np.array([rng.choice(np.flatnonzero(m)) for m in mask])
    cost = np.full(mask.shape, 12.0, np.float32)
    cost[np.arange(len(target)), target] = 11.0
    data = {**rows, "cost": cost}

    def agreement() -> float:
        s = np.empty(mask.shape)
        for m in range(agent.n_agents):
            i = np.flatnonzero(rows["uav"] == m)
            x = np.zeros((len(i), agent.n_agents, rows["x"].shape[1]), np.float32)
            x[:, m] = rows["x"][i]
            w = np.zeros((len(i), agent.n_agents, 2))
            w[:, m] = rows["w"][i]
            s[i] = np.einsum("nh,nha->na", rows["w"][i], agent.q_values(x, w)[:, m])
        return float((np.where(mask, s, -np.inf).argmax(-1) == target).mean())

    before = agreement()
    cfg = ImproveConfig(steps=400, eval_every=400, lr=1e-3, anchor=0.0, batch_size=64)
    calls = []
    t, history = fit(agent, data, cfg, validate=lambda a: calls.append(1) or -len(calls))
    assert before < 0.7
    assert agreement() > 0.9
    assert [h["step"] for h in history] == [0, 400] and t == -2  # validated before and after, kept the better


def test_improve_keeps_only_what_validates_better(small, tmp_path):
    """One short round on ``small``: the policy written as best.pt flies the validation
    episodes in exactly the T reported for it, and that T is no worse than the start's."""
    cfg = ImproveConfig(rounds=1, episodes=8, samples=2, steps=60, eval_every=30, val_episodes=30)
    s = improve(small, checkpoint.shipped(small), tmp_path, cfg, jobs=1)
    assert s["best_T"] <= s["start_T"]
    agent, info = checkpoint.load(s["best"], small)
    assert validation_T(small, agent, cfg.val_episodes, cfg.val_seed) == pytest.approx(s["best_T"])
    assert info["improve_validation_T"] == pytest.approx(s["best_T"])
    logged = (tmp_path / "improve.csv").read_text().splitlines()
    assert logged[0] == "round,step,validation_T,hinge" and len(logged) == 2 + 2  # start + two validations
    assert json.loads((tmp_path / "improve.json").read_text())["best_T"] == pytest.approx(s["best_T"])
    assert (tmp_path / "improve.png").stat().st_size > 0


@pytest.mark.parametrize(
    ("policy", "says"),
    [("nowhere.pt", "no such checkpoint"), ("policies/checkpoints/paper-default-hdwdrl.pt", "paper-default")],
)
def test_improve_refuses_a_checkpoint_it_cannot_use(policy, says, tmp_path, capsys):
    """A missing checkpoint, or one trained for another mission: exit status 2 and one line
    naming the problem, before any rollout (nothing is written)."""
    rc = main(["improve", "--mission", MISSION, "--policy", policy, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and says in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_improve_refuses_zero_rounds(tmp_path, capsys):
    """--rounds 0 is a usage error (exit status 2), not an empty run."""
    with pytest.raises(SystemExit) as exc:
        main(["improve", "--mission", MISSION, "--rounds", "0", "--out", str(tmp_path / "o")])
    assert exc.value.code == 2 and "--rounds" in capsys.readouterr().err
