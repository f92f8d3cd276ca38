"""Separation between the fleet's aircraft: where in a cell each one waits, and at which height.

The policy moves UAVs between cells and may send several to one cell, or two through each
other (a swap). Real aircraft need separation, so the service turns each cell into a few
*queue slots*: the first UAV into a cell takes its centre (the point the camera model needs, at
the mission height), the next ones wait at points 0.3 cell from it on the diagonals. A leg that
would still pass another aircraft closer than the horizontal floor is flown a layer higher (a
climb of ``LAYER_M`` is quick, and the descent back fits in one slot's flight). Returning, each
UAV has its own layer above the mission height. The floor itself is the simulator's
(``sim_bridge.simulator.SEPARATION_*``): 20 m horizontally or 5 m vertically.

All of this assumes the legs start together. A command can reach one vehicle late (a retry over
a lossy link), so :func:`waits_for` names, for each UAV, the ones still at the point it flies to:
the service holds its command until they are on their way (their vehicle accepted its target,
or is seen 20 m away).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: One layer: above the 5 m vertical floor, and small enough that PX4's default descent
#: (MPC_Z_VEL_MAX_DN 1.5 m/s) comes back to the mission height within one slot's 5 s of flight.
LAYER_M = 6.0
#: Queue slots sit this fraction of a cell from its centre, on the diagonals.
SLOT_OFFSET = 0.3
#: Legs that pass closer than this (horizontally) are separated vertically.
HORIZONTAL_FLOOR_M = 20.0
#: Launch layers are wider: a UAV that leaves the launch cell descends to the mission height
#: while it passes the others still waiting there (PX4 descends at 1.5 m/s).
LAUNCH_LAYER_M = 10.0
#: Climb rate assumed for a layer change (PX4's MPC_Z_VEL_MAX_UP default 3 m/s).
CLIMB_MPS = 3.0
#: Launch: the next UAV takes off once the previous one is this high (m above its home).
STAGGER_ALT_M = 10.0


#: Vertical rates (m/s) a crossing is checked with: each aircraft's height change may run at the
#: slow or the fast end (PX4's and ArduCopter's defaults: 1-1.5 m/s down, 2.5-3 m/s up), and the
#: smallest vertical gap over those counts, so it is never overestimated.
DESCENT_CHECK_MPS = (1.0, 2.0)
CLIMB_CHECK_MPS = (2.5, 3.5)
#: Two aircraft count as vertically apart when this much apart (the 5 m floor, with a margin).
VERTICAL_CLEAR_M = 5.5


@dataclass(frozen=True)
class Move:
    """One UAV's slot: where it is (local x, y; ``start_alt_m`` above the mission height) and the
    cell it goes to (None: it stays)."""

    sysid: int
    start: tuple[float, float]
    target: tuple[int, int] | None
    start_alt_m: float = 0.0


@dataclass(frozen=True)
class Point:
    """Where one UAV is sent: local x, y and the height above the mission height (0: at it)."""

    x: float
    y: float
    extra_alt_m: float = 0.0
    centre: bool = True  # the cell's centre (where its photo is taken)


def queue_slots(cell_m: float) -> list[tuple[float, float]]:
    """Offsets from a cell's centre: the centre first, then the four diagonal waiting points."""
    d = SLOT_OFFSET * cell_m
    return [(0.0, 0.0), (d, d), (-d, d), (d, -d), (-d, -d)]


def _first_close(a0, a1, b0, b1, speed: float, floor: float = HORIZONTAL_FLOOR_M) -> float | None:
    """When two aircraft that start their legs together at the same speed first come closer than
    ``floor`` horizontally (seconds), None if never (exact: the relative motion is linear until
    the shorter leg ends, then linear again)."""
    ta, tb = math.dist(a0, a1) / speed, math.dist(b0, b1) / speed

    def velocity(p0, p1, t_leg):
        return (0.0, 0.0) if t_leg == 0 else ((p1[0] - p0[0]) / t_leg, (p1[1] - p0[1]) / t_leg)

    va, vb = velocity(a0, a1, ta), velocity(b0, b1, tb)
    rx, ry = a0[0] - b0[0], a0[1] - b0[1]
    if math.hypot(rx, ry) < floor:
        return 0.0
    t_prev = 0.0
    for t_end in sorted({ta, tb}):
        dt = t_end - t_prev
        ux = (va[0] if t_prev < ta else 0.0) - (vb[0] if t_prev < tb else 0.0)
        uy = (va[1] if t_prev < ta else 0.0) - (vb[1] if t_prev < tb else 0.0)
        # |r + u t| = floor: a u.u t^2 + 2 r.u t + r.r - floor^2 = 0, the first root in [0, dt]
        a, b, c = ux * ux + uy * uy, 2 * (rx * ux + ry * uy), rx * rx + ry * ry - floor * floor
        disc = b * b - 4 * a * c
        if a > 0 and disc >= 0:
            t = (-b - math.sqrt(disc)) / (2 * a)
            if 0 <= t <= dt:
                return t_prev + t
        rx, ry, t_prev = rx + ux * dt, ry + uy * dt, t_end
    return None


def _heights(z0: float, z1: float, t: np.ndarray) -> np.ndarray:
    """(2, len(t)) heights above the mission height at times ``t`` of a leg from z0 to z1, its
    height change at the slow and at the fast check rate (:data:`CLIMB_CHECK_MPS`,
    :data:`DESCENT_CHECK_MPS`)."""
    rates = np.array(CLIMB_CHECK_MPS if z1 > z0 else DESCENT_CHECK_MPS)[:, None]
    return z0 + np.sign(z1 - z0) * np.minimum(rates * t[None], abs(z1 - z0))


def _legs_meet(a0, a1, za, b0, b1, zb, speed: float, floor: float = HORIZONTAL_FLOOR_M) -> bool:
    """Whether two legs that start together come closer than ``floor`` horizontally while less
    than :data:`VERTICAL_CLEAR_M` apart vertically (``za``, ``zb``: (start, end) heights above the
    mission height; each height change at the slow or the fast check rate, the smallest gap of the
    four combinations counting). Checked from the start of the horizontal window given by
    :func:`_first_close`, sampled every 20 ms of flight (0.4 m at 20 m/s)."""
    t_in = _first_close(a0, a1, b0, b1, speed, floor)
    if t_in is None:
        return False
    if za[0] == za[1] and zb[0] == zb[1]:  # level legs: apart vertically all along, or not at all
        return abs(za[0] - zb[0]) < VERTICAL_CLEAR_M
    ta, tb = math.dist(a0, a1) / speed, math.dist(b0, b1) / speed
    slowest = min(DESCENT_CHECK_MPS[0], CLIMB_CHECK_MPS[0])
    end = max(ta, tb, abs(za[1] - za[0]) / slowest, abs(zb[1] - zb[0]) / slowest) + 0.02
    t = np.arange(t_in, end + 0.02, 0.02)

    def at(p0, p1, t_leg):
        f = np.ones_like(t) if t_leg == 0 else np.minimum(t / t_leg, 1.0)
        return np.stack([p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1])])

    pa, pb = at(a0, a1, ta), at(b0, b1, tb)
    close = np.hypot(*(pa - pb)) < floor
    if not close.any():
        return False
    ha, hb = _heights(*za, t[close]), _heights(*zb, t[close])
    gap = np.abs(ha[:, None, :] - hb[None, :, :])  # (2, 2, n): every pairing of the rates
    return bool((gap < VERTICAL_CLEAR_M).any())


def assign(moves: list[Move], cell_m: float, speed_mps: float) -> dict[int, Point]:
    """Points for every UAV that moves (those that stay keep theirs and block them).

    In the order given (the policy's priority order): the first free queue slot of the target
    cell; with every slot taken, the centre a layer up per extra UAV. Then any two legs that would
    pass closer than :data:`HORIZONTAL_FLOOR_M` get the later UAV a layer higher.
    """
    slots = queue_slots(cell_m)

    def cell_of(p: tuple[float, float]) -> tuple[int, int]:
        return math.floor(p[1] / cell_m), math.floor(p[0] / cell_m)

    def slot_point(cell: tuple[int, int], k: int) -> tuple[float, float]:
        cx, cy = (cell[1] + 0.5) * cell_m, (cell[0] + 0.5) * cell_m
        return cx + slots[k][0], cy + slots[k][1]

    taken: dict[tuple[int, int], set[int]] = {}
    for m in moves:
        if m.target is None:  # it stays: its slot is taken
            cell = cell_of(m.start)
            k = min(range(len(slots)), key=lambda i: math.dist(slot_point(cell, i), m.start))
            taken.setdefault(cell, set()).add(k)
    out: dict[int, Point] = {}
    stacked: dict[tuple[int, int], int] = {}
    for m in moves:
        if m.target is None:
            continue
        used = taken.setdefault(m.target, set())
        free = [k for k in range(len(slots)) if k not in used]
        if free:
            used.add(free[0])
            x, y = slot_point(m.target, free[0])
            out[m.sysid] = Point(x, y, 0.0, centre=free[0] == 0)
        else:
            stacked[m.target] = stacked.get(m.target, 0) + 1
            x, y = slot_point(m.target, 0)
            out[m.sysid] = Point(x, y, LAYER_M * stacked[m.target], centre=False)
    starts = {m.sysid: m.start for m in moves}
    heights = {m.sysid: m.start_alt_m for m in moves}
    order = [m.sysid for m in moves]
    targets = {m.sysid: m.target for m in moves}

    def end(s: int) -> tuple[float, float]:
        return (out[s].x, out[s].y) if s in out else starts[s]

    def conflicts(b: int, pb: Point) -> list[tuple[int, float]]:
        """Earlier legs that ``b``'s leg to ``pb`` passes too close, vertically unseparated."""
        found = []
        for a in order[: order.index(b)]:
            pa = out.get(a, Point(*starts[a], heights[a]))
            za, zb = (heights[a], pa.extra_alt_m), (heights[b], pb.extra_alt_m)
            if _legs_meet(starts[a], end(a), za, starts[b], (pb.x, pb.y), zb, speed_mps):
                found.append((a, _first_close(starts[a], end(a), starts[b], (pb.x, pb.y), speed_mps)))
        return found

    for b in order:
        if b not in out or not conflicts(b, out[b]):
            continue
        pb = out[b]
        # A waiting point of the same cell that is clear of the others, if b is only waiting.
        if not pb.centre and targets[b] is not None:
            used = taken[targets[b]]
            for k in range(1, len(slots)):
                if k in used:
                    continue
                x, y = slot_point(targets[b], k)
                alt = Point(x, y, pb.extra_alt_m, centre=False)
                if not conflicts(b, alt):
                    used.discard(next(i for i in used if slot_point(targets[b], i) == (pb.x, pb.y)))
                    used.add(k)
                    out[b] = pb = alt
                    break
        # Otherwise a layer up, if the climb is done before the legs come close ...
        found = conflicts(b, pb)
        if not found:  # the other waiting point cleared it
            continue
        up = pb
        if min(t for _, t in found) >= VERTICAL_CLEAR_M / CLIMB_CHECK_MPS[0]:  # the climb can be done in time
            for _ in range(4):  # a few layers at most: above that, holding is better
                above = max([up.extra_alt_m, *(out[a].extra_alt_m if a in out else heights[a] for a, _ in found)])
                up = Point(pb.x, pb.y, above + LAYER_M, pb.centre)
                if not (found := conflicts(b, up)):
                    break
        if not found:
            out[b] = up
        elif not conflicts(b, Point(*starts[b], heights[b])):
            del out[b]  # ... else it holds where it is for this slot (no target sent)
        else:  # nothing clears it: the highest layer of the two, the best there is
            out[b] = Point(
                pb.x, pb.y, max(out[a].extra_alt_m if a in out else heights[a] for a, _ in found) + LAYER_M, pb.centre
            )
    return out


def waits_for(moves: list[Move], points: dict[int, Point], extra_m: dict[int, float]) -> dict[int, list[int]]:
    """For each UAV sent somewhere, the moving UAVs still at its destination: within the
    horizontal floor of it and less than a layer apart in height (``extra_m``: each UAV's height
    above the mission height now). A UAV that follows another into the cell it leaves gets
    there in one slot's flight, while the other's command may still be on its way."""
    out: dict[int, list[int]] = {}
    for b in moves:
        pb = points.get(b.sysid)
        if pb is None:
            continue
        there = [
            a.sysid
            for a in moves
            if a.sysid != b.sysid and a.sysid in points
            and math.dist(a.start, (points[a.sysid].x, points[a.sysid].y)) >= HORIZONTAL_FLOOR_M  # it leaves
            and math.dist(a.start, (pb.x, pb.y)) < HORIZONTAL_FLOOR_M
            and abs(extra_m.get(a.sysid, 0.0) - pb.extra_alt_m) < LAYER_M
        ]  # fmt: skip
        if there:
            out[b.sysid] = there
    return out


#: The geofence lies at least this far outside the area and the homes (m) ...
FENCE_MARGIN_M = 30.0
#: ... and far enough for a vehicle at the mission speed to stop braking at this rate (m/s^2):
#: PX4's predictive fence (GF_PREDICT) triggers when the stopping distance reaches the fence.
FENCE_BRAKE_MPS2 = 2.0


def fence_margin(speed_mps: float) -> float:
    """How far the fence lies outside what the service flies: 30 m, or the stopping distance
    from ``speed_mps`` at 2 m/s^2 if longer (100 m at the paper's 20 m/s)."""
    return max(FENCE_MARGIN_M, speed_mps**2 / (2 * FENCE_BRAKE_MPS2))


def fence_polygon(width_m: float, height_m: float, homes: list[tuple[float, float]],
                  margin_m: float = FENCE_MARGIN_M) -> list[tuple[float, float]]:  # fmt: skip
    """The mission's geofence in the local frame: the rectangle around the area and every home,
    ``margin_m`` wider on each side (``fence_margin``), its corners counter-clockwise from the
    south-west. Every point the service commands (cell centres, waiting points in a cell, homes
    and the layers above them) lies inside it."""
    xs = [0.0, width_m, *(h[0] for h in homes)]
    ys = [0.0, height_m, *(h[1] for h in homes)]
    x0, x1, y0, y1 = min(xs) - margin_m, max(xs) + margin_m, min(ys) - margin_m, max(ys) + margin_m
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def launch_layer(index: int) -> float:
    """UAV ``index``'s waiting height over its launch spot, above the mission height (m)."""
    return LAUNCH_LAYER_M * index


def return_layer(index: int, altitude_m: float) -> float:
    """UAV ``index``'s return altitude above its home: one layer each, above the mission height."""
    return altitude_m + LAYER_M * (index + 1)


@dataclass(frozen=True)
class HomePlan:
    """How the fleet comes home at the end: each UAV climbs in place to its layer, flies to the
    point above its home at that layer, and lands there once those it must wait for are down.

    ``layer_amsl``: the waiting height of each UAV (AMSL), one :data:`LAYER_M` apart, ranked by the
    UAVs' heights now, so no climb passes another UAV of the same column. ``after``: the UAVs that
    must be on the ground before this one descends: those of a lower layer that land within
    :data:`HORIZONTAL_FLOOR_M` of its home (a shared landing spot). UAVs whose homes are that far
    apart land at the same time, each through empty air."""

    layer_amsl: dict[int, float]
    after: dict[int, frozenset[int]]

    def descent_m(self, sysid: int, home_amsl: float) -> float:
        return max(self.layer_amsl[sysid] - home_amsl, 0.0)


def plan_homecoming(
    alt_amsl: dict[int, float],
    homes: dict[int, tuple[float, float]],
    base_amsl: float,
    floor_m: float = HORIZONTAL_FLOOR_M,
) -> HomePlan:
    """The :class:`HomePlan` of the UAVs in ``alt_amsl`` (their heights now, AMSL) with their
    ``homes`` (local x, y). ``base_amsl`` is the mission height over the highest home: the lowest
    layer is one :data:`LAYER_M` above it, so every UAV going home is above the working height."""
    order = sorted(alt_amsl, key=lambda s: (alt_amsl[s], s))
    layer = {s: base_amsl + LAYER_M * (k + 1) for k, s in enumerate(order)}
    after = {s: frozenset(t for t in order[:k] if math.dist(homes[t], homes[s]) < floor_m) for k, s in enumerate(order)}
    return HomePlan(layer, after)
