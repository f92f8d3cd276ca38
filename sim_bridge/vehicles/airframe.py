"""The airframe of a software multicopter: point-mass flight, energy, camera, battery failsafe.

This is the part of a vehicle that physics decides, whatever autopilot flies it (PX4 SITL
separates its simulator from the flight stack the same way). :class:`Airframe` knows where the
vehicle is, how fast it may move, how much energy it has spent (the paper's model: constant
propulsion power while airborne) and which grid cells its downward camera has photographed. It
knows nothing of MAVLink, modes or parameters: an autopilot personality
(:class:`sim_bridge.vehicles.vehicle.MavlinkVehicle`, under :class:`sim_bridge.vehicles.px4.Px4Uav` or
:class:`sim_bridge.vehicles.ardupilot.ArduCopterUav`) subclasses it, decides where to fly
(:meth:`Airframe._step`), and supplies the few numbers and reactions physics needs from it
(climb / descent rates, what to do with a photo and with an empty battery).

All quantities are in the mission's local frame (x east, y north, z up from the origin's
altitude, metres) and in *simulated* seconds.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from sim_bridge.world.geo import Grid, LocalFrame
from sim_bridge.world.mission import Mission

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Capture:
    """One photograph: which cell, where and when (simulated seconds since start)."""

    index: int
    sysid: int
    row: int
    col: int
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    sim_time_s: float
    wall_time: float  # time.time() at capture
    #: The cells the photo covers by the camera rule (sim_bridge.world.camera): from where and how high
    #: it was taken; empty when it covers none (too high, too low, too far off a centre).
    cells: tuple[tuple[int, int], ...] = ()

    @property
    def covers(self) -> bool:
        """Whether the photo counts for any cell."""
        return bool(self.cells)


class Airframe:
    """Point-mass quadrotor over a mission's grid (see the module docstring).

    Args:
        mission: speeds, altitude, energy model and grid.
        sysid: the vehicle's number (named in captures and log lines).
        home_cell: (row, col) where it stands at start.
        capture_radius_m: horizontal distance to a cell centre that counts as "reached".
        capture_alt_tol_m: how close to ``mission.uav.altitude_m`` the camera must be.
        auto_capture: photograph every cell centre passed (the old behaviour); False = only
            when the autopilot triggers the camera (:meth:`_capture_here`), as real ones do.
        ground_alt_m: elevation of the ground under this vehicle above the mission origin (flat
            terrain): it stands, lands and photographs relative to it.
        home_offset_m: (east, north) of its launch spot from the home cell's centre: real aircraft
            of one fleet stand apart on the ground, not all on one point.
    """

    def __init__(
        self,
        mission: Mission,
        sysid: int,
        home_cell: tuple[int, int],
        *,
        capture_radius_m: float = 1.0,
        capture_alt_tol_m: float = 0.25,
        auto_capture: bool = True,
        ground_alt_m: float = 0.0,
        home_offset_m: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        self.mission = mission
        self.sysid = sysid
        self.grid = Grid.from_mission(mission)
        self.frame: LocalFrame = self.grid.frame
        self.capture_radius_m = capture_radius_m
        self.capture_alt_tol_m = capture_alt_tol_m
        self.auto_capture = auto_capture
        self.on_capture: Callable[[Capture], None] | None = None  # called for every photo (coverage truth)
        r, c = home_cell
        if not self.grid.contains(r, c):
            raise ValueError(f"home_cell {(r, c)} is outside the {self.grid.rows}x{self.grid.cols} grid")
        hx, hy = self.grid.cell_center_local(r, c)
        hx, hy = hx + home_offset_m[0], hy + home_offset_m[1]
        if self.grid.cell_of_local(hx, hy) != (r, c):
            raise ValueError(f"home_offset_m {home_offset_m} leaves the home cell {(r, c)}")
        self.sim_time = 0.0
        if not math.isfinite(ground_alt_m):
            raise ValueError(f"ground_alt_m must be finite, got {ground_alt_m}")
        self.ground_z = float(ground_alt_m)
        self.x, self.y, self.z = hx, hy, self.ground_z
        self.vx = self.vy = self.vz = 0.0
        self.heading_rad = 0.0  # 0 = north, clockwise
        self.on_ground = True
        self.energy_used_j = 0.0
        self.cruise_speed = mission.uav.speed_mps
        self._battery_failsafe = False
        self.camera = mission.camera  # the one camera rule
        self.captures: list[Capture] = []
        self.captured_cells: set[tuple[int, int]] = set()
        self._in_disc: tuple[int, int] | None = None
        self.trigger_distance_m = 0.0  # distance triggering (DO_SET_CAM_TRIGG_DIST); 0 = off
        self._last_shot_xy: tuple[float, float] | None = None  # where the trigger last fired

    # ------------------------------------------------------------------ what the autopilot supplies
    def _step(self, dt: float) -> float:
        """Fly the autopilot's current behaviour for up to ``dt``; returns the simulated time used."""
        raise NotImplementedError

    def _climb_rate(self) -> float:
        return 3.0

    def _descent_rate(self) -> float:
        return 1.5

    def _photo_taken(self, cap: Capture) -> None:
        """A photo exists: the autopilot reports it (CAMERA_IMAGE_CAPTURED on MAVLink)."""

    def _on_battery_empty(self) -> None:
        """The battery failsafe fired in the air (once per flight): the autopilot lands."""

    @property
    def agl(self) -> float:
        """Height above the ground below (what the camera footprint depends on), m."""
        return self.z - self.ground_z

    @property
    def battery_fraction(self) -> float:
        """Energy left over the budget, in [0, 1] (the paper's model: power x airborne time)."""
        budget = self.mission.uav.energy_budget_j
        return max(0.0, budget - self.energy_used_j) / budget

    def _advance(self, dt: float) -> None:
        """Move simulated time on by ``dt``, possibly through several behaviours (waypoint, wait, ...)."""
        power = self.mission.uav.propulsion_power_w
        remaining = dt
        for _ in range(256):  # a bound against zero-duration loops (e.g. DO_JUMP between DO items)
            if remaining <= 1e-12:
                break
            airborne = not self.on_ground
            used = self._step(remaining)
            if airborne or not self.on_ground:
                self.energy_used_j += power * used
                self._flew_since_arm = True
            self.sim_time += used
            remaining -= used
            self._check_battery()
        else:
            if not self.on_ground:
                self.energy_used_j += power * remaining
            self.sim_time += remaining

    def _check_battery(self) -> None:
        if self.battery_fraction <= 0 and not self.on_ground and not self._battery_failsafe:
            self._battery_failsafe = True
            self._on_battery_empty()

    def _hover(self, dt: float) -> float:
        self.vx = self.vy = self.vz = 0.0
        return dt

    def _fly_to(self, tx: float, ty: float, tz: float, dt: float, down_rate: float | None = None) -> tuple[bool, float]:
        """Straight-line flight: horizontal at cruise speed, vertical at the climb / descent rate,
        both at once; returns (arrived, time used). Arrival is exact, so waypoints are hit dead on."""
        dx, dy, dz = tx - self.x, ty - self.y, tz - self.z
        dh = math.hypot(dx, dy)
        speed = max(self.cruise_speed, 1e-3)
        rate = self._climb_rate() if dz > 0 else (down_rate or self._descent_rate())
        need = max(dh / speed, abs(dz) / rate)
        if need <= dt:
            self._move_to(tx, ty, tz, need)
            return True, need
        fh = min(1.0, speed * dt / dh) if dh > 0 else 0.0
        fv = min(1.0, rate * dt / abs(dz)) if dz != 0 else 0.0
        self._move_to(self.x + dx * fh, self.y + dy * fh, self.z + dz * fv, dt)
        return False, dt

    def _move_to(self, nx: float, ny: float, nz: float, used: float) -> None:
        x0, y0 = self.x, self.y
        if used > 0:
            self.vx, self.vy, self.vz = (nx - x0) / used, (ny - y0) / used, (nz - self.z) / used
        if math.hypot(nx - x0, ny - y0) > 1e-6:
            self.heading_rad = math.atan2(nx - x0, ny - y0)
        self.x, self.y, self.z = nx, ny, nz
        if self.auto_capture:
            self._check_captures(x0, y0, nx, ny)
        if self.trigger_distance_m > 0:
            self._check_distance_trigger(x0, y0, nx, ny)

    # ================================================================== camera
    def _camera_ready(self) -> bool:
        return not self.on_ground and abs(self.agl - self.mission.uav.altitude_m) <= self.capture_alt_tol_m

    def _check_captures(self, x0: float, y0: float, x1: float, y1: float) -> None:
        """Photograph every cell whose centre the segment passes within ``capture_radius_m`` of.

        Edge-triggered: hovering over a centre takes one photo; leaving and coming back takes another.
        Checking the segment, not its end point, keeps this exact however large the time warp.
        """
        if not self._camera_ready():
            self._in_disc = None
            return
        r, cell = self.capture_radius_m, self.grid.cell_m
        sx, sy = x1 - x0, y1 - y0
        seg2 = sx * sx + sy * sy
        hits: list[tuple[float, int, int]] = []
        c_lo, c_hi = math.floor((min(x0, x1) - r) / cell - 0.5), math.floor((max(x0, x1) + r) / cell - 0.5) + 1
        r_lo, r_hi = math.floor((min(y0, y1) - r) / cell - 0.5), math.floor((max(y0, y1) + r) / cell - 0.5) + 1
        for row in range(max(r_lo, 0), min(r_hi, self.grid.rows - 1) + 1):
            for col in range(max(c_lo, 0), min(c_hi, self.grid.cols - 1) + 1):
                cx, cy = (col + 0.5) * cell, (row + 0.5) * cell
                t = 0.0 if seg2 == 0 else max(0.0, min(1.0, ((cx - x0) * sx + (cy - y0) * sy) / seg2))
                if math.hypot(x0 + t * sx - cx, y0 + t * sy - cy) <= r:
                    hits.append((t, row, col))
        for t, row, col in sorted(hits):
            if (row, col) != self._in_disc:
                self._capture(row, col, at=(x0 + t * sx, y0 + t * sy))
        end = self.grid.cell_of_local(x1, y1)
        if end is not None:
            cx, cy = self.grid.cell_center_local(*end)
            end = end if math.hypot(x1 - cx, y1 - cy) <= r else None
        self._in_disc = end

    def _check_distance_trigger(self, x0: float, y0: float, x1: float, y1: float) -> None:
        """Distance triggering as PX4's camera_trigger does it: a photo each time the vehicle is
        ``trigger_distance_m`` (horizontally) from where the last one was taken. Solved on the
        segment, so the photo is taken at the exact point whatever the time warp; with the grid's
        cell size and moves between neighbouring centres, every photo is over a centre."""
        if self.on_ground:
            return
        d = self.trigger_distance_m - 1e-6  # a leg of exactly one cell triggers at its end
        sx, sy = x1 - x0, y1 - y0
        a = sx * sx + sy * sy
        t0 = 0.0
        for _ in range(64):  # bounded: at most a few photos per tick
            if self._last_shot_xy is None:
                self._last_shot_xy = (x0, y0)
            lx, ly = self._last_shot_xy
            px, py = x0 + t0 * sx - lx, y0 + t0 * sy - ly
            c = px * px + py * py - d * d
            if c >= 0:
                t = t0
            elif a == 0:
                return
            else:
                b = 2 * (sx * px + sy * py)
                t = t0 + (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
                if t > 1.0:
                    return
            self._capture_at(x0 + t * sx, y0 + t * sy)
            t0 = t

    def _capture_here(self) -> None:
        """A commanded photo (IMAGE_START_CAPTURE, a trigger), taken where the vehicle is now."""
        self._capture_at(self.x, self.y)

    def _capture_at(self, x: float, y: float) -> None:
        """A photo at (x, y) at the present height: the camera rule says which cells it covers.
        Off the grid or on the ground nothing is taken at all."""
        self._last_shot_xy = (x, y)
        cell = self.grid.cell_of_local(x, y)
        if cell is None or self.on_ground:
            return
        self._capture(*cell, at=(x, y), cells=self.camera.cells(x, y, self.agl))

    def _capture(
        self,
        row: int,
        col: int,
        at: tuple[float, float] | None = None,
        cells: tuple[tuple[int, int], ...] | None = None,
    ) -> None:
        x, y = (self.x, self.y) if at is None else at
        if cells is None:
            cells = self.camera.cells(x, y, self.agl)
        lat, lon, alt = self.frame.to_wgs84(x, y, self.z)
        cap = Capture(len(self.captures), self.sysid, row, col, lat, lon, alt, self.sim_time, time.time(), cells)
        self.captures.append(cap)
        self.captured_cells.update(cells)
        self._photo_taken(cap)
        if self.on_capture is not None:
            try:
                self.on_capture(cap)
            except Exception:
                log.exception("uav %d: on_capture callback failed", self.sysid)

    def _battery_electrics(self) -> tuple[float, float]:
        """(volts, amps) of a 4S pack: linear 16.8 V full -> 14.0 V empty; current = power / voltage."""
        volts = 14.0 + 2.8 * self.battery_fraction
        amps = self.mission.uav.propulsion_power_w / volts if not self.on_ground else 0.2
        return volts, amps

    def _battery_percent(self) -> int:
        return max(0, min(100, math.ceil(100.0 * self.battery_fraction - 1e-9)))  # 0 only when empty
