"""Compiled (numba) kernels of the priority-ordered decision: the greedy masked choice
(``decide_greedy`` in sim_bridge/world/model.py) and the reference planners' target choice
(policies/planners/reference.py), each the loop of ``decide_sequential`` UAV by UAV.

A file of their own, beside sim_bridge/world/_kernels.py (which re-exports them, so that the
world's kernel module is the one place to load): they call no kernel of that file and none of
its calls theirs, so numba's on-disk cache, which does not follow jitted calls across files,
cannot run stale code here. The same rules hold: no fastmath, the reference's order of every
floating-point expression, ties broken as ``argmax`` does. Importing it raises ImportError
without numba.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_jit = nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
_jit_inline = nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", inline="always")


# ------------------------------------------------------------------ greedy decision
@_jit_inline
def _slot_start(cell: np.ndarray, blocking: np.ndarray, can_fly: np.ndarray, b: int, W: int, flat: np.ndarray,
                block: np.ndarray) -> bool:  # fmt: skip
    """The priority loop's start in environment b: every UAV's flat cell and whether it holds it
    in the air (``flat``, ``block``); returns whether UAVs still wait on the launch cell."""
    waiting = False
    for j in range(flat.shape[0]):
        flat[j] = cell[b, j, 0] * W + cell[b, j, 1]
        block[j] = blocking[b, j]
        if can_fly[b, j] and not blocking[b, j]:
            waiting = True
    return waiting


@_jit_inline
def _legal(cell: np.ndarray, blocking: np.ndarray, can_fly: np.ndarray, b: int, m: int, k: int, moves: np.ndarray,
           H: int, W: int, has_launch: bool, waiting: bool, pad: int, block: np.ndarray,
           flat: np.ndarray) -> bool:  # fmt: skip
    """Whether move k of UAV m (environment b) is legal in the priority loop: on the grid, the UAV
    flying, not onto the launch cell while UAVs wait there, and not into a cell another UAV holds
    (``flat``/``block``: the predecessors' new cells, the successors' current ones)."""
    r = cell[b, m, 0] + moves[k, 0]
    c = cell[b, m, 1] + moves[k, 1]
    t = r * W + c
    if not (0 <= r < H and 0 <= c < W and can_fly[b, m]):
        return False
    if has_launch and waiting and blocking[b, m] and t == pad:
        return False
    for j in range(flat.shape[0]):  # noqa: SIM110 (numba compiles no generator for all())
        if j != m and block[j] and flat[j] == t:
            return False
    return True


@_jit
def greedy_decide(cell: np.ndarray, blocking: np.ndarray, can_fly: np.ndarray, H: int, W: int, scores: np.ndarray,
                  has_launch: bool, pad: int, moves: np.ndarray, actions: np.ndarray,
                  masks: np.ndarray) -> None:  # fmt: skip
    """``world.decide_greedy`` as the priority loop it is equivalent to: UAV by UAV, its mask
    from its successors' current cells and its predecessors' new ones, then the first maximum
    of ``where(mask, scores, -inf)`` as numpy's argmax takes it (a NaN first, else the first of
    equal maxima; 0 when nothing is legal). Writes ``actions`` (B, M) and ``masks`` (B, M, 4)."""
    B, M = blocking.shape
    flat = np.empty(M, np.int64)
    block = np.empty(M, np.bool_)
    for b in range(B):
        waiting = _slot_start(cell, blocking, can_fly, b, W, flat, block)
        for m in range(M):
            best = 0
            best_v = -np.inf
            found_nan = False
            for k in range(4):
                legal = _legal(cell, blocking, can_fly, b, m, k, moves, H, W, has_launch, waiting, pad, block, flat)
                masks[b, m, k] = legal
                v = scores[b, m, k] if legal else -np.inf
                if not found_nan:
                    if v != v:
                        best, found_nan = k, True
                    elif v > best_v:
                        best, best_v = k, v
            actions[b, m] = best
            if masks[b, m, best]:  # it moves: its new cell is taken for the UAVs after it
                flat[m] = (cell[b, m, 0] + moves[best, 0]) * W + cell[b, m, 1] + moves[best, 1]
                block[m] = True


# ------------------------------------------------------------------ reference planners' targets
@_jit
def target_decide(cell: np.ndarray, blocking: np.ndarray, can_fly: np.ndarray, H: int, W: int, has_launch: bool,
                  pad: int, moves: np.ndarray, uncaptured: np.ndarray, data: np.ndarray, neigh: np.ndarray,
                  kind: int, piece: np.ndarray, start: np.ndarray, heading: np.ndarray, actions: np.ndarray,
                  masks: np.ndarray) -> None:  # fmt: skip
    """``_TargetPlanner.act`` of policies/planners/reference.py inside ``decide_sequential``, UAV
    by UAV: the mask as :func:`greedy_decide` builds it, then the planner's target (``kind`` 0
    greedy, 1 lawnmower, 2 coverage; ``piece[start[m]:start[m + 1]]`` UAV m's piece of the sweep,
    ``heading`` (B, M) the coverage planner's turn-round flags, updated as the planner updates
    them), the cells it claims, and the legal move toward the target (first maximum as
    ``argmax``). ``uncaptured`` (B, HW), ``data`` (B, HW) the users' data per cell, ``neigh``
    (HW, HW) the service areas. Writes ``actions`` (B, M) and ``masks`` (B, M, 4)."""
    B, M = blocking.shape
    HW = H * W
    flat = np.empty(M, np.int64)
    block = np.empty(M, np.bool_)
    left = np.empty(HW, np.bool_)
    taken_serve = np.empty(HW, np.bool_)
    for b in range(B):
        waiting = _slot_start(cell, blocking, can_fly, b, W, flat, block)
        dmax = -np.inf
        for c in range(HW):
            left[c] = uncaptured[b, c]
            taken_serve[c] = False
            if data[b, c] > dmax:
                dmax = data[b, c]
        for m in range(M):
            r0, c0 = cell[b, m, 0], cell[b, m, 1]
            for k in range(4):
                masks[b, m, k] = _legal(cell, blocking, can_fly, b, m, k, moves, H, W, has_launch, waiting, pad, block,
                                        flat)  # fmt: skip
            # the planner's own target (the first uncaptured, unclaimed cell of its piece)
            has_own = False
            own = 0
            if kind != 0:
                for i in range(start[m], start[m + 1]):
                    if left[piece[i]]:
                        own, has_own = piece[i], True
                        break
            any_left = False
            front = 0
            best = np.inf
            for q in range(HW):  # the nearest unclaimed uncaptured cell, ties toward more data
                if left[q]:
                    any_left = True
                    d = float(abs(q // W - r0) + abs(q % W - c0))
                    v = d - 0.5 * (data[b, q] / (dmax + 1.0))
                    if v < best:
                        best, front = v, q
            if kind == 2:  # coverage: sweep the piece end to end, turning round at either end
                ends0, ends1 = piece[start[m]], piece[start[m + 1] - 1]
                go = heading[b, m]
                if r0 * W + c0 == (ends1 if go else ends0):
                    go = not go
                heading[b, m] = go
                idle = ends1 if go else ends0
            else:  # the unclaimed cell with the most data left
                idle = 0
                top = -np.inf
                for q in range(HW):
                    v = -1.0 if taken_serve[q] else data[b, q]
                    if v > top:
                        top, idle = v, q
            if has_own:
                target = own
            elif any_left:
                target = front
            else:
                target = idle
            if has_own or any_left:
                left[target] = False
            else:
                for q in range(HW):
                    if neigh[target, q]:
                        taken_serve[q] = True
            tr, tc = target // W, target % W
            a = 0
            top = -np.inf
            for k in range(4):
                if masks[b, m, k]:
                    v = -float(abs(r0 + moves[k, 0] - tr) + abs(c0 + moves[k, 1] - tc))
                    if v > top:
                        top, a = v, k
            actions[b, m] = a
            if masks[b, m, a]:
                flat[m] = (r0 + moves[a, 0]) * W + c0 + moves[a, 1]
                block[m] = True
