"""Flying an uploaded mission (PX4's Mission mode, ArduCopter's AUTO): the mission server's wiring,
the current item, and each item flown in turn.
"""

from __future__ import annotations

import abc
import logging
import math
import time

from sim_bridge.vehicles.common import (
    _FLY_TO_COMMANDS,
    COMPID,
    FlightMode,
    _as_int,
    m2,
)
from sim_bridge.vehicles.link import Sender
from sim_bridge.vehicles.mission_protocol import MissionItem, MissionServer, mission_id

log = logging.getLogger("sim_bridge.vehicles.vehicle")  # one logger for the whole vehicle


class MissionFlight(abc.ABC):
    """Mission execution of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` (module docstring)."""

    def set_mission(self, items: list[MissionItem]) -> None:
        """Install a mission directly (validated like an upload); for tests and local demos."""
        for k, it in enumerate(items):
            if it.seq != k:
                raise ValueError(f"mission item {k} has seq {it.seq}")
            if (res := it.validate()) != m2.MAV_MISSION_ACCEPTED:
                raise ValueError(f"mission item {it.seq} rejected with MAV_MISSION_RESULT {res}")
        with self._lock:
            self.mission_server.items = tuple(items)
            self._on_mission_changed(self.mission_server.items)

    @property
    def mission_items(self) -> tuple[MissionItem, ...]:
        return self.mission_server.items

    @property
    def mission_id(self) -> int:
        """Changes whenever the stored plan does (0: none); lets a client detect another uploader."""
        return mission_id(self.mission_server.items)

    @property
    @abc.abstractmethod
    def mission_state(self) -> int:
        """MISSION_CURRENT's mission_state (MISSION_STATE_*), as the personality reports it."""

    def _on_mission_set_current(self, msg, sender: Sender) -> None:
        if msg.target_component not in (0, COMPID):
            return
        if not self._set_current(msg.seq):
            self._status(m2.MAV_SEVERITY_WARNING, f"mission item {msg.seq} does not exist")
        self._send_to(self._msg_mission_current(), None)  # the answer, accepted or not

    # ================================================================== mission execution
    @abc.abstractmethod
    def _make_mission_server(self, max_items: int, final_ack_repeats: int) -> MissionServer:
        """The personality's mission protocol, wired to this vehicle (called once, from ``__init__``)."""

    def _on_mission_changed(self, items: tuple[MissionItem, ...]) -> None:
        self._mission_checked_at = time.monotonic() + self.strict.mission_check_s
        self.current_seq = 0
        self._mission_started = False
        self._mission_complete = False
        self._item_phase = "travel"
        self._mission_takeoff_z = None
        self._jumps = {}
        self.reached = []
        if self.mode == FlightMode.MISSION:
            if items:
                self._mission_started = True  # PX4 flies a new plan at once when in mission mode
            else:
                self._set_mode(FlightMode.HOLD)
        self._send_to(self._msg_mission_current(), None)

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.mission_server.items):
            return False
        self.current_seq = seq
        self._item_phase = "travel"
        self._mission_complete = False
        return True

    def _on_mission_finished(self) -> None:  # noqa: B027 (a hook whose default does nothing)
        """After the last item: the personality's mode (ArduCopter stays in AUTO, loitering)."""

    def _on_disarmed_by_landing(self) -> None:  # noqa: B027 (a hook whose default does nothing)
        """At the auto-disarm of a landing: the personality's mode (ArduCopter keeps its own)."""

    def _item_reached(self, seq: int) -> None:
        self.reached.append(seq)
        self._send_to(self._enc.mission_item_reached_encode(seq), None)

    def _next_item(self) -> None:
        items = self.mission_server.items
        self._item_phase = "travel"
        if self.current_seq + 1 >= len(items):
            self._mission_complete = True
            self._hold_target = (self.x, self.y, self.z)
            self._status(m2.MAV_SEVERITY_INFO, "Mission finished, loitering")
            self._on_mission_finished()
        else:
            self.current_seq += 1
        self._send_to(self._msg_mission_current(), None)

    def _item_target(self, item: MissionItem) -> tuple[float, float, float]:
        if item.has_position:
            x, y, _ = self.frame.to_local(item.lat_deg, item.lon_deg)
        else:
            x, y = self.x, self.y
        z = self._alt_to_local(item.z, item.frame)
        return x, y, self.z if z is None else max(self.ground_z, z)

    def _step_mission(self, dt: float) -> float:
        items = self.mission_server.items
        if self._mission_complete or not items:
            return self._hover(dt)
        if self._mission_takeoff_z is not None:  # the implicit takeoff of a mission started on the ground
            arrived, used = self._fly_to(self.x, self.y, self._mission_takeoff_z, dt)
            if arrived:
                self._mission_takeoff_z = None
                self._taking_off = False
            return used
        item = items[self.current_seq]
        cmd = item.command
        if self._item_phase == "wait":
            used = min(dt, self._item_wait_s)
            self._hover(used)
            self._item_wait_s -= used
            if self._item_wait_s <= 1e-9:
                self._finish_item()
            return used
        if self._item_phase == "loiter":
            return self._hover(dt)
        if self._item_phase == "land":
            used = self._descend(dt)
            if self.on_ground:
                self._finish_item()
            return used
        # "travel": the item starts
        if cmd in _FLY_TO_COMMANDS:
            tx, ty, tz = self._item_target(item)
            if cmd == m2.MAV_CMD_NAV_TAKEOFF:
                tx, ty = self.x, self.y  # PX4 climbs vertically first
                self._taking_off = True
            arrived, used = self._fly_to(tx, ty, tz, dt)
            if arrived:
                self._taking_off = False
                if cmd == m2.MAV_CMD_NAV_LOITER_UNLIM:
                    self._item_phase = "loiter"
                else:
                    hold = item.param1 if cmd != m2.MAV_CMD_NAV_TAKEOFF and math.isfinite(item.param1) else 0.0
                    if hold > 0:
                        self._item_phase, self._item_wait_s = "wait", hold
                    else:
                        self._finish_item()
            return used
        if cmd == m2.MAV_CMD_NAV_LAND:
            tx, ty, _ = self._item_target(item)
            arrived, used = self._fly_to(tx, ty, self.z, dt)
            if arrived:
                self._item_phase = "land"
            return used
        if cmd == m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._item_reached(self.current_seq)
            self._set_mode(FlightMode.RTL)
            return 0.0
        if cmd == m2.MAV_CMD_DO_JUMP:
            target, repeat = _as_int(item.param1), _as_int(item.param2, 0)
            left = self._jumps.setdefault(self.current_seq, repeat)
            if left != 0 and 0 <= target < len(items):
                if left > 0:
                    self._jumps[self.current_seq] = left - 1
                self.current_seq = target
                self._item_phase = "travel"
                self._send_to(self._msg_mission_current(), None)
            else:
                self._finish_item()
            return 0.0
        if cmd == m2.MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0:
            self.cruise_speed = self._speed_limited(item.param2)
        elif cmd == m2.MAV_CMD_IMAGE_START_CAPTURE:
            self._capture_here()
        elif cmd == m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
            self._cmd_trigger_distance(item.param1, item.param3)
        self._finish_item()  # other DO_* items (gimbal, trigger distance, video) need no flying
        return 0.0

    def _finish_item(self) -> None:
        self._item_reached(self.current_seq)
        self._next_item()
