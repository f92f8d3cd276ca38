"""A vehicle's telemetry: the HEARTBEAT and every stream a client asks for, each message built
from the airframe's state in the personality's identity.
"""

from __future__ import annotations

import abc
import logging
import math
import time

from sim_bridge.vehicles.common import (
    FlightMode,
    _cms,
    m2,
)

log = logging.getLogger("sim_bridge.vehicles.vehicle")  # one logger for the whole vehicle


class Streams(abc.ABC):
    """Telemetry streams of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` (module docstring)."""

    def _send_streams(self, now: float) -> None:
        for mid, (interval, due) in list(self._streams.items()):
            if interval is None or now < due:
                continue
            self._send_to(self._builders[mid](), None)
            due += interval
            self._streams[mid] = (interval, due if due > now else now + interval)

    def _send_heartbeat_now(self) -> None:
        """Mode and arming changes go out at once rather than at the next 1 Hz beat (clients react sooner)."""
        if self._link is not None:
            self._send_to(self._msg_heartbeat(), None)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_wall) * 1000) & 0xFFFFFFFF

    # ================================================================== message builders
    def _msg_heartbeat(self):
        base = m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in (FlightMode.MANUAL, FlightMode.ALTCTL, FlightMode.POSCTL):
            base |= m2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | m2.MAV_MODE_FLAG_STABILIZE_ENABLED
        else:
            base |= m2.MAV_MODE_FLAG_AUTO_ENABLED | m2.MAV_MODE_FLAG_GUIDED_ENABLED | m2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= m2.MAV_MODE_FLAG_SAFETY_ARMED
        if self.battery_fraction <= 0:
            status = m2.MAV_STATE_CRITICAL
        else:
            status = m2.MAV_STATE_ACTIVE if self.armed else m2.MAV_STATE_STANDBY
        autopilot, mode = self._identity()
        return self._enc.heartbeat_encode(m2.MAV_TYPE_QUADROTOR, autopilot, base, mode, status, 3)

    @abc.abstractmethod
    def _identity(self) -> tuple[int, int]:
        """(HEARTBEAT autopilot, custom_mode) in the personality's numbers."""

    def _msg_global_position(self):
        lat, lon, alt = self.frame.to_wgs84(self.x, self.y, self.z)
        hdg = round(math.degrees(self.heading_rad) * 100) % 36000
        return self._enc.global_position_int_encode(
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            round((self.z - self.home[2]) * 1000), _cms(self.vy), _cms(self.vx), _cms(-self.vz), hdg,
        )  # fmt: skip

    def _msg_extended_sys_state(self):
        return self._enc.extended_sys_state_encode(m2.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _msg_attitude(self):
        yaw = math.atan2(math.sin(self.heading_rad), math.cos(self.heading_rad))
        return self._enc.attitude_encode(self._boot_ms(), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)

    def _msg_sys_status(self):
        volts, amps = self._battery_electrics()
        health = self._SENSORS & ~(m2.MAV_SYS_STATUS_SENSOR_BATTERY if self.battery_fraction <= 0 else 0)
        errors = 0 if self._link is None else min(self._link.stats.malformed, 65535)
        return self._enc.sys_status_encode(
            self._SENSORS, self._SENSORS, health, 150, round(volts * 1000), round(amps * 100),
            self._battery_percent(), 0, errors, 0, 0, 0, 0,
        )  # fmt: skip

    def _msg_battery_status(self):
        volts, amps = self._battery_electrics()
        frac = self.battery_fraction
        if frac <= 0:
            charge = m2.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif frac < 0.07:
            charge = m2.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif frac < 0.15:
            charge = m2.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = m2.MAV_BATTERY_CHARGE_STATE_OK
        left_j = frac * self.mission.uav.energy_budget_j
        time_left = round(left_j / self.mission.uav.propulsion_power_w)  # simulated seconds of flight
        consumed_mah = round(self.energy_used_j / (15.4 * 3.6))  # at the nominal pack voltage
        return self._enc.battery_status_encode(
            0, m2.MAV_BATTERY_FUNCTION_ALL, m2.MAV_BATTERY_TYPE_LIPO, 32767, [round(volts * 1000)] + [65535] * 9,
            round(amps * 100), consumed_mah, round(self.energy_used_j / 100), self._battery_percent(),
            time_left, charge,
        )  # fmt: skip

    def _msg_home_position(self):
        hx, hy, hz = self.home
        lat, lon, alt = self.frame.to_wgs84(hx, hy, hz)
        return self._enc.home_position_encode(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000), hy, hx, -hz, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(time.time() * 1e6),
        )  # fmt: skip

    @abc.abstractmethod
    def _msg_mission_current(self):
        """MISSION_CURRENT as the personality counts its items and reports its mission mode."""

    def _msg_gps_raw(self):
        lat, lon, alt = self.frame.to_wgs84(self.x, self.y, self.z)
        speed = math.hypot(self.vx, self.vy)
        cog = round(math.degrees(self.heading_rad) * 100) % 36000
        return self._enc.gps_raw_int_encode(
            int(time.time() * 1e6), m2.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            80, 120, round(speed * 100), cog, 14,
        )  # fmt: skip

    def _msg_vfr_hud(self):
        _, _, alt = self.frame.to_wgs84(self.x, self.y, self.z)
        speed = math.hypot(self.vx, self.vy)
        heading = round(math.degrees(self.heading_rad)) % 360
        return self._enc.vfr_hud_encode(speed, speed, heading, 0 if self.on_ground else 55, alt, self.vz)

    def _msg_autopilot_version(self):
        caps = (
            m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | m2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | m2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | m2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        )
        uid = (0x53494D << 40) | self.sysid  # "SIM" + the system id: unique per vehicle, stable across runs
        return self._enc.autopilot_version_encode(caps, self._SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid)
