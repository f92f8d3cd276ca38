"""The training environments: PettingZoo's own API test, vector rewards, the batched fast path."""

from __future__ import annotations

import numpy as np
from pettingzoo.test import parallel_api_test

from policies.env import CoverageCommEnv, VectorEnv
from policies.observation import local_state_dim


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
    # north and east lead into the grid; south and west off it
    for a in env.agents:
        assert infos[a]["action_mask"].tolist() == [1, 0, 1, 0]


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
