"""Scenario knobs in the world: the fleet-wide band and clustered users."""

from __future__ import annotations

import itertools

import numpy as np
from conftest import variant
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.world.model import World, associate_fleet


def test_default_layout_draws_exactly_what_it_always_drew(paper) -> None:
    """Uniform start positions are the first draw of the seed's generator, as before the knob."""
    w = World(paper, 3, seed=5)
    expect = np.random.default_rng(5).uniform(0.0, 1.0, (3, 50, 2)) * 1000.0
    assert np.array_equal(w.state.gu_pos, expect)


def test_fleet_matching_by_hand() -> None:
    """Gains [UAV][GU]; capacity 2. Best UAVs: GU0 -> 1 (5), GU1 -> 0 (4), GU2 -> 0 (3), GU3
    none eligible. The two strongest best gains are GU0 and GU1: GU2 waits, though UAV 0
    has room, because the fleet has only two sub-channels."""
    gain = np.array([[[1.0, 4.0, 3.0, 9.0], [5.0, 2.0, 0.5, 9.0]]])
    elig = np.ones_like(gain, bool)
    elig[:, :, 3] = False
    assert associate_fleet(gain, elig, 2).tolist() == [[1, 0, -1, -1]]
    assert associate_fleet(gain, elig, 3).tolist() == [[1, 0, 0, -1]]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 3), n=st.integers(1, 4), cap=st.integers(1, 4))
def test_fleet_matching_maximises_the_sum_rate(seed: int, m: int, n: int, cap: int) -> None:
    """Against brute force over every feasible assignment (each GU to one eligible UAV or none,
    at most ``cap`` served): no assignment has a larger sum of log2(1 + SNR) rates."""
    rng = np.random.default_rng(seed)
    gain = rng.exponential(1.0, (1, m, n))
    elig = rng.random((1, m, n)) < 0.7
    got = associate_fleet(gain, elig, cap)[0]

    def rate(assign) -> float:
        return sum(np.log2(1 + 100 * gain[0, a, g]) for g, a in enumerate(assign) if a >= 0)

    assert (got >= 0).sum() <= cap
    assert all(a < 0 or elig[0, a, g] for g, a in enumerate(got))
    best = max(
        rate(a)
        for a in itertools.product(range(-1, m), repeat=n)
        if sum(x >= 0 for x in a) <= cap and all(x < 0 or elig[0, x, g] for g, x in enumerate(a))
    )
    assert np.isclose(rate(got), best)


def test_fleet_band_serves_at_most_s_users_per_slot() -> None:
    """paper-default with the band fleet-wide: never more than 10 GUs served in a slot (uav
    scope serves up to 60), each by one UAV; the same seed gives the same users and fading."""
    fleet = variant(channel={"subchannel_scope": "fleet"})
    per_uav = variant()
    wf, wu = World(fleet, 20, seed=3), World(per_uav, 20, seed=3)
    rng = np.random.default_rng(0)
    most_f = most_u = 0
    for _ in range(15):
        a = rng.integers(0, 4, (20, 6))
        wf.step(a)
        wu.step(a)
        most_f = max(most_f, int((wf.state.assoc >= 0).sum(axis=1).max()))
        most_u = max(most_u, int((wu.state.assoc >= 0).sum(axis=1).max()))
        assert np.array_equal(wf.state.gu_pos, wu.state.gu_pos)  # draws unchanged by the scope
    assert most_f == 10 and most_u > 10


def test_clusters_at_fixed_centres() -> None:
    """User n starts around centre n mod 3; a centre on the edge reflects its users inside."""
    centres = [[200.0, 800.0], [900.0, 300.0], [1000.0, 0.0]]
    m = variant(users={"layout": "clusters", "clusters": 3, "cluster_spread_m": 30.0, "cluster_centres_m": centres})
    w = World(m, 400, seed=1)
    pos = w.state.gu_pos  # (400, 50, 2)
    assert ((pos >= 0) & (pos <= 1000)).all()
    which = np.arange(50) % 3
    off = pos - np.asarray(centres)[which]
    for k in (0, 1):  # interior hotspots: mean offset ~0, std ~30 m per axis
        o = off[:, which == k].reshape(-1, 2)
        assert np.allclose(o.mean(axis=0), 0.0, atol=1.0) and np.allclose(o.std(axis=0), 30.0, rtol=0.05)
    corner = pos[:, which == 2].reshape(-1, 2)  # folded into the corner: |N(0, 30)| from it
    assert np.isclose(np.abs(corner - [1000.0, 0.0]).mean(), 30.0 * np.sqrt(2 / np.pi), rtol=0.05)


def test_random_centres_keep_their_distance_from_the_launch() -> None:
    """Hotspots drawn per episode: every one at least 700 m from the launch cell's centre, other
    hotspots in other episodes, the same ones for the same seed."""
    m = variant("clustered", users={"cluster_spread_m": 1e-6})  # users sit on their hotspot
    a, b = World(m, 300, seed=9), World(m, 300, seed=9)
    hot = a.state.gu_pos[:, :3]  # users 0, 1, 2 sit on hotspots 0, 1, 2
    assert (np.linalg.norm(hot - [50.0, 50.0], axis=-1) >= 700.0 - 1e-3).all()
    assert np.array_equal(a.state.gu_pos, b.state.gu_pos)
    assert np.unique(hot[:, 0, 0].round()).size > 250
    a.reset(envs=np.arange(300) < 150)
    assert not np.array_equal(a.state.gu_pos[:150], b.state.gu_pos[:150])
    assert np.array_equal(a.state.gu_pos[150:], b.state.gu_pos[150:])


def test_first_slot_of_each_task_and_t(small) -> None:
    """The world records the first slot each threshold is met (C and R only grow), and T is
    the later of the two, as tracked here slot by slot."""
    m = variant("small", users={"initial_data_mbit": 300.0})
    w = World(m, 50, seed=4)
    rng = np.random.default_rng(4)
    tc = np.full(50, -1)
    tr = np.full(50, -1)
    while not w.done.all():
        live = ~w.done
        w.step(rng.integers(0, 4, (50, 2)))
        tc = np.where(live & (tc < 0) & (w.state.coverage >= 0.8 - 1e-12), w.state.t, tc)
        tr = np.where(live & (tr < 0) & (w.state.comm_ratio >= 0.98 - 1e-12), w.state.t, tr)
    got = w.metrics()
    assert np.array_equal(got["coverage_slot"], tc) and np.array_equal(got["communication_slot"], tr)
    both = (tc > 0) & (tr > 0)
    assert both.any() and (tc != tr).any()
    assert np.array_equal(got["completion_slot"][both], np.maximum(tc, tr)[both])
