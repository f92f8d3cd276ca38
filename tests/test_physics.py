"""The system model's formulas against values computed by hand from the paper's numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import variant
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.world.model import World, associate, bits_per_slot, large_scale_gain, qos_radius_m, rate_bps

# Hand computation, paper section IV: B_s = 16 MHz / 10 = 1.6 MHz, h = 50 m,
# alpha_mn = 5e-5, K_ps = 2, p_tx = 0.18 W, sigma^2 = 1e-14 W.
BETA_0 = 5e-5 / 50**2  # 2e-8 directly above the user
SNR_0 = BETA_0 * 0.18 / 1e-14  # 360 000
RATE_0 = 1.6e6 * math.log2(1 + SNR_0)  # about 29.53 Mbit/s
BETA_300 = 5e-5 / (50**2 + 300**2)  # 5.405e-10
RATE_300 = 1.6e6 * math.log2(1 + BETA_300 * 0.18 / 1e-14)  # about 21.2 Mbit/s


def test_rate_directly_above_and_at_300_m(paper) -> None:
    assert math.isclose(float(large_scale_gain(paper, 0.0)), 2e-8, rel_tol=1e-12)
    assert math.isclose(float(rate_bps(paper, BETA_0)), RATE_0, rel_tol=1e-12)
    assert math.isclose(float(rate_bps(paper, large_scale_gain(paper, 300.0))), RATE_300, rel_tol=1e-12)
    assert 29.5e6 < RATE_0 < 29.6e6 and 21.1e6 < RATE_300 < 21.3e6


def test_bits_per_slot_and_service_slots(paper) -> None:
    """About 22 Mbit per slot at best: a user's 100 Mbit needs at least 5 slots of service."""
    best = bits_per_slot(paper, 0.0)
    assert math.isclose(best, RATE_0 * 0.75, rel_tol=1e-12)
    assert 22.1e6 < best < 22.2e6
    assert math.ceil(100e6 / best) == 5


def test_qos_radius_is_350_m(paper) -> None:
    """|h| >= 2e-5 at mean gain: 5e-5 / (2500 + d^2) >= 4e-10  <=>  d <= sqrt(122500) = 350 m."""
    assert math.isclose(qos_radius_m(paper), 350.0, rel_tol=1e-9)


def test_energy_per_slot_and_budget(paper) -> None:
    """497.25 W over a 5.86 s slot is 2913.885 J; 250 kJ lasts 85 whole slots."""
    assert math.isclose(paper.slot.total_s, 5.86, rel_tol=1e-12)
    assert math.isclose(paper.energy_per_slot_j, 2913.885, rel_tol=1e-12)
    assert paper.slots_per_budget == 85


def test_episode_ends_when_the_energy_is_spent() -> None:
    """Users with too much data: the mission cannot finish, and all UAVs stop after 85 slots."""
    m = variant(users={"initial_data_mbit": 1e9})
    w = World(m, 2, seed=3)
    rng = np.random.default_rng(0)
    slots = 0
    while not w.done.all():
        w.step(rng.integers(0, 4, (2, m.uav.count)))
        slots += 1
    assert slots == 85
    assert (w.state.t == 85).all()
    assert np.allclose(w.state.energy_j, 250e3 - 85 * 2913.885)
    assert (w.completion_slot == -1).all()


def test_rician_fading_has_unit_mean_power(paper) -> None:
    """E|h~|^2 = K/(K+1) + 1/(K+1) = 1, so the mean gain is the path-loss gain beta."""
    w = World(paper, 64, seed=1)
    w.state.cell[:] = (4, 4)
    w.state.gu_pos[:] = (450.0, 450.0)  # directly below the UAVs: beta = 2e-8
    g = np.concatenate([w.channel_gain().ravel() for _ in range(10)])
    assert abs(g.mean() / 2e-8 - 1) < 0.01
    # Rician K=1: Var|h~|^2 = (1 + 2K) / (1 + K)^2 = 0.75
    assert abs((g / 2e-8).var() - 0.75) < 0.03


def _still_users(**extra):
    return variant(users={"mean_speed_mps": 0.0, "speed_std_mps": 0.0, "count": 1, **extra}, channel={"rician_k": 1e12})


def test_one_slot_of_service_drains_the_hand_computed_amount() -> None:
    """A UAV arriving over a still user uploads R(0 m) x 0.75 s of its data in that slot."""
    m = _still_users()
    w = World(m, 1, seed=0)
    w.state.gu_pos[0, 0] = (150.0, 50.0)  # centre of cell (0, 1)
    actions = np.zeros((1, 6), np.int64)
    actions[0, 0] = 2  # UAV 0 east to (0, 1); the others try north
    res = w.step(actions)
    expected = 1.6e6 * math.log2(1 + BETA_0 * 0.18 / 1e-14) * 0.75
    assert w.state.assoc[0, 0] == 0
    assert math.isclose(res.uploaded_bits[0, 0], expected, rel_tol=1e-6)
    assert math.isclose(100e6 - w.state.gu_data[0, 0], expected, rel_tol=1e-6)
    assert math.isclose(w.state.comm_ratio[0], expected / 100e6, rel_tol=1e-6)


def test_user_beyond_qos_radius_is_not_served() -> None:
    """A user 400 m from the nearest UAV (beyond 350 m) gets nothing; one at 340 m is served."""
    m = _still_users()
    w = World(m, 1, seed=0)
    # After the first slot UAV 0 is over (0, 1) = (150, 50) and UAV 1 over (1, 0) = (50, 150).
    w.state.gu_pos[0, 0] = (150.0 + 400.0, 50.0)  # 400 m east of UAV 0, farther from UAV 1
    w.step(np.array([[2, 0, 0, 0, 0, 0]]))
    assert w.state.assoc[0, 0] == -1
    assert w.state.gu_data[0, 0] == 100e6
    w.reset()
    w.state.gu_pos[0, 0] = (150.0 + 340.0, 50.0)
    w.step(np.array([[2, 0, 0, 0, 0, 0]]))
    assert w.state.assoc[0, 0] == 0


def test_a_uav_serves_at_most_its_subchannels() -> None:
    """Fifteen users under one UAV: it serves the ten nearest, the next UAV takes the other five."""
    m = variant(users={"count": 15, "mean_speed_mps": 0.0, "speed_std_mps": 0.0}, channel={"rician_k": 1e12})
    w = World(m, 1, seed=0)
    ys = np.linspace(21.0, 83.0, 15)  # no two at the same distance
    w.state.gu_pos[0] = np.column_stack([np.full(15, 150.0), ys])
    w.step(np.array([[2, 0, 0, 0, 0, 0]]))  # UAV 0 to (0, 1) = (150, 50); UAV 1 to (1, 0) = (50, 150)
    by0 = np.nonzero(w.state.assoc[0] == 0)[0]
    by1 = np.nonzero(w.state.assoc[0] == 1)[0]
    assert len(by0) == 10 and len(by1) == 5
    nearest = np.argsort(np.abs(ys - 50.0), kind="stable")[:10]
    assert set(by0) == set(nearest)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(1, 12),
    st.integers(1, 4),
    st.integers(0, 2**32 - 1),
)
def test_association_is_feasible_and_stable(m: int, n: int, cap: int, seed: int) -> None:
    """Each UAV within capacity, each GU at most one UAV, only eligible pairs, no blocking pair."""
    rng = np.random.default_rng(seed)
    gain = rng.random((2, m, n))
    elig = rng.random((2, m, n)) < 0.7
    a = associate(gain, elig, cap)
    for b in range(2):
        for j in range(m):
            assert (a[b] == j).sum() <= cap
        for i in range(n):
            if a[b, i] >= 0:
                assert elig[b, a[b, i], i]
        # stability: no (GU i, UAV j) that both prefer each other to their match
        for i in range(n):
            mine = gain[b, a[b, i], i] if a[b, i] >= 0 else -1.0
            for j in range(m):
                if not elig[b, j, i] or gain[b, j, i] <= mine:
                    continue
                held = np.nonzero(a[b] == j)[0]
                assert len(held) == cap, "a UAV with a free channel left a willing GU unserved"
                assert gain[b, j, held].min() >= gain[b, j, i], "a UAV kept a weaker GU"


def test_association_respects_eligibility_when_none() -> None:
    a = associate(np.ones((1, 2, 3)), np.zeros((1, 2, 3), bool), 10)
    assert (a == -1).all()


@pytest.mark.parametrize("k", [0.0, 1.0, 10.0])
def test_fading_mean_is_one_for_any_k(k: float) -> None:
    m = variant(channel={"rician_k": k})
    w = World(m, 32, seed=2)
    w.state.cell[:] = (0, 0)
    w.state.gu_pos[:] = (50.0, 50.0)
    g = np.concatenate([w.channel_gain().ravel() for _ in range(10)])
    assert abs(g.mean() / 2e-8 - 1) < 0.02
