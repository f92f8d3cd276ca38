"""The observation contract of section III-B: sizes, contents and normalisation."""

from __future__ import annotations

import numpy as np

from policies.learner.observation import EpisodeTracker, global_context, guidance, layout, local_state_dim, local_states
from sim_bridge.world.model import World


def test_local_state_size(paper, small) -> None:
    """x_t = [P_m (2), U_m (10 x 4), P_-m (5 x 2), U_-m (5 x 10 x 4), C_m (9), F_m (16)] = 277 for the paper."""
    assert local_state_dim(paper) == 2 + 40 + 10 + 200 + 9 + 16 == 277
    assert local_state_dim(small) == 2 + 40 + 2 + 40 + 9 + 16


def test_contents_match_the_state(paper) -> None:
    w = World(paper, 3, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(12):
        w.step(rng.integers(0, 4, (3, 6)))
    x = local_states(w.state, paper)
    lay = layout(paper)
    assert x.shape == (3, 6, 277) and x.dtype == np.float32
    assert np.isfinite(x).all() and (x >= 0).all() and (x <= 1).all()
    s = w.state
    for b in range(3):
        for m in range(6):
            r, c = s.cell[b, m]
            assert np.allclose(x[b, m, lay.own_pos], [(c + 0.5) / 10, (r + 0.5) / 10])
            users = x[b, m, lay.own_users].reshape(10, 4)
            mine = np.nonzero(s.assoc[b] == m)[0]
            assert users[:, 0].sum() == len(mine)
            assert (users[len(mine) :] == 0).all()
            for k, n in enumerate(mine):
                expect = [1, s.gu_pos[b, n, 0] / 1000, s.gu_pos[b, n, 1] / 1000, s.gu_data[b, n] / 1e8]
                assert np.allclose(users[k], expect)
            others = [j for j in range(6) if j != m]
            op = x[b, m, lay.other_pos].reshape(5, 2)
            assert np.allclose(op, x[b, others][:, lay.own_pos])
            ou = x[b, m, lay.other_users].reshape(5, 40)
            assert np.allclose(ou, x[b, others][:, lay.own_users])
            win = x[b, m, lay.capture].reshape(3, 3)
            for i, dr in enumerate((1, 0, -1)):
                for j, dc in enumerate((-1, 0, 1)):
                    rr, cc = r + dr, c + dc
                    inside = 0 <= rr < 10 and 0 <= cc < 10
                    assert win[i, j] == (s.captured[b, rr, cc] if inside else 1.0)


def test_corner_window_reads_outside_as_captured(paper) -> None:
    w = World(paper, 1, seed=0)
    x = local_states(w.state, paper)[0, 0]
    win = x[layout(paper).capture].reshape(3, 3)
    # at (0, 0): the south row and west column are outside; centre captured; N, NE, E not yet
    assert win.tolist() == [[1, 0, 0], [1, 1, 0], [1, 1, 1]]


def test_global_context() -> None:
    g = global_context(np.array([0.3]), np.array([0.9]), 0.25)
    assert np.allclose(g, [[0.3, 0.9, 0.7, 0.1, 0.25, 0.75, -0.6]])


def test_episode_state_ema() -> None:
    """C_bar_k = 0.75 C_bar_{k-1} + 0.25 C_k; zeta = (C_bar - R_bar + 1) / 2."""
    t = EpisodeTracker(0.25, alpha0=0.5)
    assert np.allclose(t.state(), [0, 0, 0.5, 0.5])
    t.update(0.8, 0.4, alpha=0.6)
    assert np.allclose(t.state(), [0.2, 0.1, 0.55, 0.6])
    t.update(0.8, 0.4, alpha=0.7)
    assert np.allclose(t.state(), [0.35, 0.175, 0.5875, 0.7])


def test_guidance_by_hand(small) -> None:
    """F_m on a 5x5 grid with two UAVs, read off a drawing of the grid.

    UAV 0 at (row 1, col 1), UAV 1 at (3, 3); everything captured except cells (4, 0) and (0, 4),
    and one user holding half its data at (x 50, y 450), in cell (4, 0)."""
    w = World(small, 1, seed=0)
    s = w.state
    H, W = small.area.rows, small.area.cols
    assert (H, W, small.uav.count) == (5, 5, 2)
    s.cell[0] = [[1, 1], [3, 3]]
    s.departed[0] = True
    s.captured[0] = True
    s.captured[0, 4, 0] = s.captured[0, 0, 4] = False
    s.gu_data[0] = 0.0
    s.gu_pos[0, 0] = [0.5 * small.area.cell_m, 4.5 * small.area.cell_m]
    s.gu_data[0, 0] = 0.5 * s.data0_total / small.users.count
    f = guidance(s, small)[0]
    big = H + W
    # UAV 0: N -> (2,1): 3 to (4,0); S -> (0,1): 3 to (0,4); E -> (1,2): 3 to (0,4); W -> (1,0): 3 to (4,0)
    assert np.allclose(f[0, 0:4], np.array([3, 3, 3, 3]) / big)
    # UAV 1 at (3,3): N -> (4,3): 3; S -> (2,3): 3 to (0,4); E -> (3,4): 3 to (0,4); W -> (3,2): 3 to (4,0)
    assert np.allclose(f[1, 0:4], np.array([3, 3, 3, 3]) / big)
    # half-planes: (4, 0) is north and west of both UAVs, (0, 4) south and east of both
    assert np.allclose(f[:, 4:8], 1 / 25)
    # (4,0) is 4 from UAV 0 and 4 from UAV 1, (0,4) likewise: a tie is in both territories
    assert np.allclose(f[:, 8:12], 1 / 25)
    # UAV 1 moved to (3, 4): (0, 4) is 3 from it and 4 from UAV 0, (4, 0) 5 from it and 4 from UAV 0:
    # one gap each; (0, 4) lies south of UAV 1 and in its own column (neither east nor west)
    s.cell[0, 1] = [3, 4]
    f = guidance(s, small)[0]
    assert np.allclose(f[0, 8:12], [1 / 25, 0, 0, 1 / 25]) and np.allclose(f[1, 8:12], [0, 1 / 25, 0, 0])
    s.cell[0, 1] = [3, 3]
    f = guidance(s, small)[0]
    # the user (x 50, y 450) is north and west of UAV 0's centre (150, 150), north-west of UAV 1's
    share = 0.5 / small.users.count
    assert np.allclose(f[0, 12:16], [share, 0, 0, share]) and np.allclose(f[1, 12:16], [share, 0, 0, share])
    # off the grid, or nothing left to capture: distance 1
    s.cell[0, 0] = [0, 0]
    s.captured[0] = True
    f = guidance(s, small)[0]
    assert np.allclose(f[:, 0:4], 1.0) and np.allclose(f[:, 4:12], 0.0)


def _guidance_reference(state, mission) -> np.ndarray:
    """F_m[:12] by brute force over every (UAV, move, cell): the definition the fast path must match."""
    B, M, _ = state.cell.shape
    H, W = state.captured.shape[1:]
    big, hw = H + W, H * W
    out = np.zeros((B, M, 12))
    moves = [(1, 0), (-1, 0), (0, 1), (0, -1)]
    for b in range(B):
        gaps = [(i, j) for i in range(H) for j in range(W) if not state.captured[b, i, j]]
        for m in range(M):
            r, c = state.cell[b, m]
            for k, (dr, dc) in enumerate(moves):
                tr, tc = r + dr, c + dc
                inside = 0 <= tr < H and 0 <= tc < W
                nearest = min((abs(tr - i) + abs(tc - j) for i, j in gaps), default=big)
                out[b, m, k] = (nearest if inside else big) / big

            def nearest_uav(i: int, j: int, b: int = b) -> int:
                return min(abs(r2 - i) + abs(c2 - j) for r2, c2 in state.cell[b])

            mine = [(i, j) for i, j in gaps if abs(r - i) + abs(c - j) <= nearest_uav(i, j)]
            sides = [[i > r, i < r, j > c, j < c] for i, j in gaps]
            sides_mine = [[i > r, i < r, j > c, j < c] for i, j in mine]
            for k in range(4):
                out[b, m, 4 + k] = sum(s[k] for s in sides) / hw
                out[b, m, 8 + k] = sum(s[k] for s in sides_mine) / hw
    return out


def test_guidance_matches_its_definition_on_random_states(paper, small) -> None:
    """The distance transform and prefix sums give exactly the brute-force features."""
    rng = np.random.default_rng(7)
    for mission in (paper, small):
        w = World(mission, 6, seed=3)
        for t in range(25):
            w.step(rng.integers(0, 4, (6, mission.uav.count)))
            if t % 6 == 5:
                fast = guidance(w.state, mission)
                np.testing.assert_allclose(fast[..., :12], _guidance_reference(w.state, mission))
    # and with nothing left to capture anywhere
    w.state.captured[...] = True
    np.testing.assert_allclose(guidance(w.state, small)[..., :12], _guidance_reference(w.state, small))
