"""The training environments: PettingZoo's own API test, vector rewards, the batched fast path."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from policies.learner.env import CoverageCommEnv, VectorEnv
from policies.learner.observation import local_state_dim


def test_pettingzoo_parallel_api(paper) -> None:
    parallel_api_test(CoverageCommEnv(paper, seed=0), num_cycles=300)


def test_parallel_env_episode(small) -> None:
    """Agents act until the mission ends; rewards are [coverage, communication] vectors."""
    env = CoverageCommEnv(small, seed=0)
    obs, infos = env.reset(seed=3)
    assert set(obs) == {"uav_0", "uav_1"}
    assert env.reward_space("uav_0").shape == (2,)
    assert obs["uav_0"].shape == (local_state_dim(small),)
    assert env.observation_space("uav_0").contains(obs["uav_0"])
    total = np.zeros(2)
    rng = np.random.default_rng(0)
    steps = 0
    while env.agents:
        acts = {}
        for a in env.agents:
            legal = np.flatnonzero(infos[a]["action_mask"])
            acts[a] = int(rng.choice(legal)) if legal.size else 0
        obs, rew, _term, _trunc, infos = env.step(acts)
        for r in rew.values():
            assert r.shape == (2,) and (r >= 0).all()
            total += r
        steps += 1
    w = env.world
    assert np.isclose(total[0], w.state.coverage[0] - 1 / 25)
    assert np.isclose(total[1], w.state.comm_ratio[0])
    assert steps == w.state.t[0]


def test_slot_start_mask_at_the_launch_corner(paper) -> None:
    env = CoverageCommEnv(paper, seed=0)
    _, infos = env.reset()
    # north and east lead into the grid; south and west off it; no hold while a move is legal
    for a in env.agents:
        assert infos[a]["action_mask"].tolist() == [1, 0, 1, 0, 0]


def test_a_live_agent_always_has_a_legal_action(paper) -> None:
    """Random legal play over whole episodes: every live agent's mask allows something; the hold
    (action 4) is offered only when no move is, keeps the UAV in its cell, and no two airborne
    UAVs ever share a cell."""
    env = CoverageCommEnv(paper, seed=0)
    rng = np.random.default_rng(0)
    holds = 0
    for ep in range(5):
        _, infos = env.reset(seed=ep)
        while env.agents:
            acts = {}
            for a in env.agents:
                mask = infos[a]["action_mask"]
                assert mask.any(), (a, env.world.state.t[0])
                assert mask[4] == (not mask[:4].any())
                acts[a] = int(rng.choice(np.flatnonzero(mask)))
            before = env.world.state.cell[0].copy()
            _, _, _, _, infos = env.step(acts)
            s = env.world.state
            for a, act in acts.items():
                if act == 4:
                    holds += 1
                    m = int(a.split("_")[1])
                    assert (s.cell[0, m] == before[m]).all()
            air = s.cell[0][s.departed[0]]
            assert len({tuple(c) for c in air}) == len(air)
    assert holds > 0  # the case happened and was exercised


def test_vector_env_autoreset(small) -> None:
    """Finished environments restart at once and report their final metrics."""
    env = VectorEnv(small, 8, seed=0)
    obs = env.reset()
    assert obs.shape == (8, 2, local_state_dim(small))
    rng = np.random.default_rng(0)
    finals = []
    for _ in range(200):
        obs, rew, done, info = env.step(rng.integers(0, 4, (8, 2)))
        assert rew.shape == (8, 2, 2)
        if done.any():
            finals.append(info["final"])
            assert (env.world.state.t[done] == 0).all()
    assert finals, "no episode finished in 200 slots"
    assert all(((f["slots"] > 0) & (f["slots"] <= 85)).all() for f in finals)


def test_global_state_for_centralised_critics(small) -> None:
    """`env.state()` is the global state in `env.state_space`: it changes as the mission goes on."""
    env = CoverageCommEnv(small, seed=0)
    env.reset(seed=1)
    s0 = env.state()
    assert env.state_space.contains(s0)
    env.step(dict.fromkeys(env.agents, 0))
    s1 = env.state()
    assert env.state_space.contains(s1) and not np.array_equal(s0, s1)
    H, W = small.area.rows, small.area.cols
    assert s1[: H * W].sum() > s0[: H * W].sum()  # a cell more photographed


def test_render_draws_the_world_with_a_legend(small) -> None:
    """`render_mode="rgb_array"`: `render()` returns the 640 x 520 figure as an RGB picture, with
    a legend (photographed, not yet, UAV, waiting to launch, launch cell, user), the data colour
    bar and a title naming the slot and C/R against the thresholds; a step changes it. None
    without a render mode; an unknown mode is refused."""
    from policies.learner.env import parallel_env

    env = parallel_env("small", seed=0, render_mode="rgb_array")
    env.reset()
    before = env.render()
    assert before.dtype == np.uint8 and before.shape == (520, 640, 3)
    texts = [t.get_text() for t in env._fig.legends[0].get_texts()]
    assert texts == ["photographed", "not yet", "UAV (number)", "waiting to launch", "launch cell", "user"]
    assert env._fig.axes[0].get_title().startswith("slot 0: C 0.0") and "(needs 0.8)" in env._fig.axes[0].get_title()
    assert env._fig.axes[1].get_ylabel() == "user data left"
    env.step(dict.fromkeys(env.agents, 0))
    after = env.render()
    assert not np.array_equal(before, after) and env._fig.axes[0].get_title().startswith("slot 1")
    assert CoverageCommEnv(small).render() is None  # no render mode: nothing drawn
    with pytest.raises(ValueError, match="render_mode"):
        CoverageCommEnv(small, render_mode="ansi")


def test_render_human_draws_in_a_window_and_returns_nothing(small, monkeypatch) -> None:
    """`render_mode="human"`: each `render()` redraws one pyplot window at render_fps and returns
    None, as Gymnasium's human mode does; `close()` closes it. (Here on Agg: no screen, the
    figure is drawn all the same.)"""
    import matplotlib.pyplot as plt

    paused: list[float] = []
    monkeypatch.setattr(plt, "pause", paused.append)
    env = CoverageCommEnv(small, seed=0, render_mode="human")
    env.reset()
    assert env.render() is None and env.render() is None
    assert paused == [1 / env.metadata["render_fps"]] * 2
    fig = env._fig
    assert plt.fignum_exists(fig.number) and fig.axes[0].get_title().startswith("slot 0")
    env.close()
    assert not plt.fignum_exists(fig.number) and env._fig is None


def test_parallel_env_factory_passes_pettingzoo_api_test() -> None:
    """`policies.learner.env.parallel_env(name)` builds the environment like PettingZoo's own factories."""
    from policies.learner.env import parallel_env

    env = parallel_env("small", seed=0)
    parallel_api_test(env, num_cycles=100)
    assert env.metadata["name"] == "hdwdrl_coverage_comm_v0"


def test_momaland_accepts_the_environment(small) -> None:
    """MOMAland's own API test passes on the environment converted to its AEC form, and its
    reward wrappers work on it: LinearizeReward turns the vector reward into w . r per agent."""
    pytest.importorskip("momaland")
    from momaland.test.api_test import api_test
    from momaland.utils.conversions import mo_parallel_to_aec
    from momaland.utils.parallel_wrappers import LinearizeReward

    env = CoverageCommEnv(small, seed=0)
    assert set(env.reward_spaces) == set(env.possible_agents)
    api_test(mo_parallel_to_aec(env), num_cycles=200)
    weights = {a: np.array([0.25, 0.75]) for a in env.possible_agents}
    vec, lin = CoverageCommEnv(small, seed=3), LinearizeReward(CoverageCommEnv(small, seed=3), weights)
    (_, info), _ = vec.reset(seed=3), lin.reset(seed=3)
    for _ in range(8):
        acts = {a: int(np.flatnonzero(info[a]["action_mask"])[0]) for a in vec.agents}
        _, r_vec, _, _, info = vec.step(acts)
        _, r_lin, _, _, _ = lin.step(acts)
        for a in acts:
            assert r_lin[a] == pytest.approx(float(weights[a] @ r_vec[a]))
