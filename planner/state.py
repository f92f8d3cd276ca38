"""The service's picture of the mission, built only from what arrives over zenoh.

:class:`MissionState` turns validated telemetry, camera captures and GU reports into the
same :class:`~sim_bridge.world.model.FleetState` the training environment produces, so the
observation builder sees in service exactly what it saw in training. It also keeps what the
policy does not see but the operator needs: which vehicles and users are alive, energy, and
counters of every input it refused (unknown system id, a position outside the area, a GU
report older than the last one).

UAV index m (the policy's priority order) is the m-th system id of the fleet, sorted.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from sim_bridge.bus.contract import Capture, GuReport, Telemetry
from sim_bridge.world.geo import Grid
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import FleetState

#: How far outside the area a vehicle may report itself before the sample is refused (m).
AREA_MARGIN_M = 500.0
#: A photo reported only on zenoh (not by the vehicle on its own MAVLink link) counts where the
#: vehicle's telemetry track passed within this of where the photo says it was taken (m,
#: horizontally and vertically), in the last ``TRACK_S`` wall seconds.
CORROBORATE_M = 5.0
TRACK_S = 10.0
#: Small-scale fading margin of the delivery bound: a user's report may not claim more than one
#: sub-channel carries at this many times the mean channel power gain from the nearest UAV
#: (Rician |h~|^2 exceeds 30 with probability below 1e-12 for any K >= 0).
FADING_MARGIN = 30.0


@dataclass
class UavTrack:
    sysid: int
    index: int
    x: float = math.nan
    y: float = math.nan
    rel_alt: float = math.nan
    lat: float = math.nan
    lon: float = math.nan
    cell: tuple[int, int] | None = None
    armed: bool = False
    mode: str = "unknown"
    landed: str = "unknown"
    battery_pct: float = -1.0
    max_speed: float = 0.0  # highest horizontal ground speed reported, m/s (did the speed command take?)
    speed: float = 0.0  # horizontal ground speed, m/s, from the last telemetry
    h_acc: float = 0.0  # its GPS's stated horizontal accuracy, m (0: none stated)
    seen: float = 0.0  # monotonic time of the last telemetry
    alive: bool = False
    lost: bool = False  # its liveliness ended (the bridge stopped hearing it)
    link_lost: bool = False  # no telemetry for a while: planned around, reinstated when it returns
    link_lost_since: float = 0.0  # monotonic time its link was lost
    departed: bool = False
    #: Why the service no longer commands it ("" while it does): it left the mission's mode (a
    #: pilot or a failsafe switched it), or it refused to launch. Planned around, never fought.
    released: str = ""
    #: (monotonic time, x, y, height above home) of its recent telemetry: what a photo reported
    #: only on zenoh is checked against (``MissionState.corroborated``).
    track: deque = field(default_factory=lambda: deque(maxlen=256), repr=False)

    @property
    def reachable(self) -> bool:
        """Telemetry flows: the policy may plan with it. A silent vehicle may still be flying."""
        return self.alive and not self.lost and not self.link_lost

    @property
    def airborne(self) -> bool:
        return self.landed in ("in_air", "takeoff", "landing") or (math.isfinite(self.rel_alt) and self.rel_alt > 5.0)


class MissionState:
    def __init__(self, mission: Mission, sysids: list[int]) -> None:
        self.mission = mission
        self.grid = Grid.from_mission(mission)
        self.sysids = sorted(sysids)
        self.uavs = {s: UavTrack(s, i) for i, s in enumerate(self.sysids)}
        H, W, N = mission.area.rows, mission.area.cols, mission.users.count
        self.captured = np.zeros((H, W), bool)
        r0, c0 = mission.uav.initial_cell
        self.captured[r0, c0] = True  # as in the model: photographed at take-off
        self.launch = (r0, c0)
        self.gu_pos = np.zeros((N, 2))
        self.gu_data = np.full(N, mission.users.initial_data_mbit * 1e6)
        self.gu_assoc = np.full(N, -1, np.int64)
        self.gu_gain = np.zeros(N)
        self.gu_slot = np.full(N, -1, np.int64)
        self.gu_present = np.ones(N, bool)
        self.gu_reported = np.zeros(N, bool)
        self.sim_slot = -1
        self.refused: Counter[str] = Counter()
        self.captures_seen: set[tuple[int, int]] = set()
        self.commanded: dict[int, tuple[int, int]] = {}  # last target cell sent to each vehicle
        self.camera = mission.camera  # the one camera rule (sim_bridge.world.camera)
        self.home_amsl: dict[int, float] = {}  # each vehicle's home altitude (HOME_POSITION), for photo heights
        self.reinstated: list[int] = []  # vehicles whose telemetry came back, for the service to log
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ inputs
    def apply_telemetry(self, t: Telemetry) -> bool:
        u = self.uavs.get(t.sysid)
        if u is None:
            self.refused["unknown_sysid"] += 1
            return False
        x, y, _ = self.grid.frame.to_local(t.lat, t.lon, t.alt_m)
        a = self.mission.area
        if not (-AREA_MARGIN_M <= x <= a.width_m + AREA_MARGIN_M and -AREA_MARGIN_M <= y <= a.height_m + AREA_MARGIN_M):
            self.refused["out_of_area"] += 1
            return False
        with self._lock:
            if u.link_lost or u.lost:  # telemetry is back: the vehicle never left, its link did
                u.link_lost = u.lost = False
                self.reinstated.append(u.sysid)
            u.x, u.y, u.rel_alt, u.lat, u.lon = float(x), float(y), t.rel_alt_m, t.lat, t.lon
            u.track.append((time.monotonic(), u.x, u.y, t.rel_alt_m))
            u.cell = self.grid.cell_of_local(float(x), float(y))
            u.armed, u.mode, u.landed, u.battery_pct = t.armed, t.mode, t.landed, t.battery_pct
            u.speed = math.hypot(t.vx, t.vy)
            u.h_acc = t.h_acc_m or 0.0
            u.max_speed = max(u.max_speed, u.speed)
            u.seen = time.monotonic()
            u.alive = True
            if u.cell is not None and u.cell != self.launch and u.airborne:
                u.departed = True
        return True

    def corroborated(self, c: Capture) -> bool:
        """Whether the vehicle's own telemetry puts it where the photo says it was taken: some
        leg between two of its positions of the last ``TRACK_S`` s passes within
        ``CORROBORATE_M`` of the photo's point, at its height. (A leg, not a sample: at a high
        time warp a vehicle crosses a cell between two telemetry messages.)"""
        u = self.uavs.get(c.sysid)
        if u is None or not u.track:
            return False
        x, y, _ = self.grid.frame.to_local(c.lat, c.lon)
        home = self.home_amsl.get(c.sysid, self.mission.mission.origin.altitude_m)
        agl = c.rel_alt_m if c.rel_alt_m is not None else c.alt_m - home
        since = time.monotonic() - TRACK_S
        pts = [(px, py, pz) for t, px, py, pz in u.track if t >= since]
        if not pts:
            return False
        p = np.array([float(x), float(y)])
        for (ax, ay, az), (bx, by, bz) in zip(pts, pts[1:] + pts[-1:], strict=True):
            a, b = np.array([ax, ay]), np.array([bx, by])
            ab = b - a
            f = 0.0 if not ab.any() else float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
            z = az + f * (bz - az)
            if np.hypot(*(a + f * ab - p)) <= CORROBORATE_M and abs(z - agl) <= CORROBORATE_M:
                return True
        return False

    def delivery_bound_bits(self, n: int, slots: int) -> float:
        """The most data user ``n`` can have sent in ``slots`` slots by the mission's channel:
        one sub-channel at ``FADING_MARGIN`` times the mean gain from the nearest UAV the
        telemetry places (two cells' slack on the distance; anywhere: distance 0)."""
        from sim_bridge.world.model import large_scale_gain, rate_bps

        gx, gy = self.gu_pos[n] if self.gu_reported[n] else (math.nan, math.nan)
        ds = [math.hypot(u.x - gx, u.y - gy) for u in self.uavs.values() if math.isfinite(u.x)]
        d = min(ds) if ds and math.isfinite(gx) else 0.0
        d = max(0.0, d - 2.0 * self.mission.area.cell_m)
        gain = FADING_MARGIN * float(large_scale_gain(self.mission, d))
        return float(rate_bps(self.mission, gain)) * self.mission.slot.comm_s * max(slots, 1)

    def apply_capture(self, c: Capture) -> bool:
        """Mark the cells the photo covers by the camera rule (sim_bridge.world.camera: where it was
        taken and how high above the vehicle's home); a repeated (vehicle, image) is ignored, so
        none counts twice. A photo that covers no cell (too high, too low, off a centre) is
        counted as refused: ``capture_off_footprint``."""
        if c.sysid not in self.uavs:
            self.refused["unknown_sysid"] += 1
            return False
        if self.grid.cell_of_wgs84(c.lat, c.lon) is None:
            self.refused["capture_outside"] += 1
            return False
        x, y, _ = self.grid.frame.to_local(c.lat, c.lon)
        home = self.home_amsl.get(c.sysid, self.mission.mission.origin.altitude_m)
        agl = c.rel_alt_m if c.rel_alt_m is not None else c.alt_m - home
        cells = self.camera.cells(float(x), float(y), float(agl))
        with self._lock:
            key = (c.sysid, c.image_index)
            if key in self.captures_seen:
                return False
            self.captures_seen.add(key)
            if not cells:
                self.refused["capture_off_footprint"] += 1
                return False
            for cell in cells:
                self.captured[cell] = True
        return True

    def apply_gu(self, r: GuReport) -> bool:
        """One user's report, checked: older than its last, or more data delivered since its
        last report than the channel could carry (``delivery_bound_bits``): refused, counted."""
        n = r.gu
        if n >= len(self.gu_data):
            self.refused["unknown_gu"] += 1
            return False
        a = self.mission.area
        if r.x_m > a.width_m or r.y_m > a.height_m or r.data_bits > self.mission.users.initial_data_mbit * 1e6:
            self.refused["gu_out_of_range"] += 1
            return False
        with self._lock:
            if r.slot < self.gu_slot[n]:
                self.refused["stale_gu"] += 1
                return False
            delivered = self.gu_data[n] - r.data_bits
            if delivered > 0 and delivered > self.delivery_bound_bits(n, int(r.slot - self.gu_slot[n])):
                self.refused["gu_delivery_implausible"] += 1  # more than the channel can carry
                return False
            self.gu_slot[n] = r.slot
            self.gu_pos[n] = (r.x_m, r.y_m)
            self.gu_data[n] = min(self.gu_data[n], r.data_bits)  # queues only drain
            m = self.sysids.index(r.serving_sysid) if r.serving_sysid in self.uavs else -1
            self.gu_assoc[n] = m
            self.gu_gain[n] = r.gain
            self.gu_reported[n] = True
            self.gu_present[n] = True
            self.sim_slot = max(self.sim_slot, r.slot)
        return True

    def gu_gone(self, n: int) -> None:
        with self._lock:
            if 0 <= n < len(self.gu_present):
                self.gu_present[n] = False

    def vehicle_gone(self, sysid: int) -> None:
        with self._lock:
            if sysid in self.uavs:
                self.uavs[sysid].lost = True

    def vehicle_back(self, sysid: int) -> None:
        with self._lock:
            if sysid in self.uavs:
                self.uavs[sysid].lost = False

    def mark_stale(self, timeout_s: float) -> list[int]:
        """Vehicles with no telemetry for ``timeout_s`` become 'link lost' (not lost: a radio
        gap or a stalled bridge is not a vehicle gone); returns the newly link-lost."""
        now, out = time.monotonic(), []
        with self._lock:
            for u in self.uavs.values():
                if u.alive and not u.link_lost and now - u.seen > timeout_s:
                    u.link_lost, u.link_lost_since = True, now
                    out.append(u.sysid)
        return out

    # ------------------------------------------------------------------ outputs
    @property
    def coverage(self) -> float:
        return float(self.captured.mean())

    @property
    def comm_ratio(self) -> float:
        d0 = self.mission.users.initial_data_mbit * 1e6
        present = self.gu_present
        if not present.any():  # every user left: that is not every user served
            return self.comm_ratio_all
        return float(1.0 - self.gu_data[present].sum() / (d0 * present.sum()))

    @property
    def comm_ratio_all(self) -> float:
        """R over every user of the mission, those that left counted with the data they still held."""
        d0 = self.mission.users.initial_data_mbit * 1e6
        return float(1.0 - self.gu_data.sum() / (d0 * len(self.gu_data))) if len(self.gu_data) else 1.0

    def flying(self) -> np.ndarray:
        """(M,) the policy may command this UAV: its telemetry flows, airborne, over the grid."""
        return np.array([u.reachable and u.airborne and u.cell is not None and not u.released for u in self._ordered()])

    def release(self, sysid: int, why: str) -> None:
        """Stop commanding a vehicle (a pilot or a failsafe has it): plan from where it reports
        itself, not from where it was sent."""
        with self._lock:
            self.uavs[sysid].released = why
            self.commanded.pop(sysid, None)

    def _ordered(self) -> list[UavTrack]:
        return [self.uavs[s] for s in self.sysids]

    def expected_cell(self, u: UavTrack) -> tuple[int, int] | None:
        """Where the vehicle is at the slot boundary: its commanded cell while its telemetry is
        on the way there (within 1.5 cells of the target centre), else its reported cell.

        Telemetry is sampled at 10 Hz of wall time, so under a time warp the last sample can be
        most of a slot old; the model, like any slotted planner, plans from the cell each UAV
        was sent to, and telemetry tells when a vehicle did not get there.
        """
        target = self.commanded.get(u.sysid)
        if target is None or not math.isfinite(u.x):
            return u.cell
        L = self.mission.area.cell_m
        tx, ty = (target[1] + 0.5) * L, (target[0] + 0.5) * L
        return target if math.hypot(u.x - tx, u.y - ty) <= 1.5 * L else u.cell

    def fleet_state(self) -> tuple[FleetState, np.ndarray, np.ndarray]:
        """(FleetState with B = 1, can_fly (1, M), blocking (1, M)) for the decision stage.

        A lost vehicle keeps blocking the last cell it reported: it may still be flying there.
        Users that left are removed from the policy's view (no position, no data). Cells count as
        photographed only where a photo covered them (the slot waits for its photos).
        """
        with self._lock:
            uavs = self._ordered()
            M = len(uavs)
            cells = [self.expected_cell(u) for u in uavs]
            cell = np.array([c if c is not None else self.launch for c in cells], np.int64).reshape(1, M, 2)
            can_fly = self.flying()[None]
            departed = np.array(
                [u.departed or (c is not None and c != self.launch) for u, c in zip(uavs, cells, strict=True)]
            )[None]
            # A released vehicle blocks its cell while it is airborne (nobody knows where it goes next).
            blocking = (
                departed
                & np.array(
                    [c is not None and (not u.released or u.airborne) for u, c in zip(uavs, cells, strict=True)]
                )[None]
            )
            captured = self.captured.copy()  # only what photos covered: a missed photo is planned for
            energy = np.array(
                [self.mission.uav.energy_budget_j * (u.battery_pct / 100 if u.battery_pct >= 0 else 1.0) for u in uavs]
            )[None]
            present = self.gu_present
            assoc = np.where(present, self.gu_assoc, -1)
            fs = FleetState(
                cell=cell,
                departed=departed,
                energy_j=energy,
                captured=captured[None],
                gu_pos=self.gu_pos[None].copy(),
                gu_data=np.where(present, self.gu_data, 0.0)[None],
                assoc=assoc[None],
                gain=np.where(present, self.gu_gain, 0.0)[None],
                data0_total=self.mission.users.initial_data_mbit * 1e6 * self.mission.users.count,
                t=np.array([max(self.sim_slot, 0)]),
                present=present[None].copy(),
            )
        return fs, can_fly, blocking
