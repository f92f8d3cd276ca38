"""HDWDRL's parts against the paper's formulas, and the ablations removing what they name."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.learner.config import Config
from policies.learner.hdwdrl import epsilon_at, train
from policies.learner.methods import METHODS
from policies.learner.networks import EpisodeActor, EpisodeCritic, HdwdrlAgent, MultiHeadQ, StepWeightNet
from policies.learner.observation import local_state_dim
from policies.learner.weighting import fuse, mixing_coefficient, normalize, step_target


def test_every_hyper_parameter_comes_from_the_mission(paper) -> None:
    cfg = Config.from_mission(paper, "hdwdrl")
    t = paper.training
    for name in (
        "gamma",
        "softmax_tau",
        "lr_dqn",
        "replay_size",
        "target_update_steps",
        "delta_0",
        "epsilon_decay_slots",
    ):
        assert getattr(cfg, name) == getattr(t, name)
    assert cfg.reward_scale == 100


def test_only_the_increment_reward_is_scaled(paper) -> None:
    """x H W makes a new cell worth 1; the literal C(t), R(t) rewards are already in [0, 1]."""
    from conftest import variant

    literal = variant("paper-default", task={"reward": "ratio"})
    assert Config.from_mission(literal, "hdwdrl").reward_scale == 1.0
    assert Config.from_mission(paper, "hdwdrl").reward_scale == paper.area.rows * paper.area.cols


def test_unknown_method_and_bad_learning_rate(paper) -> None:
    with pytest.raises(ValueError, match="unknown method"):
        Config.from_mission(paper, "ppo")
    with pytest.raises(ValueError, match="lr_dqn must be positive"):
        Config.from_mission(paper, "hdwdrl", lr_dqn=-1e-3)


def test_network_shapes_and_ranges() -> None:
    q = MultiHeadQ(6, 261, 64)
    out = q(torch.randn(6, 32, 261))
    assert out.shape == (6, 32, 2, 4)
    net = StepWeightNet(6, 268, 64, tau=0.5)
    w = net(torch.randn(6, 32, 268))
    assert w.shape == (6, 32, 2)
    assert torch.allclose(w.sum(-1), torch.ones(6, 32)) and (w > 0).all()
    a = EpisodeActor(32)(torch.rand(16, 4))
    assert a.shape == (16,) and ((a > 0) & (a < 1)).all()
    v = EpisodeCritic(32)(torch.rand(16, 4), a)
    assert v.shape == (16,)


def test_temperature_sharpens_the_step_weights() -> None:
    """Softmax(f / tau): the same logits give a more decided weight at a lower temperature."""
    torch.manual_seed(0)
    net = StepWeightNet(1, 10, 16, tau=1.0)
    x = torch.randn(1, 50, 10)
    soft = net(x)
    net.tau = 0.25
    sharp = net(x)
    assert (sharp.max(-1).values >= soft.max(-1).values - 1e-7).all()
    logits = net.net(x)
    assert torch.allclose(sharp, torch.softmax(logits / 0.25, -1))


def test_ensemble_members_are_independent() -> None:
    """Each UAV has its own decision module: changing UAV 0's input leaves UAV 1's Q alone."""
    q = MultiHeadQ(2, 5, 8)
    x = torch.randn(2, 3, 5)
    y = x.clone()
    y[0] += 1.0
    assert not torch.allclose(q(x)[0], q(y)[0])
    assert torch.allclose(q(x)[1], q(y)[1])


def test_mixing_coefficient_by_hand(paper) -> None:
    """delta_t = clip(delta_0 + beta |R - C|, delta_min, delta_max)."""
    cfg = Config.from_mission(paper, "hdwdrl")
    # The paper's numbers: delta_0 = delta_max = 0.45, so delta is 0.45 whatever the imbalance.
    assert np.allclose(mixing_coefficient(cfg, np.array([0.1, 0.9]), np.array([0.9, 0.9])), [0.45, 0.45])
    cfg2 = Config.from_mission(paper, "hdwdrl", delta_0=0.2, delta_min=0.15, delta_max=0.45)
    # d = |0.7 - 0.2| = 0.5 -> 0.2 + 0.1 = 0.3 ; d = 0 -> 0.2 ; d = 2 (impossible, clipped) -> 0.45
    got = mixing_coefficient(cfg2, np.array([0.3, 0.5, 0.0]), np.array([0.8, 0.5, 2.0]))
    assert np.allclose(got, [0.3, 0.2, 0.45])
    cfg3 = Config.from_mission(paper, "hdwdrl", delta_0=0.0, delta_beta=0.1)
    assert np.allclose(mixing_coefficient(cfg3, np.array([0.5]), np.array([0.6])), [0.15])  # clipped up


def test_fusion_by_hand() -> None:
    """w = Normalize(0.55 [0.7, 0.3] + 0.45 [0.2, 0.8]) = [0.475, 0.525]."""
    w = fuse(np.array([0.7, 0.3]), np.array([0.2, 0.8]), np.array(0.45))
    assert np.allclose(w, [0.475, 0.525])
    assert np.allclose(fuse(np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]]), np.array([0.15])), [[0.85, 0.15]])


def test_step_target_by_hand(paper) -> None:
    """Reward [2, 0] -> G = [1, 0]; deficits [0.7, 0.4] -> b = [7/11, 4/11]; w_ep = [0.6, 0.4]."""
    cfg = Config.from_mission(paper, "hdwdrl")  # lambdas 0.4, 0.4, 0.2
    tgt = step_target(cfg, np.array([[2.0, 0.0]]), np.float64(0.3), np.float64(0.6), np.array([[0.6, 0.4]]))
    expect = np.array([0.4 + 0.4 * 7 / 11 + 0.2 * 0.6, 0.4 * 4 / 11 + 0.2 * 0.4])
    assert np.allclose(tgt, [expect / expect.sum()])
    # a step with no reward: G drops out
    tgt0 = step_target(cfg, np.array([[0.0, 0.0]]), np.float64(0.3), np.float64(0.6), np.array([[0.6, 0.4]]))
    e0 = np.array([0.4 * 7 / 11 + 0.2 * 0.6, 0.4 * 4 / 11 + 0.2 * 0.4])
    assert np.allclose(tgt0, [e0 / e0.sum()])


def test_normalize() -> None:
    assert np.allclose(normalize(np.array([3.0, 1.0])), [0.75, 0.25])
    assert np.allclose(normalize(np.array([0.0, 0.0])), [0.5, 0.5])
    assert np.allclose(normalize(np.array([0.0, 0.0]), empty="zero"), [0, 0])


def test_epsilon_schedule(paper) -> None:
    """eps_t = 1 - t/7500 (1 - 0.0025), then held at 0.0025."""
    cfg = Config.from_mission(paper, "hdwdrl")
    assert epsilon_at(cfg, 0) == 1.0
    assert np.isclose(epsilon_at(cfg, 3750), 1 - 0.5 * 0.9975)
    assert np.isclose(epsilon_at(cfg, 7500), 0.0025) and np.isclose(epsilon_at(cfg, 10**6), 0.0025)


@pytest.mark.parametrize("method", METHODS)
def test_methods_have_exactly_their_parts(small, method: str) -> None:
    cfg = Config.from_mission(small, method)
    agent = HdwdrlAgent(cfg, small.uav.count, local_state_dim(small))
    assert (agent.actor is not None) == (method in ("hdwdrl", "hdwdrl-no-sws"))
    assert (agent.critic is not None) == (method in ("hdwdrl", "hdwdrl-no-sws"))
    assert (agent.step_net is not None) == (method in ("hdwdrl", "hdwdrl-no-eac"))
    q_in = agent.q.backbone[0][0].weight.shape[1]
    assert q_in == local_state_dim(small) + (2 if method == "dynamic" else 0)


def _short(small, method: str, episodes: int = 4, seed: int = 0):
    cfg = Config.from_mission(small, method, seed=seed, episodes=episodes, eval_every=0, learning_starts=16)
    return train(small, cfg, progress=False)


def test_no_eac_never_moves_the_episode_weight(small) -> None:
    """Without the episode-level actor-critic alpha stays 0.5 in every episode; with it, it moves."""
    res = _short(small, "hdwdrl-no-eac", episodes=5)
    assert all(r["alpha"] == 0.5 for r in res.episodes)
    assert all(np.isnan(r["loss_actor"]) for r in res.episodes)
    full = _short(small, "hdwdrl", episodes=5)
    assert len({round(r["alpha"], 6) for r in full.episodes}) > 1
    assert all(np.isfinite(r["loss_actor"]) for r in full.episodes)


def test_actor_weights_change_only_with_eac(small) -> None:
    cfg = Config.from_mission(small, "hdwdrl", seed=0, episodes=3, eval_every=0, learning_starts=16)
    torch.manual_seed(0)
    before = HdwdrlAgent(cfg, 2, local_state_dim(small)).actor.state_dict()
    after = train(small, cfg, progress=False).agent.actor.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_no_sws_uses_the_episode_weight_alone(small) -> None:
    """Without step-wise supervision w_t = w_ep: the mean w_cov of an episode is its alpha."""
    res = _short(small, "hdwdrl-no-sws", episodes=4)
    for r in res.episodes:
        assert np.isclose(r["w_cov_mean"], r["alpha"])
        assert np.isnan(r["loss_step"])
    full = _short(small, "hdwdrl", episodes=4)
    assert all(np.isfinite(r["loss_step"]) for r in full.episodes)
    assert any(not np.isclose(r["w_cov_mean"], r["alpha"]) for r in full.episodes)


def test_static_keeps_its_fixed_weight(small) -> None:
    res = _short(small, "static", episodes=3)
    for r in res.episodes:
        assert r["alpha"] == small.training.static_weight_cov
        assert np.isclose(r["w_cov_mean"], small.training.static_weight_cov)


def test_seeded_training_is_reproducible(small) -> None:
    a, b = _short(small, "hdwdrl", episodes=4, seed=7), _short(small, "hdwdrl", episodes=4, seed=7)
    for ra, rb in zip(a.episodes, b.episodes, strict=True):
        for k in ra:
            if k != "wall_s":
                assert ra[k] == rb[k] or (np.isnan(ra[k]) and np.isnan(rb[k])), k
    sa, sb = a.agent.state_dict(), b.agent.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    c = _short(small, "hdwdrl", episodes=4, seed=8)
    assert any(ra["completion_slot"] != rc["completion_slot"] for ra, rc in zip(a.episodes, c.episodes, strict=True))


def test_vectorised_learner_runs_its_episodes_reproducibly(small) -> None:
    """With several environments stepped together, episodes overlap but each is counted once,
    each starts from a fresh episode weight, and the same seed gives the same run."""
    kw = dict(seed=3, episodes=10, eval_every=0, learning_starts=16, n_envs=4, updates_per_step=2)
    a = train(small, Config.from_mission(small, "hdwdrl", **kw), progress=False)
    b = train(small, Config.from_mission(small, "hdwdrl", **kw), progress=False)
    assert [r["episode"] for r in a.episodes] == list(range(1, 11))
    assert [r["completion_slot"] for r in a.episodes] == [r["completion_slot"] for r in b.episodes]
    assert a.slots >= sum(r["slots"] for r in a.episodes)  # unfinished episodes also ran
    sa, sb = a.agent.state_dict(), b.agent.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # the episode-level weight is drawn per episode: the four first episodes do not share one alpha
    assert len({round(r["alpha"], 9) for r in a.episodes[:4]}) > 1


def test_dynamic_weights_forget_only_the_reset_environment() -> None:
    """A new episode in one environment resets its history and leaves the others' alone."""
    from policies.learner.weighting import DynamicWeights

    d = DynamicWeights(2, ema=0.25)
    d.weights(np.array([0.0, 0.0]), np.array([0.0, 0.0]))
    d.weights(np.array([0.1, 0.1]), np.array([0.0, 0.0]))  # coverage progressed in both
    assert np.allclose(d.g_bar, [[0.625, 0.375], [0.625, 0.375]])  # 0.75 * 0.5 + 0.25 * [1, 0]
    d.reset(np.array([True, False]))
    d.weights(np.array([0.0, 0.2]), np.array([0.0, 0.0]))
    # env 0: first call of its episode, no progress folded in; env 1: coverage progressed again
    assert np.allclose(d.g_bar[0], [0.5, 0.5]) and np.allclose(d.g_bar[1], [0.71875, 0.28125])


def test_n_step_transitions_by_hand(small) -> None:
    """A 4-slot episode with n = 3: returns r_t + g r_t+1 + g^2 r_t+2, cut and terminal at the end."""
    from policies.learner.hdwdrl import Learner

    cfg = Config.from_mission(small, "static", seed=0, episodes=1, eval_every=0, n_step=3, n_envs=1)
    ln = Learner(small, cfg)
    g, M, D = cfg.gamma, small.uav.count, ln.obs_dim
    for t in range(4):
        x = np.full((1, M, D), t, np.float32)
        rew = np.zeros((1, M, 2), np.float32)
        rew[..., 0] = 10.0**t  # 1, 10, 100, 1000: each slot's share is readable in the sum
        ln._store_n_step(
            x,
            np.zeros((1, M), np.int64),
            rew,
            x + 1,
            np.array([t == 3]),
            np.zeros((1, M, 2)),
            np.zeros((1, M, 2)),
            np.ones((1, M, 4), bool),
            np.ones((1, M)),
            np.ones((1, M, 4), bool),
        )
    f = ln.replay.fields
    stored = ln.replay.data[0, :4]
    expect = [1 + 10 * g + 100 * g**2, 10 + 100 * g + 1000 * g**2, 100 + 1000 * g, 1000]
    assert np.allclose(stored[:, f["reward"]][:, 0], expect)
    # next state of t is x_{t+3} (= t + 3), capped at the end (4); every window but the first reaches the end: terminal
    assert np.allclose(stored[:, f["next_obs"]][:, 0], [3, 4, 4, 4])
    assert stored[:, f["done"]][:, 0].tolist() == [0, 1, 1, 1]


def test_dynamic_history_folds_each_slot_once_with_several_environments(small) -> None:
    """When one environment's episode ends and it is reset, the others' progress history still
    takes exactly one EMA step for that slot (a second, zero-progress fold would decay it)."""
    from policies.learner.hdwdrl import Learner
    from policies.learner.weighting import normalize

    cfg = Config.from_mission(small, "dynamic", seed=2, episodes=50, eval_every=0, n_envs=3, learning_starts=10**9)
    ln = Learner(small, cfg)
    checked = 0
    for _ in range(400):
        g_bar, last = ln.dyn.g_bar.copy(), ln.dyn._last.copy()
        rows = ln.step()
        if not rows:
            continue
        st = ln.world.state
        going = ~(st.t == 0)  # the environments that were not reset this slot
        now = np.stack([st.coverage, st.comm_ratio], -1)
        expect = 0.75 * g_bar + 0.25 * normalize((now - last).clip(0), empty="zero")
        np.testing.assert_allclose(ln.dyn.g_bar[going], expect[going])
        checked += int(going.sum())
        if checked >= 5:
            break
    assert checked >= 5
