"""A size-free observation for one policy over every mission (issue 25; layout ``LAYOUT``).

The paper's local state (``policies.learner.observation``) has a length set by the fleet, the
users and the sub-channels, so its networks fit one mission. This one has the same shapes for
any grid, fleet and user count, per UAV:

* ``local`` (C_L, K, K): an egocentric window of K x K cells centred on the UAV, north up:
  uncaptured cells, cells outside the grid, the users' data left per cell (relative to the
  mission's mean data per cell), the other airborne UAVs;
* ``global`` (C_G, G, G): the whole grid resampled to G x G blocks (area-weighted): the share of
  cells uncaptured, the users' data left and the other UAVs (each relative to its mission
  mean), and where this UAV is;
* ``scalars`` (S,): the mission's parameters and progress: rho_c, rho_r, C, R, what each still
  lacks, the budget used and left, the fleet and user densities, the band (per UAV or fleet-wide,
  sub-channels per user), the grid's size, the UAV's own position, energy and take-off flag;
* ``others`` (K_O, 4) and ``users`` (K_U, 4) with masks: the ``NEAREST_UAVS`` nearest other
  UAVs and the ``NEAREST_USERS`` nearest users still holding data, relative to this UAV (dx, dy
  in cells over the grid's longer side, and flags or data), for permutation-invariant pooling;
  masks say which rows are real (fewer than K of them: the rest masked). The far ones are in
  the resampled maps already; cutting the sets to the nearest keeps a decision's cost bounded
  by K, not by the fleet times the users (100 UAVs x 400 users was 20 ms of pooling).

Everything is float32 in [-1, 1] (maps and scalars in [0, 1]); relative densities saturate at
``DENSITY_CAP`` times the mission mean. The layout's version is ``LAYOUT``: a checkpoint records
it, and one of another layout is refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from sim_bridge.world.mission import Mission
from sim_bridge.world.model import FleetState

#: The observation layout's version (a checkpoint of another one is refused).
LAYOUT = "general-3"  # 2: the anchor planner's move as an input (general_net); 3: the nearest sets
LOCAL_K = 9  # egocentric window, cells a side (odd: the UAV's own cell in the middle)
GLOBAL_G = 8  # the resampled whole grid, blocks a side
LOCAL_CHANNELS = ("uncaptured", "outside", "user_data", "uavs")
GLOBAL_CHANNELS = ("uncaptured", "user_data", "uavs", "self")
SCALARS = (
    "rho_c", "rho_r", "coverage", "communication", "coverage_lack", "communication_lack", "budget_used",
    "budget_left", "fleet_density", "user_density", "band_fleet", "subchannels_per_user", "rows", "cols",
    "own_row", "own_col", "energy_left", "departed",
)  # fmt: skip
#: The sets' lengths: this many nearest other UAVs, and nearest users holding data.
NEAREST_UAVS, NEAREST_USERS = 8, 16
#: Relative densities (data, UAVs per cell over the mission's mean) are clipped at this, then / it.
DENSITY_CAP = 4.0
#: Grid sides are given as a share of this (the generator's largest grid).
SIDE_SCALE = 20.0


@dataclass
class GeneralObs:
    """One observation of B environments x M UAVs (module docstring); arrays, batch first."""

    local: np.ndarray  # (B, M, C_L, K, K)
    global_: np.ndarray  # (B, M, C_G, G, G)
    scalars: np.ndarray  # (B, M, S)
    others: np.ndarray  # (B, M, K_O, 4): dx, dy, departed, 1 (a real row)
    others_mask: np.ndarray  # (B, M, K_O) bool: a real other UAV
    users: np.ndarray  # (B, M, K_U, 4): dx, dy, data left, present
    users_mask: np.ndarray  # (B, M, K_U) bool: a user taking part and holding data


@lru_cache(maxsize=64)
def _block_weights(n: int, g: int) -> np.ndarray:
    """(g, n) area weights resampling n cells onto g blocks, each row summing to 1."""
    edges = np.linspace(0.0, n, g + 1)
    w = np.zeros((g, n))
    for b in range(g):
        lo, hi = edges[b], edges[b + 1]
        for c in range(int(np.floor(lo)), min(int(np.ceil(hi)), n)):
            w[b, c] = max(0.0, min(hi, c + 1) - max(lo, c))
    w /= w.sum(axis=1, keepdims=True)
    w.setflags(write=False)
    return w


def resample(maps: np.ndarray, g: int = GLOBAL_G) -> np.ndarray:
    """(..., H, W) maps as (..., g, g) area-weighted block means (exact for any H, W; a grid
    smaller than g is spread over the blocks it covers)."""
    H, W = maps.shape[-2:]
    return _block_weights(H, g) @ maps @ _block_weights(W, g).T  # two matmuls: no einsum path search per call


def _users_per_cell(state: FleetState, mission: Mission) -> tuple[np.ndarray, np.ndarray]:
    """(B, H, W) the users' data left per cell (share of one user's initial data), and each
    user's (row, col)."""
    B, N = state.gu_data.shape
    H, W, L = mission.area.rows, mission.area.cols, mission.area.cell_m
    rc = np.stack([np.clip((state.gu_pos[..., 1] // L).astype(int), 0, H - 1),
                   np.clip((state.gu_pos[..., 0] // L).astype(int), 0, W - 1)], axis=-1)  # fmt: skip
    d0 = state.data0_total / N
    left = state.gu_data / d0
    if state.present is not None:
        left = left * state.present
    flat = (np.arange(B)[:, None] * (H * W) + rc[..., 0] * W + rc[..., 1]).ravel()
    per = np.bincount(flat, weights=left.ravel(), minlength=B * H * W)  # summed in order, as np.add.at
    return per.reshape(B, H, W), rc


def _nearest(d2: np.ndarray, keep: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(B, M, k) indices of the ``k`` nearest of n rows at squared distances ``d2`` (B, M, n)
    among those ``keep`` (B, M, n) allows (nearest first; ties in the order argpartition leaves
    them), and whether each is a real one."""
    n = d2.shape[2]
    d = np.where(keep, d2, np.inf)
    idx = np.argpartition(d, k - 1, axis=-1)[..., :k] if n > k else np.broadcast_to(np.arange(n), d.shape).copy()
    near = np.take_along_axis(d, idx, -1)
    order = near.argsort(axis=-1, kind="stable")
    idx = np.take_along_axis(idx, order, -1)
    real = np.isfinite(np.take_along_axis(near, order, -1))
    if n < k:
        pad = k - n
        idx = np.concatenate([idx, np.zeros((*idx.shape[:2], pad), idx.dtype)], axis=-1)
        real = np.concatenate([real, np.zeros((*real.shape[:2], pad), bool)], axis=-1)
    return idx, real


def observe(state: FleetState, mission: Mission, k: int = LOCAL_K, g: int = GLOBAL_G) -> GeneralObs:
    """The size-free observation of every UAV in every environment (module docstring).

    Array work of O(B (H W + M N)) without a per-UAV map: the windows are views into one padded
    plane stack, a UAV's own resampled position is the outer product of two block-weight
    columns (a one-hot map resampled), and the others' resampled map is the fleet's less its own
    (resampling is linear); 100 UAVs x 400 users in about 2 ms (docs/BENCHMARKS.md)."""
    B, M = state.cell.shape[:2]
    H, W = mission.area.rows, mission.area.cols
    N = state.gu_data.shape[1]
    cells = H * W
    h = k // 2
    r_, c_ = state.cell[..., 0], state.cell[..., 1]
    uncaptured = (~state.captured).astype(np.float64)
    data, _ = _users_per_cell(state, mission)
    data_rel = np.minimum(data / max(N / cells, 1e-9), DENSITY_CAP) / DENSITY_CAP
    up = state.departed
    upf = up.astype(np.float64)
    flat = (np.arange(B)[:, None] * cells + r_ * W + c_).ravel()
    occupancy = np.bincount(flat, weights=upf.ravel(), minlength=B * cells).reshape(B, H, W)
    # Egocentric windows: the maps padded by h on every side (outside: captured, no users, no UAVs).
    planes = np.zeros((B, 4, H + 2 * h, W + 2 * h))
    planes[:, 1] = 1.0
    inner = (slice(None), slice(h, h + H), slice(h, h + W))
    planes[:, 0][inner], planes[:, 1][inner], planes[:, 2][inner], planes[:, 3][inner] = (
        uncaptured, 0.0, data_rel, occupancy)  # fmt: skip
    windows = np.lib.stride_tricks.sliding_window_view(planes, (k, k), axis=(2, 3))  # (B, 4, H, W, k, k)
    local = windows[np.arange(B)[:, None], :, r_, c_]  # (B, M, 4, k, k), rows south first
    # The others, excluding the UAV itself when it is up (its own cell is the window's centre).
    local[:, :, 3, h, h] -= up
    local[:, :, 3] = np.minimum(local[:, :, 3], DENSITY_CAP) / DENSITY_CAP
    local = local[:, :, :, ::-1, :]  # rows north to south, as a map is read
    wr, wc = _block_weights(H, g), _block_weights(W, g)
    own = wr.T[r_][..., :, None] * wc.T[c_][..., None, :]  # (B, M, g, g): the one-hot map resampled, exactly
    others_rs = resample(occupancy, g)[:, None] - own * upf[..., None, None]
    glob = np.stack([
        np.broadcast_to(resample(uncaptured, g)[:, None], (B, M, g, g)),
        np.broadcast_to(resample(data_rel, g)[:, None], (B, M, g, g)),
        np.minimum(np.maximum(others_rs, 0.0) / max(M / cells, 1e-9), DENSITY_CAP) / DENSITY_CAP,
        own / np.maximum(own.max(axis=(-2, -1), keepdims=True), 1e-12),
    ], axis=2)[:, :, :, ::-1, :]  # fmt: skip
    cov, comm = state.coverage, np.clip(state.comm_ratio, 0.0, 1.0)
    t = (state.t if state.t is not None else np.zeros(B)) / max(mission.slots_per_budget, 1)
    per_env = np.stack([
        np.full(B, mission.task.rho_c), np.full(B, mission.task.rho_r), cov, comm,
        np.clip(mission.task.rho_c - cov, 0, 1), np.clip(mission.task.rho_r - comm, 0, 1), np.clip(t, 0, 1),
        np.clip(1 - t, 0, 1), np.full(B, min(M / cells, 1.0)), np.full(B, min(N / cells / DENSITY_CAP, 1.0)),
        np.full(B, float(mission.channel.subchannel_scope == "fleet")),
        np.full(B, min(mission.channel.subchannels / max(N, 1), 1.0)),
        np.full(B, min(H / SIDE_SCALE, 1.0)), np.full(B, min(W / SIDE_SCALE, 1.0)),
    ], axis=-1)  # fmt: skip
    per_uav = np.stack([
        (r_ + 0.5) / H, (c_ + 0.5) / W, np.clip(state.energy_j / mission.uav.energy_budget_j, 0, 1), upf,
    ], axis=-1)  # fmt: skip
    scalars = np.concatenate([np.broadcast_to(per_env[:, None], (B, M, per_env.shape[-1])), per_uav], axis=-1)
    span = float(max(H, W))
    x, y = c_ + 0.5, r_ + 0.5  # (B, M) in cells
    ox, oy = (x[:, None, :] - x[:, :, None]) / span, (y[:, None, :] - y[:, :, None]) / span  # (B, M, M)
    not_self = np.broadcast_to(~np.eye(M, dtype=bool)[None], (B, M, M))
    di, dj = r_[:, None, :] - r_[:, :, None], c_[:, None, :] - c_[:, :, None]  # whole cells: exact ties
    oi, others_mask = _nearest(di * di + dj * dj, not_self, NEAREST_UAVS)
    b3 = np.arange(B)[:, None, None]
    take = lambda a, i: np.take_along_axis(a, i, 2)  # noqa: E731
    others = np.stack([take(ox, oi), take(oy, oi), upf[b3, oi], others_mask.astype(np.float64)], axis=-1)
    ux, uy = state.gu_pos[..., 0] / mission.area.cell_m, state.gu_pos[..., 1] / mission.area.cell_m  # (B, N)
    udx, udy = (ux[:, None, :] - x[..., None]) / span, (uy[:, None, :] - y[..., None]) / span  # (B, M, N)
    d0 = state.data0_total / max(N, 1)
    present = np.ones((B, N), bool) if state.present is None else state.present
    live = present & (state.gu_data > 0)
    ui, users_mask = _nearest(udx * udx + udy * udy, np.broadcast_to(live[:, None], (B, M, N)), NEAREST_USERS)
    users = np.stack([take(udx, ui), take(udy, ui), np.clip(state.gu_data / d0, 0, 1)[b3, ui],
                      present.astype(np.float64)[b3, ui]], axis=-1)  # fmt: skip
    others = np.where(others_mask[..., None], others, 0.0)
    users = np.where(users_mask[..., None], users, 0.0)
    f32 = np.float32
    return GeneralObs(np.ascontiguousarray(local, f32), np.ascontiguousarray(glob, f32),
                      np.ascontiguousarray(scalars, f32), np.clip(others, -1, 1).astype(f32), others_mask,
                      np.clip(users, -1, 1).astype(f32), users_mask)  # fmt: skip


#: The mission's parameters the episode-level actor reads (size-free: no count, no side).
EPISODE_FEATURES = ("rho_c", "rho_r", "band_fleet", "fleet_density", "user_density", "budget_per_cell")


def episode_features(mission: Mission) -> np.ndarray:
    """(len(EPISODE_FEATURES),) float32 in [0, 1]: what alpha_k is a function of."""
    cells = mission.area.rows * mission.area.cols
    M, N = mission.uav.count, mission.users.count
    return np.array([
        mission.task.rho_c, mission.task.rho_r, float(mission.channel.subchannel_scope == "fleet"),
        min(M / cells, 1.0), min(N / cells / 4.0, 1.0), min(mission.slots_per_budget * M / cells / 10.0, 1.0),
    ], np.float32)  # fmt: skip
