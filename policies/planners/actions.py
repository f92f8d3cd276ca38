"""The action contract: the paper's four moves and priority-ordered, collision-free choice.

Action ``a`` of UAV m moves it one cell: 0 north (+row), 1 south, 2 east (+col), 3 west.
Decisions are taken in priority order (UAV 0 first) with masking, so no two airborne UAVs
ever share a cell (the paper's constraint (d)); a UAV with no legal move holds its cell.
The physics of a move lives with the world model; this module is the single place the
training side and the planner service take the contract from.
"""

from __future__ import annotations

import numpy as np

from sim_bridge.world.model import MOVE_NAMES, MOVES, N_ACTIONS, Chooser, decide_sequential

__all__ = ["MOVES", "MOVE_NAMES", "N_ACTIONS", "Chooser", "decide_sequential", "greedy_masked", "target_cells"]


def target_cells(cell: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(..., 2) cell reached by each action from ``cell`` (no legality check)."""
    return cell + MOVES[np.asarray(actions, np.int64)]


def greedy_masked(scores: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """argmax of ``scores`` (B, 4) over legal moves; any move where none is legal."""
    return np.where(mask, scores, -np.inf).argmax(axis=-1)
