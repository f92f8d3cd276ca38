"""The observation contract of section III-B: one builder for training and for service.

The training environment and the planner service both call these functions on a
:class:`~sim_bridge.world.model.FleetState`, so the policy sees, bit for bit, the same input in
both places. Everything is normalised to roughly [0, 1] and has a fixed size:

* local state  x_t = [P_m, U_m, P_-m, U_-m, C_m]          (per UAV, :func:`local_states`)
* global context g_t = [C, R, 1-C, 1-R, a_k, 1-a_k, C-R]   (per env, :func:`global_context`)
* episode state s_k^ep = [C_bar, R_bar, zeta_k, a_{k-1}]   (:class:`EpisodeTracker`)

Layout choices (see docs/PAPER.md): positions are (x east, y north) divided by the area
size; each UAV's GU list is padded to the sub-channel count with rows of zeros, a GU row
being (1, x, y, D_n / D_n(0)) sorted by GU id (the leading 1 marks a real row: a GU served
in the last slot may have just emptied its queue, so data alone cannot mark padding);
other UAVs come in priority order; C_m is the 3x3 capture
window around the UAV, rows north to south, with cells outside the grid read as captured
(there is nothing to gain there).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from types import ModuleType

import numpy as np

from sim_bridge.world.mission import Mission
from sim_bridge.world.model import MOVES, FleetState, _load_kernels, kernels_ready

GU_FEATURES = 4  # present, x, y, data fraction
GUIDANCE_DIM = 16  # 4 moves x nearest gap, 4 half-planes x (gaps, own gaps, data left)
GLOBAL_CONTEXT_DIM = 7
EPISODE_STATE_DIM = 4


@dataclass(frozen=True)
class ObsLayout:
    """Sizes and offsets of the local state, so that tests and tools can slice it."""

    uavs: int
    slots: int  # sub-channels: GU rows per UAV

    @property
    def own_pos(self) -> slice:
        return slice(0, 2)

    @property
    def own_users(self) -> slice:
        return slice(2, 2 + self.slots * GU_FEATURES)

    @property
    def other_pos(self) -> slice:
        s = self.own_users.stop
        return slice(s, s + 2 * (self.uavs - 1))

    @property
    def other_users(self) -> slice:
        s = self.other_pos.stop
        return slice(s, s + (self.uavs - 1) * self.slots * GU_FEATURES)

    @property
    def capture(self) -> slice:
        s = self.other_users.stop
        return slice(s, s + 9)

    @property
    def guidance(self) -> slice:
        s = self.capture.stop
        return slice(s, s + GUIDANCE_DIM)

    @property
    def dim(self) -> int:
        return self.guidance.stop


def layout(mission: Mission) -> ObsLayout:
    return ObsLayout(uavs=mission.uav.count, slots=mission.channel.subchannels)


def local_state_dim(mission: Mission) -> int:
    return layout(mission).dim


_NO_PRESENT = np.ones((1, 1), bool)  # the compiled data terms' ``present`` when every user takes part
_TERMS_BUFFER = 1 << 18  # float64 values (2 MiB): the compiled data terms, per call

# The 3x3 window around a UAV: (d_row, d_col), rows from north (+1) to south (-1).
_WINDOW = np.array([(dr, dc) for dr in (1, 0, -1) for dc in (-1, 0, 1)], dtype=np.int64)


@lru_cache(maxsize=32)
def _tables(M: int, S: int, H: int, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index tables of one fleet and grid shape, built once (they cost O(M^2) Python to build).

    ``others`` (M, M-1): the other UAVs in priority order; ``users_idx`` (M, (M-1) S F): for
    each UAV, where its other-users block reads in the flattened (M S F) users of the fleet;
    ``cells`` (2, H W): the row and column of every flat cell index."""
    others = np.array([[j for j in range(M) if j != m] for m in range(M)], dtype=np.int64).reshape(M, M - 1)
    block = S * GU_FEATURES
    users_idx = (others[:, :, None] * block + np.arange(block)).reshape(M, (M - 1) * block)
    cells = np.stack(np.divmod(np.arange(H * W), W))
    for t in (others, users_idx, cells):
        t.flags.writeable = False
    return others, users_idx, cells


def local_states(state: FleetState, mission: Mission, kernel: str | None = None) -> np.ndarray:
    """(B, M, D) float32 local states x_t of every UAV in every environment.

    Written straight into the float32 result: each value is the float64 computation rounded
    once to float32, as before when the parts were concatenated in float64 and cast at the end.
    All but the guidance features' float sums run in one compiled kernel (``local_obs``), with
    identical results, where this process has loaded the kernels (``kernel`` as in
    :func:`guidance`): the numpy code below is the reference, and a decision's largest part.
    """
    lay = layout(mission)
    B, M, _ = state.cell.shape
    N = state.gu_pos.shape[1]
    S = lay.slots
    width, height = mission.area.width_m, mission.area.height_m
    H, W = state.captured.shape[1:]
    cell_m = mission.area.cell_m
    out = np.empty((B, M, lay.dim), np.float32)
    k = _kernels_for(kernel)
    if k is not None and _float64(state) and k.local_obs(
        np.ascontiguousarray(state.cell, np.int64), np.ascontiguousarray(state.assoc, np.int64),
        np.ascontiguousarray(state.gu_pos, np.float64), np.ascontiguousarray(state.gu_data, np.float64),
        np.ascontiguousarray(state.captured, bool), float(width), float(height), float(cell_m),
        state.data0_total / N, S, out,
    ):  # fmt: skip
        out[..., lay.guidance] = guidance(state, mission, kernel)
        return out
    _, users_idx, _ = _tables(M, S, H, W)

    # P: UAV positions as normalised cell centres (x, y).
    pos = out[..., lay.own_pos]
    pos[..., 0] = (state.cell[..., 1] + 0.5) * cell_m / width
    pos[..., 1] = (state.cell[..., 0] + 0.5) * cell_m / height

    # U: per-UAV padded list of the GUs it served in the last slot.
    users = np.zeros((B, M, S, GU_FEATURES), np.float32)
    b, n = np.nonzero(state.assoc >= 0)
    if len(b):
        m = state.assoc[b, n]
        # slot = rank of GU n among the GUs of its UAV, by GU id (np.nonzero is in (b, n) order)
        key = b * M + m
        order = np.argsort(key, kind="stable")
        ks = key[order]
        first = np.searchsorted(ks, ks, side="left")
        slot = np.empty_like(order)
        slot[order] = np.arange(len(order)) - first
        keep = slot < S
        b, m, n, slot = b[keep], m[keep], n[keep], slot[keep]
        users[b, m, slot, 0] = 1.0
        users[b, m, slot, 1] = state.gu_pos[b, n, 0] / width
        users[b, m, slot, 2] = state.gu_pos[b, n, 1] / height
        users[b, m, slot, 3] = state.gu_data[b, n] / (state.data0_total / N)
    users = users.reshape(B, M, S * GU_FEATURES)
    out[..., lay.own_users] = users

    # Others, in priority order, excluding self.
    if M > 1:
        out[..., lay.other_pos] = np.take(pos.reshape(B, 2 * M), users_idx_pos(M), axis=1)
        flat = users.reshape(B, M * S * GU_FEATURES)
        if M < 16:  # one gather through the cached table
            out[..., lay.other_users] = np.take(flat, users_idx, axis=1)
        else:  # UAV m's block is the fleet's with block m cut out: two contiguous copies, no index traffic
            blk, o = S * GU_FEATURES, lay.other_users.start
            for m in range(M):
                out[:, m, o : o + m * blk] = flat[:, : m * blk]
                out[:, m, o + m * blk : o + (M - 1) * blk] = flat[:, (m + 1) * blk :]

    # C_m: 3x3 window, outside the grid counts as captured.
    padded = np.ones((B, H + 2, W + 2), np.float32)
    padded[:, 1:-1, 1:-1] = state.captured
    rows = state.cell[..., 0][:, :, None] + _WINDOW[None, None, :, 0] + 1
    cols = state.cell[..., 1][:, :, None] + _WINDOW[None, None, :, 1] + 1
    out[..., lay.capture] = padded[np.arange(B)[:, None, None], rows, cols]  # (B, M, 9)
    out[..., lay.guidance] = guidance(state, mission)
    return out


def _kernels_for(kernel: str | None) -> ModuleType | None:
    """The kernel module an observation function uses: None (the numpy reference) for "numpy",
    loaded for "numba", and for None only if this process has loaded it already."""
    if kernel is None:
        return kernels_ready()
    return None if kernel == "numpy" else _load_kernels()


def _float64(state: FleetState) -> bool:
    """The kernels compute in float64: a state held in float32 (a user's own) goes to numpy,
    whose float32 arithmetic rounds differently."""
    return state.gu_pos.dtype == np.float64 and state.gu_data.dtype == np.float64


@lru_cache(maxsize=32)
def users_idx_pos(M: int) -> np.ndarray:
    """(M, 2 (M-1)): where each UAV's other-positions block reads in the flattened (M 2) positions."""
    others = _tables(M, 1, 1, 1)[0]
    idx = (others[:, :, None] * 2 + np.arange(2)).reshape(M, 2 * (M - 1))
    idx.flags.writeable = False
    return idx


def guidance(state: FleetState, mission: Mission, kernel: str | None = None) -> np.ndarray:
    """(B, M, 16) F_m: where the work is, beyond the 3x3 window (the project's addition to x_t).

    The paper's x_t shows a UAV the captures of its 3x3 window only: once its neighbourhood is
    done it cannot tell where the uncaptured cells are, nor which of them another UAV will reach
    first, nor where the undelivered data is. These features are what a lawnmower or a greedy
    planner reads from the fleet state, compressed to a fixed size:

    * for each move (N, S, E, W): the Manhattan distance from the cell it reaches to the nearest
      uncaptured cell, divided by H + W (1 for a move off the grid, or when all is captured);
    * for each half-plane (north of the UAV's row, south, east of its column, west): the share
      of all cells that are uncaptured there; the share that are uncaptured and no farther from
      this UAV than from any other (its "territory"); and the share of the users' initial data
      still undelivered there (users no longer present excluded).

    The integer part and the data terms (not their sums) run in compiled kernels, with identical
    results, where this process has loaded the kernels already (``kernel`` None; "numba" loads
    them, "numpy" is the reference); a cell off the grid, or a state held in float32, takes the
    numpy path for the part concerned.
    """
    B, M, _ = state.cell.shape
    out = np.empty((B, M, GUIDANCE_DIM), np.float64)
    k = _kernels_for(kernel)
    cell = np.ascontiguousarray(state.cell, np.int64)
    # the same integers, compiled, where every UAV's cell is on the grid (the kernel checks)
    if k is None or not k.guidance_cells(np.ascontiguousarray(state.captured, bool), cell, MOVES, out):
        _guidance_cells(state, out)
    if k is None or not _float64(state):
        _guidance_data(state, mission, out)
        return out
    # the data terms compiled too, a few environments at a time (a bounded buffer); their sums
    # stay numpy's, whose pairwise order is the reference's
    N = state.gu_data.shape[1]
    pos, data = np.ascontiguousarray(state.gu_pos), np.ascontiguousarray(state.gu_data)
    present = _NO_PRESENT if state.present is None else np.ascontiguousarray(state.present, bool)
    step = max(1, _TERMS_BUFFER // (M * 4 * N))
    terms = np.empty((min(B, step), M, 4, N), np.float64)
    for b0 in range(0, B, step):
        sl = slice(b0, min(B, b0 + step))
        t = terms[: sl.stop - b0]
        k.guidance_data_terms(cell[sl], pos[sl], data[sl], present if state.present is None else present[sl],
                              state.present is not None, float(mission.area.cell_m), float(state.data0_total),
                              t)  # fmt: skip
        out[sl, :, 12:16] = t.sum(-1)
    return out


def _guidance_cells(state: FleetState, out: np.ndarray) -> None:
    """Entries 0-11 of :func:`guidance` in numpy (the reference of the compiled kernel)."""
    B, M, _ = state.cell.shape
    H, W = state.captured.shape[1:]
    hw = H * W
    big = H + W
    unc = ~state.captured  # (B, H, W)
    r, c = state.cell[..., 0], state.cell[..., 1]  # (B, M)

    # Distance of every cell to the nearest uncaptured one: the Manhattan distance transform,
    # separable (a forward and a backward sweep along the columns, then along the rows).
    d = np.where(unc, 0, big).astype(np.int64)
    for k in range(1, W):
        np.minimum(d[:, :, k], d[:, :, k - 1] + 1, out=d[:, :, k])
    for k in range(W - 2, -1, -1):
        np.minimum(d[:, :, k], d[:, :, k + 1] + 1, out=d[:, :, k])
    for k in range(1, H):
        np.minimum(d[:, k], d[:, k - 1] + 1, out=d[:, k])
    for k in range(H - 2, -1, -1):
        np.minimum(d[:, k], d[:, k + 1] + 1, out=d[:, k])
    np.minimum(d, big, out=d)
    tgt = state.cell[:, :, None, :] + MOVES[None, None]  # (B, M, 4, 2)
    tr, tc = tgt[..., 0], tgt[..., 1]
    inside = (tr >= 0) & (tr < H) & (tc >= 0) & (tc < W)
    near = d[np.arange(B)[:, None, None], np.clip(tr, 0, H - 1), np.clip(tc, 0, W - 1)]
    out[..., 0:4] = np.where(inside, near, big) / big

    # Half-planes, in the order of the moves: north (row > r), south, east (col > c), west;
    # counted from prefix sums of uncaptured cells per row and per column.
    def halves(per_row: np.ndarray, per_col: np.ndarray) -> np.ndarray:
        """(B, M or 1, H) and (B, M or 1, W) counts -> (B, M, 4) counts beyond each UAV's row / column."""
        rs, cs = np.cumsum(per_row, axis=-1), np.cumsum(per_col, axis=-1)
        upto_r = np.take_along_axis(rs, r[..., None], -1)[..., 0]  # rows <= r
        upto_c = np.take_along_axis(cs, c[..., None], -1)[..., 0]
        at_r = np.take_along_axis(per_row, r[..., None], -1)[..., 0]
        at_c = np.take_along_axis(per_col, c[..., None], -1)[..., 0]
        return np.stack([rs[..., -1] - upto_r, upto_r - at_r, cs[..., -1] - upto_c, upto_c - at_c], -1)

    rows_unc, cols_unc = unc.sum(axis=2), unc.sum(axis=1)  # (B, H), (B, W)
    out[..., 4:8] = halves(rows_unc[:, None], cols_unc[:, None]) / hw  # the same counts for every UAV
    # Territory: the cells no other UAV is nearer to, i.e. those where this UAV is at the fleet's
    # minimum distance (ties shared).
    rr, cc = _tables(M, 1, H, W)[2]
    own = np.abs(rr - r[..., None]) + np.abs(cc - c[..., None])  # (B, M, HW)
    mine = (own == own.min(axis=1, keepdims=True)).reshape(B, M, H, W) & unc[:, None]
    out[..., 8:12] = halves(mine.sum(axis=3), mine.sum(axis=2)) / hw


def _guidance_data(state: FleetState, mission: Mission, out: np.ndarray) -> None:
    """Entries 12-15 of :func:`guidance`: the undelivered data per half-plane, by the users'
    positions against the UAV's cell centre (float sums: numpy's order, never compiled)."""
    cell_m = mission.area.cell_m
    ux = ((state.cell[..., 1] + 0.5) * cell_m)[..., None]  # (B, M, 1)
    uy = ((state.cell[..., 0] + 0.5) * cell_m)[..., None]
    gx, gy = state.gu_pos[:, None, :, 0], state.gu_pos[:, None, :, 1]  # (B, 1, N)
    data = state.gu_data if state.present is None else state.gu_data * state.present
    data = data[:, None, :] / state.data0_total
    out[..., 12] = (data * (gy > uy)).sum(-1)
    out[..., 13] = (data * (gy < uy)).sum(-1)
    out[..., 14] = (data * (gx > ux)).sum(-1)
    out[..., 15] = (data * (gx < ux)).sum(-1)


def global_context(coverage: np.ndarray, comm: np.ndarray, alpha: np.ndarray | float) -> np.ndarray:
    """(B, 7) g_t = [C, R, 1-C, 1-R, a_k, 1-a_k, C-R] for the step-level weight network."""
    c = np.asarray(coverage, np.float64)
    r = np.asarray(comm, np.float64)
    a = np.asarray(alpha, np.float64)
    a = a if a.shape == c.shape else np.full(c.shape, a)
    # each value computed in float64 and rounded once, as stack + astype did, in fewer calls
    g = np.array([c, r, 1 - c, 1 - r, a, 1 - a, c - r], np.float32)
    return (g.T if g.ndim == 2 else np.moveaxis(g, 0, -1)).copy()


class EpisodeTracker:
    """Exponential moving averages of C(T) and R(T) across episodes, and s_k^ep.

    C_bar_k = (1 - a_ema) C_bar_{k-1} + a_ema C_k (the paper's footnote); before the first
    episode both averages are 0, the paper's implicit start.
    """

    def __init__(self, ema_alpha: float, alpha0: float = 0.5) -> None:
        self.ema_alpha = ema_alpha
        self.c_bar = 0.0
        self.r_bar = 0.0
        self.alpha_prev = alpha0

    def state(self) -> np.ndarray:
        """s_k^ep = [C_bar_{k-1}, R_bar_{k-1}, zeta_k, alpha_{k-1}]."""
        zeta = (self.c_bar - self.r_bar + 1.0) / 2.0
        return np.array([self.c_bar, self.r_bar, zeta, self.alpha_prev], np.float32)

    def update(self, coverage: float, comm: float, alpha: float) -> None:
        a = self.ema_alpha
        self.c_bar = (1 - a) * self.c_bar + a * float(coverage)
        self.r_bar = (1 - a) * self.r_bar + a * float(comm)
        self.alpha_prev = float(alpha)
