"""Lower bounds on the completion time T, so every result can be read against physics.

Coverage: a cell at Manhattan distance d from the launch cell cannot be photographed
before slot d, and at most M new cells are photographed per slot (the launch cell is
captured at take-off). The largest number of cells capturable by slot t is found by
filling slots t, t-1, ..., 1 in turn with the farthest still-free cells they can reach
(an exchange argument shows this greedy order is optimal). This relaxes the collision
rule and the launch-cell departure queue, so it is a true lower bound.

Communication: a GU can upload at most ``bits_per_slot(0)`` per slot (a UAV right above
it, mean channel gain), so it needs ``k = ceil(D_n(0) / that)`` slots of service, the
first of them no earlier than slot 1. R >= rho_r needs all but a (1 - rho_r) share of the
data delivered. With the users' start positions known (one episode), service of user n
starts no earlier than the first slot a UAV can be over a cell within the QoS radius of
it. The fading can exceed its mean, so this part holds at the mean channel gain; it is
stated as such wherever it is printed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.mission import Mission
from sim_bridge.world import bits_per_slot, qos_radius_m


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


def service_slots(mission: Mission) -> int:
    """Slots of service a GU needs at the best possible rate (mean channel gain)."""
    return math.ceil(mission.users.initial_data_mbit * 1e6 / bits_per_slot(mission, 0.0) - 1e-9)


def earliest_service_slot(mission: Mission, gu_xy: np.ndarray) -> np.ndarray:
    """(N,) first slot at which some UAV can be over a cell within the QoS radius of each GU."""
    rows, cols, L = mission.area.rows, mission.area.cols, mission.area.cell_m
    rr, cc = np.divmod(np.arange(rows * cols), cols)
    centres = np.stack([(cc + 0.5) * L, (rr + 0.5) * L], axis=1)  # (HW, 2) x, y
    reach = _distances_from_start(mission)
    d = np.linalg.norm(gu_xy[:, None, :] - centres[None], axis=2)  # (N, HW)
    slot = np.where(d <= qos_radius_m(mission), np.maximum(reach, 1)[None], np.iinfo(np.int64).max)
    return slot.min(axis=1)


def communication_bound(mission: Mission, gu_xy: np.ndarray | None = None) -> int:
    """Fewest slots to reach R >= rho_r; with start positions, for that episode."""
    k = service_slots(mission)
    if gu_xy is None:
        return k
    per = bits_per_slot(mission, 0.0)
    d0 = mission.users.initial_data_mbit * 1e6
    start = earliest_service_slot(mission, gu_xy)
    need = mission.task.rho_r * d0 * len(start) - 1e-6
    t = int(start.min(initial=1))
    horizon = mission.slots_per_budget + k + 1
    while t <= horizon:
        delivered = np.minimum(d0, np.maximum(0, t - start + 1) * per).sum()
        if delivered >= need:
            return t
        t += 1
    return t


@dataclass(frozen=True)
class Bound:
    coverage_slots: int  # to C >= rho_c
    full_coverage_slots: int  # to C = 1
    service_slots: int  # per GU at the best rate
    communication_slots: int  # to R >= rho_r
    completion_slots: int  # max of the two thresholds: T >= this
    energy_slots: int  # slots the energy budget lasts


def mission_bound(mission: Mission) -> Bound:
    """The bound from the mission alone (best case for the users' positions)."""
    c = coverage_bound(mission, mission.task.rho_c)
    r = communication_bound(mission)
    return Bound(
        coverage_slots=c,
        full_coverage_slots=coverage_bound(mission, 1.0),
        service_slots=service_slots(mission),
        communication_slots=r,
        completion_slots=max(c, r),
        energy_slots=mission.slots_per_budget,
    )


def episode_bound(mission: Mission, gu_xy: np.ndarray) -> int:
    """The bound for one episode given the users' start positions (N, 2)."""
    return max(coverage_bound(mission, mission.task.rho_c), communication_bound(mission, gu_xy))
