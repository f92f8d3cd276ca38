"""The PX4 personality over the shared MAVLink vehicle: a software quadrotor a client takes for PX4.

:class:`Px4Uav` is a :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` that identifies itself as PX4
(HEARTBEAT autopilot 12, v1.15.0), reports PX4's custom modes (main mode << 16 | sub mode << 24,
the values of :class:`~sim_bridge.vehicles.vehicle.FlightMode`), publishes PX4's parameters (MPC_XY_CRUISE,
MPC_XY_VEL_MAX, NAV_DLL_ACT, COM_DL_LOSS_T, ...; integers bytewise in the float field) and keeps
PX4's command semantics where they are its own: NAV_TAKEOFF in any mode (a COMMAND_LONG's
altitude AMSL), MISSION_START from a given item, SET_POSITION_TARGET_GLOBAL_INT as an OFFBOARD
setpoint stream, the data-link-loss failsafe of commander's dataLinkCheck (Hold, then the action
after COM_FAIL_ACT_T), PX4's mission protocol (:class:`~sim_bridge.vehicles.mission_protocol.MissionServer`)
and MISSION_CURRENT. It listens on PX4 SITL's ports, close enough to PX4 SITL for MAVSDK,
QGroundControl, MAVProxy and plain pymavlink. Everything physical is the airframe's and
everything the personalities share is the base class's.
"""

from __future__ import annotations

import struct
import time

from sim_bridge.vehicles.common import COMPID, FlightMode, Param, _as_int
from sim_bridge.vehicles.link import Sender, mavlink2
from sim_bridge.vehicles.mission_protocol import MissionServer
from sim_bridge.vehicles.vehicle import MavlinkVehicle

__all__ = ["PX4_XY_CRUISE_MPS", "PX4_XY_VEL_MAX_MPS", "Px4Uav"]

m2 = mavlink2

#: PX4 SITL's offboard/API link: instance i listens here + i ...
PX4_SITL_VEHICLE_PORT = 14580
#: ... and sends to 127.0.0.1 here + i (where MAVSDK listens by default).
PX4_SITL_CLIENT_PORT = 14540
#: PX4 SITL's GCS link: instance i listens here + i and streams to 127.0.0.1:14550 (QGroundControl).
PX4_SITL_GCS_PORT = 18570
PX4_SITL_GCS_CLIENT_PORT = 14550
#: PX4 SITL's onboard (companion computer) link: listens here + i, sends to 14030 + i.
PX4_SITL_ONBOARD_PORT = 14280
PX4_SITL_ONBOARD_CLIENT_PORT = 14030
#: Away from PX4's own ports, a fleet's GCS links listen this far above its API ports (PX4's
#: +3990 would leave the band around the base that a user gives a simulator), and its clients
#: (MAVSDK's end) are this far above (PX4's -40 would meet the API ports of a fleet of over 40,
#: and PX4's GCS end at -30 of one over 10; +700 keeps a fleet of 200 inside the band).
MOVED_GCS_OFFSET, MOVED_CLIENT_OFFSET = 500, 700


def port_layout(base_port: int) -> dict[str, int]:
    """Every port of a software fleet whose API links listen from ``base_port``: PX4 SITL's own
    layout at PX4's base (14580: clients at 14540 + i, GCS links 18570 + i streaming to 14550,
    onboard links 14280 + i sending to 14030 + i); at any other base B the same offsets from it
    (GCS to B - 30, onboard links B - 300 + i sending to B - 550 + i), except the GCS links at
    B + 500 + i and the clients at B + 700 + i. Every port lies in [B - 550, B + 900) for a
    fleet of up to 200 (no group meets another; a demo's zenoh is at B + 900), so simulators on
    bases 2,000 apart never meet."""
    b, stock = base_port, base_port == PX4_SITL_VEHICLE_PORT
    gcs = PX4_SITL_GCS_PORT if stock else b + MOVED_GCS_OFFSET
    return {
        "base_client_port": PX4_SITL_CLIENT_PORT if stock else b + MOVED_CLIENT_OFFSET,
        "base_gcs_port": gcs,
        "gcs_client_port": b + PX4_SITL_GCS_CLIENT_PORT - PX4_SITL_VEHICLE_PORT,
        "base_onboard_port": b + PX4_SITL_ONBOARD_PORT - PX4_SITL_VEHICLE_PORT,
        "base_onboard_client_port": b + PX4_SITL_ONBOARD_CLIENT_PORT - PX4_SITL_VEHICLE_PORT,
    }


PX4_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 release

#: PX4's defaults (multicopter position control).
PX4_XY_CRUISE_MPS = 5.0
PX4_XY_VEL_MAX_MPS = 12.0

#: The shared tuning keys (MavlinkVehicle._tuning) under PX4's names, in their own (SI) units.
_PX4_TUNING: dict[str, tuple[str, float]] = {
    "takeoff_alt": ("MIS_TAKEOFF_ALT", 1.0),
    "xy_cruise": ("MPC_XY_CRUISE", 1.0),
    "xy_vel_max": ("MPC_XY_VEL_MAX", 1.0),
    "z_vel_up": ("MPC_Z_VEL_MAX_UP", 1.0),
    "z_vel_dn": ("MPC_Z_VEL_MAX_DN", 1.0),
    "land_speed": ("MPC_LAND_SPEED", 1.0),
    "rtl_alt": ("RTL_RETURN_ALT", 1.0),
    "disarm_land": ("COM_DISARM_LAND", 1.0),
    "disarm_preflight": ("COM_DISARM_PRFLT", 1.0),
    "offboard_loss": ("COM_OF_LOSS_T", 1.0),
}


class Px4Uav(MavlinkVehicle):
    """One software quadrotor speaking PX4's MAVLink on UDP (see the module docstring and, for the
    arguments, :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle`)."""

    VEHICLE_PORT = PX4_SITL_VEHICLE_PORT
    CLIENT_PORT = PX4_SITL_CLIENT_PORT
    GCS_CLIENT_PORT = PX4_SITL_GCS_CLIENT_PORT
    ONBOARD_CLIENT_PORT = PX4_SITL_ONBOARD_CLIENT_PORT
    _SW_VERSION = PX4_SW_VERSION
    _SYSID_PARAM = "MAV_SYS_ID"
    _TUNING_PARAMS = _PX4_TUNING

    # ================================================================== identity and modes
    def _identity(self) -> tuple[int, int]:
        """(HEARTBEAT autopilot, custom_mode): PX4's, main mode << 16 | sub mode << 24."""
        return m2.MAV_AUTOPILOT_PX4, self.mode.custom_mode

    def _do_set_mode(self, custom_mode: int, custom_sub_mode: int) -> int:
        """DO_SET_MODE / SET_MODE with PX4's main and sub mode."""
        mode = FlightMode.from_px4(custom_mode, custom_sub_mode)
        if mode is None:
            self._status(m2.MAV_SEVERITY_WARNING, f"mode {custom_mode}.{custom_sub_mode} not available")
            return m2.MAV_RESULT_DENIED
        return self._set_mode(mode)

    def _on_set_mode(self, msg, sender: Sender) -> None:
        """The deprecated SET_MODE message (MAVProxy's ``mode``): PX4 answers it with an ACK of DO_SET_MODE."""
        if not msg.base_mode & m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = m2.MAV_RESULT_DENIED
        else:
            result = self._do_set_mode((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
        self._ack(m2.MAV_CMD_DO_SET_MODE, result, sender)

    # ================================================================== commands
    def _command(
        self, cmd: int, p: list[float], lat: float, lon: float, alt: float, frame: int, sender: Sender | None
    ) -> int:
        c = m2
        if cmd == c.MAV_CMD_NAV_TAKEOFF:
            # PX4 v1.14 (its SITL, probed) takes it disarmed: Takeoff mode, off once armed.
            return self._cmd_takeoff(self._alt_to_local(alt, frame), while_disarmed=self.on_ground)
        if cmd == c.MAV_CMD_MISSION_START:
            if not self.mission_server.items or time.monotonic() < self._mission_checked_at:
                self._status(c.MAV_SEVERITY_CRITICAL, "Mission start denied! No valid mission")
                return c.MAV_RESULT_DENIED
            first = _as_int(p[0], 0)
            if first != self.current_seq and not self._set_current(first):
                return c.MAV_RESULT_DENIED
            return self._set_mode(FlightMode.MISSION)
        if cmd == c.MAV_CMD_IMAGE_START_CAPTURE and self.strict.photos_on_command:
            # PX4 v1.14's autopilot takes no camera-protocol command (UNSUPPORTED, as its SITL
            # answers); a MAVLink camera component does (CAMERA_COMPID, strict vehicles have one).
            return c.MAV_RESULT_UNSUPPORTED
        if cmd == c.MAV_CMD_DO_DIGICAM_CONTROL:  # camera_trigger: param 5 (here ``lat``) = 1, one photo now
            if _as_int(lat, 0) == 1:
                self._capture_here()
            return c.MAV_RESULT_ACCEPTED
        return super()._command(cmd, p, lat, lon, alt, frame, sender)

    def _on_set_position_target_global_int(self, msg, sender: Sender) -> None:
        """Position setpoints, followed in OFFBOARD mode (as PX4); they must keep coming (COM_OF_LOSS_T)."""
        if msg.target_component not in (0, COMPID):
            return
        if (target := self._position_target(msg)) is not None:
            self._offboard_sp = target
            self._offboard_sp_wall = time.monotonic()

    # ================================================================== missions
    def _make_mission_server(self, max_items: int, final_ack_repeats: int) -> MissionServer:
        return MissionServer(
            self.sysid,
            self._send_to,
            self._on_mission_changed,
            lambda: self.current_seq,
            max_items=max_items,
            final_ack_repeats=final_ack_repeats,
        )

    def _on_mission_finished(self) -> None:
        """PX4 switches to Hold (AUTO.LOITER) once the last item is done, as its SITL does."""
        self._set_mode(FlightMode.HOLD)

    def _on_disarmed_by_landing(self) -> None:
        """PX4 v1.14 SITL names Hold once a landing (RTL, Land) has disarmed it."""
        self._set_mode(FlightMode.HOLD)

    @property
    def mission_state(self) -> int:
        if not self.mission_server.items:
            return m2.MISSION_STATE_NO_MISSION
        if self._mission_complete:
            return m2.MISSION_STATE_COMPLETE
        if self.mode == FlightMode.MISSION and self._mission_started:
            return m2.MISSION_STATE_ACTIVE
        return m2.MISSION_STATE_PAUSED if self._mission_started else m2.MISSION_STATE_NOT_STARTED

    def _msg_mission_current(self):
        n = len(self.mission_server.items)
        mode = 1 if self.mode == FlightMode.MISSION else 2
        return self._enc.mission_current_encode(
            min(self.current_seq, 65535), n if n else 65535, self.mission_state, mode
        )

    # ================================================================== parameters
    def _param_table(self) -> list[Param]:
        tuning = {p.name: p for p in self._tuning()}
        # PX4's own speed defaults when it keeps the autopilot's speeds (the shared ones otherwise:
        # the mission's speed, no separate limit).
        strict_defaults = {"xy_cruise": PX4_XY_CRUISE_MPS, "xy_vel_max": PX4_XY_VEL_MAX_MPS}
        defaults = strict_defaults if self.strict.autopilot_speed else {}
        f32, i32 = m2.MAV_PARAM_TYPE_REAL32, m2.MAV_PARAM_TYPE_INT32
        out = [
            Param("MAV_SYS_ID", i32, self.sysid, 1, 250, "MAVLink system id (read-only here)"),
            Param("SYS_AUTOSTART", i32, 4001, 0, 9999999, "airframe: 4001 = PX4 SITL quadrotor x500"),
        ]
        for key, (name, _) in _PX4_TUNING.items():
            t = tuning[key]
            out.append(Param(name, f32, defaults.get(key, t.default), t.low, t.high, t.doc))
        out += [
            # PX4's data-link-loss failsafe (commander dataLinkCheck + failsafe.cpp): off by default;
            # 5 Terminate and 6 Disarm are not simulated.
            Param("NAV_DLL_ACT", i32, 0, 0, 3, "GCS link loss action: 0 off, 1 Hold, 2 Return, 3 Land"),
            Param("COM_DL_LOSS_T", i32, 10, 5, 300, "no GCS heartbeat this long = data link lost, wall s"),
            Param("COM_FAIL_ACT_T", f32, 5.0, 0, 25, "Hold this long before a failsafe action, wall s"),
            Param("SIM_SPEEDUP", f32, self.speedup, 0.01, 10000, "time warp of flight and energy (not of links)"),
            # PX4's geofence (navigator/geofence.cpp): an uploaded fence plan is enforced with this
            # action; 4 Terminate is flown as Land here.
            Param("GF_ACTION", i32, 2, 0, 5, "geofence breach action: 0 none, 1 warning, 2 Hold, 3 Return, 5 Land"),
        ]
        return out

    def _fence_check(self) -> tuple[bool, FlightMode | None]:
        """PX4 enforces whatever fence plan it holds (GF_ACTION says how)."""
        inc, exc, circles = self.fence_shapes
        if not (inc or exc or circles):
            return False, None
        action = {2: FlightMode.HOLD, 3: FlightMode.RTL, 4: FlightMode.LAND, 5: FlightMode.LAND}
        return self.outside_fence(self.x, self.y), action.get(int(self._p("GF_ACTION")))

    @staticmethod
    def _encode_param(value: float, ptype: int) -> float:
        """PX4 sends integer parameters bytewise in the float field (PARAM_ENCODE_BYTEWISE)."""
        if ptype == m2.MAV_PARAM_TYPE_INT32:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    @staticmethod
    def _decode_param(raw: float, ptype: int) -> float:
        if ptype == m2.MAV_PARAM_TYPE_INT32:
            return float(struct.unpack("<i", struct.pack("<f", raw))[0])
        return float(raw)

    def _apply_param(self, name: str, value: float) -> None:
        if name == "MPC_XY_CRUISE":
            self.cruise_speed = self._speed_limited(value)
        elif name == "MPC_XY_VEL_MAX":
            self.cruise_speed = self._speed_limited(self.cruise_speed)
        else:
            super()._apply_param(name, value)

    # ================================================================== data-link-loss failsafe
    #: STATUSTEXTs of the failsafe, PX4's words (commander's dataLinkCheck, the failsafe framework).
    _DLL_LOST_TEXT = "Connection to ground station lost"
    _DLL_BACK_TEXT = "GCS connection regained"
    _DLL_DELAY_TEXT = "Failsafe activated: entering Hold for {delay:.0f} seconds"
    _DLL_ACTION_TEXT = "Failsafe activated"  # then the mode change, in the HEARTBEAT
    _DLL_RESTORES = True  # a Hold failsafe gives the vehicle back its mode when the link returns (PX4)

    def _is_gcs_heartbeat(self, msg, sender: Sender) -> bool:
        """Does this HEARTBEAT keep the data link alive? PX4 counts a heartbeat of type GCS from
        another system, on any of its links (MAVSDK and our planner send MAV_TYPE_GCS; the
        telemetry bridge says it is an onboard controller, so it does not count)."""
        return msg.type == m2.MAV_TYPE_GCS and sender.sysid != self.sysid

    def _dll_settings(self) -> tuple[bool, FlightMode | None, float, float]:
        """(check the link at all, the action or None, timeout, delay; wall seconds): NAV_DLL_ACT,
        COM_DL_LOSS_T and COM_FAIL_ACT_T, PX4's wait in Hold before a failsafe action (0.1 s or
        less: none). PX4 says the link is lost even with the action off."""
        action = {1: FlightMode.HOLD, 2: FlightMode.RTL, 3: FlightMode.LAND}.get(int(self._p("NAV_DLL_ACT")))
        delay = self._p("COM_FAIL_ACT_T")
        return True, action, self._p("COM_DL_LOSS_T"), delay if delay > 0.1 else 0.0
