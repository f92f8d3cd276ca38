"""Reference planners and the lower bound: the yardsticks every learned policy is read against."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import variant

from policies.planners.bound import (
    communication_bound,
    communication_estimate,
    coverage_bound,
    earliest_service_slot,
    max_cells_by,
    mission_bound,
    service_slots_estimate,
)
from policies.planners.reference import PLANNERS, make_planner, serpentine
from policies.planners.rollout import run_episodes
from sim_bridge.world.mission import load_mission
from sim_bridge.world.model import World

BEST = 22.1492e6  # bits_per_slot(paper, 0): 1.6 MHz log2(1 + 360000) 0.75 s, test_physics


def test_bound_of_the_paper_mission(paper) -> None:
    """From a corner: 15 slots to C >= 0.8, 19 to full coverage, 5 slots of service per user
    (estimate). Provable communication part: slot 1 has 2 UAVs airborne (20 users served),
    slot 2 up to 6 (the 5 cells at distance 1-2 and the launch cell): 49 users by slot 2."""
    b = mission_bound(paper)
    assert (b.coverage_slots, b.full_coverage_slots, b.service_slots_estimate) == (15, 19, 5)
    assert b.communication_slots == 2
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


def test_communication_estimate_per_episode(paper) -> None:
    """Users far from the corner are reached later, so the per-episode estimate exceeds the mission's."""
    far = np.array([[950.0, 950.0]] * 50)
    start = earliest_service_slot(paper, far)
    # (950, 950) is the centre of cell (9, 9); cell (9 - dr, 9 - dc) is within 350 m when
    # 100 sqrt(dr^2 + dc^2) <= 350, i.e. dr^2 + dc^2 <= 12.25: dr + dc is at most 4 ((2, 2) or
    # (3, 1)), so the nearest such cell is 18 - 4 = 14 moves from the launch corner.
    assert (start == 14).all()
    assert communication_estimate(paper, far) == 14 + service_slots_estimate(paper) - 1
    # Mission level, rho_r = 0.98 of 5000 Mbit = 4900: slot 1 serves 20 users, later slots all 50,
    # at 22.15 Mbit: 5 slots give 20 x 22.15 + 4 x 50 x 22.15 = 4873 < 4900, so 6.
    assert 20 * BEST + 4 * 50 * BEST < 4900e6 <= 20 * BEST + 5 * 50 * BEST
    assert communication_estimate(paper) == 6


def test_mission_bound_counts_rho_r_and_capacity(small) -> None:
    """The issue's case: rho_r = 0.5, rho_c = 0.04 on small. Provably T >= 1 only (one slot of
    service can empty 5 users under unbounded fading); the mean-gain estimate is 3 slots
    (500 Mbit at 10 x 22.15 Mbit per slot), no longer 5."""
    m = variant("small", task={"rho_c": 0.04, "rho_r": 0.5})
    b = mission_bound(m)
    assert (b.coverage_slots, b.communication_slots, b.completion_slots) == (0, 1, 1)
    assert b.communication_slots_estimate == 3 and 2 * 10 * BEST < 500e6 <= 3 * 10 * BEST
    lm = run_episodes(m, make_planner("lawnmower"), episodes=40, seed=5)
    assert (lm.completion_slot >= b.completion_slots).all()
    # Fleet-wide band on the paper's mission: ceil(49 / 10) = 5 slots provably, and
    # ceil(4900 / (10 x 22.15)) = 23 at mean gain.
    fleet = load_mission("missions/paper-fleet-band.toml")
    assert communication_bound(fleet) == 5 and communication_estimate(fleet) == 23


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
    assert (r.completion_slot[ok] >= mission_bound(paper).completion_slots).all()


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


def _first_slots(mission, name: str, episodes: int, seed: int, slots: int = 85) -> tuple[np.ndarray, np.ndarray]:
    """(B,) first slot with C >= rho_c and with R >= rho_r (-1: never within ``slots``)."""
    w = World(mission, episodes, seed=seed)
    p = make_planner(name, seed=seed)
    p.reset(w)
    tc = np.full(episodes, -1)
    tr = np.full(episodes, -1)
    for _ in range(slots):
        if w.done.all():
            break
        w.step(p.act(w))
        tc = np.where((tc < 0) & (w.state.coverage >= mission.task.rho_c), w.state.t, tc)
        tr = np.where((tr < 0) & (w.state.comm_ratio >= mission.task.rho_r - 1e-12), w.state.t, tr)
    return tc, tr


def test_comm_only_serves_first_and_coverage_only_covers_first() -> None:
    """On the clustered mission (hotspots >= 700 m from the launch), the comm-only planner
    reaches R >= rho_r in fewer slots than the lawnmower and the coverage-only planner, and
    the coverage-only planner reaches C >= rho_c long before the comm-only planner does."""
    m = load_mission("missions/clustered.toml")
    cov_c, cov_r = _first_slots(m, "coverage", 30, 7)
    _, lm_r = _first_slots(m, "lawnmower", 30, 7)
    com_c, com_r = _first_slots(m, "comm", 30, 7)
    assert (com_r > 0).all() and (cov_r > 0).all() and (lm_r > 0).all()
    assert com_r.mean() + 4 < min(cov_r.mean(), lm_r.mean())
    assert (cov_c == 17).all()  # the sweep's C is the lawnmower's: users never change its path
    never = np.where(com_c < 0, 86, com_c)
    assert (never > cov_c).all()


def test_coverage_only_never_looks_at_users(paper) -> None:
    """Two seeds give other users and fading but the same UAV paths under the coverage-only
    planner (its moves depend on the map of captures only), while the lawnmower, which serves
    users once the map is done, diverges."""
    m = variant(users={"initial_data_mbit": 1e4})  # episodes run to the energy limit
    paths = {}
    for name in ("coverage", "lawnmower"):
        for seed in (1, 2):
            w = World(m, 1, seed=seed)
            p = make_planner(name)
            p.reset(w)
            cells = []
            for _ in range(40):
                w.step(p.act(w))
                cells.append(w.state.cell[0].copy())
            paths[name, seed] = np.array(cells)
    assert np.array_equal(paths["coverage", 1], paths["coverage", 2])
    assert not np.array_equal(paths["lawnmower", 1], paths["lawnmower", 2])
    # after the grid is captured (slot 19 at best) it keeps flying: it sweeps, it does not park
    assert (np.abs(np.diff(paths["coverage", 1][25:], axis=0)).sum(axis=(1, 2)) > 0).all()
