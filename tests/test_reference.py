"""Reference planners and the lower bound: the yardsticks every learned policy is read against."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import variant

from policies.bound import (
    communication_bound,
    coverage_bound,
    earliest_service_slot,
    max_cells_by,
    mission_bound,
    service_slots,
)
from policies.reference import PLANNERS, make_planner, serpentine
from policies.rollout import run_episodes


def test_bound_of_the_paper_mission(paper) -> None:
    """From a corner: 15 slots to C >= 0.8, 19 to full coverage, 5 slots of service per user."""
    b = mission_bound(paper)
    assert (b.coverage_slots, b.full_coverage_slots, b.service_slots) == (15, 19, 5)
    assert b.completion_slots == 15 and b.energy_slots == 85


def test_reachable_cells_by_hand(small) -> None:
    """Two UAVs from the corner of a 5x5 grid: 1 + 2 t cells while the frontier is wide enough."""
    # slot 1 reaches only the 2 cells at distance 1: 3 cells; slot 2: 5; ... slot 9 caps at 19
    assert [max_cells_by(small, t) for t in range(5)] == [1, 3, 5, 7, 9]
    assert coverage_bound(small, 0.8) == 10  # 20 cells: 1 + 2 t >= 20
    # full: the far corner is 8 steps away, 25 cells need 12 slots
    assert coverage_bound(small, 1.0) == 12


def test_bound_grows_with_distance() -> None:
    """A single UAV covers one cell per slot: C >= 0.8 of 100 cells needs 79 slots."""
    one = variant(uav={"count": 1})
    assert coverage_bound(one, 0.8) == 79


def test_communication_bound_per_episode(paper) -> None:
    """Users far from the corner are reached later, so the per-episode bound exceeds 5 slots."""
    far = np.array([[950.0, 950.0]] * 50)
    start = earliest_service_slot(paper, far)
    # (950, 950) is the centre of cell (9, 9); cell (9 - dr, 9 - dc) is within 350 m when
    # 100 sqrt(dr^2 + dc^2) <= 350, i.e. dr^2 + dc^2 <= 12.25: dr + dc is at most 4 ((2, 2) or
    # (3, 1)), so the nearest such cell is 18 - 4 = 14 moves from the launch corner.
    assert (start == 14).all()
    assert communication_bound(paper, far) == 14 + service_slots(paper) - 1
    assert communication_bound(paper) == 5


def test_serpentine_covers_every_cell_once() -> None:
    path = serpentine(4, 3, (0, 0))
    assert path.tolist() == [0, 1, 2, 5, 4, 3, 6, 7, 8, 11, 10, 9]
    assert sorted(serpentine(5, 5, (4, 4)).tolist()) == list(range(25))
    assert serpentine(5, 5, (4, 4))[0] == 24


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_reference_planners_never_collide(paper, name: str) -> None:
    r = run_episodes(paper, make_planner(name, seed=0), episodes=20, seed=1)
    assert r.collisions.sum() == 0


@pytest.mark.parametrize("name", ["lawnmower", "greedy"])
def test_sweeps_complete_the_paper_mission(paper, name: str) -> None:
    """The non-learning sweeps meet both thresholds in every episode, not far above the bound."""
    r = run_episodes(paper, make_planner(name), episodes=30, seed=2)
    assert (r.completion_slot > 0).all()
    assert (r.completion_slot >= 15).all()  # never beats the lower bound
    assert r.completion_slot.mean() < 1.5 * 15
    assert (r.coverage >= 0.8).all() and (r.communication >= 0.98).all()


def test_lawnmower_beats_random(paper) -> None:
    lm = run_episodes(paper, make_planner("lawnmower"), episodes=20, seed=3)
    rnd = run_episodes(paper, make_planner("random", seed=3), episodes=20, seed=3)
    t_rnd = np.where(rnd.completion_slot > 0, rnd.completion_slot, 86)
    assert lm.completion_slot.mean() < 0.5 * t_rnd.mean()


def test_lower_bound_holds_for_every_episode(paper) -> None:
    r = run_episodes(paper, make_planner("greedy"), episodes=30, seed=4)
    ok = r.completion_slot > 0
    assert (r.completion_slot[ok] >= r.episode_bound[ok]).all()


@pytest.mark.parametrize("name", ["lawnmower", "random"])
def test_evaluation_stops_at_completion_with_the_same_results(paper, name) -> None:
    """An evaluation stops each episode at T: T, C(T), R(T) are those of a run to the paper's end."""
    short = run_episodes(paper, make_planner(name, seed=5), episodes=12, seed=9)
    full = run_episodes(paper, make_planner(name, seed=5), episodes=12, seed=9, full=True)
    np.testing.assert_array_equal(short.completion_slot, full.completion_slot)
    np.testing.assert_array_equal(short.coverage, full.coverage)
    np.testing.assert_array_equal(short.communication, full.communication)
    ok = short.completion_slot > 0
    assert ok.any()
    # Stopped at T, not flown on; the full run flew on past T and reports where it ended.
    np.testing.assert_array_equal(short.episode_slots[ok], short.completion_slot[ok])
    assert (full.episode_slots[ok] > full.completion_slot[ok]).all()
    assert short.final_coverage is None and full.final_coverage is not None
    assert (full.final_coverage >= full.coverage).all()
