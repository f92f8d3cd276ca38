"""The planner protocol: fleet state and legal-move masks in, one move per UAV out.

Every planner of the project — the reference planners (``policies.planners.reference``), the learned
policies (``policies.learner.policy.LearnedPlanner``) and a user's own — implements :class:`Planner`
and sees the mission through a :class:`PlanningView`. Two things provide that view: the
batched world model (:class:`~sim_bridge.world.model.World`, B episodes at once, what ``planner
evaluate`` and training run) and :class:`FleetView` (B = 1, the fleet as the service knows it
from telemetry, what ``planner serve`` and ``planner demo`` fly). So a planner written once
runs offline and in service unchanged; docs/PLANNERS.md is the user's guide.

Names become planners in one place above this one, :mod:`policies.registry`, so this
protocol imports no planner: every planner imports it.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sim_bridge.world.mission import Mission
from sim_bridge.world.model import MOVES, Chooser, FleetState, decide_greedy, decide_sequential


@runtime_checkable
class PlanningView(Protocol):
    """What a planner may read: the mission, its sizes, the fleet state, and the masked decision.

    ``state`` holds B environments (B = 1 in service); ``decide(choose)`` calls
    ``choose(m, mask)`` for UAV m = 0..M-1 in priority order with the (B, 4) bool mask of its
    legal moves (on the grid, no collision with the UAVs decided before it) and returns the
    (B, M) moves. Deciding through it is what makes every planner collision-free.
    """

    mission: Mission
    state: FleetState
    B: int  # environments
    M: int  # UAVs
    N: int  # users
    H: int  # grid rows
    W: int  # grid columns
    cell_m: float
    capacity: int  # sub-channels (per UAV, or for the fleet: mission.channel.subchannel_scope)

    def decide(self, choose: Chooser) -> np.ndarray: ...


class Planner:
    """Base class of every planner: ``reset(view)`` once per mission, ``act(view)`` once per slot.

    ``act`` returns the (B, M) int moves (0 north, 1 south, 2 east, 3 west), normally the
    result of ``view.decide(choose)``; a move the mask forbids is not flown (the UAV holds).
    ``weights``, when a planner sets it in ``act``, is the (B, M, 2) task weighting
    [w_cov, w_comm] it used; the service publishes it with each plan.
    """

    name = "planner"
    weights: np.ndarray | None = None

    def reset(self, view: PlanningView) -> None:
        """Called once before the first ``act`` (after ``World.reset()``, or at service start)."""

    def act(self, view: PlanningView) -> np.ndarray:
        raise NotImplementedError


class FleetView:
    """A :class:`PlanningView` of one fleet (B = 1) from the service's fleet state.

    ``can_fly`` (1, M): the planner may command the UAV this slot; ``blocking`` (1, M): it
    occupies its cell in the air. ``masks`` records the mask each UAV was given, so the
    service can tell a flown move from a refused one.
    """

    def __init__(self, mission: Mission, state: FleetState, can_fly: np.ndarray, blocking: np.ndarray) -> None:
        self.mission, self.state = mission, state
        self.can_fly, self.blocking = can_fly, blocking
        self.B, self.M = state.cell.shape[:2]
        self.N = state.gu_pos.shape[1]
        self.H, self.W = mission.area.rows, mission.area.cols
        self.cell_m = mission.area.cell_m
        self.capacity = mission.channel.subchannels
        self.masks = np.zeros((self.B, self.M, len(MOVES)), bool)

    def decide(self, choose: Chooser) -> np.ndarray:
        def recording(m: int, mask: np.ndarray) -> np.ndarray:
            self.masks[:, m] = mask
            return choose(m, mask)

        return decide_sequential(
            self.state.cell, self.blocking, self.can_fly, (self.H, self.W), recording, self.mission.uav.initial_cell
        )

    def decision_inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int] | None]:
        """What ``decide`` decides on: the cells, blocking, can-fly and the launch cell (a planner
        that runs the priority loop compiled writes ``masks`` itself)."""
        return self.state.cell, self.blocking, self.can_fly, self.mission.uav.initial_cell

    def decide_greedy(self, scores: np.ndarray) -> np.ndarray:
        """``decide`` with each UAV's best-scoring legal move, vectorised (:func:`decide_greedy`)."""
        acts, self.masks[...] = decide_greedy(
            self.state.cell, self.blocking, self.can_fly, (self.H, self.W), scores, self.mission.uav.initial_cell
        )
        return acts


def move_toward(view: PlanningView, m: int, mask: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B,) the legal move that brings UAV m closest (Manhattan) to ``target`` (B, 2) cells (row, col).

    The helper most planners need inside ``choose``; where no move is legal the answer is
    ignored (the UAV holds).
    """
    nxt = view.state.cell[:, m, None, :] + MOVES[None]  # (B, 4, 2)
    dist = np.abs(nxt - np.asarray(target)[:, None, :]).sum(-1)
    return np.where(mask, -dist, -np.inf).argmax(axis=1)


class StallGuard(Planner):
    """A planner that hands over to a fallback while the fleet makes no progress.

    A deterministic policy can fly in a circle: a learned greedy policy that meets a state it
    never saw in training (a vehicle that held its cell for a while because its link was cut)
    may shuttle between captured cells for the rest of its energy. "Progress" is a new cell
    captured while coverage is below rho_c, or data delivered while R is below rho_r. The
    guard calls it a stall when the fleet is back at an arrangement of cells it flew before
    with no progress since (a loop, caught on its second lap), or when nothing progressed for
    ``patience`` slots (default: the grid's rows + columns, the longest path to a cell). While
    stalled the fallback decides; the first progress hands the decision back to the primary.

    ``slots`` (B,) counts the slots the fallback decided, ``engaged`` (B,) the hand-overs,
    ``idle`` (B,) the slots since the last progress.
    """

    def __init__(self, primary: Planner, fallback: Planner, patience: int | None = None) -> None:
        self.primary, self.fallback = primary, fallback
        self.name = getattr(primary, "name", "planner")
        self.patience = patience
        self.slots, self.engaged = np.zeros(1, np.int64), np.zeros(1, np.int64)
        self.stalled = np.zeros(1, bool)
        self._token: list[tuple | None] = []

    def reset(self, view: PlanningView) -> None:
        self.primary.reset(view)
        self.fallback.reset(view)
        self.patience_slots = self.patience or view.H + view.W
        self.slots = np.zeros(view.B, np.int64)
        self.engaged = np.zeros(view.B, np.int64)
        self.stalled = np.zeros(view.B, bool)
        self._token = [None] * view.B
        self.idle = np.zeros(view.B, np.int64)
        self._seen: list[set[bytes]] = [set() for _ in range(view.B)]  # arrangements since then

    def _progress_token(self, view: PlanningView) -> list[tuple]:
        """Per environment, what only progress changes: captured cells while coverage is short
        of rho_c, the data still held while R is short of rho_r (a met task counts no more)."""
        s, task = view.state, view.mission.task
        cov, comm = s.coverage, s.comm_ratio
        cells = np.where(cov < task.rho_c - 1e-12, s.captured.reshape(view.B, -1).sum(axis=1), -1)
        left = np.where(comm < task.rho_r - 1e-12, s.gu_data.sum(axis=1), -1.0)
        return list(zip(cells.tolist(), left.tolist(), strict=True))

    def act(self, view: PlanningView) -> np.ndarray:
        if len(self._token) != view.B:  # used without reset (a planner's contract asks for one)
            self.reset(view)
        tokens = self._progress_token(view)
        where = view.state.cell.reshape(view.B, -1)
        done = getattr(view, "done", None)  # a World's finished episodes are not stalled
        for b in range(view.B):
            if done is not None and done[b]:
                self.stalled[b] = False
                continue
            if tokens[b] != self._token[b]:  # progress (or the first slot): the primary decides
                self._token[b], self.idle[b], self.stalled[b] = tokens[b], 0, False
                self._seen[b].clear()
            else:
                self.idle[b] += 1
            key = where[b].tobytes()
            if not self.stalled[b] and (key in self._seen[b] or self.idle[b] >= self.patience_slots):
                self.stalled[b] = True
                self.engaged[b] += 1
            self._seen[b].add(key)
        self.slots += self.stalled
        if not self.stalled.any():
            acts = self.primary.act(view)
            self.weights = self.primary.weights
            return acts
        self.fallback.weights = None
        if self.stalled.all():
            acts = self.fallback.act(view)
            self.weights = self.fallback.weights
            return acts
        # Some environments stalled (offline, B > 1): each takes its own planner's moves.
        first = np.asarray(self.primary.act(view)).reshape(view.B, view.M)
        w = self.primary.weights
        second = np.asarray(self.fallback.act(view)).reshape(view.B, view.M)
        self.weights = None if w is None else np.where(self.stalled[:, None, None], 0.5, w)
        return np.where(self.stalled[:, None], second, first)
