"""Non-learning reference planners: what a planner engineer would try before any RL.

All of them implement the planner protocol (:class:`~policies.planners.protocol.Planner`): they read
a :class:`~policies.planners.protocol.PlanningView` (the batched world model offline, the fleet as the
service sees it in flight) and decide through the same priority-ordered, masked decision as
the learned policy (``view.decide``), so none can cause a collision and all are compared on
equal terms, offline and in ``planner serve``.

* ``random``: a uniformly random legal move.
* ``lawnmower``: the grid's boustrophedon (serpentine) path, split into M contiguous
  pieces, one per UAV; each UAV flies to the first uncaptured cell of its piece. When its
  piece is done it helps with the nearest uncaptured cell anywhere, and when the whole
  grid is captured it flies to the users with the most data left ("serving the users in
  reach": the channel serves whoever is within the QoS radius on the way).
* ``greedy``: each UAV heads for the nearest uncaptured cell that no higher-priority UAV
  has taken as its target this slot, ties broken toward cells holding more undelivered
  user data; then the same user service as the lawnmower.
* ``coverage``: coverage only, the lawnmower blind to users (no service target, no
  tie-break on data); after the grid is captured it keeps sweeping its piece.
* ``comm``: communication only, every UAV heads for the cell with the most data left that
  is not in a higher-priority UAV's service area; it never aims at a cell to photograph.
"""

from __future__ import annotations

import numpy as np

from policies.planners.protocol import FleetView, Planner, move_toward
from sim_bridge.world.model import MOVES, World, kernels_ready, large_scale_gain, qos_radius_m, rate_bps


class RandomPlanner(Planner):
    name = "random"

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, world: World) -> np.ndarray:
        def choose(m: int, mask: np.ndarray) -> np.ndarray:
            return np.where(mask, self.rng.random(mask.shape), -1.0).argmax(axis=1)

        return world.decide(choose)


def serpentine(rows: int, cols: int, start: tuple[int, int]) -> np.ndarray:
    """Flat cell indices of a boustrophedon path over the grid beginning at a corner near ``start``.

    Rows are swept in turn from the start's side; the first row runs away from the start's
    column. For a non-corner start the nearest corner is used.
    """
    r0 = 0 if start[0] < rows / 2 else rows - 1
    c0 = 0 if start[1] < cols / 2 else cols - 1
    order = range(rows) if r0 == 0 else range(rows - 1, -1, -1)
    path = []
    for k, r in enumerate(order):
        cs = range(cols) if (c0 == 0) == (k % 2 == 0) else range(cols - 1, -1, -1)
        path.extend(r * cols + c for c in cs)
    return np.array(path, np.int64)


class _TargetPlanner(Planner):
    """Shared machinery: pick a target cell per UAV, then take the legal move toward it."""

    def reset(self, world: World) -> None:
        H, W = world.H, world.W
        rr, cc = np.divmod(np.arange(H * W), W)
        self._cells = np.stack([rr, cc], axis=1)  # (HW, 2)
        self._packed = None  # the compiled loop's copy of the sweep's pieces (``_compiled``)

    def _distances(self, world: World, m: int) -> np.ndarray:
        """(B, HW) Manhattan distance from UAV m to every cell."""
        cell = world.state.cell[:, m]
        return np.abs(self._cells[None, :, 0] - cell[:, None, 0]) + np.abs(self._cells[None, :, 1] - cell[:, None, 1])

    def _user_data_per_cell(self, world: World) -> np.ndarray:
        """(B, HW) undelivered bits of the users standing in each cell."""
        s = world.state
        col = np.clip((s.gu_pos[..., 0] // world.cell_m).astype(np.int64), 0, world.W - 1)
        row = np.clip((s.gu_pos[..., 1] // world.cell_m).astype(np.int64), 0, world.H - 1)
        flat = row * world.W + col + np.arange(world.B)[:, None] * (world.H * world.W)
        per = np.bincount(flat.ravel(), weights=s.gu_data.ravel(), minlength=world.B * world.H * world.W)
        return per.reshape(world.B, world.H * world.W)

    def _toward(self, world: World, m: int, mask: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The legal move that brings UAV m closest (Manhattan) to ``target`` (B,) flat cells."""
        return move_toward(world, m, mask, np.stack(np.divmod(target, world.W), axis=-1))

    def _serve_targets(self, world: World, m: int, data: np.ndarray, taken: np.ndarray) -> np.ndarray:
        """Cell of the not-yet-taken user cell with the most data left (B,)."""
        score = np.where(taken, -1.0, data)
        return score.argmax(axis=1)

    def _frontier(self, world: World, m: int, uncaptured: np.ndarray, data: np.ndarray) -> np.ndarray:
        dist = self._distances(world, m).astype(np.float64)
        tie = data / (data.max(axis=1, keepdims=True) + 1.0)  # < 1: only breaks ties
        return np.where(uncaptured, dist - 0.5 * tie, np.inf).argmin(axis=1)

    def _own_target(self, world: World, m: int, uncaptured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(target, has_target): a planner-specific coverage target for UAV m."""
        raise NotImplementedError

    #: Does the planner look at the users at all? (False: the coverage-only planner.)
    sees_users = True

    def _idle_target(self, world: World, m: int, data: np.ndarray, taken_serve: np.ndarray) -> np.ndarray:
        """Where UAV m goes once no uncaptured cell is left for it: serve the users."""
        return self._serve_targets(world, m, data, taken_serve)

    def act(self, world: World) -> np.ndarray:
        s = world.state
        uncaptured = ~s.captured.reshape(world.B, -1)
        data = self._user_data_per_cell(world) if self.sees_users else np.zeros(uncaptured.shape)
        # Cells within one step of a served cell count as taken for service, to spread UAVs.
        neigh = self._neighbourhood(world)
        fast = self._compiled(world, uncaptured, data, neigh)
        if fast is not None:
            return fast
        taken_cover = np.zeros_like(uncaptured)
        taken_serve = np.zeros_like(uncaptured)

        def choose(m: int, mask: np.ndarray) -> np.ndarray:
            own, has_own = self._own_target(world, m, uncaptured & ~taken_cover)
            left = uncaptured & ~taken_cover
            any_left = left.any(axis=1)
            front = self._frontier(world, m, left, data)
            idle = self._idle_target(world, m, data, taken_serve)
            target = np.where(has_own, own, np.where(any_left, front, idle))
            covering = has_own | any_left
            rows = np.arange(world.B)
            taken_cover[rows[covering], target[covering]] = True
            taken_serve[~covering] |= neigh[target[~covering]]
            return self._toward(world, m, mask, target)

        return world.decide(choose)

    #: The kind of target the compiled loop (sim_bridge/world/_decide_kernels.py ``target_decide``)
    #: computes for this planner: 0 greedy, 1 lawnmower, 2 coverage; None: no compiled loop.
    _kernel_kind: int | None = None

    def _compiled(self, world: World, uncaptured: np.ndarray, data: np.ndarray, neigh: np.ndarray) -> np.ndarray | None:
        """The moves of ``act``, computed by the compiled loop where this process has loaded the
        kernels and the view says what it decides on and decides as its class does (the same
        moves and masks, tests/test_fast_decide.py: 100 UAVs in well under a millisecond instead
        of ~10 ms of Python); else None."""
        inputs = getattr(world, "decision_inputs", None)
        # Only where ``decide`` is the view's own: a view whose decide is wrapped (the teacher's
        # replay records each UAV's mask through it) must see every ``choose`` call.
        plain = getattr(getattr(world, "decide", None), "__func__", None) in (World.decide, FleetView.decide)
        k = kernels_ready() if self._kernel_kind is not None and inputs is not None and plain else None
        if k is None:
            return None
        cell, blocking, can_fly, launch = inputs()
        B, M = blocking.shape
        pieces = getattr(self, "_piece", None)
        if getattr(self, "_packed", None) is None or self._packed[0] is not pieces:  # once a mission
            parts = pieces or [np.zeros(0, np.int64)] * M
            start = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
            self._packed = (pieces, np.concatenate([*parts, np.zeros(0, np.int64)]).astype(np.int64), start)
        _, flat, start = self._packed
        heading = getattr(self, "_heading_to_end", None)
        head = np.zeros((B, M), bool) if heading is None else np.ascontiguousarray(heading)
        acts, masks = np.empty((B, M), np.int64), np.empty((B, M, 4), bool)
        pad = -1 if launch is None else launch[0] * world.W + launch[1]
        k.target_decide(np.ascontiguousarray(cell, np.int64), np.ascontiguousarray(blocking, bool),
                        np.ascontiguousarray(can_fly, bool), world.H, world.W, launch is not None, pad, MOVES,
                        np.ascontiguousarray(uncaptured, bool), np.ascontiguousarray(data, np.float64), neigh,
                        self._kernel_kind, flat, start, head, acts, masks)  # fmt: skip
        if heading is not None:
            heading[...] = head
        if hasattr(world, "masks"):  # the fleet view records what each UAV was offered
            world.masks[...] = masks
        return acts

    def _neighbourhood(self, world: World) -> np.ndarray:
        """(HW, HW) cells within Chebyshev distance 2 of each cell (one UAV's service area)."""
        if getattr(self, "_neigh", None) is None or self._neigh.shape[0] != world.H * world.W:
            c = self._cells
            self._neigh = np.abs(c[:, None, :] - c[None, :, :]).max(axis=2) <= 2
        return self._neigh


class GreedyPlanner(_TargetPlanner):
    name = "greedy"
    _kernel_kind = 0

    def _own_target(self, world: World, m: int, uncaptured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        none = np.zeros(world.B, bool)
        return np.zeros(world.B, np.int64), none


class LawnmowerPlanner(_TargetPlanner):
    name = "lawnmower"
    _kernel_kind = 1

    def reset(self, world: World) -> None:
        super().reset(world)
        path = serpentine(world.H, world.W, world.mission.uav.initial_cell)
        # Piece k of the path goes to UAV M-1-k: the farthest piece to the highest
        # priority, so the convoy leaving the launch cell is led by the UAV going farthest
        # (a UAV may not enter a lower-priority UAV's cell, so the leader must outrank).
        pieces = np.array_split(path, world.M)
        self._piece = [pieces[world.M - 1 - m] for m in range(world.M)]

    def _own_target(self, world: World, m: int, uncaptured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        piece = self._piece[m]
        left = uncaptured[:, piece]  # (B, L) in sweep order
        has = left.any(axis=1)
        return piece[left.argmax(axis=1)], has


class CoveragePlanner(LawnmowerPlanner):
    """Coverage only: the lawnmower that never looks at a user.

    It sweeps its piece, then helps with the nearest uncaptured cell (no tie-break on user
    data), and once the grid is captured keeps sweeping its own piece end to end. What it
    serves, it serves by passing: the yardstick for "communication for free".
    """

    name = "coverage"
    sees_users = False
    _kernel_kind = 2

    def reset(self, world: World) -> None:
        super().reset(world)
        self._heading_to_end = np.ones((world.B, world.M), bool)  # toward the piece's last cell

    def _idle_target(self, world: World, m: int, data: np.ndarray, taken_serve: np.ndarray) -> np.ndarray:
        piece = self._piece[m]
        ends = np.array([piece[0], piece[-1]])
        at = world.state.cell[:, m, 0] * world.W + world.state.cell[:, m, 1]
        go = self._heading_to_end[:, m]
        go ^= at == ends[go.astype(np.int64)]  # reached the end it was flying to: turn round
        return ends[go.astype(np.int64)]


class CommPlanner(_TargetPlanner):
    """Communication only: every UAV flies to where it can deliver the most data.

    A cell's worth for UAV m is the data it could collect there in one slot at mean channel
    gain, ``sum_n w_n min(D_n, bits_per_slot(d_cn))`` over the users within the QoS radius,
    discounted by ``DISCOUNT`` per slot of travel (a hotspot far away is worth going to only
    if nothing near is). UAVs are spread out by claims, in priority order: a UAV that picks a
    cell with ``k`` (weighted) users in reach takes ``min(1, S / k)`` of each one's weight
    ``w_n``, S being the users it can serve per slot, so the next UAV goes to users this one
    cannot serve; for the same reason a cell's worth is scaled by ``min(1, S / k)``.
    It never aims at a cell to photograph it; it captures what it passes over.
    """

    name = "comm"
    #: value of a target per slot of travel to it
    DISCOUNT = 0.97

    def reset(self, world: World) -> None:
        super().reset(world)
        L = world.cell_m
        self._centres = np.stack([(self._cells[:, 1] + 0.5) * L, (self._cells[:, 0] + 0.5) * L], axis=1)
        self._r2 = qos_radius_m(world.mission) ** 2

    @staticmethod
    def _capacity(world: World) -> float:
        """Users one UAV can serve per slot: its S sub-channels, or its share S / M of the
        fleet's S when the band is fleet-wide (then UAVs should sit right above few users)."""
        if world.mission.channel.subchannel_scope == "fleet":
            return world.capacity / world.M
        return float(world.capacity)

    def act(self, world: World) -> np.ndarray:
        s = world.state
        d2 = np.square(self._centres[None, :, None, :] - s.gu_pos[:, None, :, :]).sum(-1)  # (B, HW, N)
        reach = d2 <= self._r2
        per_slot = rate_bps(world.mission, large_scale_gain(world.mission, np.sqrt(d2))) * world.mission.slot.comm_s
        bits = np.where(reach, np.minimum(per_slot, s.gu_data[:, None, :]), 0.0)  # (B, HW, N)
        weight = np.ones((world.B, world.N))
        rows = np.arange(world.B)
        cap = self._capacity(world)

        def choose(m: int, mask: np.ndarray) -> np.ndarray:
            worth = np.einsum("bcn,bn->bc", bits, weight)
            users = np.einsum("bcn,bn->bc", reach & (bits > 0), weight)
            worth *= np.minimum(1.0, cap / np.maximum(users, 1e-9))  # it serves at most cap of them
            worth *= np.power(self.DISCOUNT, self._distances(world, m))
            here = s.cell[:, m, 0] * world.W + s.cell[:, m, 1]
            target = np.where(worth.max(axis=1) > 0, worth.argmax(axis=1), here)
            took = reach[rows, target] & (bits[rows, target] > 0)  # (B, N)
            k = (weight * took).sum(axis=1, keepdims=True)
            share = np.minimum(1.0, cap / np.maximum(k, 1e-9))
            weight[...] = np.where(took, weight * (1.0 - share), weight)
            return self._toward(world, m, mask, target)

        return world.decide(choose)


#: The reference half of the one registry of planner names (policies.registry.planner_names).
PLANNERS: dict[str, type[Planner]] = {
    p.name: p for p in (RandomPlanner, LawnmowerPlanner, GreedyPlanner, CoveragePlanner, CommPlanner)
}


def make_planner(name: str, seed: int | None = None) -> Planner:
    """A fresh reference planner by name (``random`` draws from ``seed``)."""
    if name not in PLANNERS:
        raise KeyError(name)
    cls = PLANNERS[name]
    return cls(seed) if cls is RandomPlanner else cls()
