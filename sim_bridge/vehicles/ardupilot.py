"""The ArduCopter personality over the same airframe: what an ArduPilot multicopter does differently.

:class:`ArduCopterUav` is a :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` that identifies itself as
ArduPilot (HEARTBEAT autopilot 3), uses ArduCopter's custom mode numbers (GUIDED 4, LOITER 5,
AUTO 3, RTL 6, LAND 9, ...), ArduCopter's parameter names and units (WPNAV_SPEED and RTL_ALT in
centimetres, plain floats on the wire), and its guided semantics: NAV_TAKEOFF only in GUIDED, with
the altitude of a COMMAND_LONG above home; SET_POSITION_TARGET_GLOBAL_INT is a guided go-to
(no setpoint stream needed). Everything physical (flight, energy, camera) is the airframe's, and
everything the personalities share is the base class's: ArduCopter's parameters are translated
onto its tuning (:meth:`~sim_bridge.vehicles.vehicle.MavlinkVehicle._tuning`), so both personalities fly
alike. It is a sibling of :mod:`sim_bridge.vehicles.px4`, and imports nothing of it.

Missions are ArduPilot's (:class:`~sim_bridge.vehicles.mission_protocol.ArduPilotMissionServer` for the
protocol): slot 0 is home and is never flown, AUTO starts at item 1 and is refused without a
mission, or on the ground armed when the first navigation item is not a take-off ("Auto: Missing
Takeoff Cmd"); arming in AUTO is refused (AUTO_OPTIONS 0); MISSION_CURRENT counts the items
without home, reports 0 until the mission starts and mission_mode 1 only in AUTO;
MISSION_ITEM_REACHED goes out for every completed item except those AP_Mission finishes by itself
(DO_JUMP, DO_SET_CAM_TRIGG_DIST, DO_DIGICAM_CONTROL).
"""

from __future__ import annotations

import math
import struct

from sim_bridge.vehicles.common import COMPID, FlightMode, Param
from sim_bridge.vehicles.link import Sender, mavlink2
from sim_bridge.vehicles.mission_protocol import (
    AP_SILENT_COMMANDS,
    ArduPilotMissionServer,
    MissionItem,
    MissionServer,
    ardupilot_stored,
    ardupilot_validate,
)
from sim_bridge.vehicles.vehicle import MavlinkVehicle

m2 = mavlink2

#: ArduCopter custom modes (ArduCopter/mode.h) and the behaviour of ours that flies each.
COPTER_MODES: dict[int, FlightMode] = {
    0: FlightMode.POSCTL,  # STABILIZE: with no pilot input, it holds
    2: FlightMode.ALTCTL,  # ALT_HOLD
    3: FlightMode.MISSION,  # AUTO
    4: FlightMode.HOLD,  # GUIDED: holds, flies go-to targets
    5: FlightMode.HOLD,  # LOITER
    6: FlightMode.RTL,
    9: FlightMode.LAND,
    17: FlightMode.HOLD,  # BRAKE
}
GUIDED, LOITER, AUTO, RTL, LAND = 4, 5, 3, 6, 9
_INT8, _INT16, _INT32 = m2.MAV_PARAM_TYPE_INT8, m2.MAV_PARAM_TYPE_INT16, m2.MAV_PARAM_TYPE_INT32
#: The storage types ArduCopter 4.6 reports in PARAM_VALUE (read from its SITL; the value itself
#: always travels as a plain float): the integers among the parameters modelled here.
_PARAM_TYPES = {"LAND_SPEED": _INT16, "RTL_ALT": _INT32, "DISARM_DELAY": _INT8}
#: MAV_CMD ids up to this one are navigation commands for AP_Mission (MAV_CMD_NAV_LAST).
_NAV_LAST = 95
#: ArduCopter's default waypoint / guided speed (WPNAV_SPEED 1000 cm/s): below the mission's 20.
COPTER_WPNAV_SPEED_MPS = 10.0
_BEHAVIOUR_MODE = {FlightMode.MISSION: AUTO, FlightMode.RTL: RTL, FlightMode.LAND: LAND, FlightMode.TAKEOFF: GUIDED}

#: The base class's shared tuning keys -> (ArduCopter parameter, scale to the key's SI unit).
_PARAM_MAP: dict[str, tuple[str, float]] = {
    "takeoff_alt": ("PILOT_TKOFF_ALT", 0.01),
    "xy_cruise": ("WPNAV_SPEED", 0.01),
    "xy_vel_max": ("SIM_XY_VEL_MAX", 1.0),
    "z_vel_up": ("WPNAV_SPEED_UP", 0.01),
    "z_vel_dn": ("WPNAV_SPEED_DN", 0.01),
    "land_speed": ("LAND_SPEED", 0.01),
    "rtl_alt": ("RTL_ALT", 0.01),
    "disarm_land": ("DISARM_DELAY", 1.0),
    "disarm_preflight": ("SIM_DISARM_PRFLT", 1.0),
    "offboard_loss": ("SIM_GUID_TIMEOUT", 1.0),
}
#: The port layout and AUTOPILOT_VERSION these vehicles have always had here, PX4 SITL's (instance
#: i listens on 14580 + i and sends to 14540 + i; GCS link to 14550, onboard link to 14030 + i) and
#: PX4's v1.15.0 as flight_sw_version, so one fleet mixes both personalities on one layout.
AP_VEHICLE_PORT, AP_CLIENT_PORT, AP_GCS_CLIENT_PORT, AP_ONBOARD_CLIENT_PORT = 14580, 14540, 14550, 14030
AP_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255


class ArduCopterUav(MavlinkVehicle):
    """A software quadrotor that a MAVLink client takes for ArduCopter (see the module docstring and,
    for the arguments, :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle`)."""

    VEHICLE_PORT = AP_VEHICLE_PORT
    CLIENT_PORT = AP_CLIENT_PORT
    GCS_CLIENT_PORT = AP_GCS_CLIENT_PORT
    ONBOARD_CLIENT_PORT = AP_ONBOARD_CLIENT_PORT
    _SW_VERSION = AP_SW_VERSION
    _SYSID_PARAM = "SYSID_THISMAV"
    _TUNING_PARAMS = _PARAM_MAP

    def __init__(self, *args, **kwargs) -> None:
        self.copter_mode = LOITER
        self._nav_index_set = False  # MISSION_SET_CURRENT before the start loads AP_Mission's nav command
        super().__init__(*args, **kwargs)

    def _make_mission_server(self, max_items: int, final_ack_repeats: int) -> MissionServer:
        """ArduPilot's mission protocol: home in slot 0, guided go-tos as current = 2 items."""
        return ArduPilotMissionServer(
            self.sysid,
            self._send_to,
            self._on_mission_changed,
            self._current_nav_index,
            self._home_item,
            guided=self._guided_item,
            running=lambda: self.mode == FlightMode.MISSION and self._mission_started and not self._mission_complete,
            status=lambda text: self._status(m2.MAV_SEVERITY_INFO, text),
            max_items=max_items,
            final_ack_repeats=final_ack_repeats,
        )

    # -- the camera
    def _photo_taken(self, cap) -> None:
        """ArduPilot's camera library reports each photo it triggers as CAMERA_FEEDBACK (its own
        dialect's message: image index, where and how high, in metres), not as the camera
        protocol's CAMERA_IMAGE_CAPTURED, which only a MAVLink camera component sends."""
        if self._shutter_compid != COMPID:
            return super()._photo_taken(cap)
        from pymavlink.dialects.v20 import ardupilotmega

        msg = ardupilotmega.MAVLink_camera_feedback_message(
            int(cap.wall_time * 1e6), 0, 0, cap.index, round(cap.lat_deg * 1e7), round(cap.lon_deg * 1e7),
            float(cap.alt_m), float(self.z - self.home[2]), 0.0, 0.0, 0.0, 0.0, 0, cap.index + 1,
        )  # fmt: skip
        self._send_to(msg, None, compid=COMPID)

    # -- identity and modes
    def _identity(self) -> tuple[int, int]:
        return m2.MAV_AUTOPILOT_ARDUPILOTMEGA, self.copter_mode

    def _set_mode(self, mode: FlightMode, keep_takeoff_alt: bool = False) -> int:
        if mode == FlightMode.MISSION and self.mode != mode and (why := self._auto_refused()) is not None:
            self._status(m2.MAV_SEVERITY_WARNING, why)
            return m2.MAV_RESULT_FAILED
        result = super()._set_mode(mode, keep_takeoff_alt)
        if result == m2.MAV_RESULT_ACCEPTED:
            if mode in _BEHAVIOUR_MODE:
                self.copter_mode = _BEHAVIOUR_MODE[mode]
            elif COPTER_MODES.get(self.copter_mode) != mode:  # e.g. take-off complete: stays GUIDED
                self.copter_mode = next(k for k, v in COPTER_MODES.items() if v == mode)
        return result

    def _set_copter_mode(self, number: int) -> int:
        mode = COPTER_MODES.get(number)
        if mode is None:
            self._status(m2.MAV_SEVERITY_WARNING, f"mode {number} not available")
            return m2.MAV_RESULT_DENIED
        if mode == FlightMode.MISSION and (why := self._auto_refused()) is not None:
            self._status(m2.MAV_SEVERITY_WARNING, why)
            return m2.MAV_RESULT_FAILED
        result = super()._set_mode(mode)
        if result == m2.MAV_RESULT_ACCEPTED:
            self.copter_mode = number
        return result

    def _do_set_mode(self, custom_mode: int, custom_sub_mode: int) -> int:  # param2 is the mode number
        return self._set_copter_mode(custom_mode)

    def _on_set_mode(self, msg, sender: Sender) -> None:
        result = self._set_copter_mode(msg.custom_mode)
        self._ack(m2.MAV_CMD_DO_SET_MODE, result, sender)

    # -- missions: slot 0 is home
    def _auto_refused(self) -> str | None:
        """Why ArduCopter's ModeAuto::init would refuse AUTO now (None: it accepts)."""
        items = self.mission_server.items
        if len(items) <= 1:
            return "Mode change to AUTO failed: no mission"
        if self.armed and self.on_ground:
            first_nav = next((it for it in items[1:] if it.command <= _NAV_LAST), None)
            if first_nav is None or first_nav.command != m2.MAV_CMD_NAV_TAKEOFF:
                return "Auto: Missing Takeoff Cmd"
        return None

    def _home_item(self) -> MissionItem:
        """Slot 0 as ArduPilot reports it: the home position, AMSL, as a plain waypoint."""
        lat, lon, alt = self.frame.to_wgs84(*self.home)
        z = struct.unpack("<f", struct.pack("<f", round(alt * 100) / 100))[0]  # whole cm, sent as a float
        return MissionItem(
            0, m2.MAV_FRAME_GLOBAL, m2.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
            round(lat * 1e7), round(lon * 1e7), z,
        )  # fmt: skip

    def _current_nav_index(self) -> int:
        """AP_Mission's current command index: none (-1 here, 0 on the wire) until the mission starts
        or a ground station sets the current item."""
        return self.current_seq if self._mission_started or self._nav_index_set else -1

    def _guided_item(self, item: MissionItem) -> bool:
        """A MISSION_ITEM_INT with current = 2: "fly here" in GUIDED (MAVProxy's ``guided``)."""
        if self.copter_mode != GUIDED or self.on_ground or not item.has_position:
            return False
        z = self._alt_to_local(item.z, item.frame)
        if z is None:
            return False
        x, y, _ = self.frame.to_local(item.lat_deg, item.lon_deg)
        if self.mode != FlightMode.HOLD:
            self._set_mode(FlightMode.HOLD)  # a go-to during a guided take-off ends the take-off, as in ModeGuided
        self._hold_target = (x, y, max(self.ground_z + 0.5, z))
        return True

    def set_mission(self, items: list[MissionItem]) -> None:
        """Install a mission directly, as an upload would store it: item 0 is home (kept, never
        flown), each item checked and cut down to what ArduPilot keeps."""
        for k, it in enumerate(items):
            if it.seq != k:
                raise ValueError(f"mission item {k} has seq {it.seq}")
            if (res := ardupilot_validate(it, len(items))) != m2.MAV_MISSION_ACCEPTED:
                raise ValueError(f"mission item {it.seq} rejected with MAV_MISSION_RESULT {res}")
        with self._lock:
            self.mission_server.items = tuple(ardupilot_stored(it) for it in items)
            self._on_mission_changed(self.mission_server.items)

    @property
    def mission_items(self) -> tuple[MissionItem, ...]:
        """The plan as a download returns it: home in slot 0, then the stored items."""
        with self._lock:
            return self.mission_server.download_items()

    @property
    def mission_state(self) -> int:
        """ArduPilot's MISSION_STATE: no mission until something beyond home is stored; never PAUSED."""
        if len(self.mission_server.items) <= 1:
            return m2.MISSION_STATE_NO_MISSION
        if self._mission_complete:
            return m2.MISSION_STATE_COMPLETE
        if self.mode == FlightMode.MISSION and self._mission_started:
            return m2.MISSION_STATE_ACTIVE
        return m2.MISSION_STATE_NOT_STARTED

    def _on_mission_changed(self, items: tuple[MissionItem, ...]) -> None:
        self._nav_index_set = False
        super()._on_mission_changed(items)
        self.current_seq = 1 if len(items) > 1 else 0  # AP_MISSION_FIRST_REAL_COMMAND
        if len(items) == 1 and self.mode == FlightMode.MISSION:  # home only: nothing to fly
            self._mission_complete = True
            self._hold_target = (self.x, self.y, self.z)

    def _set_current(self, seq: int) -> bool:
        """AP_Mission::set_current_cmd: 0 restarts the mission at item 1; home alone is no mission."""
        if len(self.mission_server.items) <= 1:
            return False
        ok = super()._set_current(1 if seq == 0 else seq)
        self._nav_index_set = self._nav_index_set or ok
        return ok

    def _item_reached(self, seq: int) -> None:
        items = self.mission_server.items
        if 0 <= seq < len(items) and items[seq].command in AP_SILENT_COMMANDS:
            return  # AP_Mission completes these itself, without telling the ground station
        super()._item_reached(seq)

    def _msg_mission_current(self):
        n = len(self.mission_server.items)
        seq = max(self._current_nav_index(), 0)
        return self._enc.mission_current_encode(
            min(seq, 65535), max(n - 1, 0), self.mission_state, 1 if self.mode == FlightMode.MISSION else 0
        )

    def _cmd_arm(self, p1: float, p2: float) -> int:
        if p1 == 1 and not self.armed and self.copter_mode == AUTO:
            self._status(m2.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")  # AUTO_OPTIONS bit 0 unset
            return m2.MAV_RESULT_FAILED
        return super()._cmd_arm(p1, p2)

    # -- command semantics
    def _command(self, cmd: int, p, lat: float, lon: float, alt: float, frame: int, sender) -> int:
        if cmd == m2.MAV_CMD_MISSION_START:
            # ArduCopter: switch to AUTO and start or resume (param 1 / 2 are ignored); a completed
            # mission starts over from item 1.
            if self._mission_complete:
                self._set_current(1)
            return self._set_copter_mode(AUTO)
        if cmd == m2.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:  # Mode::do_user_takeoff refuses a disarmed vehicle: FAILED, as its SITL
                self._status(m2.MAV_SEVERITY_WARNING, "takeoff denied: disarmed")
                return m2.MAV_RESULT_FAILED
            if self.copter_mode != GUIDED:
                self._status(m2.MAV_SEVERITY_WARNING, "takeoff denied: not in GUIDED")
                return m2.MAV_RESULT_FAILED
            if frame == m2.MAV_FRAME_GLOBAL:  # a COMMAND_LONG: ArduCopter reads the altitude above home
                frame = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT
            result = self._cmd_takeoff(self._alt_to_local(alt, frame))
            self.copter_mode = GUIDED
            return result
        if cmd == m2.MAV_CMD_DO_CHANGE_SPEED and self.copter_mode not in (GUIDED, AUTO):
            return m2.MAV_RESULT_FAILED  # only GUIDED and AUTO take a speed (Mode::set_speed_xy), as its SITL
        if cmd == m2.MAV_CMD_DO_DIGICAM_CONTROL:  # AP_Camera: param 5 (here ``lat``) = 1, one photo now
            if round(lat) == 1:
                self._capture_here()
            return m2.MAV_RESULT_ACCEPTED
        return super()._command(cmd, p, lat, lon, alt, frame, sender)

    def _on_set_position_target_global_int(self, msg, sender: Sender) -> None:
        """In GUIDED, a position target is a go-to, held until the next one (no stream needed)."""
        if self.copter_mode == GUIDED and (target := self._position_target(msg)) is not None:
            self._hold_target = target

    # -- parameters: ArduCopter's names and units on the wire, the base's internals underneath
    def _param_table(self) -> list[Param]:
        f32 = m2.MAV_PARAM_TYPE_REAL32
        base = {p.name: p for p in self._tuning()}
        out = [Param("SYSID_THISMAV", _INT16, self.sysid, 1, 250, "MAVLink system id (read-only here)"),
               Param("FRAME_CLASS", _INT8, 1, 0, 20, "1 = quad")]  # fmt: skip
        for key, (name, scale) in _PARAM_MAP.items():
            p = base[key]
            default = p.default
            if key == "xy_cruise" and self.strict.autopilot_speed:
                default = COPTER_WPNAV_SPEED_MPS
            elif key == "xy_vel_max":
                default = p.high  # no separate speed limit to raise, unlike PX4's MPC_XY_VEL_MAX
            ptype = _PARAM_TYPES.get(name, f32)
            out.append(Param(name, ptype, default / scale, p.low / scale, p.high / scale, p.doc))
        out.append(Param("SIM_SPEEDUP", f32, self.speedup, 0.01, 10000, "time warp of flight and energy"))
        # GCS failsafe (ArduCopter/events.cpp failsafe_gcs_check): off by default; 1-4 and 6 return
        # (no SmartRTL or DO_LAND_START here), 5 lands, 7 brakes. Only SYSID_MYGCS's heartbeats count.
        out += [Param("FS_GCS_ENABLE", _INT8, 0, 0, 7, "GCS failsafe: 0 off, 1 RTL, 5 Land, 7 Brake"),
                Param("FS_GCS_TIMEOUT", f32, 5, 2, 120, "GCS failsafe timeout, s"),
                Param("SYSID_MYGCS", _INT16, 255, 1, 255, "system id of the GCS whose heartbeat counts")]  # fmt: skip
        # The fence (AC_Fence): off until FENCE_ENABLE; FENCE_TYPE bits 1 max altitude, 2 circle
        # around home, 4 the uploaded polygons (8, a minimum altitude, is not simulated).
        out += [Param("FENCE_ENABLE", _INT8, 0, 0, 1, "fence on"),
                Param("FENCE_TYPE", _INT8, 7, 0, 15, "fences enforced: 1 max altitude, 2 circle, 4 polygon"),
                Param("FENCE_ACTION", _INT8, 1, 0, 5, "breach: 0 report, 1 RTL or land, 2 land, 3/5 RTL, 4 brake"),
                Param("FENCE_ALT_MAX", f32, 100, 10, 1000, "maximum height above home, m"),
                Param("FENCE_RADIUS", f32, 300, 30, 10000, "circle around home, m")]  # fmt: skip
        return out

    _FENCE_TEXT = "Fence Breached"

    def _fence_check(self) -> tuple[bool, FlightMode | None]:
        p = self._param_values
        if not int(p["FENCE_ENABLE"]):
            return False, None
        kind, hx, hy, hz = int(p["FENCE_TYPE"]), *self.home
        breach = bool(kind & 1) and self.z - hz > p["FENCE_ALT_MAX"]
        breach |= bool(kind & 2) and math.hypot(self.x - hx, self.y - hy) > p["FENCE_RADIUS"]
        breach |= bool(kind & 4) and self.outside_fence(self.x, self.y)
        action = {0: None, 2: FlightMode.LAND, 4: FlightMode.HOLD}.get(int(p["FENCE_ACTION"]), FlightMode.RTL)
        return breach, action

    def _fence_engage(self, action: FlightMode) -> None:
        if action == FlightMode.HOLD:  # FENCE_ACTION 4: BRAKE, where it is
            self._set_copter_mode(17)
            self._hold_target = (self.x, self.y, self.z)
        else:
            self._set_mode(action)

    #: ArduPilot stores a PARAM_SET's float in the parameter's own type, whatever type it names.
    _PARAM_SET_TYPE_CHECKED = False
    _DLL_LOST_TEXT, _DLL_BACK_TEXT, _DLL_RESTORES = "GCS Failsafe", "GCS Failsafe Cleared", False
    _DLL_DELAY_TEXT = _DLL_ACTION_TEXT = None  # no delay: the mode changes at once

    def _is_gcs_heartbeat(self, msg, sender) -> bool:
        return sender.sysid == int(self._param_values["SYSID_MYGCS"])

    def _dll_settings(self) -> tuple[bool, FlightMode | None, float, float]:
        enable = int(self._param_values["FS_GCS_ENABLE"])
        action = {0: None, 5: FlightMode.LAND, 7: FlightMode.HOLD}.get(enable, FlightMode.RTL)
        return enable != 0, action, self._param_values["FS_GCS_TIMEOUT"], 0.0

    def _dll_engage(self, action: FlightMode) -> None:
        _ = self._set_copter_mode(17) if action == FlightMode.HOLD else self._set_mode(action)  # 17: BRAKE

    def _apply_param(self, name: str, value: float) -> None:
        if name == "WPNAV_SPEED":
            self.cruise_speed = self._speed_limited(value * 0.01)
        elif name == "SIM_SPEEDUP":
            self.speedup = value

    @staticmethod
    def _encode_param(value: float, ptype: int) -> float:
        """ArduPilot sends every parameter as a plain float (no bytewise integers)."""
        return float(struct.unpack("<f", struct.pack("<f", value))[0]) if math.isfinite(value) else value

    @staticmethod
    def _decode_param(raw: float, ptype: int) -> float:
        return float(raw)
