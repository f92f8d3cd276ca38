"""A vehicle's parameters: storage, the personality's table and the PARAM_* protocol (list, read, set)."""

from __future__ import annotations

import abc
import logging
import math

from sim_bridge.vehicles.common import (
    Param,
    m2,
)
from sim_bridge.vehicles.link import Sender, mavlink2

log = logging.getLogger("sim_bridge.vehicles.vehicle")  # one logger for the whole vehicle


class Parameters(abc.ABC):
    """Parameters of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` (module docstring)."""

    def param(self, name: str) -> float:
        """Current value of a parameter (KeyError for a name the vehicle does not have)."""
        with self._lock:
            return self._param_values[name]

    # ================================================================== parameters
    @abc.abstractmethod
    def _param_table(self) -> list[Param]:
        """Every parameter the vehicle has, in PARAM_VALUE index order, with the personality's names."""

    def _tuning(self) -> list[Param]:
        """The shared flight code's tuning, by key, in SI units, with the simulated quadrotor's
        defaults and ranges (PX4's numbers, which ArduCopter shares here): each personality
        publishes these under its own names and units (:attr:`_TUNING_PARAMS`) in its table."""
        u = self.mission.uav
        f32 = m2.MAV_PARAM_TYPE_REAL32
        return [
            Param("takeoff_alt", f32, u.altitude_m, 0.5, 500, "takeoff altitude above home, m"),
            Param("xy_cruise", f32, u.speed_mps, 0.5, 50, "horizontal cruise speed, m/s"),
            Param("xy_vel_max", f32, 50.0, 0.5, 50, "horizontal speed limit: no command flies faster, m/s"),
            Param("z_vel_up", f32, 3.0, 0.5, 10, "climb rate, m/s"),
            Param("z_vel_dn", f32, 1.5, 0.5, 5, "descent rate, m/s"),
            Param("land_speed", f32, 0.7, 0.2, 3, "descent rate of the last 10 m of a landing, m/s"),
            Param("rtl_alt", f32, u.altitude_m, 0, 500, "minimum altitude above home on return, m"),
            Param("disarm_land", f32, 2.0, -1, 20, "auto-disarm after landing, simulated s (<0: off)"),
            Param("disarm_preflight", f32, 10.0, -1, 60, "auto-disarm when armed but not flying, wall s (<0: off)"),
            Param("offboard_loss", f32, 1.0, 0, 60, "offboard setpoint timeout before Hold, wall s"),
        ]

    def _p(self, name: str) -> float:
        """A shared tuning key's value in SI units (read from the personality's parameter), or a
        parameter of the personality's own by name."""
        if name in self._TUNING_PARAMS:
            param, scale = self._TUNING_PARAMS[name]
            return self._param_values[param] * scale
        return self._param_values[name]

    def _speed_limited(self, speed: float) -> float:
        """A commanded horizontal speed as PX4 flies it: never above the speed limit (MPC_XY_VEL_MAX)."""
        return min(speed, self._p("xy_vel_max"))

    @staticmethod
    @abc.abstractmethod
    def _encode_param(value: float, ptype: int) -> float:
        """A parameter's value as the personality puts it in PARAM_VALUE's float field."""

    @staticmethod
    @abc.abstractmethod
    def _decode_param(raw: float, ptype: int) -> float:
        """PARAM_SET's float field as the personality reads it."""

    def _param_msg(self, name: str) -> mavlink2.MAVLink_param_value_message:
        p = self.params[name]
        index = list(self.params).index(name)
        value = self._encode_param(self._param_values[name], p.type)
        return self._enc.param_value_encode(name.encode(), value, p.type, len(self.params), index)

    def _on_param_request_list(self, msg, sender: Sender) -> None:
        for name in self.params:
            self._send_to(self._param_msg(name), sender.address)

    def _on_param_request_read(self, msg, sender: Sender) -> None:
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_to(self._param_msg(names[msg.param_index]), sender.address)
            else:
                self._status(m2.MAV_SEVERITY_WARNING, f"param index {msg.param_index} out of range")
            return
        name = str(msg.param_id)
        if name in self.params:
            self._send_to(self._param_msg(name), sender.address)
        else:
            self._status(m2.MAV_SEVERITY_WARNING, f"unknown param {name[:30]}")

    def _on_param_set(self, msg, sender: Sender) -> None:
        name = str(msg.param_id)
        p = self.params.get(name)
        if p is None:
            self._status(m2.MAV_SEVERITY_WARNING, f"unknown param {name[:30]}")
            return
        if msg.param_type != p.type and self._PARAM_SET_TYPE_CHECKED:
            self._status(m2.MAV_SEVERITY_WARNING, f"param {name}: wrong type {msg.param_type}")
        elif (why := self._set_param(name, self._decode_param(msg.param_value, p.type))) is not None:
            self._status(m2.MAV_SEVERITY_WARNING, why)
        # PX4 broadcasts the (possibly unchanged) value so every client's cache agrees.
        self._send_to(self._param_msg(name), None)

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter as PARAM_SET would (same checks); ValueError says why it was refused."""
        with self._lock:
            if name not in self.params:
                raise KeyError(name)
            if (why := self._set_param(name, float(value))) is not None:
                raise ValueError(why)
            self._send_to(self._param_msg(name), None)

    def _set_param(self, name: str, value: float) -> str | None:
        p = self.params[name]
        if name == self._SYSID_PARAM and value != self.sysid:
            return f"{name} is fixed in the simulator"
        if not (math.isfinite(value) and p.low <= value <= p.high):
            return f"param {name}: {value:g} outside [{p.low:g}, {p.high:g}]"
        self._param_values[name] = value
        self._apply_param(name, value)
        return None

    def _apply_param(self, name: str, value: float) -> None:
        """A parameter just set takes effect (personalities add their own before this)."""
        if name == "SIM_SPEEDUP":
            self.speedup = value
