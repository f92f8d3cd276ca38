"""The HDWDRL system model (paper section II), vectorised over environments, UAVs and users.

One :class:`World` holds ``B`` independent episodes of the same mission. Every piece of
state is an array whose first axis is the environment, so a single environment is just
``B = 1`` and the training loop, the evaluator and the MAVLink simulator all run the same
code. The physics of one slot, in the order the paper's slot decomposition gives it:

1. decision (``t_d``): each UAV picks one of four moves; moves are resolved in priority
   order (UAV 0 first) so that no two airborne UAVs ever share a cell (constraint (d));
2. flight (``t_f``): the UAV flies to the centre of the neighbouring cell (100 m at 20 m/s);
3. capture (``t_cov``): it photographs the cell it arrived at (``C^t``);
4. communication (``t_comm``): ground users (GUs) upload over OFDMA sub-channels through
   Rician channels (eq. 4-5), subject to the QoS threshold on ``|h|``;

and, over the whole slot, the GUs move by Gauss-Markov mobility and every flying UAV
spends ``p_prop * t_slot`` of its energy budget. Interpretations of the paper are listed
in ``docs/PAPER.md``.

One file of about 930 lines, on purpose: the slot of :class:`World` is one pass over the state
arrays of B environments, and the free functions above it (physics, association, the masked
move resolution) are its own steps, kept at module level so that the single-environment views
of the planners and the service call the very same code; the compiled kernels mirror them one
for one (``_kernels``), and the equivalence tests read the two side by side.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from sim_bridge.world.mission import Mission

#: The paper's four moves as (d_row, d_col); rows grow northward, columns eastward.
MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.int64)
MOVE_NAMES = ("north", "south", "east", "west")
N_ACTIONS = len(MOVES)
#: Not one of the paper's moves: "stay in this cell", for APIs that must offer a live agent a
#: legal action when no move is legal (policies/learner/env.py). ``World.step`` takes the four moves only.
HOLD = N_ACTIONS
_MOVES_OR_HOLD = np.vstack([MOVES, np.zeros((1, 2), np.int64)])


_KERNEL_MODULE: ModuleType | None = None  # sim_bridge.world._kernels once imported


def _load_kernels() -> ModuleType | None:
    """sim_bridge.world._kernels when numba is installed (the ``fast`` extra) and not turned off
    with ``HDWDRL_KERNEL=numpy``; None otherwise (the numpy reference path)."""
    global _KERNEL_MODULE
    if os.environ.get("HDWDRL_KERNEL", "numba") == "numpy":
        return None
    if _KERNEL_MODULE is None:  # the import statement costs microseconds a call, in every decision
        try:
            from sim_bridge.world import _kernels
        except ImportError:
            return None
        _KERNEL_MODULE = _kernels
    return _KERNEL_MODULE


_KERNELS_WARM = False

#: Below this many UAV-user pairs per batched slot, a process that has not loaded the kernels yet
#: runs a World faster in numpy: loading them costs about 0.6 s once (numba's import and its LLVM
#: start), which a 100-episode paper-default evaluation (30,000 pairs, ~20 slots) never earns back;
#: `large` at 100 episodes (960,000) does (docs/BENCHMARKS.md).
COMPILE_FROM_PAIRS = 500_000


def _warm_kernels(mission: Mission) -> None:
    """Load (or compile) every kernel once per process, on a throwaway world, when the first
    compiled World is built: a first call costs 0.1-0.2 s (seconds without numba's cache), and
    the simulator must not pay that inside a slot at 50x time warp, after its clock started.
    The observation's kernels are loaded here too (a FleetLayer loads its own)."""
    w = World(mission, 1, seed=0, kernel="numba")
    w.step(np.zeros((1, w.M), np.int64))
    fly = w.active & ~w.done[:, None]
    w.advance(*w._resolve(np.full((1, w.M), HOLD), fly), flying=fly, capture=False)
    s, S = w.state, mission.channel.subchannels
    w._k.guidance_cells(s.captured, s.cell, MOVES, np.empty((1, w.M, 16)))
    w._k.guidance_data_terms(s.cell, s.gu_pos, s.gu_data, np.ones((1, w.N), bool), True, 1.0, 1.0,
                             np.empty((1, w.M, 4, w.N)))  # fmt: skip
    dim = 2 + 4 * S + (w.M - 1) * (2 + 4 * S) + 9 + 16  # policies/learner/observation.py's layout
    w._k.local_obs(s.cell, s.assoc, s.gu_pos, s.gu_data, s.captured, 1.0, 1.0, 1.0, 1.0, S,
                   np.empty((1, w.M, dim), np.float32))  # fmt: skip
    decide_greedy(w.state.cell, w.state.departed, w.active, (w.H, w.W), np.zeros((1, w.M, 4)), w.launch, kernel="numba")
    for dtype in (np.float32, np.float64):  # a World draws these compiled only from 2048 values on
        w._k.fill_normal(np.random.default_rng(0), np.empty(8, dtype), min_size=0)


def warm_kernels(mission: Mission) -> bool:
    """Load every compiled kernel now, if numba is there (and not turned off), so that no later
    call pays for it: what a service does before its first decision. True if they are loaded."""
    global _KERNELS_WARM
    if _load_kernels() is None:
        return False
    if not _KERNELS_WARM:
        _KERNELS_WARM = True
        _warm_kernels(mission)
    return True


def kernels_ready() -> ModuleType | None:
    """The kernel module if this process has already loaded it (a compiled World was built, or
    :func:`warm_kernels` ran), else None: code outside the World uses the kernels only where
    their loading is already paid for."""
    return _load_kernels() if _KERNELS_WARM else None


def kernel_for(mission: Mission, envs: int) -> str | None:
    """The ``kernel`` for a World of ``envs`` environments in a short run (an evaluation): the
    compiled one where it is loaded already or the work is large enough to pay for loading it
    (:data:`COMPILE_FROM_PAIRS`), else numpy. Either gives the same episodes."""
    if kernels_ready() is not None or envs * mission.uav.count * mission.users.count >= COMPILE_FROM_PAIRS:
        return None
    return "numpy"


# --------------------------------------------------------------------------- physics
# Pure functions of the mission, so that tests can check them against hand computation
# and the planner can reuse them without a World.


def large_scale_gain(mission: Mission, horizontal_m: np.ndarray | float) -> np.ndarray:
    """beta_mn = alpha_mn / (h^2 + d^2)^(K_ps / 2): path loss at altitude h (eq. 4)."""
    h2 = mission.uav.altitude_m**2
    return mission.channel.ref_gain / np.power(h2 + np.square(horizontal_m), mission.channel.path_loss_exponent / 2)


def rate_bps(mission: Mission, power_gain: np.ndarray | float) -> np.ndarray:
    """Achievable rate on one sub-channel, eq. 5: B_s log2(1 + |h|^2 p_tx / sigma^2)."""
    ch = mission.channel
    bs = ch.bandwidth_hz / ch.subchannels
    return bs * np.log2(1.0 + np.asarray(power_gain) * ch.tx_power_w / ch.noise_w)


def qos_radius_m(mission: Mission) -> float:
    """Horizontal distance at which the mean channel amplitude meets the QoS threshold.

    With |h~|^2 = 1 (its mean), |h| >= h_min  <=>  beta >= h_min^2, solved for d.
    """
    ch = mission.channel
    r2 = (ch.ref_gain / ch.qos_threshold**2) ** (2 / ch.path_loss_exponent) - mission.uav.altitude_m**2
    return float(np.sqrt(max(r2, 0.0)))


def bits_per_slot(mission: Mission, horizontal_m: float) -> float:
    """Data a GU uploads in one slot at the mean channel gain and a given distance."""
    return float(rate_bps(mission, large_scale_gain(mission, horizontal_m)) * mission.slot.comm_s)


# --------------------------------------------------------------------------- state


@dataclass
class FleetState:
    """Everything the observation builder and the metrics need, for B environments.

    The World owns one and mutates it in place; the planner service fills one from
    telemetry and GU reports, so the policy sees the same structure in both places.
    """

    cell: np.ndarray  # (B, M, 2) int: (row, col) of each UAV
    departed: np.ndarray  # (B, M) bool: has left the launch cell (airborne, occupies a cell)
    energy_j: np.ndarray  # (B, M) float: energy left
    captured: np.ndarray  # (B, H, W) bool: C^t
    gu_pos: np.ndarray  # (B, N, 2) float: (x east, y north) in metres
    gu_data: np.ndarray  # (B, N) float: D_n(t) in bits
    assoc: np.ndarray  # (B, N) int: serving UAV in the last slot, -1 if none
    gain: np.ndarray  # (B, N) float: |h|^2 to the serving UAV in the last slot (0 if none)
    data0_total: float  # sum_n D_n(0) in bits
    t: np.ndarray = field(default=None)  # (B,) int: slots elapsed  # type: ignore[assignment]
    present: np.ndarray | None = None  # (B, N) bool: users still taking part (None: all)

    @property
    def coverage(self) -> np.ndarray:
        """C(t): fraction of cells captured, per environment."""
        return self.captured.sum(axis=(1, 2)) / self.captured[0].size

    @property
    def comm_ratio(self) -> np.ndarray:
        """R(t) = 1 - sum D_n(t) / sum D_n(0), per environment (over the users present)."""
        if self.present is None:
            return 1.0 - self.gu_data.sum(axis=1) / self.data0_total
        d0 = self.data0_total / self.gu_data.shape[1]
        n = np.maximum(self.present.sum(axis=1), 1)
        return 1.0 - (self.gu_data * self.present).sum(axis=1) / (d0 * n)


@dataclass
class StepResult:
    reward: np.ndarray  # (B, M, 2): [coverage, communication] per UAV
    done: np.ndarray  # (B,) bool: the episode ended in this slot
    new_cells: np.ndarray  # (B, M) bool: UAV captured a new cell
    uploaded_bits: np.ndarray  # (B, M) float: data received by each UAV this slot
    hovered: np.ndarray  # (B, M) bool: the requested move was illegal, the UAV held


# --------------------------------------------------------------------------- association


def associate(gain: np.ndarray, eligible: np.ndarray, capacity: int) -> np.ndarray:
    """Match GUs to UAVs: a GU to at most one UAV, a UAV to at most ``capacity`` GUs.

    GU-proposing deferred acceptance on the channel gain (vectorised over environments):
    each unmatched GU proposes to its best UAV that has not yet refused it; each UAV keeps
    its ``capacity`` strongest proposers. The result is stable: no GU and UAV both prefer
    each other to what they got. One round suffices unless a UAV is over-subscribed.

    gain, eligible: (B, M, N). Returns (B, N) int with -1 for unmatched GUs.
    """
    b, m, n = gain.shape
    score = np.where(eligible, gain, -1.0)
    assoc = np.full((b, n), -1, dtype=np.int64)
    if not eligible.any():
        return assoc
    uav_ids = np.arange(m)[None, :, None]
    for _ in range(m * n + 1):  # each round refuses at least one (GU, UAV) pair for good
        best = score.argmax(axis=1)  # (B, N)
        best_score = score.max(axis=1)
        propose = (assoc < 0) & (best_score >= 0)
        if not propose.any():
            break
        assoc = np.where(propose, best, assoc)
        held = assoc[:, None, :] == uav_ids  # (B, M, N)
        if (held.sum(axis=2) <= capacity).all():
            break
        # Rank each UAV's holders by gain; those beyond capacity are refused for good.
        order = np.argsort(-np.where(held, score, -1.0), axis=2, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.broadcast_to(np.arange(n), order.shape), axis=2)
        refused = held & (rank >= capacity)
        score = np.where(refused, -1.0, score)
        assoc = np.where(refused.any(axis=1), -1, assoc)
    return assoc


def associate_fleet(gain: np.ndarray, eligible: np.ndarray, capacity: int) -> np.ndarray:
    """Match GUs to UAVs when the fleet shares ``capacity`` sub-channels (``subchannel_scope = "fleet"``).

    Each GU takes its best eligible UAV (strongest gain); the ``capacity`` GUs whose best
    gains are strongest are served, the rest wait. With no per-UAV limit left, this is the
    matching that maximises the slot's sum rate (every GU's rate depends only on its own UAV,
    so the best any matching can do is the ``capacity`` largest per-GU best rates), and it is
    stable in the same sense as :func:`associate`: no waiting GU has a stronger channel than a
    served one, and no served GU prefers another UAV. Ties go to the lower GU index.

    gain, eligible: (B, M, N). Returns (B, N) int with -1 for unmatched GUs.
    """
    score = np.where(eligible, gain, -1.0)
    best = score.argmax(axis=1)  # (B, N)
    best_score = score.max(axis=1)
    order = np.argsort(-best_score, axis=1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.broadcast_to(np.arange(order.shape[1]), order.shape), axis=1)
    return np.where((best_score >= 0) & (rank < capacity), best, -1)


def reflect_into(pos: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Fold positions into [0, size] per axis by mirror reflection at the edges (any distance)."""
    q = np.mod(pos, 2 * size)
    return np.where(q > size, 2 * size - q, q)


# --------------------------------------------------------------------------- moves

Chooser = Callable[[int, np.ndarray], np.ndarray]


def _on_grid(tgt: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return (tgt[..., 0] >= 0) & (tgt[..., 0] < shape[0]) & (tgt[..., 1] >= 0) & (tgt[..., 1] < shape[1])


def _pad_closed(
    tflat: np.ndarray, blocking: np.ndarray, can_fly: np.ndarray, launch: tuple[int, int] | None, W: int
) -> np.ndarray:
    """Moves into the launch cell while UAVs still wait there to take off (they would climb
    through the arriving UAV, or swap cells with it): refused for every UAV already in the air.

    ``tflat`` (B, M, K) target cells; returns a (B, M, K) bool "refused"."""
    if launch is None:
        return np.zeros(tflat.shape, bool)
    waiting = (can_fly & ~blocking).any(axis=1)  # (B,): the launch queue is not empty
    pad = launch[0] * W + launch[1]
    return (tflat == pad) & (waiting[:, None] & blocking)[..., None]


def decide_sequential(
    cell: np.ndarray,
    blocking: np.ndarray,
    can_fly: np.ndarray,
    shape: tuple[int, int],
    choose: Chooser,
    launch: tuple[int, int] | None = None,
) -> np.ndarray:
    """Decisions in priority order (UAV 0 first), each UAV seeing its predecessors' moves.

    This is how the paper enforces constraint (d). ``cell`` (B, M, 2) holds the UAVs'
    cells, ``blocking`` (B, M) whether each occupies its cell in the air, ``can_fly`` (B, M)
    whether it flies this slot. ``choose(m, mask) -> (B,) int`` is called for m = 0..M-1
    with the (B, 4) mask of UAV m's legal moves: on the grid, and into a cell that neither
    a predecessor will occupy nor a successor occupies now (the successor has not moved
    yet; refusing its cell also rules out head-on swaps), nor, with ``launch`` given, the
    launch cell while UAVs still wait there. Where a UAV has no legal move it holds its cell
    and ``choose`` may return anything. Returns the (B, M) actions.
    """
    B, M, _ = cell.shape
    W = shape[1]
    all_tgt = cell[:, :, None, :] + MOVES[None, None]  # (B, M, 4, 2)
    pad = _pad_closed(all_tgt[..., 0] * W + all_tgt[..., 1], blocking, can_fly, launch, W)  # (B, M, 4)
    new_flat = cell[..., 0] * W + cell[..., 1]
    new_block = blocking.copy()
    actions = np.zeros((B, M), np.int64)
    rows = np.arange(B)
    for m in range(M):
        tgt = cell[:, m, None, :] + MOVES[None]  # (B, 4, 2)
        tflat = tgt[..., 0] * W + tgt[..., 1]
        others = new_block.copy()
        others[:, m] = False
        hit = ((tflat[:, :, None] == new_flat[:, None, :]) & others[:, None, :]).any(axis=2)
        mask = _on_grid(tgt, shape) & ~hit & can_fly[:, m : m + 1] & ~pad[:, m]
        a = np.asarray(choose(m, mask), dtype=np.int64).reshape(B)
        actions[:, m] = a
        ok = mask[rows, a]
        new_flat[:, m] = np.where(ok, tflat[rows, a], new_flat[:, m])
        new_block[:, m] |= ok
    return actions


def decide_greedy(
    cell: np.ndarray,
    blocking: np.ndarray,
    can_fly: np.ndarray,
    shape: tuple[int, int],
    scores: np.ndarray,
    launch: tuple[int, int] | None = None,
    kernel: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`decide_sequential` with ``choose`` = the best-scoring legal move, without the loop.

    Where this process has loaded the compiled kernels (``kernel`` None; "numba" loads them,
    "numpy" is this function's own fixed point), the loop runs compiled instead: 6 UAVs in a few
    microseconds, against about a hundred for the fixed point on one environment.

    ``scores`` (B, M, 4). Returns the (B, M) actions and the (B, M, 4) masks each UAV was given,
    both exactly those of the loop with ``choose(m, mask) = argmax(where(mask, scores[:, m], -inf))``.
    Why it is exact: UAV m's mask depends only on the moves of UAVs j < m, so iterating "take
    the current guess of everyone's move, recompute every mask and choice" fixes UAV 0 in the
    first round, UAV 1 in the second, ...; it stops when the masks no longer change (after two
    or three rounds unless moves conflict in a chain), at most M + 1 rounds. Each round is a
    handful of (B, M, 4, M) array operations instead of M rounds of Python, which is faster
    from a few UAVs on (docs/BENCHMARKS.md).
    """
    B, M, _ = cell.shape
    W = shape[1]
    k = (kernels_ready() if kernel is None else _load_kernels()) if kernel != "numpy" else None
    if k is not None:  # the loop itself, compiled: the same masks and moves (tests/test_fast_decide.py)
        acts, masks = np.empty((B, M), np.int64), np.empty((B, M, 4), bool)
        pad = -1 if launch is None else launch[0] * W + launch[1]
        k.greedy_decide(np.ascontiguousarray(cell, np.int64), np.ascontiguousarray(blocking, bool),
                        np.ascontiguousarray(can_fly, bool), shape[0], W, np.ascontiguousarray(scores, np.float64),
                        launch is not None, pad, MOVES, acts, masks)  # fmt: skip
        return acts, masks
    tgt = cell[:, :, None, :] + MOVES[None, None]  # (B, M, 4, 2)
    tflat = tgt[..., 0] * W + tgt[..., 1]
    cur = cell[..., 0] * W + cell[..., 1]
    # static part: on the grid, flying, pad open, and not into a successor's current cell
    succ = blocking[:, None, :] & np.triu(np.ones((M, M), bool), k=1)[None]  # (B, M, M) [m, j]: j > m
    vs_succ = ((tflat[..., None] == cur[:, None, None, :]) & succ[:, :, None, :]).any(axis=-1)
    static = _on_grid(tgt, shape) & can_fly[..., None] & ~vs_succ & ~_pad_closed(tflat, blocking, can_fly, launch, W)
    pred = np.tril(np.ones((M, M), bool), k=-1)[None]  # [m, j]: j < m
    rows_b, rows_m = np.arange(B)[:, None], np.arange(M)[None, :]
    mask = static
    for _ in range(M + 1):
        a = np.where(mask, scores, -np.inf).argmax(axis=-1)  # (B, M)
        ok = mask[rows_b, rows_m, a]
        new_flat = np.where(ok, tflat[rows_b, rows_m, a], cur)
        occupied = (blocking | ok)[:, None, :] & pred  # (B, M, M): j < m occupies new_flat[j]
        hit = ((tflat[..., None] == new_flat[:, None, None, :]) & occupied[:, :, None, :]).any(axis=-1)
        nxt = static & ~hit
        if np.array_equal(nxt, mask):
            break
        mask = nxt
    return a, mask


def slot_start_masks(
    cell: np.ndarray,
    blocking: np.ndarray,
    can_fly: np.ndarray,
    shape: tuple[int, int],
    launch: tuple[int, int] | None = None,
) -> np.ndarray:
    """(B, M, 4) legal moves of every UAV against the others' current cells.

    What each UAV knows before anyone has decided; the sequential masks of
    :func:`decide_sequential` are never looser than these for UAV 0 and may be stricter
    for later UAVs.
    """
    M = cell.shape[1]
    W = shape[1]
    tgt = cell[:, :, None, :] + MOVES[None, None]  # (B, M, 4, 2)
    tflat = tgt[..., 0] * W + tgt[..., 1]
    cur = cell[..., 0] * W + cell[..., 1]
    others = blocking[:, None, :] & ~np.eye(M, dtype=bool)[None]  # (B, M, M) [m, j]
    hit = ((tflat[..., None] == cur[:, None, None, :]) & others[:, :, None, :]).any(axis=-1)
    return _on_grid(tgt, shape) & ~hit & can_fly[..., None] & ~_pad_closed(tflat, blocking, can_fly, launch, W)


# --------------------------------------------------------------------------- the world


class World:
    """B independent episodes of one mission, stepped together.

    The same seed gives the same episodes. Random draws per slot have a fixed shape
    whatever the UAVs do, so the users' trajectories and fading depend only on the seed:
    two planners evaluated on one seed face exactly the same users.
    """

    def __init__(
        self,
        mission: Mission,
        n_envs: int = 1,
        seed: int | None = None,
        stop_at_completion: bool = False,
        kernel: str | None = None,
    ) -> None:
        """``stop_at_completion`` ends each episode at its completion slot T whatever the mission's
        ``task.termination`` says: an evaluation that only reports C(T), R(T) and T need not fly
        on to the paper's full termination. The random draws keep their shape, so every episode
        that runs is the same as without it.

        ``kernel``: "numba" runs the priority rule, the users' motion, the channel, the
        association and the upload in compiled kernels over preallocated buffers (bit-identical
        to numpy, tests/test_fast_world.py); "numpy" the reference code; None (default) numba
        when it is installed, unless ``HDWDRL_KERNEL=numpy``."""
        if n_envs < 1:
            raise ValueError("n_envs must be at least 1")
        self.mission = mission
        self.B = n_envs
        self.M = mission.uav.count
        self.N = mission.users.count
        self.H = mission.area.rows
        self.W = mission.area.cols
        self.cell_m = mission.area.cell_m
        self.e_slot = mission.energy_per_slot_j
        self.t_slot = mission.slot.total_s
        self.capacity = mission.channel.subchannels
        self.stop_at_completion = stop_at_completion
        self.launch = tuple(mission.uav.initial_cell)
        k = mission.channel.rician_k
        self._los = np.sqrt(k / (k + 1.0))
        self._nlos = np.sqrt(1.0 / (k + 1.0)) / np.sqrt(2.0)  # per real dimension of CN(0,1)
        self._qos_gain = mission.channel.qos_threshold**2  # the threshold is on |h|
        self._snr_scale = mission.channel.tx_power_w / mission.channel.noise_w
        self._bs = mission.channel.bandwidth_hz / mission.channel.subchannels
        self._h2 = mission.uav.altitude_m**2
        self._kps_half = mission.channel.path_loss_exponent / 2
        self._gm_a = mission.users.memory
        self._gm_noise = np.sqrt(1.0 - self._gm_a**2)
        self._size = np.array([mission.area.width_m, mission.area.height_m])
        self._data0 = mission.users.initial_data_mbit * 1e6
        self._lower_prio = np.triu(np.ones((self.M, self.M), dtype=bool), k=1)  # [m, j]: j > m
        self._higher_prio = self._lower_prio.T  # [m, j]: j < m
        self._b_idx = np.arange(n_envs)[:, None]
        self._n_idx = np.arange(self.N)[None, :]
        self._bm_idx = np.broadcast_to(self._b_idx, (n_envs, self.M))
        self.rng = np.random.default_rng(seed)
        B, M, N, H, W = self.B, self.M, self.N, self.H, self.W
        if kernel not in (None, "numba", "numpy"):
            raise ValueError(f"kernel must be 'numba', 'numpy' or None, not {kernel!r}")
        self._k = None if kernel == "numpy" else _load_kernels()
        if kernel == "numba" and self._k is None:
            raise ImportError("kernel='numba' needs numba: pip install 'hdwdrl-planner[fast]'")
        if self._k is not None and self._kps_half != 1:
            self._k = None  # the kernel's path loss is the paper's exponent 2 (no pow): stay exact
        self.kernel = "numpy" if self._k is None else "numba"
        if self._k is not None:
            warm_kernels(mission)
        if self._k is not None:  # per-slot buffers, allocated once
            self._buf_new_cell = np.empty((B, M, 2), np.int64)
            self._buf_ok = np.empty((B, M), bool)
            self._buf_noise = np.empty((2, B, N))
            self._buf_speed = np.empty((B, N))
            self._buf_heading = np.empty((B, N))
            self._buf_cos = np.empty((B, N))
            self._buf_sin = np.empty((B, N))
            self._buf_pos = np.empty((B, N, 2))
            self._buf_out = np.empty((B, N, 2), bool)
            self._buf_z = np.empty((2, B, M, N), np.float32)
            self._buf_score = np.empty((B, M, N))
            self._buf_assoc = np.empty((B, N), np.int64)
            self._buf_g = np.empty((B, N))
            self._buf_bits = np.empty((B, N))
            self._buf_fly = np.empty((B, M), bool)
            self._buf_block = np.empty((B, M), bool)
            self._active_thr = self.e_slot * (1 - 1e-12)
        self.state = FleetState(
            cell=np.zeros((B, M, 2), np.int64),
            departed=np.zeros((B, M), bool),
            energy_j=np.zeros((B, M)),
            captured=np.zeros((B, H, W), bool),
            gu_pos=np.zeros((B, N, 2)),
            gu_data=np.zeros((B, N)),
            assoc=np.full((B, N), -1, np.int64),
            gain=np.zeros((B, N)),
            data0_total=self._data0 * N,
            t=np.zeros(B, np.int64),
        )
        self.gu_speed = np.zeros((B, N))
        self.gu_heading = np.zeros((B, N))
        self.done = np.zeros(B, bool)
        self.completion_slot = np.full(B, -1, np.int64)
        self.at_completion = np.full((B, 2), np.nan)  # C(T), R(T) at the completion slot
        self.task_slot = np.full((B, 2), -1, np.int64)  # first slot with C >= rho_c, with R >= rho_r
        self.collisions = np.zeros(B, np.int64)
        self.hovers = np.zeros(B, np.int64)
        self.reset()

    # ------------------------------------------------------------------ reset
    def __getstate__(self) -> dict:
        """A World pickles (a training snapshot: ``planner train --resume``) without its kernel
        module, which a module cannot be; the copy loads the kernels again on unpickling."""
        state = self.__dict__.copy()
        state["_k"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.kernel == "numba":  # the same arithmetic either way (bit-identical), so no kernel is no harm
            self._k = _load_kernels()
            self.kernel = "numpy" if self._k is None else "numba"

    def reset(self, seed: int | None = None, envs: np.ndarray | None = None) -> None:
        """Start new episodes in ``envs`` (a (B,) bool mask; all when None)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        sel = np.ones(self.B, bool) if envs is None else np.asarray(envs, bool)
        k = int(sel.sum())
        if k == 0:
            return
        s, u = self.state, self.mission.users
        r0, c0 = self.mission.uav.initial_cell
        s.cell[sel] = (r0, c0)
        s.departed[sel] = False
        s.energy_j[sel] = self.mission.uav.energy_budget_j
        s.captured[sel] = False
        s.captured[sel, r0, c0] = True  # the launch cell is photographed at take-off
        if u.layout == "uniform":
            s.gu_pos[sel] = self.rng.uniform(0.0, 1.0, (k, self.N, 2)) * self._size
        else:
            s.gu_pos[sel] = self._clustered_positions(k)
        # Start the Gauss-Markov processes in their stationary distribution.
        self.gu_speed[sel] = u.mean_speed_mps + u.speed_std_mps * self.rng.standard_normal((k, self.N))
        self.gu_heading[sel] = u.mean_heading_rad + u.heading_std_rad * self.rng.standard_normal((k, self.N))
        s.gu_data[sel] = self._data0
        s.assoc[sel] = -1
        s.gain[sel] = 0.0
        s.t[sel] = 0
        self.done[sel] = False
        self.completion_slot[sel] = -1
        self.at_completion[sel] = np.nan
        self.task_slot[sel] = -1
        self.collisions[sel] = 0
        self.hovers[sel] = 0

    def load(
        self,
        src: FleetState,
        rows: np.ndarray,
        gu_speed: np.ndarray | None = None,
        gu_heading: np.ndarray | None = None,
    ) -> None:
        """Set environment i to ``src``'s environment ``rows[i]``: where a look-ahead starts
        (policies/learner/lookahead.py). ``gu_speed`` / ``gu_heading`` (src's B, N) are the users'
        Gauss-Markov state; without them (the service knows positions only) every user starts
        at the mission's mean speed and heading. Users absent from ``src`` carry no data. The
        episodes' bookkeeping (completion, task slots, collisions, holds) starts afresh; the
        random stream stays this world's own (reseed ``rng`` for common random numbers)."""
        rows = np.asarray(rows, np.int64)
        if rows.shape != (self.B,):
            raise ValueError(f"rows must have one entry per environment ({self.B})")
        s = self.state
        for name in ("cell", "departed", "energy_j", "captured", "gu_pos", "gu_data", "assoc", "gain", "t"):
            getattr(s, name)[...] = getattr(src, name)[rows]
        if src.present is not None:
            s.gu_data[~src.present[rows]] = 0.0
        u = self.mission.users
        self.gu_speed[...] = u.mean_speed_mps if gu_speed is None else gu_speed[rows]
        self.gu_heading[...] = u.mean_heading_rad if gu_heading is None else gu_heading[rows]
        self.done[...] = False
        self.completion_slot[...] = -1
        self.at_completion[...] = np.nan
        self.task_slot[...] = -1
        self.collisions[...] = 0
        self.hovers[...] = 0

    def _clustered_positions(self, k: int) -> np.ndarray:
        """(k, N, 2) start positions around the hotspots (``users.layout = "clusters"``).

        User n belongs to hotspot n mod K, so every hotspot holds N / K users whatever the
        draw (a fair comparison across seeds); the offset is Gaussian with the spread per
        axis and reflected into the area, like the users' motion at the edges.
        """
        u = self.mission.users
        K = int(u.clusters)
        if u.cluster_centres_m is not None:
            centres = np.broadcast_to(np.asarray(u.cluster_centres_m, float), (k, K, 2))
        else:
            centres = self._draw_centres(k, K, float(u.cluster_min_distance_m))
        pos = centres[:, np.arange(self.N) % K] + u.cluster_spread_m * self.rng.standard_normal((k, self.N, 2))
        return reflect_into(pos, self._size)

    def _draw_centres(self, k: int, K: int, min_dist: float) -> np.ndarray:
        """(k, K, 2) hotspots uniform over the part of the area at least ``min_dist`` from the
        launch cell's centre, by rejection (the mission validator ensures that part is >= 1 %)."""
        launch = np.asarray(self.mission.launch_xy_m)
        out = np.empty((k, K, 2))
        todo = np.ones((k, K), bool)
        while todo.any():
            cand = self.rng.uniform(0.0, 1.0, (k, K, 2)) * self._size
            ok = todo & (np.linalg.norm(cand - launch, axis=-1) >= min_dist)
            out[ok] = cand[ok]
            todo &= ~ok
        return out

    # ------------------------------------------------------------------ derived state
    @property
    def active(self) -> np.ndarray:
        """(B, M): the UAV has energy for one more whole slot."""
        return self.state.energy_j >= self.e_slot * (1 - 1e-12)

    def _flat(self, cell: np.ndarray) -> np.ndarray:
        return cell[..., 0] * self.W + cell[..., 1]

    # ------------------------------------------------------------------ actions
    def decide(self, choose: Chooser) -> np.ndarray:
        """Priority-ordered decisions for every environment; see :func:`decide_sequential`."""
        can_fly = self.active & ~self.done[:, None]
        s = self.state
        return decide_sequential(s.cell, s.departed & can_fly, can_fly, (self.H, self.W), choose, self.launch)

    def decision_inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int] | None]:
        """What ``decide`` decides on: the cells, blocking, can-fly and the launch cell (for a
        planner that runs the priority loop compiled, policies/planners/reference.py)."""
        can_fly = self.active & ~self.done[:, None]
        return self.state.cell, self.state.departed & can_fly, can_fly, self.launch

    def decide_greedy(self, scores: np.ndarray) -> np.ndarray:
        """``decide`` choosing each UAV's best-scoring legal move; see :func:`decide_greedy`."""
        can_fly = self.active & ~self.done[:, None]
        s = self.state
        return decide_greedy(s.cell, s.departed & can_fly, can_fly, (self.H, self.W), scores, self.launch)[0]

    def slot_start_masks(self) -> np.ndarray:
        """(B, M, 4) legal moves against the others' current cells; see :func:`slot_start_masks`."""
        can_fly = self.active & ~self.done[:, None]
        s = self.state
        return slot_start_masks(s.cell, s.departed & can_fly, can_fly, (self.H, self.W), self.launch)

    def _resolve(self, actions: np.ndarray, can_fly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply the priority rule to simultaneous requests; returns (new cells, moved).

        Equivalent to checking UAV 0, then 1, ... against the masks of
        :func:`decide_sequential`, but vectorised:
        UAV m's legality depends only on UAVs j < m, so iterating "assume the current
        guess, recompute legality" reaches the sequential answer in at most M rounds
        (usually two: the first guess is right whenever nobody conflicts).
        """
        s = self.state
        cur = s.cell
        if self._k is not None:
            self._k.resolve(actions, _MOVES_OR_HOLD, len(_MOVES_OR_HOLD), can_fly, s.departed & can_fly,
                            *self._resolve_args())  # fmt: skip
            return self._buf_new_cell.copy(), self._buf_ok.copy()
        # A HOLD targets the UAV's own cell. No other UAV may enter it this slot (an occupied cell
        # is refused to everyone, the launch cell is closed while UAVs wait there), so a hold is
        # always granted; the caller must not count it as a move.
        tgt = cur + _MOVES_OR_HOLD[actions]  # (B, M, 2)
        inb = _on_grid(tgt, (self.H, self.W))
        can = inb & can_fly
        cur_flat = self._flat(cur)
        tgt_flat = np.where(inb, self._flat(tgt), -1)
        cur_block = s.departed & can_fly
        # Conflicts with lower-priority UAVs' current cells do not depend on the guess.
        vs_cur = (tgt_flat[:, :, None] == cur_flat[:, None, :]) & cur_block[:, None, :] & self._lower_prio
        can &= ~vs_cur.any(axis=2)
        can &= ~_pad_closed(tgt_flat[..., None], cur_block, can_fly, self.launch, self.W)[..., 0]
        ok = can.copy()
        for _ in range(self.M):
            new_flat = np.where(ok, tgt_flat, cur_flat)
            new_block = cur_block | ok
            vs_new = (tgt_flat[:, :, None] == new_flat[:, None, :]) & new_block[:, None, :] & self._higher_prio
            nxt = can & ~vs_new.any(axis=2)
            if np.array_equal(nxt, ok):
                break
            ok = nxt
        new = np.where(ok[..., None], tgt, cur)
        return new, ok

    def _flight_masks(self) -> tuple[np.ndarray, np.ndarray]:
        """(can_fly, blocking) of this slot, into buffers (the fast path)."""
        s = self.state
        self._k.flight_masks(s.energy_j, self._active_thr, self.done, s.departed, self._buf_fly, self._buf_block)
        return self._buf_fly, self._buf_block

    def _resolve_args(self) -> tuple:
        r0, c0 = self.launch
        return self.state.cell, self.H, self.W, r0, c0, True, self._buf_new_cell, self._buf_ok

    # ------------------------------------------------------------------ the slot
    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every live environment by one slot. ``actions``: (B, M) ints in [0, 4).

        A move that is illegal for the priority rule (off the grid, or into a cell taken by
        another UAV) is not flown: the UAV holds its cell, and the hold is counted. Finished
        environments do not change until they are reset.
        """
        actions = np.asarray(actions, dtype=np.int64).reshape(self.B, self.M)
        if self._k is not None:
            if not self._k.resolve(actions, _MOVES_OR_HOLD, N_ACTIONS, *self._flight_masks(), *self._resolve_args()):
                raise ValueError(f"actions must be in [0, {N_ACTIONS})")
            return self._advance_fast(self._buf_new_cell, self._buf_ok, None, True)
        if actions.min(initial=0) < 0 or actions.max(initial=0) >= N_ACTIONS:
            raise ValueError(f"actions must be in [0, {N_ACTIONS})")
        active = self.active & ~self.done[:, None]  # flies this slot
        # 1-2. decision and flight
        new_cell, moved = self._resolve(actions, active)
        return self.advance(new_cell, moved)

    def advance(
        self, new_cell: np.ndarray, moved: np.ndarray, flying: np.ndarray | None = None, capture: bool = True
    ) -> StepResult:
        """The rest of the slot once the UAVs have reached ``new_cell`` (B, M, 2).

        ``moved`` (B, M) says which UAVs flew to a new cell this slot. ``step`` calls this after
        the priority rule; the MAVLink simulator calls it with the cells its vehicles actually
        reached, so both run the same capture, mobility, channel, queue and energy code. The
        simulator also passes ``flying`` (B, M), which vehicles are in the air at mission
        altitude now (a landed or lost vehicle serves nobody), and ``capture=False``: its
        coverage truth comes from the vehicles' cameras, not from arrival.
        """
        if self._k is not None:
            return self._advance_fast(new_cell, moved, flying, capture)
        s = self.state
        live = ~self.done
        active = self.active & live[:, None]
        moved = moved & active
        hovered = active & ~moved
        s.cell[...] = np.where(active[..., None], new_cell, s.cell)
        s.departed |= moved
        airborne = s.departed & active
        if flying is not None:
            airborne &= flying
        new_cell = s.cell

        # 3. capture at the cell centre reached
        bi = self._bm_idx
        rows, cols = new_cell[..., 0], new_cell[..., 1]
        new_cells = moved & ~s.captured[bi, rows, cols]
        if capture:
            s.captured[bi[moved], rows[moved], cols[moved]] = True
        else:
            new_cells[...] = False

        # GU mobility over the slot (Gauss-Markov, standard form, reflection at the edges)
        all_live = bool(live.all())
        self._move_users(live, all_live)

        # 4. communication at the new positions
        uploaded = self._communicate(airborne, live, all_live)

        # energy for the whole slot, for every UAV that flew it
        s.energy_j -= np.where(active, self.e_slot, 0.0)
        s.t += live

        # bookkeeping: collisions (a guard: the priority rule makes them impossible)
        flat = np.where(airborne, self._flat(s.cell), -1 - np.arange(self.M))  # unique when grounded
        self.collisions += ((flat[:, :, None] == flat[:, None, :]) & self._lower_prio).sum(axis=(1, 2))
        self.hovers += hovered.sum(axis=1)

        cov = s.coverage
        comm = s.comm_ratio
        task = self.mission.task
        each = np.stack([cov >= task.rho_c - 1e-12, comm >= task.rho_r - 1e-12], axis=1)  # (B, 2)
        self.task_slot[...] = np.where(each & (self.task_slot < 0) & live[:, None], s.t[:, None], self.task_slot)
        met = each.all(axis=1)
        first = met & (self.completion_slot < 0) & live
        self.completion_slot[first] = s.t[first]
        self.at_completion[first, 0] = cov[first]
        self.at_completion[first, 1] = comm[first]
        if task.termination == "thresholds" or self.stop_at_completion:
            finished = met
        else:
            finished = s.captured.all(axis=(1, 2)) & (s.gu_data <= 0).all(axis=1)
        ended = live & (finished | ~self.active.any(axis=1))
        self.done |= ended

        if task.reward == "increment":
            reward = np.empty((self.B, self.M, 2))
            reward[..., 0] = new_cells * (1.0 / (self.H * self.W))
            reward[..., 1] = uploaded * (1.0 / s.data0_total)
        else:  # "ratio": the paper's literal Q targets, C(t) and R(t), shared by all UAVs
            reward = np.broadcast_to(np.stack([cov, comm], -1)[:, None, :], (self.B, self.M, 2)).copy()
        reward[~live] = 0.0
        return StepResult(reward=reward, done=ended, new_cells=new_cells, uploaded_bits=uploaded, hovered=hovered)

    def _advance_fast(
        self, new_cell: np.ndarray, moved: np.ndarray, flying: np.ndarray | None, capture: bool
    ) -> StepResult:
        """``advance`` in kernels, bit-identical; only the (B, M) results are allocated."""
        s, k, B, M = self.state, self._k, self.B, self.M
        live = ~self.done
        active, airborne = self._buf_fly, self._buf_block
        moved_out, hovered, new_cells = np.empty((B, M), bool), np.empty((B, M), bool), np.empty((B, M), bool)
        fl = self._buf_ok if flying is None else np.asarray(flying, bool)
        k.advance_pre(np.asarray(new_cell, np.int64), np.asarray(moved, bool), fl, flying is not None, capture,
                      s.energy_j, self._active_thr, self.done, s.cell, s.departed, s.captured, active, moved_out,
                      hovered, airborne, new_cells)  # fmt: skip
        all_live = bool(live.all())
        self._move_users(live, all_live)
        uploaded = self._communicate(airborne, live, all_live)
        comm = s.comm_ratio
        task = self.mission.task
        ended, reward = np.empty(B, bool), np.empty((B, M, 2))
        k.advance_post(active, airborne, hovered, new_cells, uploaded, np.asarray(comm, np.float64), live,
                       self.e_slot, self._active_thr, task.rho_c, task.rho_r,
                       task.termination == "thresholds" or self.stop_at_completion, task.reward == "increment",
                       1.0 / (self.H * self.W), 1.0 / s.data0_total, s.cell, s.captured, s.gu_data, s.energy_j, s.t,
                       self.collisions, self.hovers, self.task_slot, self.completion_slot, self.at_completion,
                       self.done, ended, reward)  # fmt: skip
        return StepResult(reward=reward, done=ended, new_cells=new_cells, uploaded_bits=uploaded, hovered=hovered)

    def _move_users(self, live: np.ndarray, all_live: bool) -> None:
        u, s = self.mission.users, self.state
        if self._k is not None:
            a = self._gm_a
            noise = self._buf_noise
            self._k.fill_normal(self.rng, noise)  # = rng.standard_normal(out=noise), compiled
            sp, hd = self._buf_speed, self._buf_heading
            self._k.gauss_markov(self.gu_speed, self.gu_heading, noise, a, (1 - a) * u.mean_speed_mps,
                                 self._gm_noise * u.speed_std_mps, (1 - a) * u.mean_heading_rad,
                                 self._gm_noise * u.heading_std_rad, sp, hd)  # fmt: skip
            np.cos(hd, out=self._buf_cos)  # numpy's transcendentals, bit for bit
            np.sin(hd, out=self._buf_sin)
            self._k.move_users(s.gu_pos, sp, hd, self._buf_cos, self._buf_sin, self.t_slot, float(self._size[0]),
                               float(self._size[1]), live, self.gu_speed, self.gu_heading, self._buf_pos,
                               self._buf_out)  # fmt: skip
            return
        a = self._gm_a
        noise = self.rng.standard_normal((2, self.B, self.N))
        speed = a * self.gu_speed + ((1 - a) * u.mean_speed_mps) + (self._gm_noise * u.speed_std_mps) * noise[0]
        heading = a * self.gu_heading + ((1 - a) * u.mean_heading_rad) + (self._gm_noise * u.heading_std_rad) * noise[1]
        # A negative Gauss-Markov speed would walk backwards; users stop instead.
        step = np.maximum(speed, 0.0) * self.t_slot
        pos = np.empty_like(s.gu_pos)
        pos[..., 0] = s.gu_pos[..., 0] + step * np.cos(heading)
        pos[..., 1] = s.gu_pos[..., 1] + step * np.sin(heading)
        # Reflect at the area boundary: position mirrored, heading mirrored with it.
        out = (pos < 0) | (pos > self._size)
        if out.any():
            pos = np.abs(pos)
            pos = np.where(pos > self._size, 2 * self._size - pos, pos)
            np.clip(pos, 0.0, self._size, out=pos)  # a step longer than the area (never by default)
            heading = np.where(out[..., 0], np.pi - heading, heading)
            heading = np.where(out[..., 1], -heading, heading)
            # Wrap only the mirrored headings: wrapping changes the next Gauss-Markov value
            # (a theta - 2 pi != a theta - 2 pi a), so users that did not reflect must not be touched.
            bounced = out.any(axis=-1)
            heading = np.where(bounced, np.remainder(heading + np.pi, 2 * np.pi) - np.pi, heading)
        if all_live:
            s.gu_pos[...] = pos
            self.gu_speed[...] = speed
            self.gu_heading[...] = heading
        else:
            lv = live[:, None]
            s.gu_pos[...] = np.where(lv[..., None], pos, s.gu_pos)
            self.gu_speed[...] = np.where(lv, speed, self.gu_speed)
            self.gu_heading[...] = np.where(lv, heading, self.gu_heading)

    def channel_gain(self) -> np.ndarray:
        """(B, M, N) instantaneous |h_mn|^2 for the current positions, one fading draw."""
        s = self.state
        ux = (s.cell[:, :, 1:2] + 0.5) * self.cell_m  # (B, M, 1) east
        uy = (s.cell[:, :, 0:1] + 0.5) * self.cell_m  # (B, M, 1) north
        dist = np.square(ux - s.gu_pos[:, None, :, 0]) + np.square(uy - s.gu_pos[:, None, :, 1]) + self._h2
        beta = self.mission.channel.ref_gain / (dist if self._kps_half == 1 else np.power(dist, self._kps_half))
        # Rician small-scale fading, drawn in float32 (its precision is irrelevant here).
        z = self.rng.standard_normal((2, self.B, self.M, self.N), dtype=np.float32)
        fade = np.square(z[0] * np.float32(self._nlos) + np.float32(self._los)) + np.square(
            z[1] * np.float32(self._nlos)
        )
        return beta * fade

    def _communicate(self, airborne: np.ndarray, live: np.ndarray, all_live: bool) -> np.ndarray:
        s = self.state
        if self._k is not None:
            return self._communicate_fast(airborne, live)
        gain = self.channel_gain()
        eligible = (gain >= self._qos_gain) & airborne[:, :, None] & (s.gu_data > 0)[:, None, :]
        if not all_live:
            eligible &= live[:, None, None]
        match = associate_fleet if self.mission.channel.subchannel_scope == "fleet" else associate
        assoc = match(gain, eligible, self.capacity)
        served = assoc >= 0
        g = np.where(served, gain[self._b_idx, np.maximum(assoc, 0), self._n_idx], 0.0)
        bits = np.log2(1.0 + g * self._snr_scale) * (self._bs * self.mission.slot.comm_s)
        np.minimum(bits, s.gu_data, out=bits)
        s.gu_data -= bits
        np.maximum(s.gu_data, 0.0, out=s.gu_data)
        if all_live:
            s.assoc[...] = assoc
            s.gain[...] = g
        else:
            keep = live[:, None]
            s.assoc[...] = np.where(keep, assoc, s.assoc)
            s.gain[...] = np.where(keep, g, s.gain)
        # per-UAV credit: data received
        flat = np.where(served, assoc + self._b_idx * self.M, self.B * self.M)
        per_uav = np.bincount(flat.ravel(), weights=bits.ravel(), minlength=self.B * self.M + 1)
        return per_uav[: self.B * self.M].reshape(self.B, self.M)

    def _communicate_fast(self, airborne: np.ndarray, live: np.ndarray) -> np.ndarray:
        """``_communicate`` in kernels: the same fading draw, the same bits, no (B, M, N) temporaries."""
        s, ch = self.state, self.mission.channel
        z = self._buf_z
        self._k.fill_normal(self.rng, z)  # = rng.standard_normal(dtype=np.float32, out=z), compiled
        assoc, g, bits = self._buf_assoc, self._buf_g, self._buf_bits
        self._k.channel_and_match(s.cell, s.gu_pos, z, self.cell_m, self._h2, ch.ref_gain, np.float32(self._nlos),
                                  np.float32(self._los), self._qos_gain, airborne, live, s.gu_data, self.capacity,
                                  ch.subchannel_scope == "fleet", self._snr_scale, self._buf_score, assoc, g,
                                  bits)  # fmt: skip
        np.log2(bits, out=bits)  # numpy's log2, bit for bit
        per_uav = np.empty((self.B, self.M))
        self._k.deliver(bits, self._bs * self.mission.slot.comm_s, assoc, g, live, s.gu_data, s.assoc, s.gain,
                        per_uav)  # fmt: skip
        return per_uav

    # ------------------------------------------------------------------ metrics
    def metrics(self) -> dict[str, np.ndarray]:
        """Per-environment C(t), R(t), slots elapsed, completion slot T and the first slots at
        which C >= rho_c and R >= rho_r were each met (-1 if not met): which task binds."""
        s = self.state
        return {
            "coverage": s.coverage,
            "communication": s.comm_ratio,
            "slots": s.t.copy(),
            "completion_slot": self.completion_slot.copy(),
            "coverage_slot": self.task_slot[:, 0].copy(),
            "communication_slot": self.task_slot[:, 1].copy(),
            "collisions": self.collisions.copy(),
            "hovers": self.hovers.copy(),
        }
