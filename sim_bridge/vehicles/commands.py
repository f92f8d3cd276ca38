"""A vehicle's commands: COMMAND_LONG / COMMAND_INT and their ACKs, arming, take-off, reposition,
home, message intervals, the camera, mode changes and guided position targets (the generic part;
a personality overrides where its autopilot differs).
"""

from __future__ import annotations

import abc
import logging
import math
import time

from sim_bridge.vehicles.common import (
    _POSITION_HOLD_MODES,
    _POSITIONAL_COMMANDS,
    CAMERA_COMPID,
    COMPID,
    FORCE_MAGIC,
    INT32_MAX,
    FlightMode,
    _as_int,
    m2,
)
from sim_bridge.vehicles.link import Sender
from sim_bridge.vehicles.mission_protocol import GLOBAL_FRAMES, RELATIVE_FRAMES

log = logging.getLogger("sim_bridge.vehicles.vehicle")  # one logger for the whole vehicle


class Commands(abc.ABC):
    """Commands of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` (module docstring)."""

    def _on_command_long(self, msg, sender: Sender) -> None:
        if msg.target_component == CAMERA_COMPID and self.strict.photos_on_command:
            self._camera_command(msg, sender)
            return
        if msg.target_component not in (0, COMPID):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        result = self._command_safely(
            msg.command, params, msg.param5, msg.param6, msg.param7, m2.MAV_FRAME_GLOBAL, sender
        )
        self._ack(msg.command, result, sender)
        self._flush_after_ack()

    def _on_command_int(self, msg, sender: Sender) -> None:
        if msg.target_component not in (0, COMPID):
            return
        frame = msg.frame
        # x / y are degE7 only in global frames; elsewhere a position is not something we can use.
        ignore = frame not in GLOBAL_FRAMES or (msg.x == INT32_MAX and msg.y == INT32_MAX)
        lat, lon = (math.nan, math.nan) if ignore else (msg.x * 1e-7, msg.y * 1e-7)
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        if frame not in GLOBAL_FRAMES and msg.command in _POSITIONAL_COMMANDS:
            result = m2.MAV_RESULT_DENIED
        else:
            result = self._command_safely(msg.command, params, lat, lon, msg.z, frame, sender)
        self._ack(msg.command, result, sender)
        self._flush_after_ack()

    def _camera_command(self, msg, sender: Sender) -> None:
        """The camera component (MAVLink camera protocol): single photos on IMAGE_START_CAPTURE."""
        single = msg.command == m2.MAV_CMD_IMAGE_START_CAPTURE and _as_int(msg.param3, 0) == 1
        result = m2.MAV_RESULT_ACCEPTED if single else m2.MAV_RESULT_UNSUPPORTED  # no interval / burst capture
        ack = self._enc.command_ack_encode(msg.command, result, 0, 0, sender.sysid, sender.compid)
        self._send_to(ack, sender.address, compid=CAMERA_COMPID)
        if single:  # the ACK first, then the photo and its CAMERA_IMAGE_CAPTURED, as a camera answers
            self._shutter_compid = CAMERA_COMPID
            try:
                self._capture_here()
            finally:
                self._shutter_compid = COMPID

    def _cmd_trigger_distance(self, distance_m: float, once: float) -> int:
        """DO_SET_CAM_TRIGG_DIST: a photo every ``distance_m`` from the last one (0: off); ``once``
        = 1 also takes one now. The distance counts from here, as PX4 does on enabling."""
        if not (math.isfinite(distance_m) and distance_m >= 0):
            return m2.MAV_RESULT_DENIED
        self.trigger_distance_m = float(distance_m)
        self._last_shot_xy = (self.x, self.y)
        if once == 1:
            self._capture_here()
        return m2.MAV_RESULT_ACCEPTED

    def _command_safely(self, cmd: int, *args) -> int:
        """Every command gets an ACK, even one that trips a bug: MAV_RESULT_FAILED, and it is counted."""
        try:
            return self._command(cmd, *args)
        except Exception:
            self.handler_errors += 1
            self._after_ack.clear()
            log.exception("uav %d: command %d failed", self.sysid, cmd)
            return m2.MAV_RESULT_FAILED

    def _flush_after_ack(self) -> None:
        todo, self._after_ack = self._after_ack, []
        for fn in todo:
            fn()

    def _ack(self, command: int, result: int, sender: Sender) -> None:
        self._send_to(self._enc.command_ack_encode(command, result, 0, 0, sender.sysid, sender.compid), sender.address)

    @abc.abstractmethod
    def _on_set_mode(self, msg, sender: Sender) -> None:
        """The deprecated SET_MODE message (MAVProxy's ``mode``): its custom_mode in the personality's numbers."""

    @abc.abstractmethod
    def _on_set_position_target_global_int(self, msg, sender: Sender) -> None:
        """A position setpoint: what it means is the personality's (PX4 offboard, ArduCopter guided)."""

    def _position_target(self, msg) -> tuple[float, float, float] | None:
        """A SET_POSITION_TARGET_GLOBAL_INT's position in the local frame (None: none usable;
        velocity / acceleration setpoints are not modelled)."""
        if msg.type_mask & 0b111:
            return None
        z = self._alt_to_local(msg.alt, msg.coordinate_frame)
        if z is None or not (-90 <= msg.lat_int * 1e-7 <= 90 and -180 <= msg.lon_int * 1e-7 <= 180):
            return None
        x, y, _ = self.frame.to_local(msg.lat_int * 1e-7, msg.lon_int * 1e-7)
        return x, y, max(self.ground_z, z)

    # ================================================================== commands
    def _alt_to_local(self, alt: float, frame: int) -> float | None:
        """An altitude of a command / setpoint in ``frame`` -> local z (None if it is not usable)."""
        if not math.isfinite(alt):
            return None
        if frame in RELATIVE_FRAMES:
            return self.home[2] + alt
        if frame in (m2.MAV_FRAME_GLOBAL, m2.MAV_FRAME_GLOBAL_INT):
            return alt - self.frame.alt0_m
        return None

    def _command(
        self, cmd: int, p: list[float], lat: float, lon: float, alt: float, frame: int, sender: Sender | None
    ) -> int:
        """The commands every personality executes alike; a personality handles NAV_TAKEOFF and
        MISSION_START (and whatever else it means differently) and passes the rest on here."""
        c = m2
        if cmd == c.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._cmd_arm(p[0], p[1])
        if cmd == c.MAV_CMD_NAV_LAND:
            return self._set_mode(FlightMode.LAND)
        if cmd == c.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_mode(FlightMode.RTL)
        if cmd == c.MAV_CMD_DO_SET_MODE:
            if not _as_int(p[0], 0) & c.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return c.MAV_RESULT_DENIED  # only custom modes mean anything to the personalities
            return self._do_set_mode(_as_int(p[1]), _as_int(p[2], 0))
        if cmd == c.MAV_CMD_DO_REPOSITION:
            return self._cmd_reposition(p, lat, lon, alt, frame)
        if cmd == c.MAV_CMD_DO_CHANGE_SPEED:
            if not (p[1] > 0):
                return c.MAV_RESULT_DENIED if math.isfinite(p[1]) and p[1] != -1 else c.MAV_RESULT_ACCEPTED
            self.cruise_speed = self._speed_limited(p[1])
            return c.MAV_RESULT_ACCEPTED
        if cmd == c.MAV_CMD_DO_SET_MISSION_CURRENT:
            ok = self._set_current(_as_int(p[0]))
            self._send_to(self._msg_mission_current(), None)
            return c.MAV_RESULT_ACCEPTED if ok else c.MAV_RESULT_DENIED
        if cmd == c.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_message_interval(p[0], p[1])
        if cmd == c.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._cmd_get_message_interval(p[0], sender)
        if cmd == c.MAV_CMD_REQUEST_MESSAGE:
            return self._cmd_request_message(p[0], alt, sender)
        if cmd == c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._cmd_request_message(c.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, sender)
        if cmd == c.MAV_CMD_GET_HOME_POSITION:
            return self._cmd_request_message(c.MAVLINK_MSG_ID_HOME_POSITION, 0, sender)
        if cmd == c.MAV_CMD_DO_SET_HOME:
            return self._cmd_set_home(p[0], lat, lon, alt, frame)
        if cmd == c.MAV_CMD_IMAGE_START_CAPTURE:
            self._capture_here()
            return c.MAV_RESULT_ACCEPTED
        if cmd == c.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
            return self._cmd_trigger_distance(p[0], p[2])
        return c.MAV_RESULT_UNSUPPORTED

    def _cmd_arm(self, p1: float, p2: float) -> int:
        if p1 == 1:
            if self.armed:
                return m2.MAV_RESULT_ACCEPTED
            if self.battery_fraction <= 0:
                self._status(m2.MAV_SEVERITY_CRITICAL, "arming denied: battery empty")
                return m2.MAV_RESULT_DENIED
            self.armed = True
            self._armed_wall = time.monotonic()
            self._flew_since_arm = False
            self._landed_at = None
            self._status(m2.MAV_SEVERITY_INFO, "Armed")
            self._send_heartbeat_now()
            return m2.MAV_RESULT_ACCEPTED
        if p1 == 0:
            if not self.armed:
                return m2.MAV_RESULT_ACCEPTED
            if not self.on_ground:
                if _as_int(p2) != FORCE_MAGIC:
                    self._status(m2.MAV_SEVERITY_WARNING, "disarming denied: not landed")
                    return m2.MAV_RESULT_DENIED
                self._status(m2.MAV_SEVERITY_CRITICAL, "killed in the air")
                self.z, self.on_ground = self.ground_z, True
                self._taking_off = self._landing = False
            self._disarm("Disarmed")
            return m2.MAV_RESULT_ACCEPTED
        return m2.MAV_RESULT_DENIED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.vx = self.vy = self.vz = 0.0
        self._status(m2.MAV_SEVERITY_INFO, why)
        self._send_heartbeat_now()

    def _cmd_takeoff(self, z: float | None, while_disarmed: bool = False) -> int:
        """Take-off mode to ``z`` (None: the take-off altitude); disarmed, it is refused unless
        ``while_disarmed`` (then it waits in Takeoff mode and goes once armed: ``_step_ground``)."""
        if not self.armed and not while_disarmed:
            self._status(m2.MAV_SEVERITY_WARNING, "takeoff denied: disarmed")
            return m2.MAV_RESULT_DENIED
        self._takeoff_z = (
            max(self.z, self.home[2] + self._p("takeoff_alt")) if z is None else max(self.ground_z + 0.5, z)
        )
        return self._set_mode(FlightMode.TAKEOFF, keep_takeoff_alt=True)

    def _cmd_reposition(self, p: list[float], lat: float, lon: float, alt: float, frame: int) -> int:
        if self.on_ground:
            self._status(m2.MAV_SEVERITY_WARNING, "reposition denied: not in the air")
            return m2.MAV_RESULT_TEMPORARILY_REJECTED
        change_mode = _as_int(p[1], 0) & m2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if not change_mode and self.mode != FlightMode.HOLD:
            return m2.MAV_RESULT_ACCEPTED  # PX4: without the flag a reposition only applies in Hold
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                return m2.MAV_RESULT_DENIED
            x, y, _ = self.frame.to_local(lat, lon)
        else:
            x, y = self.x, self.y
        z = self._alt_to_local(alt, frame)
        z = self.z if z is None else max(self.ground_z + 0.5, z)
        if math.isfinite(p[0]) and p[0] > 0:
            self.cruise_speed = self._speed_limited(p[0])
        elif self.strict.autopilot_speed:  # PX4: a reposition without a speed flies the default cruise
            self.cruise_speed = self._speed_limited(self._p("xy_cruise"))
        if self.mode != FlightMode.HOLD:
            self._set_mode(FlightMode.HOLD)
        self._hold_target = (x, y, z)
        return m2.MAV_RESULT_ACCEPTED

    def _cmd_set_home(self, p1: float, lat: float, lon: float, alt: float, frame: int) -> int:
        if p1 == 1:
            self.home = (self.x, self.y, self.ground_z if self.on_ground else self.home[2])
        else:
            if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
                return m2.MAV_RESULT_DENIED
            x, y, _ = self.frame.to_local(lat, lon)
            z = self._alt_to_local(alt, frame)
            self.home = (x, y, self.ground_z if z is None else z)
        self._send_to(self._msg_home_position(), None)
        return m2.MAV_RESULT_ACCEPTED

    def _cmd_message_interval(self, msgid: float, interval_us: float) -> int:
        mid = _as_int(msgid)
        if mid not in self._default_intervals or mid == m2.MAVLINK_MSG_ID_HEARTBEAT:
            return m2.MAV_RESULT_DENIED  # the 1 Hz heartbeat is fixed: without it every client drops the vehicle
        if interval_us == -1:
            interval = None
        elif interval_us == 0 or not math.isfinite(interval_us):
            interval = self._default_intervals[mid]
        elif interval_us > 0:
            interval = max(interval_us * 1e-6, self.tick_s)  # at most one per tick of the loop
        else:
            return m2.MAV_RESULT_DENIED
        self._streams[mid] = (interval, time.monotonic())
        return m2.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, msgid: float, sender: Sender | None) -> int:
        mid = _as_int(msgid)
        if mid not in self._streams:
            return m2.MAV_RESULT_DENIED
        interval = self._streams[mid][0]
        us = -1 if interval is None else int(interval * 1e6)
        msg = self._enc.message_interval_encode(mid, us)
        self._after_ack.append(lambda: self._send_to(msg, None if sender is None else sender.address))
        return m2.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, msgid: float, response_target: float, sender: Sender | None) -> int:
        mid = _as_int(msgid)
        builder = self._builders.get(mid)
        if builder is None:
            return m2.MAV_RESULT_DENIED  # a message this vehicle does not produce
        to = None if sender is None or response_target == 2 else sender.address
        self._after_ack.append(lambda: self._send_to(builder(), to))  # the ACK first, then the message
        return m2.MAV_RESULT_ACCEPTED

    # ================================================================== modes
    @abc.abstractmethod
    def _do_set_mode(self, custom_mode: int, custom_sub_mode: int) -> int:
        """DO_SET_MODE's param2 / param3 in the personality's mode numbers -> MAV_RESULT."""

    def _set_mode(self, mode: FlightMode, keep_takeoff_alt: bool = False) -> int:
        if mode == FlightMode.MISSION and not self.mission_server.items:
            self._status(m2.MAV_SEVERITY_WARNING, "mission mode denied: no mission")
            return m2.MAV_RESULT_DENIED
        if mode == FlightMode.OFFBOARD and time.monotonic() - self._offboard_sp_wall > self._p("offboard_loss"):
            self._status(m2.MAV_SEVERITY_WARNING, "offboard denied: no setpoint stream")
            return m2.MAV_RESULT_DENIED
        previous = self.mode
        self.mode = mode
        self._taking_off = self._taking_off and mode in (FlightMode.TAKEOFF, FlightMode.MISSION)
        self._landing = self._landing and mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.MISSION)
        if mode in _POSITION_HOLD_MODES:
            self._hold_target = None  # stop here
        elif mode == FlightMode.TAKEOFF and not keep_takeoff_alt:
            self._takeoff_z = max(self.z, self.home[2] + self._p("takeoff_alt"))
        elif mode == FlightMode.RTL:
            self._rtl_phase = "climb"
        elif mode == FlightMode.MISSION and previous != FlightMode.MISSION:
            self._mission_started = True
            self._item_phase = "travel"  # resume the current item from where we are
        if mode != previous:
            self._send_heartbeat_now()
        return m2.MAV_RESULT_ACCEPTED
