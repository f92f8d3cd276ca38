"""The lower bound on T is a bound: no planner, on no episode, completes before it.

Thousands of batched episodes per mission (one World with B environments) on every suite
mission and on variants built to make the communication part bind (rho_r < 1, tiny data so
that one slot of service can empty a user, few sub-channels, fleet-wide band), where a bound
that assumed mean-gain rates would be beaten by fading.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import variant
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from policies.planners.bound import communication_estimate, episode_estimates, mission_bound
from policies.planners.reference import make_planner
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import World

THRESHOLDS = {"termination": "thresholds"}  # episodes end at T: only T is checked


def _completion(mission: Mission, planner: str, episodes: int, seed: int) -> np.ndarray:
    w = World(mission, episodes, seed=seed)
    p = make_planner(planner, seed=seed)
    p.reset(w)
    while not w.done.all():
        w.step(p.act(w))
    return w.completion_slot


def _assert_bound_holds(mission: Mission, episodes: int, seed: int) -> int:
    """T >= the bound for lawnmower, greedy and random; returns the smallest T seen."""
    bound = mission_bound(mission).completion_slots
    best = 10**9
    for planner in ("lawnmower", "greedy", "random"):
        t = _completion(mission, planner, episodes, seed)
        ok = t > 0
        assert ok.any() or planner == "random", (mission.mission.name, planner)  # random may never finish
        assert (t[ok] >= bound).all(), (mission.mission.name, planner, int(t[ok].min()), bound)
        best = min(best, int(t[ok].min(initial=10**9)))
    return best


TIGHT = [  # the communication part binds; one slot of service can empty a user
    ("small", {"rho_c": 0.04, "rho_r": 0.5}, {"initial_data_mbit": 1.0}, {}),
    ("small", {"rho_c": 0.04, "rho_r": 0.9}, {"initial_data_mbit": 0.001}, {"subchannels": 1}),
    (
        "small",
        {"rho_c": 0.04, "rho_r": 0.9},
        {"initial_data_mbit": 0.001},
        {"subchannels": 2, "subchannel_scope": "fleet"},
    ),
    ("paper-fleet-band", {"rho_c": 0.1, "rho_r": 0.9}, {"initial_data_mbit": 0.01}, {}),
    ("paper-default", {"rho_c": 0.05, "rho_r": 0.6}, {"initial_data_mbit": 5.0}, {}),
    ("clustered", {"rho_c": 0.05, "rho_r": 0.7}, {"initial_data_mbit": 1.0}, {}),
]


@pytest.mark.parametrize(("name", "task", "users", "channel"), TIGHT)
def test_bound_holds_where_communication_binds(name: str, task: dict, users: dict, channel: dict) -> None:
    m = variant(name, task={**THRESHOLDS, **task}, users=users, channel=channel)
    best = _assert_bound_holds(m, 1000, seed=11)
    b = mission_bound(m)
    assert b.communication_slots >= b.coverage_slots  # these variants test the communication part
    assert best <= b.completion_slots + 3  # and it is close: a slack bound would test little


@pytest.mark.parametrize(("name", "episodes"), [("paper-default", 200), ("paper-fleet-band", 200),
                                                ("clustered", 200), ("large", 10)])  # fmt: skip
def test_bound_holds_on_the_suite(name: str, episodes: int) -> None:
    _assert_bound_holds(variant(name, task=THRESHOLDS), episodes, seed=12)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    scope=st.sampled_from(["uav", "fleet"]),
    subchannels=st.integers(1, 10),
    rho_c=st.floats(0.0, 0.6),
    rho_r=st.floats(0.0, 1.0),
    data=st.sampled_from([1e-4, 0.01, 1.0, 30.0]),
    clustered=st.booleans(),
    uavs=st.integers(1, 4),
)
def test_bound_holds_on_random_variants(
    seed: int, scope: str, subchannels: int, rho_c: float, rho_r: float, data: float, clustered: bool, uavs: int
) -> None:
    users: dict = {"initial_data_mbit": data}
    if clustered:
        users |= {"layout": "clusters", "clusters": 2, "cluster_spread_m": 40.0, "cluster_min_distance_m": 300.0}
    m = variant(
        "small",
        uav={"count": uavs},
        task={**THRESHOLDS, "rho_c": rho_c, "rho_r": rho_r},
        users=users,
        channel={"subchannels": subchannels, "subchannel_scope": scope},
    )
    bound = mission_bound(m).completion_slots
    for planner in ("lawnmower", "random"):
        t = _completion(m, planner, 64, seed)
        assert (t[t > 0] >= bound).all(), (planner, int(t[t > 0].min()), bound)


@pytest.mark.parametrize(
    "mission",
    [variant("paper-default"), variant("large"), variant("small", task={"rho_r": 0.5, "rho_c": 0.04})],
    ids=["paper-default", "large", "small-low-rho"],
)
def test_batched_episode_estimates_equal_the_one_episode_estimate(mission: Mission) -> None:
    """`planner evaluate`'s per-episode estimate of T, computed for all episodes at once, is the
    one-episode computation's for every episode (the same sums, row by row)."""
    gu = World(mission, 40, seed=9).state.gu_pos
    b = mission_bound(mission)
    one = [max(b.completion_slots, communication_estimate(mission, g)) for g in gu]
    assert one == episode_estimates(mission, gu).tolist()
