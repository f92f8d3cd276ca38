"""Invariants over arbitrary move sequences (hypothesis): what must hold whatever a policy does."""

from __future__ import annotations

import numpy as np
from conftest import variant
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim_bridge.world.model import World

SMALL_CROWDED = variant("small", uav={"count": 6})  # 6 UAVs on 25 cells: many conflicts


def _airborne_cells(w: World) -> list[list[tuple[int, int]]]:
    out = []
    for b in range(w.B):
        fly = w.state.departed[b] & w.active[b]
        out.append([tuple(c) for c in w.state.cell[b][fly]])
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    moves=st.lists(st.lists(st.integers(0, 3), min_size=6, max_size=6), min_size=1, max_size=60),
)
def test_invariants_over_random_moves(seed: int, moves: list[list[int]]) -> None:
    """No two airborne UAVs share a cell; C and R never decrease and stay in [0, 1]; data >= 0."""
    w = World(SMALL_CROWDED, 3, seed=seed)
    prev_c, prev_r = w.state.coverage.copy(), w.state.comm_ratio.copy()
    rng = np.random.default_rng(seed)
    for row in moves:
        acts = np.array([row, rng.permutation(row), rng.integers(0, 4, 6)])
        before = w.state.cell.copy()
        was_up = w.state.departed & w.active
        w.step(acts)
        # no two UAVs exchange cells in one slot (a head-on pass), counting those taking off
        moved = (w.state.cell != before).any(-1)
        for b in range(3):
            for i in range(6):
                for j in range(6):
                    if i != j and moved[b, i] and moved[b, j] and (was_up[b, i] or was_up[b, j]):
                        assert not (
                            (w.state.cell[b, i] == before[b, j]).all() and (w.state.cell[b, j] == before[b, i]).all()
                        )
        for cells in _airborne_cells(w):
            assert len(cells) == len(set(cells))
        c, r = w.state.coverage, w.state.comm_ratio
        assert (c >= prev_c).all() and (r >= prev_r - 1e-12).all()
        assert ((c >= 0) & (c <= 1)).all() and ((r >= 0) & (r <= 1 + 1e-12)).all()
        assert (w.state.gu_data >= 0).all()
        assert ((w.state.cell >= 0) & (w.state.cell < 5)).all()
        prev_c, prev_r = c.copy(), r.copy()
    assert w.collisions.sum() == 0


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), slots=st.integers(1, 40))
def test_sequential_choice_never_holds_a_uav_with_a_legal_move(seed: int, slots: int) -> None:
    """A policy that always picks a legal move from its mask is never overridden by the world."""
    w = World(SMALL_CROWDED, 2, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(slots):
        masks = {}

        def choose(m, mask, masks=masks):
            masks[m] = mask.copy()
            return np.where(mask, rng.random(mask.shape), -1).argmax(1)

        res = w.step(w.decide(choose))
        for m, mask in masks.items():
            had_move = mask.any(axis=1)
            assert not (res.hovered[:, m] & had_move).any()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_energy_never_negative_and_monotone(seed: int) -> None:
    w = World(SMALL_CROWDED, 2, seed=seed)
    rng = np.random.default_rng(seed)
    prev = w.state.energy_j.copy()
    while not w.done.all():
        w.step(rng.integers(0, 4, (2, 6)))
        assert (w.state.energy_j >= 0).all() and (w.state.energy_j <= prev).all()
        prev = w.state.energy_j.copy()
