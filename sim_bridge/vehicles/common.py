"""What every capability of the software vehicle shares: its MAVLink ids, flight modes, the
switches of real-autopilot behaviour, and the records of a parameter and of the vehicle's state.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from sim_bridge.vehicles.link import mavlink2

m2 = mavlink2

COMPID = m2.MAV_COMP_ID_AUTOPILOT1


#: The camera's own MAVLink component (strict vehicles): IMAGE_START_CAPTURE goes to it.
CAMERA_COMPID = m2.MAV_COMP_ID_CAMERA


INT32_MAX = 2**31 - 1
FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM that forces a disarm in the air (PX4 / ArduPilot / MAVSDK kill)


class FlightMode(enum.Enum):
    """The behaviours a vehicle flies, whatever its personality calls them.

    The values are PX4's (main mode, sub mode) of its custom_mode, which :mod:`sim_bridge.vehicles.px4`
    reports as they are; ArduCopter maps its own mode numbers onto these behaviours.
    """

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)  # AUTO.LOITER
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (sub << 24) | (main << 16)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> FlightMode | None:
        for mode in cls:
            if mode.value == (main, sub) or (mode.value[1] == 0 and mode.value[0] == main and main != 4):
                return mode
        return None


#: Commands whose x / y / z are a position (a COMMAND_INT of these needs a global frame).
_POSITIONAL_COMMANDS = {m2.MAV_CMD_DO_REPOSITION, m2.MAV_CMD_DO_SET_HOME, m2.MAV_CMD_NAV_TAKEOFF}


#: Mission items that fly to their position (then maybe wait) before they count as reached.
_FLY_TO_COMMANDS = {
    m2.MAV_CMD_NAV_WAYPOINT,
    m2.MAV_CMD_NAV_LOITER_TIME,
    m2.MAV_CMD_NAV_LOITER_UNLIM,
    m2.MAV_CMD_NAV_TAKEOFF,
}


#: Modes without stick input: with no RC they hold position, which is what PX4 does too (and ArduCopter's LOITER).
_POSITION_HOLD_MODES = {FlightMode.HOLD, FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.MANUAL}


@dataclass(frozen=True)
class Strict:
    """Which of a real autopilot's habits the vehicle keeps, each one switchable (``strict=True``: all).

    Off, the vehicle is the forgiving test double it used to be (it flies the mission's speed by
    itself, photographs every cell centre it passes, answers every client); on, it behaves as PX4
    does (and ArduCopter, with its own numbers), so that a service tested against it also works
    against PX4 SITL or a real vehicle.
    """

    #: Start at PX4's default cruise (MPC_XY_CRUISE 5 m/s), cap at MPC_XY_VEL_MAX (12 m/s), and
    #: fly each DO_REPOSITION at its own speed (-1: the default cruise), as PX4's navigator does.
    autopilot_speed: bool = True
    #: Photograph only when commanded (IMAGE_START_CAPTURE to the camera, DO_SET_CAM_TRIGG_DIST).
    photos_on_command: bool = True
    #: Each MAVLink port locks onto the first client that talks to it and answers no other.
    one_client_per_port: bool = True
    #: A new mission is usable only once the autopilot has checked it: PX4's navigator runs its
    #: feasibility check after the upload's ACK and refuses MISSION_START until it has (real PX4
    #: v1.14 SITL: "Mission start denied! No valid mission" for about 60 ms). Wall seconds.
    mission_check_s: float = 0.1

    @classmethod
    def of(cls, strict: bool | Strict) -> Strict:
        if isinstance(strict, Strict):
            return strict
        return cls() if strict else cls(False, False, False, mission_check_s=0.0)


@dataclass(frozen=True)
class Param:
    name: str
    type: int  # MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32
    default: float
    low: float
    high: float
    doc: str


@dataclass(frozen=True)
class UavState:
    """A consistent snapshot of one vehicle, for the Python side (tests, planner demos)."""

    sysid: int
    sim_time_s: float
    x_m: float
    y_m: float
    z_m: float  # above the origin's altitude
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    armed: bool
    in_air: bool
    landed_state: int
    mode: FlightMode
    energy_used_j: float
    battery_fraction: float
    cell: tuple[int, int] | None
    mission_count: int
    mission_current: int
    mission_state: int
    captures: int
    agl_m: float = 0.0  # above the ground below (its home's elevation)


def _as_int(v: float, default: int = -1) -> int:
    """A float command / item parameter as an int; NaN, infinities and absurd values give ``default``."""
    return int(v) if math.isfinite(v) and abs(v) < 2**31 else default


def _cms(v: float) -> int:
    """m/s -> cm/s, clamped to int16 as GLOBAL_POSITION_INT needs."""
    return max(-32768, min(32767, round(v * 100)))
