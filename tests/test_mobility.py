"""Gauss-Markov users: the paper's mean speed and heading, and nobody leaves the area."""

from __future__ import annotations

import numpy as np
from conftest import variant

from sim_bridge.world.model import World


def _run(mission, envs: int, slots: int, seed: int = 0):
    w = World(mission, envs, seed=seed)
    speeds, headings, inside = [], [], True
    for _ in range(slots):
        w._move_users(np.ones(envs, bool), True)
        speeds.append(w.gu_speed.copy())
        headings.append(w.gu_heading.copy())
        p = w.state.gu_pos
        inside &= bool(((p >= 0) & (p <= w._size)).all())
    return np.array(speeds), np.array(headings), inside, w


def test_mean_speed_converges_to_0_6(paper) -> None:
    """Over many slots the users' speed averages the paper's 0.6 m/s (stationary std 0.2)."""
    speeds, _, _, _ = _run(paper, 20, 500)
    assert abs(speeds.mean() - 0.6) < 0.01
    assert abs(speeds.std() - paper.users.speed_std_mps) < 0.01


def test_mean_speed_from_a_cold_start() -> None:
    """Even started at 3 m/s, memory 0.9 pulls the speed to 0.6 m/s within tens of slots."""
    m = variant(users={"speed_std_mps": 0.0})
    w = World(m, 4, seed=0)
    w.gu_speed[:] = 3.0
    for _ in range(100):
        w._move_users(np.ones(4, bool), True)
    # v_t - 0.6 = 0.9^t (3 - 0.6): after 100 slots, 2.4 * 0.9^100 = 6.4e-5
    assert np.allclose(w.gu_speed, 0.6 + 2.4 * 0.9**100, atol=1e-9)


def test_users_never_leave_the_area(paper) -> None:
    """Fast users bounce off the edges for thousands of slots and stay inside the 1 km square."""
    fast = variant(users={"mean_speed_mps": 15.0, "speed_std_mps": 5.0, "heading_std_rad": 2.0})
    _, _, inside, _ = _run(fast, 8, 2000, seed=4)
    assert inside
    _, _, inside, _ = _run(paper, 8, 2000, seed=5)
    assert inside


def test_heading_pulls_north_between_walls(paper) -> None:
    """Mean heading pi/2: users drift north (y grows) until the northern edge reflects them."""
    w = World(paper, 10, seed=7)
    y0 = w.state.gu_pos[..., 1].mean()
    for _ in range(20):
        w._move_users(np.ones(10, bool), True)
    # 20 slots x 5.86 s x 0.6 m/s = 70 m drift north at most; reflection only lowers it.
    dy = w.state.gu_pos[..., 1].mean() - y0
    assert 20.0 < dy < 71.0


def test_moves_are_independent_of_the_uavs(paper) -> None:
    """Same seed, different UAV moves: the users walk exactly the same paths (fair comparisons)."""
    a, b = World(paper, 3, seed=11), World(paper, 3, seed=11)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a.step(rng.integers(0, 4, (3, 6)))
        b.step(np.zeros((3, 6), np.int64))
    assert np.array_equal(a.state.gu_pos, b.state.gu_pos)


def test_reflection_at_the_edge_by_hand() -> None:
    """A user 10 m from the east edge walking east 20 m ends 10 m back inside, facing west;
    one near the north edge walking north is mirrored the same way."""
    m = variant(users={"count": 2, "speed_std_mps": 0.0, "heading_std_rad": 0.0, "memory": 1.0})
    w = World(m, 1, seed=0)
    step = 20.0 / m.slot.total_s  # speed that walks 20 m in one slot
    w.state.gu_pos[0] = [(990.0, 500.0), (500.0, 995.0)]
    w.gu_speed[0] = step
    w.gu_heading[0] = [0.0, np.pi / 2]
    w._move_users(np.ones(1, bool), True)
    assert np.allclose(w.state.gu_pos[0], [(990.0, 500.0), (500.0, 985.0)])
    assert np.allclose(np.cos(w.gu_heading[0, 0]), -1.0)  # now walking west
    assert np.allclose(np.sin(w.gu_heading[0, 1]), -1.0)  # now walking south
