"""Lower bounds on the completion time T, so every result can be read against physics, and
the mean-gain *estimates* that are no bounds.

**Provable (``mission_bound``: ``coverage_slots``, ``communication_slots``, ``completion_slots``).**

Coverage: a cell at Manhattan distance d from the launch cell cannot be photographed
before slot d, and at most M new cells are photographed per slot (the launch cell is
captured at take-off). The largest number of cells capturable by slot t is found by
filling slots t, t-1, ..., 1 in turn with the farthest still-free cells they can reach
(an exchange argument shows this greedy order is optimal). This relaxes the collision
rule and the launch-cell departure queue, so it is a true lower bound.

Communication: the Rician fading is unbounded, so neither a rate nor a QoS radius can be
bounded: a user may be eligible anywhere and emptied in one slot. What does hold is the
number of users served: each upload needs a sub-channel, a user holds at most one, and a
slot has at most ``S`` of them per airborne UAV (``subchannel_scope = "uav"``) or ``S`` for
the fleet (``"fleet"``). A user never served still holds all its data, so R(t) is at most
(users served at least once by slot t) / N, and R >= rho_r needs ``ceil(rho_r N)`` of them.
In slot s at most ``min(M, cells at distance 1..s, plus the launch cell from s = 2)`` UAVs
are airborne (UAVs waiting on the launch cell serve nobody, airborne ones occupy distinct
cells). Finally T >= 1: completion is checked at the end of a slot.

**Estimates (mean channel gain; fading beats them in some episodes).** A GU uploads at
most ``bits_per_slot(0)`` per slot *at mean gain* (a UAV right above it), so it needs
``ceil(D_n(0) / that)`` slots of service; with the users' start positions known (one
episode), its service starts no earlier than the first slot a UAV can be over a cell
within the mean-gain QoS radius of it. These are what T would be at best if the channel
were its mean; they are printed as estimates, never as bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.world.mission import Mission
from sim_bridge.world.model import bits_per_slot, qos_radius_m


def _distances_from_start(mission: Mission) -> np.ndarray:
    rows, cols = mission.area.rows, mission.area.cols
    r0, c0 = mission.uav.initial_cell
    rr, cc = np.divmod(np.arange(rows * cols), cols)
    return np.abs(rr - r0) + np.abs(cc - c0)


def max_cells_by(mission: Mission, t: int) -> int:
    """Most cells (launch cell included) that M UAVs can have captured by the end of slot t."""
    d = np.sort(_distances_from_start(mission)[1:])[::-1]  # farthest first, launch cell excluded
    taken = np.zeros(d.size, bool)
    for slot in range(t, 0, -1):
        free = np.nonzero(~taken & (d <= slot))[0][: mission.uav.count]
        taken[free] = True
    return 1 + int(taken.sum())


def coverage_bound(mission: Mission, target: float) -> int:
    """Fewest slots to reach C >= target."""
    need = math.ceil(target * mission.area.rows * mission.area.cols - 1e-9)
    t = 0
    while max_cells_by(mission, t) < need:
        t += 1
    return t


def airborne_max(mission: Mission, s: int) -> int:
    """Most UAVs airborne (able to serve) in slot s >= 1: they occupy distinct cells within
    distance s of the launch cell, and the launch cell itself only from slot 2 (out and back)."""
    d = _distances_from_start(mission)
    cells = int(((d >= 1) & (d <= s)).sum()) + (1 if s >= 2 else 0)
    return min(mission.uav.count, cells)


def users_per_slot_max(mission: Mission, s: int) -> int:
    """Most users served in slot s: one sub-channel each, S per airborne UAV or S fleet-wide."""
    S = mission.channel.subchannels
    cap = S if mission.channel.subchannel_scope == "fleet" else S * airborne_max(mission, s)
    return min(mission.users.count, cap)


def communication_bound(mission: Mission) -> int:
    """Fewest slots to R >= rho_r that any channel realisation allows (provable; module doc)."""
    need = math.ceil(mission.task.rho_r * mission.users.count - 1e-9)
    t, served = 0, 0
    while served < need:
        t += 1
        served += users_per_slot_max(mission, t)
    return t


def service_slots_estimate(mission: Mission) -> int:
    """Slots of service a GU needs at the best *mean-gain* rate (fading can do it in fewer)."""
    return math.ceil(mission.users.initial_data_mbit * 1e6 / bits_per_slot(mission, 0.0) - 1e-9)


def earliest_service_slot(mission: Mission, gu_xy: np.ndarray) -> np.ndarray:
    """(..., N) first slot at which some UAV can be over a cell within the mean-gain QoS radius
    of each GU, for users at ``gu_xy`` (..., N, 2): one episode or a batch of them at once."""
    rows, cols, L = mission.area.rows, mission.area.cols, mission.area.cell_m
    reach = np.maximum(_distances_from_start(mission), 1).reshape(rows, cols)
    radius = qos_radius_m(mission)
    xy = np.asarray(gu_xy, dtype=float)
    flat = xy.reshape(-1, 2)
    out = np.empty(len(flat), np.int64)
    never = np.iinfo(np.int64).max
    step = max(1, 4_000_000 // max(1, rows * cols))  # users per chunk: a few tens of MB of distances
    for i in range(0, len(flat), step):
        # the distance to every cell centre as |p - c| = sqrt(dx^2 + dy^2), from the x and the y
        # offsets to the columns and the rows (the same sum numpy's norm of (dx, dy) forms)
        dx = flat[i : i + step, 0, None] - (np.arange(cols) + 0.5) * L  # (chunk, W)
        dy = flat[i : i + step, 1, None] - (np.arange(rows) + 0.5) * L  # (chunk, H)
        d = np.sqrt(np.square(dx)[:, None, :] + np.square(dy)[:, :, None])  # (chunk, H, W)
        out[i : i + step] = np.where(d <= radius, reach[None], never).min(axis=(1, 2))
    return out.reshape(xy.shape[:-1])


def _channel_capacity(mission: Mission, horizon: int) -> np.ndarray:
    """(horizon,) most users served in slots 1..horizon (``users_per_slot_max`` of each slot,
    all at once: the cells within reach of each slot counted from the sorted launch distances)."""
    t = np.arange(1, horizon + 1)
    d = np.sort(_distances_from_start(mission))
    cells = np.searchsorted(d, t, side="right") - np.searchsorted(d, 1, side="left") + (t >= 2)
    S = mission.channel.subchannels
    cap = (
        np.full(horizon, S) if mission.channel.subchannel_scope == "fleet" else S * np.minimum(mission.uav.count, cells)
    )
    return np.minimum(mission.users.count, cap).astype(np.int64)


def communication_estimate(
    mission: Mission, gu_xy: np.ndarray | None = None, capacity: np.ndarray | None = None
) -> int:
    """Fewest slots to R >= rho_r at mean channel gain; with start positions, for that episode.

    Delivered data by slot t is at most the users' own limits (``D_n(0)``, the best mean rate
    from their first possible service slot on) and the sub-channels' (``users_per_slot_max``
    users per slot, each delivering at most the best mean rate or its whole queue). An estimate,
    not a bound: fading beats the mean.
    """
    n = mission.users.count
    start = np.ones(n, np.int64) if gu_xy is None else earliest_service_slot(mission, gu_xy)
    return int(_communication_slots(mission, start[None], capacity)[0])


def _communication_slots(mission: Mission, start: np.ndarray, capacity: np.ndarray | None = None) -> np.ndarray:
    """(B,) :func:`communication_estimate` of B episodes from their users' first service slots
    (B, N): one pass over the horizon for all of them."""
    per = bits_per_slot(mission, 0.0)
    d0 = mission.users.initial_data_mbit * 1e6
    need = mission.task.rho_r * d0 * mission.users.count - 1e-6
    horizon = mission.slots_per_budget + service_slots_estimate(mission) + 1
    if capacity is None:
        capacity = _channel_capacity(mission, horizon)
    est = np.full(len(start), horizon + 1, np.int64)
    open_ = np.ones(len(start), bool)
    channels = 0.0
    for t in range(1, horizon + 1):
        channels += capacity[t - 1] * min(per, d0)  # a sub-channel empties one user at most
        own = np.minimum(d0, np.maximum(0, t - start + 1) * per).sum(axis=1)
        met = open_ & (np.minimum(own, channels) >= need)
        est[met] = t
        open_ &= ~met
        if not open_.any():
            break
    return est


@dataclass(frozen=True)
class Bound:
    coverage_slots: int  # to C >= rho_c (provable)
    full_coverage_slots: int  # to C = 1 (provable)
    communication_slots: int  # to R >= rho_r (provable: sub-channel count only)
    completion_slots: int  # T >= this (provable)
    energy_slots: int  # slots the energy budget lasts
    service_slots_estimate: int  # per GU at the best mean-gain rate (estimate)
    communication_slots_estimate: int  # to R >= rho_r at mean gain (estimate)
    completion_slots_estimate: int  # max of the bound and the communication estimate


def mission_bound(mission: Mission) -> Bound:
    """The bound from the mission alone, with the mean-gain estimates beside it."""
    c = coverage_bound(mission, mission.task.rho_c)
    r = communication_bound(mission)
    r_est = communication_estimate(mission)
    return Bound(
        coverage_slots=c,
        full_coverage_slots=coverage_bound(mission, 1.0),
        communication_slots=r,
        completion_slots=max(1, c, r),
        energy_slots=mission.slots_per_budget,
        service_slots_estimate=service_slots_estimate(mission),
        communication_slots_estimate=r_est,
        completion_slots_estimate=max(1, c, r, r_est),
    )


def episode_estimate(mission: Mission, gu_xy: np.ndarray) -> int:
    """Mean-gain estimate of T for one episode given the users' start positions (N, 2)."""
    return int(episode_estimates(mission, gu_xy[None])[0])


def episode_estimates(mission: Mission, gu_xy: np.ndarray) -> np.ndarray:
    """(B,) :func:`episode_estimate` for B episodes (B, N, 2); the mission's parts computed once."""
    c = max(1, coverage_bound(mission, mission.task.rho_c), communication_bound(mission))
    start = earliest_service_slot(mission, np.asarray(gu_xy).reshape(len(gu_xy), -1, 2))
    return np.maximum(c, _communication_slots(mission, start))
