"""The failsafes of the software vehicle: the data-link-loss failsafe (a ground station's
heartbeats watched, and the personality's action, hold, return or land, when they stop, with its
words and its delay) and the geofence (the MAV_MISSION_TYPE_FENCE plan enforced: a vehicle that
leaves an inclusion polygon or circle, or enters an exclusion, takes the personality's action).
"""

from __future__ import annotations

import abc
import logging
import math
import time

from sim_bridge.vehicles.common import (
    FlightMode,
    m2,
)
from sim_bridge.vehicles.link import Sender

log = logging.getLogger("sim_bridge.vehicles.vehicle")  # one logger for the whole vehicle


class DataLinkFailsafe(abc.ABC):
    """GCS-loss failsafe of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` (module docstring)."""

    # ================================================================== data-link-loss failsafe
    @abc.abstractmethod
    def _is_gcs_heartbeat(self, msg, sender: Sender) -> bool:
        """Does this HEARTBEAT keep the data link alive (the personality's rule)?"""

    @abc.abstractmethod
    def _dll_settings(self) -> tuple[bool, FlightMode | None, float, float]:
        """(check the link at all, the action or None, timeout, delay; wall seconds), from the
        personality's parameters."""

    def _dll_engage(self, action: FlightMode) -> None:
        self._set_mode(action)

    def _on_heartbeat(self, msg, sender: Sender) -> None:
        if not self._is_gcs_heartbeat(msg, sender):
            return
        self._gcs_seen = time.monotonic()
        if self.data_link_lost:
            self.data_link_lost = False
            self._status(m2.MAV_SEVERITY_INFO, self._DLL_BACK_TEXT)
            # PX4 clears a Hold failsafe with its cause: the vehicle goes back to the mode it was
            # in, unless someone changed the mode meanwhile. A Return or Land stays, even one still
            # in its delay, until a mode change or disarm (ArduCopter's failsafes all stay).
            if self._dll_engaged == FlightMode.HOLD and self._DLL_RESTORES:
                if self.mode == FlightMode.HOLD and self._dll_prior not in (None, FlightMode.HOLD):
                    self._set_mode(self._dll_prior)
                self._dll_engaged = self._dll_prior = self._dll_due = None

    def _check_data_link(self, now: float) -> None:
        """The failsafe itself, on the wall clock (a link timer, not warped)."""
        if self._dll_due is not None and now >= self._dll_due:
            self._dll_due = None
            if self.mode == FlightMode.HOLD and not self.on_ground:  # not taken over during the delay
                self._dll_fire(self._dll_engaged)
        check, action, timeout, delay = self._dll_settings()
        if not check or self._gcs_seen is None or self.data_link_lost or now - self._gcs_seen <= timeout:
            return
        self.data_link_lost = True
        self._status(m2.MAV_SEVERITY_WARNING, self._DLL_LOST_TEXT)
        # Only an armed vehicle in the air acts; a landing goes on (PX4 ignores the loss in Land).
        if action is None or not self.armed or self.on_ground or self.mode in (FlightMode.LAND, action):
            return
        self._dll_prior, self._dll_engaged = self.mode, action
        self.dll_events += 1
        if delay > 0 and self._DLL_DELAY_TEXT is not None:
            # PX4 first holds COM_FAIL_ACT_T for the pilot to notice (a mode switch then takes
            # over); a vehicle already in Hold (a guided go-to is AUTO.LOITER) just flies on.
            self._status(m2.MAV_SEVERITY_CRITICAL, self._DLL_DELAY_TEXT.format(delay=delay))
            if self.mode != FlightMode.HOLD:
                self._set_mode(FlightMode.HOLD)
            self._dll_due = now + delay
        else:
            self._dll_fire(action)

    def _dll_fire(self, action: FlightMode | None) -> None:
        if action is None:
            return
        if self._DLL_ACTION_TEXT is not None:
            self._status(m2.MAV_SEVERITY_CRITICAL, self._DLL_ACTION_TEXT)
        if self.mode != action:
            self._dll_engage(action)


def inside_polygon(x: float, y: float, poly: list[tuple[float, float]]) -> bool:
    """Ray casting: whether (x, y) lies inside the polygon (vertices in order, either way round)."""
    inside = False
    for (x0, y0), (x1, y1) in zip(poly, poly[1:] + poly[:1], strict=True):
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


class Geofence(abc.ABC):
    """The geofence of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle`: the fence plan its
    mission server stores (polygons and circles, inclusion and exclusion, in the local frame),
    checked on the wall timers while the vehicle is armed and in the air. A breach is said once
    (STATUSTEXT, the personality's words) and acted on once (the personality's action: hold,
    return or land), until the vehicle is back inside."""

    _FENCE_TEXT = "Geofence violated"

    def _on_fence(self, items) -> None:
        """A fence plan arrived (or was cleared): its shapes in the local frame."""
        inc, exc, circles = [], [], []
        k = 0
        while k < len(items):
            it = items[k]
            x, y, _ = self.frame.to_local(it.lat_deg, it.lon_deg)
            if it.command in (m2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, m2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
                circles.append((it.command == m2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, float(x), float(y), it.param1))
                k += 1
                continue
            n = max(int(it.param1), 1)
            poly = []
            for v in items[k : k + n]:
                vx, vy, _ = self.frame.to_local(v.lat_deg, v.lon_deg)
                poly.append((float(vx), float(vy)))
            (inc if it.command == m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION else exc).append(poly)
            k += n
        self.fence_shapes = (inc, exc, circles)
        self.fence_breached = False

    def outside_fence(self, x: float, y: float) -> bool:
        """Whether a point breaks the fence plan: outside an inclusion, or inside an exclusion."""
        inc, exc, circles = self.fence_shapes
        if any(not inside_polygon(x, y, p) for p in inc) or any(inside_polygon(x, y, p) for p in exc):
            return True
        return any((math.hypot(x - cx, y - cy) <= r) != inclusion for inclusion, cx, cy, r in circles)

    @abc.abstractmethod
    def _fence_check(self) -> tuple[bool, FlightMode | None]:
        """(the vehicle is breaching the fences its personality enforces, the action or None)."""

    def _check_fence(self) -> None:
        if not self.armed or self.on_ground:
            self.fence_breached = False
            return
        breach, action = self._fence_check()
        if not breach:
            self.fence_breached = False
            return
        if self.fence_breached:
            return
        self.fence_breached = True
        self.fence_breaches += 1
        self._status(m2.MAV_SEVERITY_CRITICAL, self._FENCE_TEXT)
        if action is not None and self.mode not in (FlightMode.LAND, FlightMode.RTL):
            self._fence_engage(action)  # a return or a landing already under way goes on

    def _fence_engage(self, action: FlightMode) -> None:
        """The breach action; a Hold stops where the vehicle is (not at a target beyond the fence)."""
        if self.mode != action:
            self._set_mode(action)
        if action == FlightMode.HOLD:
            self._hold_target = (self.x, self.y, self.z)
