"""Separation of the fleet's legs (``planner.airspace.rules``), checked on the geometry itself.

A pilot watching the fleet should never see two aircraft closer than the simulator's floor
(20 m horizontally, unless 5 m apart vertically), even when a command reaches one vehicle late
over a lossy link (the service then holds whoever follows it into the spot it leaves:
``waits_for``). The checks here fly the assigned legs by sampling positions in time, not by the
module's own closed-form test.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.airspace.rules import CLIMB_MPS, LAYER_M, Move, Point, assign, launch_layer, waits_for
from sim_bridge.simulator import SEPARATION_HORIZONTAL_M, SEPARATION_VERTICAL_M
from sim_bridge.vehicles.vehicle import launch_spots
from sim_bridge.world.model import MOVES, decide_sequential

CELL_M, SPEED = 100.0, 20.0


def centre(cell: tuple[int, int]) -> tuple[float, float]:
    return (cell[1] + 0.5) * CELL_M, (cell[0] + 0.5) * CELL_M


def track(start: tuple[float, float], end: tuple[float, float], t: np.ndarray, delay: float = 0.0) -> np.ndarray:
    """(len(t), 2) positions of a UAV that leaves ``start`` ``delay`` s late at SPEED."""
    leg = math.dist(start, end)
    f = np.clip((t - delay) * SPEED / leg, 0.0, 1.0) if leg > 0 else np.zeros_like(t)
    return np.array(start)[None] + f[:, None] * (np.array(end) - np.array(start))[None]


def height(start_m: float, end_m: float, t: np.ndarray, delay: float = 0.0) -> np.ndarray:
    """Height above the mission height, climbing or descending at CLIMB_MPS."""
    step = np.clip((t - delay) * CLIMB_MPS, 0.0, abs(end_m - start_m))
    return start_m + np.sign(end_m - start_m) * step


def breaches(
    moves: list[Move], points: dict[int, Point], late: int | None = None, start_m: dict[int, float] | None = None
) -> list[tuple[int, int, float]]:
    """Pairs that come closer than the floor while every UAV flies its leg, the one ``late``
    starting a whole leg late (it is still where it was while the others fly), and with it
    every UAV the service holds for it (``waits_for``), and those held for these in turn.
    ``start_m``: heights above the mission height now (default: all at it)."""
    start_m = start_m or {}
    t = np.linspace(0.0, 2 * CELL_M / SPEED, 801)
    held = {late} if late is not None else set()
    waits = waits_for(moves, points, start_m)
    while grown := {b for b, leaders in waits.items() if b not in held and held & set(leaders)}:
        held |= grown  # a held UAV has not accepted its target either: its followers wait too
    paths = {}
    for m in moves:
        p = points.get(m.sysid)
        z0 = start_m.get(m.sysid, 0.0)
        end, alt = ((p.x, p.y), p.extra_alt_m) if p is not None else (m.start, z0)
        delay = t[-1] if m.sysid in held else 0.0
        paths[m.sysid] = (track(m.start, end, t, delay), height(z0, alt, t, delay))
    out = []
    ids = sorted(paths)
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            h = np.linalg.norm(paths[a][0] - paths[b][0], axis=1)
            v = np.abs(paths[a][1] - paths[b][1])
            bad = (h < SEPARATION_HORIZONTAL_M - 1e-6) & (v < SEPARATION_VERTICAL_M)  # the simulator's floor
            if bad.any():
                out.append((a, b, float(h[bad].min())))
    return out


def test_queue_slots_and_layers_keep_two_uavs_apart() -> None:
    """Two UAVs sent to one cell: the first gets the centre, the second a waiting point 42 m
    away; two UAVs swapping cells pass each other separated."""
    same = assign([Move(1, (50.0, 50.0), (1, 1)), Move(2, (250.0, 150.0), (1, 1))], CELL_M, SPEED)
    assert (same[1].x, same[1].y, same[1].centre) == (150.0, 150.0, True)
    assert not same[2].centre and math.dist((same[2].x, same[2].y), (150.0, 150.0)) > 40
    swap = [Move(1, (150.0, 50.0), (0, 2)), Move(2, (250.0, 50.0), (0, 1))]
    points = assign(swap, CELL_M, SPEED)
    assert breaches(swap, points) == []


def test_a_uav_following_another_into_its_cell_waits_for_it_to_leave() -> None:
    """UAV 1 leaves cell (1, 1) east while UAV 2 comes in from the west to its centre (its photo
    spot): UAV 2 is held until UAV 1 is on its way, so a late command to UAV 1 never puts the two
    together on the centre. Nobody waits where nobody is leaving."""
    moves = [Move(1, centre((1, 1)), (1, 2)), Move(2, centre((1, 0)), (1, 1)), Move(3, centre((3, 3)), (3, 4))]
    points = assign(moves, CELL_M, SPEED)
    assert (points[2].x, points[2].y, points[2].centre) == (*centre((1, 1)), True)
    assert waits_for(moves, points, {}) == {2: [1]}
    assert breaches(moves, points) == []
    assert breaches(moves, points, late=1) == []
    # without the wait, the late leader is still on the centre when UAV 2 arrives
    t = np.linspace(0.0, 10.0, 101)
    gap = np.linalg.norm(track(moves[1].start, (points[2].x, points[2].y), t) - np.array(centre((1, 1))), axis=1)
    assert gap.min() < SEPARATION_HORIZONTAL_M


def test_a_column_of_followers_waits_for_its_head() -> None:
    """Three UAVs in a column, each flying into the cell the one ahead leaves: the second waits
    for the first, the third for the second, so a late first command holds the whole column
    (hypothesis found a fleet where a model holding only direct followers met 0 m apart)."""
    moves = [Move(1, centre((2, 3)), (3, 3)), Move(2, centre((1, 3)), (2, 3)), Move(3, centre((1, 2)), (1, 3))]
    points = assign(moves, CELL_M, SPEED)
    assert waits_for(moves, points, {}) == {2: [1], 3: [2]}
    assert all(breaches(moves, points, late) == [] for late in (None, 1, 2, 3))


def test_a_uav_a_layer_away_does_not_wait() -> None:
    """The one leaving is a layer above the spot (it waited there stacked): the other is already
    vertically clear of it and goes at once."""
    moves = [Move(1, centre((1, 1)), (1, 2)), Move(2, centre((1, 0)), (1, 1))]
    points = assign(moves, CELL_M, SPEED)
    assert waits_for(moves, points, {1: LAYER_M}) == {}
    assert breaches(moves, points, late=1, start_m={1: LAYER_M}) == []


@st.composite
def fleets(draw):
    """A fleet on a 5 x 5 grid, one UAV per cell at its centre (the World's constraint (d)),
    and legal moves drawn in priority order as the policy makes them."""
    n = draw(st.integers(2, 6))
    flat = draw(st.lists(st.integers(0, 24), min_size=n, max_size=n, unique=True))
    cell = np.array([[[f // 5, f % 5] for f in flat]])
    fly = np.array([draw(st.lists(st.booleans(), min_size=n, max_size=n))])
    picks = draw(st.lists(st.integers(0, 3), min_size=n, max_size=n))

    legal: list[bool] = []

    def choose(m: int, mask: np.ndarray) -> np.ndarray:
        ok = np.flatnonzero(mask[0])
        legal.append(len(ok) > 0)
        return np.array([ok[picks[m] % len(ok)] if len(ok) else 0])

    actions = decide_sequential(cell, np.ones((1, n), bool), fly, (5, 5), choose)
    moves = []
    for m in range(n):
        here = (int(cell[0, m, 0]), int(cell[0, m, 1]))
        tgt = np.array(here) + MOVES[actions[0, m]]
        moves.append(Move(m + 1, centre(here), (int(tgt[0]), int(tgt[1])) if legal[m] else None))
    return moves


@settings(max_examples=300, deadline=None)
@given(fleets(), st.data())
def test_legal_moves_stay_separated_even_when_one_command_is_late(moves, data) -> None:
    """Any legal joint move of up to 6 UAVs: flown in step, or with any one vehicle's command a
    whole leg late (and whoever waits for it held), no two aircraft come closer than 20 m unless
    5 m apart vertically."""
    points = assign(moves, CELL_M, SPEED)
    late = data.draw(st.sampled_from([None] + [m.sysid for m in moves]))
    assert breaches(moves, points, late) == []


@pytest.mark.parametrize("pair", list(itertools.permutations(range(6), 2)))
@pytest.mark.parametrize("descent_mps", [1.0, 1.5])
def test_uavs_leaving_the_launch_cell_from_their_layers_fly_to_their_photos(pair, descent_mps) -> None:
    """Six UAVs over their launch spots (30 m apart, as `planner demo` stands them), each on its own
    launch layer: any two that leave for the two neighbouring cells at once are sent to the
    centres at the mission height (their photos, as in the model: no detour a layer up), and
    flown with PX4's climb and a descent of 1-1.5 m/s, nobody comes closer than the floor."""
    spots = [(50.0 + x, 50.0 + y) for x, y in launch_spots(6, 30.0)]
    first, second = pair
    targets = {first: (1, 0), second: (0, 1)}
    moves = [Move(k + 1, spots[k], targets.get(k), launch_layer(k)) for k in range(6)]
    points = assign(moves, CELL_M, SPEED)
    for k, cell in targets.items():
        p = points[k + 1]
        assert (p.x, p.y, p.extra_alt_m, p.centre) == (*centre(cell), 0.0, True)
    t = np.linspace(0.0, 40.0, 4001)
    paths = {}
    for m in moves:
        p = points.get(m.sysid)
        end = (p.x, p.y) if p is not None else m.start
        z0, z1 = m.start_alt_m, p.extra_alt_m if p is not None else m.start_alt_m
        rate = CLIMB_MPS if z1 > z0 else descent_mps
        paths[m.sysid] = (track(m.start, end, t), z0 + np.sign(z1 - z0) * np.clip(t * rate, 0.0, abs(z1 - z0)))
    for a, b in itertools.combinations(sorted(paths), 2):
        h = np.linalg.norm(paths[a][0] - paths[b][0], axis=1)
        v = np.abs(paths[a][1] - paths[b][1])
        assert not ((h < SEPARATION_HORIZONTAL_M) & (v < SEPARATION_VERTICAL_M)).any(), (a, b)


def test_a_crossing_counts_the_heights_the_legs_start_from() -> None:
    """Two legs that cross at one height are separated (the later one a layer up); the same legs
    flown by UAVs 10 m apart in height that both descend to the mission height only at the end
    cross clear of each other, and neither is sent up."""
    a, b = Move(1, (50.0, 35.0), (1, 0)), Move(2, (50.0, 65.0), (0, 1))
    level = assign([a, b], CELL_M, SPEED)
    assert level[2].extra_alt_m > 0 or not level[2].centre
    apart = assign([Move(1, a.start, a.target, 0.0), Move(2, b.start, b.target, 10.0)], CELL_M, SPEED)
    assert apart[1].extra_alt_m == apart[2].extra_alt_m == 0.0 and apart[2].centre
