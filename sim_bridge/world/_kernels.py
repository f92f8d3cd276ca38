"""Compiled (numba) kernels for the hot parts of :class:`~sim_bridge.world.model.World`'s slot.

Why: one slot of the numpy world is ~290 small array calls, so a single environment pays
interpreter and dispatch overhead, and a batched one pays for (B, M, N) temporaries and an
``argsort`` per association round. These kernels do the same arithmetic in loops over
preallocated buffers.

They must stay bit-identical to the numpy reference (tests/test_fast_world.py), so:

* every floating-point expression is evaluated in the reference's order, with no fastmath
  and no fused multiply-add (numba's default), float32 where the reference is float32;
* transcendental functions (cos, sin, log2) are *not* computed here: numpy's are SIMD
  implementations on this CPU and may differ from libm in the last bit, so the world calls
  numpy for them between kernels (see ``World._move_users`` / ``_communicate_fast``);
  the one exception is the normal draws' rare paths, whose exp and log1p numpy's random module
  takes from libm's scalar functions, as these kernels do;
* ties are broken exactly as ``argmax`` (first maximum) and stable ``argsort`` do.

Importing this module raises ImportError without numba; the world then stays on numpy.

One file of about 920 lines, on purpose: the kernels are cached on disk (``cache=True``), and
numba's cache invalidation does not see changes in jitted functions defined in another file (a
documented limitation of its caching), so a kernel split from the random generator or the
association it calls could keep running stale compiled code after an edit; here every change
to any kernel invalidates them all. The decision's kernels, which call none of these, are in
sim_bridge/world/_decide_kernels.py (re-exported at the end of this file).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_jit = nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")


@_jit
def resolve(
    actions: np.ndarray,
    moves: np.ndarray,
    n_valid: int,
    can_fly: np.ndarray,
    cur_block: np.ndarray,
    cell: np.ndarray,
    H: int,
    W: int,
    pad_r: int,
    pad_c: int,
    has_pad: bool,
    new_cell: np.ndarray,
    ok: np.ndarray,
) -> bool:
    """The priority rule of ``World._resolve``, UAV by UAV (the sequential definition its
    fixed-point iteration converges to). Writes ``new_cell`` (B, M, 2) and ``ok`` (B, M);
    returns False, writing nothing, if an action is outside [0, n_valid)."""
    B, M = actions.shape
    for b in range(B):
        for m in range(M):
            if actions[b, m] < 0 or actions[b, m] >= n_valid:
                return False
    pad = pad_r * W + pad_c
    tgt_flat = np.empty(M, np.int64)
    new_flat = np.empty(M, np.int64)
    for b in range(B):
        waiting = False
        if has_pad:
            for j in range(M):
                if can_fly[b, j] and not cur_block[b, j]:
                    waiting = True
        for m in range(M):
            a = actions[b, m]
            tr = cell[b, m, 0] + moves[a, 0]
            tc = cell[b, m, 1] + moves[a, 1]
            inb = tr >= 0 and tr < H and tc >= 0 and tc < W
            tgt_flat[m] = tr * W + tc if inb else -1
            legal = inb and can_fly[b, m]
            if legal and has_pad and waiting and cur_block[b, m] and tgt_flat[m] == pad:
                legal = False
            if legal:  # lower-priority UAVs' current cells
                for j in range(m + 1, M):
                    if cur_block[b, j] and tgt_flat[m] == cell[b, j, 0] * W + cell[b, j, 1]:
                        legal = False
                        break
            if legal:  # higher-priority UAVs' cells after their moves
                for j in range(m):
                    if (cur_block[b, j] or ok[b, j]) and tgt_flat[m] == new_flat[j]:
                        legal = False
                        break
            ok[b, m] = legal
            if legal:
                new_cell[b, m, 0] = tr
                new_cell[b, m, 1] = tc
                new_flat[m] = tgt_flat[m]
            else:
                new_cell[b, m, 0] = cell[b, m, 0]
                new_cell[b, m, 1] = cell[b, m, 1]
                new_flat[m] = cell[b, m, 0] * W + cell[b, m, 1]
    return True


@_jit
def gauss_markov(
    speed: np.ndarray,
    heading: np.ndarray,
    noise: np.ndarray,
    a: float,
    c_speed: float,
    s_speed: float,
    c_head: float,
    s_head: float,
    new_speed: np.ndarray,
    new_heading: np.ndarray,
) -> None:
    """One Gauss-Markov update of speeds and headings (B, N), as ``World._move_users``."""
    B, N = speed.shape
    for b in range(B):
        for n in range(N):
            new_speed[b, n] = a * speed[b, n] + c_speed + s_speed * noise[0, b, n]
            new_heading[b, n] = a * heading[b, n] + c_head + s_head * noise[1, b, n]


@_jit
def move_users(
    gu_pos: np.ndarray,
    speed: np.ndarray,
    heading: np.ndarray,
    cos_h: np.ndarray,
    sin_h: np.ndarray,
    t_slot: float,
    width: float,
    height: float,
    live: np.ndarray,
    gu_speed: np.ndarray,
    gu_heading: np.ndarray,
    pos: np.ndarray,
    out: np.ndarray,
) -> None:
    """Positions after the slot with reflection at the edges, written for live environments.

    Mirrors ``World._move_users`` including its quirk that the reflection pass (``abs``,
    mirror, clip) is applied to every position as soon as any user anywhere left the area."""
    B, N = speed.shape
    size = (width, height)
    any_out = False
    for b in range(B):
        for n in range(N):
            s = speed[b, n]
            st = (s if (s >= 0.0 or s != s) else 0.0) * t_slot
            p0 = gu_pos[b, n, 0] + st * cos_h[b, n]
            p1 = gu_pos[b, n, 1] + st * sin_h[b, n]
            pos[b, n, 0] = p0
            pos[b, n, 1] = p1
            o0 = p0 < 0.0 or p0 > width
            o1 = p1 < 0.0 or p1 > height
            out[b, n, 0] = o0
            out[b, n, 1] = o1
            any_out |= o0 | o1
    if any_out:
        two_pi = 2 * np.pi
        for b in range(B):
            for n in range(N):
                for k in range(2):
                    p = abs(pos[b, n, k])
                    if p > size[k]:
                        p = 2 * size[k] - p
                    pos[b, n, k] = min(max(p, 0.0), size[k])
                h = heading[b, n]
                if out[b, n, 0]:
                    h = np.pi - h
                if out[b, n, 1]:
                    h = -h
                if out[b, n, 0] or out[b, n, 1]:
                    h = (h + np.pi) % two_pi - np.pi  # Python's float %: numpy's remainder (npy_divmod)
                heading[b, n] = h
    for b in range(B):
        if live[b]:
            for n in range(N):
                gu_pos[b, n, 0] = pos[b, n, 0]
                gu_pos[b, n, 1] = pos[b, n, 1]
                gu_speed[b, n] = speed[b, n]
                gu_heading[b, n] = heading[b, n]


@_jit
def channel_and_match(
    cell: np.ndarray,
    gu_pos: np.ndarray,
    z: np.ndarray,
    cell_m: float,
    h2: float,
    ref_gain: float,
    nlos: np.float32,
    los: np.float32,
    qos_gain: float,
    airborne: np.ndarray,
    live: np.ndarray,
    gu_data: np.ndarray,
    capacity: int,
    fleet: bool,
    snr_scale: float,
    score: np.ndarray,
    assoc: np.ndarray,
    g: np.ndarray,
    arg: np.ndarray,
) -> None:
    """Channel gain (path loss exponent 2), QoS eligibility and the association of one slot.

    ``score`` (B, M, N) receives the gain where eligible and -1 elsewhere (the reference's
    score matrix); ``assoc`` (B, N) the serving UAV or -1, ``g`` the serving gain (0 if
    none) and ``arg`` = 1 + g * snr, whose log2 numpy takes next. Per-UAV matching is
    :func:`~sim_bridge.world.model.associate`, fleet-wide :func:`~sim_bridge.world.model.associate_fleet`.
    """
    B, M, N = score.shape
    best = np.empty(N, np.int64)
    best_score = np.empty(N)
    held = np.empty(N, np.int64)
    keys = np.empty(N)
    for b in range(B):
        any_elig = False
        for m in range(M):
            ux = (cell[b, m, 1] + 0.5) * cell_m
            uy = (cell[b, m, 0] + 0.5) * cell_m
            if not (airborne[b, m] and live[b]):
                score[b, m, :] = -1.0  # serves nobody: its gains are never read
                continue
            row = score[b, m]
            for n in range(N):  # branch-free, so that LLVM vectorises it
                dx = ux - gu_pos[b, n, 0]
                dy = uy - gu_pos[b, n, 1]
                dist = dx * dx + dy * dy + h2
                f0 = z[0, b, m, n] * nlos + los
                f1 = z[1, b, m, n] * nlos
                row[n] = (ref_gain / dist) * np.float64(f0 * f0 + f1 * f1)
            for n in range(N):
                ok = row[n] >= qos_gain and gu_data[b, n] > 0
                any_elig |= ok
                row[n] = row[n] if ok else -1.0
        for n in range(N):
            assoc[b, n] = -1
        if any_elig:
            if fleet:
                _match_fleet(score[b], capacity, best, best_score, keys, assoc[b])
            else:
                _match_per_uav(score[b], capacity, best, best_score, held, keys, assoc[b])
        for n in range(N):
            k = assoc[b, n]
            # the reference reads the serving gain back from the gain matrix: the score equals it
            gv = score[b, k, n] if k >= 0 else 0.0
            g[b, n] = gv
            arg[b, n] = 1.0 + gv * snr_scale


@_jit
def _argmax_m(score: np.ndarray, n: int) -> tuple[int, float]:
    """First maximum over UAVs of column n, as ``argmax(axis=1)``."""
    bi = 0
    bs = score[0, n]
    for m in range(1, score.shape[0]):
        if score[m, n] > bs:
            bs = score[m, n]
            bi = m
    return bi, bs


@_jit
def _match_per_uav(
    score: np.ndarray,
    capacity: int,
    best: np.ndarray,
    best_score: np.ndarray,
    held: np.ndarray,
    keys: np.ndarray,
    assoc: np.ndarray,
) -> None:
    """GU-proposing deferred acceptance of :func:`~sim_bridge.world.model.associate` for one env
    (``score`` (M, N) is refused in place, as in the reference).

    A holder's rank among its UAV's holders is the number of holders with a stronger gain plus
    those with an equal gain and a lower GU index: the position a stable descending sort gives
    it, counted without sorting or allocating (a UAV rarely holds more than a few dozen)."""
    M, N = score.shape
    count = np.zeros(M, np.int64)
    for _ in range(M * N + 1):
        propose = False
        for n in range(N):
            if assoc[n] < 0:
                bi, bs = _argmax_m(score, n)
                if bs >= 0:
                    assoc[n] = bi
                    propose = True
        if not propose:
            return
        count[:] = 0
        for n in range(N):
            if assoc[n] >= 0:
                count[assoc[n]] += 1
        over = False
        for m in range(M):
            over |= count[m] > capacity
        if not over:
            return
        for m in range(M):
            if count[m] <= capacity:
                continue
            c = 0
            for n in range(N):
                if assoc[n] == m:
                    held[c] = n
                    keys[c] = score[m, n]
                    c += 1
            for i in range(c):  # rank of holder i: stronger holders, then equal ones before it
                r = 0
                for j in range(c):
                    if keys[j] > keys[i] or (keys[j] == keys[i] and j < i):
                        r += 1
                best[i] = r
            for i in range(c):
                if best[i] >= capacity:
                    score[m, held[i]] = -1.0
                    assoc[held[i]] = -1


@_jit
def _match_fleet(
    score: np.ndarray, capacity: int, best: np.ndarray, best_score: np.ndarray, keys: np.ndarray, assoc: np.ndarray
) -> None:
    """:func:`~sim_bridge.world.model.associate_fleet` for one env: the ``capacity`` strongest best gains."""
    N = score.shape[1]
    for n in range(N):
        best[n], best_score[n] = _argmax_m(score, n)
        keys[n] = -best_score[n]
    order = np.argsort(keys, kind="mergesort")
    for r in range(min(capacity, N)):
        n = order[r]
        if best_score[n] >= 0:
            assoc[n] = best[n]


@_jit
def deliver(
    bits: np.ndarray,
    comm_scale: float,
    assoc: np.ndarray,
    g: np.ndarray,
    live: np.ndarray,
    gu_data: np.ndarray,
    s_assoc: np.ndarray,
    s_gain: np.ndarray,
    per_uav: np.ndarray,
) -> None:
    """Upload ``bits`` (B, N), holding log2(1 + g snr) on entry: queues, last association and
    per-UAV credit (summed in GU order from 0, as ``bincount``), as ``World._communicate``."""
    B, N = bits.shape
    M = per_uav.shape[1]
    for b in range(B):
        for m in range(M):
            per_uav[b, m] = 0.0
        for n in range(N):
            x = bits[b, n] * comm_scale
            d = gu_data[b, n]
            if x > d:
                x = d
            bits[b, n] = x
            d = d - x
            gu_data[b, n] = d if (d >= 0.0 or d != d) else 0.0
            if live[b]:
                s_assoc[b, n] = assoc[b, n]
                s_gain[b, n] = g[b, n]
            k = assoc[b, n]
            if k >= 0:
                per_uav[b, k] += x


@_jit
def flight_masks(
    energy: np.ndarray, threshold: float, done: np.ndarray, departed: np.ndarray, can_fly: np.ndarray,
    block: np.ndarray,
) -> None:  # fmt: skip
    """``World.active & ~done`` (flies this slot) and ``departed & can_fly`` (occupies its cell)."""
    B, M = energy.shape
    for b in range(B):
        for m in range(M):
            f = energy[b, m] >= threshold and not done[b]
            can_fly[b, m] = f
            block[b, m] = f and departed[b, m]


@_jit
def advance_pre(
    new_cell: np.ndarray,
    moved: np.ndarray,
    flying: np.ndarray,
    has_flying: bool,
    capture: bool,
    energy: np.ndarray,
    threshold: float,
    done: np.ndarray,
    cell: np.ndarray,
    departed: np.ndarray,
    captured: np.ndarray,
    active: np.ndarray,
    moved_out: np.ndarray,
    hovered: np.ndarray,
    airborne: np.ndarray,
    new_cells: np.ndarray,
) -> None:
    """Flight and capture of ``World.advance``: cells, departures, airborne, holds, new captures.

    New captures are read before any UAV of the environment marks its cell (as the reference's
    gather before scatter), so two UAVs reaching one cell would both count it."""
    B, M = moved.shape
    for b in range(B):
        for m in range(M):
            act = energy[b, m] >= threshold and not done[b]
            mv = moved[b, m] and act
            active[b, m] = act
            moved_out[b, m] = mv
            hovered[b, m] = act and not mv
            if act:
                cell[b, m, 0] = new_cell[b, m, 0]
                cell[b, m, 1] = new_cell[b, m, 1]
            if mv:
                departed[b, m] = True
            air = departed[b, m] and act
            if has_flying:
                air = air and flying[b, m]
            airborne[b, m] = air
        for m in range(M):
            new_cells[b, m] = capture and moved_out[b, m] and not captured[b, cell[b, m, 0], cell[b, m, 1]]
        if capture:
            for m in range(M):
                if moved_out[b, m]:
                    captured[b, cell[b, m, 0], cell[b, m, 1]] = True


@_jit
def advance_post(
    active: np.ndarray,
    airborne: np.ndarray,
    hovered: np.ndarray,
    new_cells: np.ndarray,
    uploaded: np.ndarray,
    comm: np.ndarray,
    live: np.ndarray,
    e_slot: float,
    threshold: float,
    rho_c: float,
    rho_r: float,
    met_is_end: bool,
    increment: bool,
    inv_cells: float,
    inv_data: float,
    cell: np.ndarray,
    captured: np.ndarray,
    gu_data: np.ndarray,
    energy: np.ndarray,
    t: np.ndarray,
    collisions: np.ndarray,
    hovers: np.ndarray,
    task_slot: np.ndarray,
    completion_slot: np.ndarray,
    at_completion: np.ndarray,
    done: np.ndarray,
    ended: np.ndarray,
    reward: np.ndarray,
) -> None:
    """Energy, clocks, the collision guard, task bookkeeping, termination and rewards of
    ``World.advance``, for the comm ratio ``comm`` (B,) numpy computed after the upload."""
    B, M = active.shape
    H, W = captured.shape[1], captured.shape[2]
    N = gu_data.shape[1]
    flat = np.empty(M, np.int64)
    for b in range(B):
        lv = live[b]
        any_active = False
        h = 0
        for m in range(M):
            if active[b, m]:
                energy[b, m] -= e_slot
            else:
                energy[b, m] -= 0.0
            any_active |= energy[b, m] >= threshold
            flat[m] = cell[b, m, 0] * W + cell[b, m, 1] if airborne[b, m] else -1 - m
            h += hovered[b, m]
        if lv:
            t[b] += 1
        c = 0
        for m in range(M):
            for j in range(m + 1, M):
                c += flat[m] == flat[j]
        collisions[b] += c
        hovers[b] += h
        n_cap = 0
        for i in range(H):
            for k in range(W):
                n_cap += captured[b, i, k]
        cov = n_cap / (H * W)
        e0 = cov >= rho_c - 1e-12
        e1 = comm[b] >= rho_r - 1e-12
        if e0 and task_slot[b, 0] < 0 and lv:
            task_slot[b, 0] = t[b]
        if e1 and task_slot[b, 1] < 0 and lv:
            task_slot[b, 1] = t[b]
        met = e0 and e1
        if met and completion_slot[b] < 0 and lv:
            completion_slot[b] = t[b]
            at_completion[b, 0] = cov
            at_completion[b, 1] = comm[b]
        if met_is_end:
            finished = met
        else:
            finished = n_cap == H * W
            for n in range(N):
                if not gu_data[b, n] <= 0:
                    finished = False
                    break
        end = lv and (finished or not any_active)
        ended[b] = end
        if end:
            done[b] = True
        for m in range(M):
            if not lv:
                reward[b, m, 0] = 0.0
                reward[b, m, 1] = 0.0
            elif increment:
                reward[b, m, 0] = new_cells[b, m] * inv_cells
                reward[b, m, 1] = uploaded[b, m] * inv_data
            else:
                reward[b, m, 0] = cov
                reward[b, m, 1] = comm[b]


@_jit
def guidance_cells(captured: np.ndarray, cell: np.ndarray, moves: np.ndarray, out: np.ndarray) -> bool:
    """Entries 0-11 of the guidance features (policies/learner/observation.py ``guidance``), which are
    integer counts and distances divided once: the distance from each move's cell to the nearest
    uncaptured cell, and the uncaptured cells and the UAV's territory in each half-plane. The
    same transform and the same divisions as the numpy code, so the results are identical.
    Returns False, having written nothing, unless every UAV's cell is on the grid (the numpy
    reference then decides what an off-grid cell means)."""
    B, H, W = captured.shape
    M = cell.shape[1]
    for b in range(B):
        for m in range(M):
            if not (0 <= cell[b, m, 0] < H and 0 <= cell[b, m, 1] < W):
                return False
    big = H + W
    hw = H * W
    d = np.empty((H, W), np.int64)
    near = np.empty((H, W), np.int64)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                d[i, j] = big if captured[b, i, j] else 0
        for i in range(H):
            for k in range(1, W):
                d[i, k] = min(d[i, k], d[i, k - 1] + 1)
            for k in range(W - 2, -1, -1):
                d[i, k] = min(d[i, k], d[i, k + 1] + 1)
        for j in range(W):
            for k in range(1, H):
                d[k, j] = min(d[k, j], d[k - 1, j] + 1)
            for k in range(H - 2, -1, -1):
                d[k, j] = min(d[k, j], d[k + 1, j] + 1)
        # the fleet's distance to every cell, for the territories
        for i in range(H):
            for j in range(W):
                best = big * 2
                for m in range(M):
                    dist = abs(i - cell[b, m, 0]) + abs(j - cell[b, m, 1])
                    if dist < best:
                        best = dist
                near[i, j] = best
        for m in range(M):
            r, c = cell[b, m, 0], cell[b, m, 1]
            for a in range(4):
                tr, tc = r + moves[a, 0], c + moves[a, 1]
                inside = tr >= 0 and tr < H and tc >= 0 and tc < W
                out[b, m, a] = min(d[tr, tc], big) / big if inside else big / big
            n_unc = np.zeros(4, np.int64)
            n_own = np.zeros(4, np.int64)
            for i in range(H):
                for j in range(W):
                    if captured[b, i, j]:
                        continue
                    own = abs(i - r) + abs(j - c) == near[i, j]
                    if i > r:
                        n_unc[0] += 1
                        n_own[0] += own
                    elif i < r:
                        n_unc[1] += 1
                        n_own[1] += own
                    if j > c:
                        n_unc[2] += 1
                        n_own[2] += own
                    elif j < c:
                        n_unc[3] += 1
                        n_own[3] += own
            for a in range(4):
                out[b, m, 4 + a] = n_unc[a] / hw
                out[b, m, 8 + a] = n_own[a] / hw
    return True


@_jit
def guidance_data_terms(cell: np.ndarray, gu_pos: np.ndarray, gu_data: np.ndarray, present: np.ndarray,
                        has_present: bool, cell_m: float, data0_total: float, terms: np.ndarray) -> None:  # fmt: skip
    """The summands of guidance entries 12-15 (``_guidance_data``): ``terms`` (B, M, 4, N) gets
    each user's share of the initial data where it lies north / south / east / west of the UAV's
    cell centre, else 0, by the reference's float64 expressions. The sums are left to numpy
    (``terms.sum(-1)``), whose pairwise order is the reference's: only the comparisons and
    the elementwise products, exact in any order, are compiled."""
    B, M = cell.shape[0], cell.shape[1]
    N = gu_data.shape[1]
    for b in range(B):
        for m in range(M):
            ux = (cell[b, m, 1] + 0.5) * cell_m
            uy = (cell[b, m, 0] + 0.5) * cell_m
            for n in range(N):
                d = gu_data[b, n]
                if has_present:
                    d = d * (1.0 if present[b, n] else 0.0)
                d = d / data0_total
                gx, gy = gu_pos[b, n, 0], gu_pos[b, n, 1]
                terms[b, m, 0, n] = d * (1.0 if gy > uy else 0.0)
                terms[b, m, 1, n] = d * (1.0 if gy < uy else 0.0)
                terms[b, m, 2, n] = d * (1.0 if gx > ux else 0.0)
                terms[b, m, 3, n] = d * (1.0 if gx < ux else 0.0)


@_jit
def local_obs(cell: np.ndarray, assoc: np.ndarray, gu_pos: np.ndarray, gu_data: np.ndarray, captured: np.ndarray,
              width: float, height: float, cell_m: float, d0n: float, S: int, out: np.ndarray) -> bool:  # fmt: skip
    """Every part of the local states x_t but the guidance features (policies/learner/observation.py
    ``local_states``): positions, the GU lists ranked by GU id, the other UAVs' parts in priority
    order and the 3x3 capture window, written into ``out`` (B, M, D) float32. Each value is the
    reference's float64 expression rounded once to float32. Returns False, having written
    nothing that counts, where the reference would index out of range (a cell off the grid, a
    serving UAV that does not exist) or ``out`` is too short for the layout (nothing is written
    past it: these loops are not bounds-checked): the caller then runs the numpy reference."""
    B, M, _ = cell.shape
    N = assoc.shape[1]
    H, W = captured.shape[1], captured.shape[2]
    blk = S * 4
    o_users = 2
    o_pos = o_users + blk
    o_ousers = o_pos + 2 * (M - 1)
    o_cap = o_ousers + (M - 1) * blk
    if out.shape[0] < B or out.shape[1] < M or out.shape[2] < o_cap + 9:
        return False
    count = np.empty(M, np.int64)
    for b in range(B):
        for m in range(M):
            if not (0 <= cell[b, m, 0] < H and 0 <= cell[b, m, 1] < W):
                return False
        for n in range(N):
            if assoc[b, n] >= M:
                return False
    for b in range(B):
        for m in range(M):
            out[b, m, 0] = (cell[b, m, 1] + 0.5) * cell_m / width
            out[b, m, 1] = (cell[b, m, 0] + 0.5) * cell_m / height
            for k in range(blk):
                out[b, m, o_users + k] = 0.0
            count[m] = 0
        for n in range(N):  # GU ids in order: each UAV's rows come ranked by id
            m = assoc[b, n]
            if m < 0:
                continue
            slot = count[m]
            count[m] += 1
            if slot < S:
                k = o_users + 4 * slot
                out[b, m, k] = 1.0
                out[b, m, k + 1] = gu_pos[b, n, 0] / width
                out[b, m, k + 2] = gu_pos[b, n, 1] / height
                out[b, m, k + 3] = gu_data[b, n] / d0n
        for m in range(M):
            i = 0
            for j in range(M):
                if j == m:
                    continue
                out[b, m, o_pos + 2 * i] = out[b, j, 0]
                out[b, m, o_pos + 2 * i + 1] = out[b, j, 1]
                for k in range(blk):
                    out[b, m, o_ousers + i * blk + k] = out[b, j, o_users + k]
                i += 1
            k = o_cap
            for dr in (1, 0, -1):  # rows north to south, columns west to east
                for dc in (-1, 0, 1):
                    r, c = cell[b, m, 0] + dr, cell[b, m, 1] + dc
                    inside = 0 <= r < H and 0 <= c < W
                    out[b, m, k] = 1.0 if not inside or captured[b, r, c] else 0.0
                    k += 1
    return True


@_jit
def rows_gemv(vals: np.ndarray, rows: np.ndarray, w: np.ndarray, out: np.ndarray) -> None:
    """``out[b] += sum_t vals[b, t] * w[rows[t]]``, the rows summed in the order given.

    For the learned policy's :class:`~policies.learner.policy.FleetLayer`: it reads each selected row of
    ``w`` once, where numpy would first copy them out (``vals @ w[rows]``: 5x slower at 100
    UAVs). A float32 sum in another order than BLAS's, so not bit-identical to numpy's product.
    """
    B, n = vals.shape
    C = w.shape[1]
    for b in range(B):
        for t in range(n):
            v = vals[b, t]
            r = rows[t]
            for c in range(C):
                out[b, c] += v * w[r, c]


# ------------------------------------------------------------------ normal draws
# numpy's ``Generator.standard_normal`` (PCG64, ziggurat) spends most of its ~10 ns a value on a
# sign branch that mispredicts half the time and on an indirect call per raw draw; the fading
# and mobility draws it makes were half to two thirds of a compiled slot (docs/BENCHMARKS.md).
# The kernels below produce the *same values and the same generator state*: PCG64's 128-bit
# LCG step and XSL-RR output, its buffered 32-bit halves (low half first), and numpy's
# ziggurat with numpy's tables (numba ships them, for its own Generator), the sign applied by
# a multiplication by +-1 (exact) instead of a branch. Rare paths (about 1.5 % of values: the
# wedges and the tail) go through the same libm exp / log1p as numpy's C code.
# tests/test_fast_world.py compares them with numpy value for value and state for state.

try:
    from llvmlite import ir
    from numba.extending import intrinsic
    from numba.np.random import _constants as _zig

    _TABLES: tuple | None = (_zig.ki_float, _zig.wi_float, _zig.fi_float, _zig.ki_double, _zig.wi_double,
                             _zig.fi_double)  # fmt: skip
    _R_F, _INV_R_F = _zig.ziggurat_nor_r_f, _zig.ziggurat_nor_inv_r_f
    _R, _INV_R = float(_zig.ziggurat_nor_r), float(_zig.ziggurat_nor_inv_r)
except ImportError:  # a numba without its tables: draws stay numpy's
    _TABLES = None
    _R_F = _INV_R_F = np.float32(0.0)
    _R = _INV_R = 0.0

    def intrinsic(fn):  # type: ignore[no-redef]
        return fn


_jit_inline = nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", inline="always")
_U32 = np.uint32
_U64 = np.uint64
_MUL_HI = np.uint64(0x2360ED051FC65DA4)  # PCG64's 128-bit multiplier, high and low words
_MUL_LO = np.uint64(0x4385DF649FCCF645)
_LOW32 = np.uint64(0xFFFFFFFF)
_MASK64 = (1 << 64) - 1
#: Fewer values than this are drawn by numpy: reading and writing the generator's state costs
#: about 5 us, which ~7 ns saved a value repays from about 700 values on.
MIN_COMPILED_DRAWS = 2048


@intrinsic
def _mulhi64(typingctx, a, b):
    """High 64 bits of the 128-bit product a * b, as one machine multiplication."""
    sig = nb.types.uint64(nb.types.uint64, nb.types.uint64)

    def codegen(context, builder, signature, args):
        i128 = ir.IntType(128)
        p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
        return builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), ir.IntType(64))

    return sig, codegen


@_jit_inline
def _pcg64_step(hi: np.uint64, lo: np.uint64, inc_hi: np.uint64, inc_lo: np.uint64) -> tuple:
    """PCG64's step on a state held in locals: (new high word, new low word, 64-bit output).
    Inlined, so that the draw loops keep the state in registers."""
    nlo = lo * _MUL_LO
    nhi = _mulhi64(lo, _MUL_LO) + lo * _MUL_HI + hi * _MUL_LO
    lo = nlo + inc_lo
    hi = nhi + inc_hi + (_U64(1) if lo < nlo else _U64(0))
    x = hi ^ lo
    rot = hi >> _U64(58)
    return hi, lo, (x >> rot) | (x << ((_U64(64) - rot) & _U64(63)))


@_jit_inline
def _pcg64_next(st: np.ndarray) -> np.uint64:
    """One 64-bit output of PCG64 (state: st[0] high, st[1] low word; increment st[2], st[3])."""
    st[0], st[1], v = _pcg64_step(st[0], st[1], st[2], st[3])
    return v


@_jit_inline
def _pcg64_next32(st: np.ndarray) -> np.uint32:
    """numpy's 32-bit draw: the low half of a 64-bit output, its high half kept for the next."""
    if st[4]:
        st[4] = _U64(0)
        return _U32(st[5])
    v = _pcg64_next(st)
    st[4], st[5] = _U64(1), v >> _U64(32)
    return _U32(v & _LOW32)


@_jit_inline
def _next_float(st: np.ndarray) -> np.float32:
    return np.float32(_pcg64_next32(st) >> _U32(8)) * np.float32(1.0 / 16777216.0)


@_jit_inline
def _next_double(st: np.ndarray) -> float:
    return float(_pcg64_next(st) >> _U64(11)) * (1.0 / 9007199254740992.0)


@_jit
def _normal_f32_rare(st: np.ndarray, idx: np.uint32, rabs: np.uint32, x: np.float32, fi: np.ndarray,
                     r_f: np.float32, inv_r_f: np.float32) -> tuple[bool, np.float32]:  # fmt: skip
    """The ziggurat's tail (layer 0) or a wedge test: (accepted, value)."""
    if idx == 0:
        while True:
            xx = -inv_r_f * np.log1p(-_next_float(st))
            yy = -np.log1p(-_next_float(st))
            if yy + yy > xx * xx:
                return True, (-(r_f + xx) if (rabs >> _U32(8)) & _U32(1) else r_f + xx)
    if (fi[idx - 1] - fi[idx]) * _next_float(st) + fi[idx] < np.exp(-0.5 * np.float64(x) * np.float64(x)):
        return True, x
    return False, x


@_jit
def normal_f32(st: np.ndarray, out: np.ndarray, ki: np.ndarray, wi: np.ndarray, fi: np.ndarray, r_f: np.float32,
               inv_r_f: np.float32) -> None:  # fmt: skip
    """``out`` (1-D float32) := the next standard normals of the PCG64 state ``st`` (6 uint64:
    state high, low, increment high, low, has-buffered-half, buffered half), which it advances."""
    hi, lo, inc_hi, inc_lo, has, half = st[0], st[1], st[2], st[3], st[4], st[5]
    n = out.size
    i = 0
    while i < n:
        if has:
            has = _U64(0)
            r = _U32(half)
        else:
            hi, lo, v = _pcg64_step(hi, lo, inc_hi, inc_lo)
            has, half = _U64(1), v >> _U64(32)
            r = _U32(v & _LOW32)
        idx = r & _U32(0xFF)
        rabs = (r >> _U32(9)) & _U32(0x007FFFFF)
        x = (np.float32(rabs) * wi[idx]) * (np.float32(1.0) - np.float32(2.0) * np.float32((r >> _U32(8)) & _U32(1)))
        if rabs < ki[idx]:  # 98.5 % of values
            out[i] = x
            i += 1
            continue
        st[0], st[1], st[4], st[5] = hi, lo, has, half
        ok, x = _normal_f32_rare(st, idx, rabs, x, fi, r_f, inv_r_f)
        hi, lo, has, half = st[0], st[1], st[4], st[5]
        if ok:
            out[i] = x
            i += 1
    st[0], st[1], st[4], st[5] = hi, lo, has, half


@_jit
def _normal_f64_rare(st: np.ndarray, idx: np.uint64, rabs: np.uint64, x: float, fi: np.ndarray, r: float,
                     inv_r: float) -> tuple[bool, float]:  # fmt: skip
    if idx == 0:
        while True:
            xx = -inv_r * np.log1p(-_next_double(st))
            yy = -np.log1p(-_next_double(st))
            if yy + yy > xx * xx:
                return True, (-(r + xx) if (rabs >> _U64(8)) & _U64(1) else r + xx)
    if (fi[idx - 1] - fi[idx]) * _next_double(st) + fi[idx] < np.exp(-0.5 * x * x):
        return True, x
    return False, x


@_jit
def normal_f64(st: np.ndarray, out: np.ndarray, ki: np.ndarray, wi: np.ndarray, fi: np.ndarray, r: float,
               inv_r: float) -> None:  # fmt: skip
    """:func:`normal_f32` for float64 values (one 64-bit draw each; the buffered half untouched)."""
    hi, lo, inc_hi, inc_lo = st[0], st[1], st[2], st[3]
    n = out.size
    i = 0
    while i < n:
        hi, lo, raw = _pcg64_step(hi, lo, inc_hi, inc_lo)
        idx = raw & _U64(0xFF)
        v = raw >> _U64(8)
        rabs = (v >> _U64(1)) & _U64(0x000FFFFFFFFFFFFF)
        x = (float(rabs) * wi[idx]) * (1.0 - 2.0 * float(v & _U64(1)))
        if rabs < ki[idx]:
            out[i] = x
            i += 1
            continue
        st[0], st[1] = hi, lo
        ok, x = _normal_f64_rare(st, idx, rabs, x, fi, r, inv_r)
        hi, lo = st[0], st[1]
        if ok:
            out[i] = x
            i += 1
    st[0], st[1] = hi, lo


def fill_normal(rng: np.random.Generator, out: np.ndarray, min_size: int = MIN_COMPILED_DRAWS) -> None:
    """``rng.standard_normal(dtype=out.dtype, out=out)``, bit for bit and leaving ``rng`` in the
    same state, compiled where that is faster (a PCG64 generator, a C-contiguous float32 or
    float64 buffer of at least ``min_size`` values); numpy's own draw otherwise."""
    bg = rng.bit_generator
    if (_TABLES is None or type(bg) is not np.random.PCG64 or out.size < min_size or not out.flags.c_contiguous
            or out.dtype not in (np.float32, np.float64)):  # fmt: skip
        rng.standard_normal(dtype=out.dtype, out=out)
        return
    with bg.lock:
        s = bg.state
        pcg = s["state"]
        st = np.array([pcg["state"] >> 64, pcg["state"] & _MASK64, pcg["inc"] >> 64, pcg["inc"] & _MASK64,
                       s["has_uint32"], s["uinteger"]], np.uint64)  # fmt: skip
        ki, wi, fi, kd, wd, fd = _TABLES
        if out.dtype == np.float32:
            normal_f32(st, out.reshape(-1), ki, wi, fi, _R_F, _INV_R_F)
        else:
            normal_f64(st, out.reshape(-1), kd, wd, fd, _R, _INV_R)
        pcg["state"] = (int(st[0]) << 64) | int(st[1])
        s["has_uint32"], s["uinteger"] = int(st[4]), int(st[5])
        bg.state = s


# The decision's kernels live in a file of their own (its docstring says why); re-exported so
# that this module stays the one the world and the planners load.
from sim_bridge.world._decide_kernels import greedy_decide, target_decide  # noqa: E402, F401
