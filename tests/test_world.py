"""The world model's slot: moves and the priority rule, coverage, rewards, termination, seeding."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import variant

from policies.planners.actions import MOVES
from sim_bridge.world.model import World, decide_sequential

N, S, E, Wst = 0, 1, 2, 3


def test_moves_are_north_south_east_west() -> None:
    assert MOVES.tolist() == [[1, 0], [-1, 0], [0, 1], [0, -1]]


def test_coverage_counts_the_cells_flown_to(small) -> None:
    """Two UAVs leave the corner, one east along row 0, one north along column 0."""
    w = World(small, 1, seed=0)
    assert w.state.coverage[0] == pytest.approx(1 / 25)  # the launch cell at take-off
    w.step([[E, N]])
    assert w.state.coverage[0] == pytest.approx(3 / 25)
    for _ in range(3):
        w.step([[E, N]])
    assert w.state.coverage[0] == pytest.approx(9 / 25)
    assert w.state.captured[0, 0].all() and w.state.captured[0, :, 0].all()
    # flying back over captured cells adds nothing
    w.step([[Wst, S]])
    assert w.state.coverage[0] == pytest.approx(9 / 25)


def test_increment_rewards_sum_to_the_gains(paper) -> None:
    """Per-UAV credit: the fleet's coverage rewards add up to dC, the communication ones to dR."""
    w = World(paper, 8, seed=1)
    rng = np.random.default_rng(1)
    for _ in range(40):
        c0, r0 = w.state.coverage.copy(), w.state.comm_ratio.copy()
        res = w.step(rng.integers(0, 4, (8, 6)))
        assert np.allclose(res.reward[..., 0].sum(1), w.state.coverage - c0)
        assert np.allclose(res.reward[..., 1].sum(1), w.state.comm_ratio - r0)
        assert np.allclose(res.reward[..., 0] * 100, res.new_cells)


def test_ratio_rewards_are_the_completion_ratios() -> None:
    m = variant(task={"reward": "ratio"})
    w = World(m, 2, seed=0)
    res = w.step(np.zeros((2, 6), np.int64))
    assert np.allclose(res.reward[..., 0], w.state.coverage[:, None])
    assert np.allclose(res.reward[..., 1], w.state.comm_ratio[:, None])


def test_only_two_uavs_leave_a_corner_per_slot(paper) -> None:
    """Six UAVs stacked on the launch corner: two free neighbours, so two leave, the rest hold."""
    w = World(paper, 1, seed=0)
    res = w.step([[N, N, E, E, N, E]])
    assert res.hovered[0].tolist() == [False, True, False, True, True, True]
    assert w.state.departed[0].tolist() == [True, False, True, False, False, False]
    assert w.collisions[0] == 0


def test_higher_priority_wins_a_contested_cell(small) -> None:
    """UAV 0 and UAV 1 both want cell (1, 1): UAV 0 decides first and gets it, UAV 1 holds."""
    w = World(small, 1, seed=0)
    w.step([[E, N]])  # UAV 0 at (0, 1), UAV 1 at (1, 0)
    res = w.step([[N, E]])
    assert w.state.cell[0, 0].tolist() == [1, 1]
    assert w.state.cell[0, 1].tolist() == [1, 0]
    assert res.hovered[0].tolist() == [False, True]


def test_swaps_and_entering_a_successors_cell_are_refused(small) -> None:
    """UAV 0 may not fly into UAV 1's current cell (UAV 1 has not moved yet): no head-on swap."""
    w = World(small, 1, seed=0)
    w.step([[E, N]])
    w.step([[N, E]])  # UAV 0 to (1, 1); UAV 1 holds at (1, 0)
    res = w.step([[Wst, E]])  # swap attempt
    assert res.hovered[0].tolist() == [True, True]
    assert w.state.cell[0].tolist() == [[1, 1], [1, 0]]


def test_a_follower_may_take_the_cell_its_leader_leaves(small) -> None:
    """UAV 1 right behind UAV 0 (higher priority) moves into the cell UAV 0 leaves in that slot,
    but UAV 0 may not follow UAV 1 the same way (UAV 1 has not moved when UAV 0 decides)."""
    w = World(small, 1, seed=0)
    w.step([[E, N]])  # UAV 0 (0, 1), UAV 1 (1, 0)
    w.step([[N, E]])  # UAV 0 (1, 1); UAV 1 wanted (1, 1) too and holds at (1, 0)
    res = w.step([[E, E]])  # convoy east, led by UAV 0
    assert not res.hovered.any()
    assert w.state.cell[0].tolist() == [[1, 2], [1, 1]]
    res = w.step([[Wst, Wst]])  # now the leader would be UAV 1 (lower priority): UAV 0 must hold
    assert res.hovered[0].tolist() == [True, False]
    assert w.state.cell[0].tolist() == [[1, 2], [1, 0]]


def test_off_grid_moves_hold(small) -> None:
    w = World(small, 1, seed=0)
    res = w.step([[S, Wst]])
    assert res.hovered.all()
    assert w.hovers[0] == 2
    assert (w.state.cell == 0).all()


def test_sequential_decisions_agree_with_the_step_rule(paper) -> None:
    """Moves chosen with the sequential masks are always flown: the two rules are one rule."""
    rng = np.random.default_rng(3)
    w = World(paper, 32, seed=3)
    for _ in range(60):

        def choose(m: int, mask: np.ndarray) -> np.ndarray:
            return np.where(mask, rng.random(mask.shape), -1).argmax(1)

        acts = w.decide(choose)
        can_fly = w.active & ~w.done[:, None]
        res = w.step(acts)
        # a UAV holds only if it had no legal move at all
        if res.hovered.any():
            b, m = np.nonzero(res.hovered)
            assert can_fly[b, m].all()
        assert w.collisions.sum() == 0


def test_decide_sequential_masks_see_predecessors() -> None:
    """UAV 1's mask excludes the cell UAV 0 just chose; UAV 0's excludes UAV 1's cell."""
    cell = np.array([[[1, 1], [1, 3]]])  # UAV 0 at (1,1), UAV 1 at (1,3), both airborne
    block = np.ones((1, 2), bool)
    seen = {}

    def choose(m, mask):
        seen[m] = mask[0].copy()
        return np.array([E])  # both want east: UAV 0 to (1, 2); UAV 1 to (1, 4)

    decide_sequential(cell, block, block, (5, 5), choose)
    assert seen[0].tolist() == [True, True, True, True]
    assert seen[1].tolist() == [True, True, True, False]  # west is (1, 2), now UAV 0's


def test_same_seed_same_episode(paper) -> None:
    """Reproducibility: a seed and a sequence of moves fix the whole episode."""
    runs = []
    for _ in range(2):
        w = World(paper, 4, seed=42)
        rng = np.random.default_rng(9)
        trace = []
        while not w.done.all():
            w.step(rng.integers(0, 4, (4, 6)))
            trace.append((w.state.coverage.copy(), w.state.comm_ratio.copy(), w.state.gu_data.copy()))
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(*runs, strict=True):
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x, y)
    other = World(paper, 4, seed=43)
    assert not np.array_equal(other.state.gu_pos, World(paper, 4, seed=42).state.gu_pos)


def test_reset_with_seed_replays(paper) -> None:
    w = World(paper, 2, seed=5)
    first = w.state.gu_pos.copy()
    w.step(np.zeros((2, 6), np.int64))
    w.reset(seed=5)
    assert np.array_equal(first, w.state.gu_pos)
    assert w.state.t.tolist() == [0, 0]


def test_threshold_termination_and_completion_slot() -> None:
    """With termination = thresholds the episode ends at T, the first slot with C>=0.8, R>=0.98."""
    m = variant("small", task={"termination": "thresholds"})
    from policies.planners.reference import make_planner

    w = World(m, 16, seed=0)
    p = make_planner("lawnmower")
    p.reset(w)
    while not w.done.all():
        w.step(p.act(w))
    ok = w.completion_slot > 0
    assert ok.all()
    assert (w.state.t == w.completion_slot).all()
    assert (w.at_completion[:, 0] >= 0.8).all() and (w.at_completion[:, 1] >= 0.98).all()


def test_finished_environments_are_frozen(paper) -> None:
    w = World(paper, 2, seed=0)
    w.done[0] = True
    before = (w.state.gu_pos[0].copy(), w.state.t[0], w.state.energy_j[0].copy())
    res = w.step(np.zeros((2, 6), np.int64))
    assert np.array_equal(w.state.gu_pos[0], before[0])
    assert w.state.t[0] == before[1] and np.array_equal(w.state.energy_j[0], before[2])
    assert (res.reward[0] == 0).all()
    assert w.state.t[1] == 1


def test_bad_actions_are_refused(paper) -> None:
    w = World(paper, 1, seed=0)
    with pytest.raises(ValueError):
        w.step([[0, 1, 2, 3, 4, 0]])
    with pytest.raises(ValueError):
        w.step([[-1, 0, 0, 0, 0, 0]])


def test_the_launch_cell_is_closed_to_arrivals_while_uavs_wait_there(paper) -> None:
    """A UAV in the air may not fly back into the launch cell while others still wait on it to
    take off: it would swap cells with a climbing UAV. Once the queue is empty it may."""
    w = World(paper, 1, seed=0)
    w.step([[N, E, N, N, N, N]])  # UAV 0 to (1, 0), UAV 1 to (0, 1); four wait at (0, 0)
    res = w.step([[S, E, N, N, N, N]])  # UAV 0 wants back to (0, 0) while UAV 2 leaves to (1, 0)
    assert res.hovered[0, 0] and w.state.cell[0, 0].tolist() == [1, 0]
    assert w.collisions[0] == 0
    for _ in range(4):  # let the queue empty: UAVs 2..5 leave north / east as cells free up
        w.step([[N, E, N, N, E, N]])
    assert w.state.departed[0].all()
    w2 = World(paper, 1, seed=0)  # and with nobody waiting, returning to the launch cell is fine
    w2.state.departed[0] = True
    w2.state.cell[0] = [[1, 0], [5, 5], [6, 6], [7, 7], [8, 8], [9, 9]]
    res = w2.step([[S, N, N, N, N, N]])
    assert not res.hovered[0, 0] and w2.state.cell[0, 0].tolist() == [0, 0]
