"""The autopilot-neutral MAVLink vehicle: what every software multicopter personality shares.

:class:`MavlinkVehicle` is one quadrotor, in layers as PX4 SITL separates its simulator from the
flight stack: the airframe (:class:`sim_bridge.vehicles.airframe.Airframe`: point-mass flight, the paper's
energy model, the downward camera, the battery failsafe trigger) and, here, the MAVLink vehicle on
top of it that every autopilot personality shares: the UDP links and their receive loop, the
message dispatch table, the heartbeat and stream scheduler, the generic part of the commands
(arming, take-off, reposition, message intervals, home, camera), parameter storage and PARAM_*,
the mission server's wiring and mission execution, the behaviours of :class:`FlightMode` and the
GCS-loss failsafe machinery. A personality subclasses it and fills in the hooks (identity and
custom modes, its parameter table and the names behind the shared tuning, command and mission
semantics where they differ, the failsafe's settings and words, its default ports):
:class:`sim_bridge.vehicles.px4.Px4Uav` is PX4, :class:`sim_bridge.vehicles.ardupilot.ArduCopterUav` ArduCopter,
and :class:`sim_bridge.vehicles.fleet.Fleet` runs one per UAV of a :class:`~sim_bridge.world.mission.Mission`.
This module imports neither personality.

Networking is a SITL-style offboard link per vehicle: with system id ``s`` (instance ``s - 1``)
it listens on UDP ``VEHICLE_PORT + s - 1`` and sends to ``127.0.0.1:CLIENT_PORT + s - 1`` (the
personality's layout; PX4 SITL's 14580 / 14540 for both here), so MAVSDK connects to it with
``udpin://127.0.0.1:CLIENT_PORT+s-1`` (see :attr:`MavlinkVehicle.connection_url`). It also
answers every address it hears from, so several clients can share one vehicle.

Time warp. ``speedup`` scales *simulated* time: flight, climb, hold times, energy and the
post-landing auto-disarm all advance ``speedup`` times faster than the wall clock, and every
simulated quantity (velocities in telemetry, battery time remaining, energy) is expressed in
simulated seconds. What a client experiences in real time is *not* warped: telemetry rates,
command ACK latency, mission-protocol retries and timeouts, the offboard-setpoint timeout and
the pre-flight auto-disarm (which waits for a person) run on the wall clock, so a client sees
normal rates and timeouts while the mission of minutes flies in seconds.

Threading. Each vehicle runs one background thread (``start()`` / ``stop()`` or a ``with``
block) that owns the socket; all state is guarded by one lock, and the public accessors take
it, so reading a vehicle from another thread is safe. :meth:`MavlinkVehicle.advance` steps the
model by hand when the thread is not running (deterministic unit tests).
"""

from __future__ import annotations

import abc
import enum
import logging
import math
import random
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from sim_bridge.vehicles.airframe import Airframe, Capture
from sim_bridge.vehicles.link import Address, MavlinkLink, Received, Sender, mavlink2
from sim_bridge.vehicles.mission_protocol import GLOBAL_FRAMES, RELATIVE_FRAMES, MissionItem, MissionServer, mission_id
from sim_bridge.world.mission import Mission

__all__ = ["FlightMode", "MavlinkVehicle", "Param", "Strict", "UavState", "launch_spots"]

log = logging.getLogger(__name__)
m2 = mavlink2

COMPID = m2.MAV_COMP_ID_AUTOPILOT1
#: The camera's own MAVLink component (strict vehicles): IMAGE_START_CAPTURE goes to it.
CAMERA_COMPID = m2.MAV_COMP_ID_CAMERA
FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM that forces a disarm in the air (PX4 / ArduPilot / MAVSDK kill)
INT32_MAX = 2**31 - 1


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


_Stream = tuple[float | None, float]  # (interval_s or None when off, next due on the wall clock)


class MavlinkVehicle(Airframe, abc.ABC):
    """One software quadrotor speaking MAVLink on UDP, less its personality (see the module docstring).

    Abstract: construct a personality (:class:`sim_bridge.vehicles.px4.Px4Uav`,
    :class:`sim_bridge.vehicles.ardupilot.ArduCopterUav`), which supplies the hooks below.

    Args:
        mission: the scenario; speeds, altitude, energy and the grid come from it.
        sysid: MAVLink system id (1..250); also the UAV's number, instance = sysid - 1.
        host: address to bind (loopback by default).
        port: UDP port to listen on; None = :attr:`VEHICLE_PORT` + instance (PX4 SITL's 14580 + instance);
            0 = any free port.
        client: address the vehicle sends to unprompted; None = ("127.0.0.1", :attr:`CLIENT_PORT` + instance).
        send_to_client: False to only answer peers (no unprompted traffic at all).
        speedup: time-warp factor for flight and energy (not for link timers).
        drop_rate: simulated packet loss on both directions, 0 <= p < 1.
        seed: seeds the loss process (None = nondeterministic).
        max_mission_items: upload limit; a bigger MISSION_COUNT gets MAV_MISSION_NO_SPACE.
        home_cell: (row, col) the vehicle starts at; None = ``mission.uav.initial_cell``.
        tick_hz: rate of the flight model / stream scheduler on the wall clock.
        capture_radius_m: horizontal distance to a cell centre that counts as "reached".
        capture_alt_tol_m: how close to ``mission.uav.altitude_m`` the camera must be (the footprint
            at that altitude is exactly one cell, so a photo from much lower would not cover it).
        on_capture: called (from the vehicle thread, under its lock) for every capture.
        final_ack_repeats: extra copies of an upload's final MISSION_ACK; None = 2 on a lossy
            link (drop_rate > 0), else 0.
        strict: which real-autopilot behaviours are on (:class:`Strict`; True = all, False = none).
        gcs_port: also listen here, PX4 SITL's GCS link (18570 + instance), streaming to
            127.0.0.1 at :attr:`GCS_CLIENT_PORT` (14550, where QGroundControl listens); None = no GCS link.
        onboard_port: also listen here, PX4 SITL's onboard link (14280 + instance, sending to
            :attr:`ONBOARD_CLIENT_PORT` + instance, 14030 + instance) for a companion computer (our
            telemetry bridge); None = none.
        home_offset_m: its launch spot, (east, north) metres from the home cell's centre.
        ground_alt_m: elevation of the vehicle's home (and of the ground it flies over) above the
            mission origin's altitude: what a vehicle launched from higher ground, or with its own
            altitude reference, reports in HOME_POSITION.
    """

    # ------------------------------------------------------------------ personality hooks (class level)
    #: Default port layout: instance i listens on VEHICLE_PORT + i and sends to CLIENT_PORT + i; a
    #: GCS link streams to GCS_CLIENT_PORT, an onboard link to ONBOARD_CLIENT_PORT + i.
    VEHICLE_PORT: ClassVar[int]
    CLIENT_PORT: ClassVar[int]
    GCS_CLIENT_PORT: ClassVar[int]
    ONBOARD_CLIENT_PORT: ClassVar[int]
    #: AUTOPILOT_VERSION's flight_sw_version.
    _SW_VERSION: ClassVar[int]
    #: The parameter holding the system id (read-only here); None: none.
    _SYSID_PARAM: ClassVar[str | None] = None
    #: Shared tuning key (:meth:`_tuning`) -> (the personality's parameter, scale from its unit to
    #: the key's SI unit): how :meth:`_p` reads the shared flight code's numbers.
    _TUNING_PARAMS: ClassVar[dict[str, tuple[str, float]]] = {}
    #: STATUSTEXTs of the data-link-loss failsafe, in the personality's words: link lost, link back,
    #: the delayed action's announcement ({delay} in seconds; None: no delay) and the action's (None:
    #: none); whether a Hold failsafe gives the vehicle back its mode when the link returns.
    _DLL_LOST_TEXT: ClassVar[str]
    _DLL_BACK_TEXT: ClassVar[str]
    _DLL_DELAY_TEXT: ClassVar[str | None]
    _DLL_ACTION_TEXT: ClassVar[str | None]
    _DLL_RESTORES: ClassVar[bool]

    def __init__(
        self,
        mission: Mission,
        sysid: int = 1,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        client: Address | None = None,
        send_to_client: bool = True,
        speedup: float = 1.0,
        drop_rate: float = 0.0,
        seed: int | None = None,
        max_mission_items: int = 500,
        home_cell: tuple[int, int] | None = None,
        tick_hz: float = 50.0,
        capture_radius_m: float = 1.0,
        capture_alt_tol_m: float = 0.25,
        on_capture: Callable[[Capture], None] | None = None,
        final_ack_repeats: int | None = None,
        strict: bool | Strict = False,
        ground_alt_m: float = 0.0,
        gcs_port: int | None = None,
        onboard_port: int | None = None,
        home_offset_m: tuple[float, float] = (0.0, 0.0),
        signing_key: bytes | None = None,
    ) -> None:
        if not 1 <= sysid <= 250:
            raise ValueError(f"sysid must be in 1..250, got {sysid}")
        if not speedup > 0:
            raise ValueError(f"speedup must be positive, got {speedup}")
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop_rate must be in [0, 1), got {drop_rate}")
        if not tick_hz > 0:
            raise ValueError(f"tick_hz must be positive, got {tick_hz}")
        super().__init__(
            mission, sysid, mission.uav.initial_cell if home_cell is None else home_cell,
            capture_radius_m=capture_radius_m, capture_alt_tol_m=capture_alt_tol_m, ground_alt_m=ground_alt_m,
            auto_capture=not Strict.of(strict).photos_on_command, home_offset_m=home_offset_m,
        )  # fmt: skip
        self.instance = sysid - 1
        self.signing_key = signing_key  # MAVLink 2 signing on every port: unsigned commands are refused
        self.strict = Strict.of(strict)
        self._shutter_compid = COMPID  # who reports the photo being taken: the autopilot or the camera
        self.speedup = float(speedup)
        self.drop_rate = drop_rate
        self.tick_s = 1.0 / tick_hz
        self.on_capture = on_capture
        self.bind: Address = (host, self.VEHICLE_PORT + self.instance if port is None else port)
        self.client: Address | None = None
        if send_to_client:
            self.client = client if client is not None else ("127.0.0.1", self.CLIENT_PORT + self.instance)
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._link: MavlinkLink | None = None  # the API link (port / client)
        self._links: list[MavlinkLink] = []  # every instance: API first, then GCS and onboard
        self._rx_link: MavlinkLink | None = None  # the link whose message is being handled
        self.instances: list[tuple[Address, Address | None]] = [(self.bind, self.client)]
        if gcs_port is not None:
            self.instances.append(((host, gcs_port), ("127.0.0.1", self.GCS_CLIENT_PORT)))
        if onboard_port is not None:
            self.instances.append(((host, onboard_port), ("127.0.0.1", self.ONBOARD_CLIENT_PORT + self.instance)))
        self._enc = m2.MAVLink(None, srcSystem=sysid, srcComponent=COMPID)  # message factory only
        self.handler_errors = 0  # messages whose handling raised (a bug, logged; the vehicle carries on)

        self.params: dict[str, Param] = {p.name: p for p in self._param_table()}
        self._param_values: dict[str, float] = {p.name: p.default for p in self.params.values()}
        self.cruise_speed = self._p("xy_cruise")

        self.mission_server = self._make_mission_server(
            max_mission_items, (2 if drop_rate > 0 else 0) if final_ack_repeats is None else final_ack_repeats
        )

        self.home: tuple[float, float, float] = (self.x, self.y, self.ground_z)
        self.armed = False
        self.mode = FlightMode.HOLD
        self._taking_off = False
        self._landing = False
        self._takeoff_z = mission.uav.altitude_m
        self._hold_target: tuple[float, float, float] | None = None
        self._rtl_phase = "climb"
        self._landed_at: float | None = None  # simulated time of the last touchdown
        self._armed_wall = 0.0
        self._flew_since_arm = False
        self._offboard_sp: tuple[float, float, float] | None = None
        self._offboard_sp_wall = -math.inf
        # Data-link-loss failsafe: like PX4 and ArduCopter it arms only once a GCS has been heard.
        self._gcs_seen: float | None = None  # wall (monotonic) time of the last GCS heartbeat
        self.data_link_lost = False
        self._dll_engaged: FlightMode | None = None  # the mode the failsafe put the vehicle in
        self._dll_prior: FlightMode | None = None  # ... and the one it left (a Hold returns to it)
        self._dll_due: float | None = None  # a delayed action (PX4's): when it fires (wall)
        self.dll_events = 0  # failsafes that changed the mode
        # Mission execution
        self.current_seq = 0
        self._mission_checked_at = 0.0  # wall time from which the mission may start (Strict.mission_check_s)
        self._mission_started = False
        self._mission_complete = False
        self._item_phase = "travel"
        self._item_wait_s = 0.0
        self._mission_takeoff_z: float | None = None
        self._jumps: dict[int, int] = {}
        self.reached: list[int] = []  # MISSION_ITEM_REACHED sent, in order (cleared on a new mission)
        # Streams: msgid -> (interval_s | None, next due on the wall clock)
        self._default_intervals: dict[int, float] = {
            m2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
            m2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
            m2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.1,
            m2.MAVLINK_MSG_ID_ATTITUDE: 0.1,
            m2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            m2.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
            m2.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
            m2.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
            m2.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
            m2.MAVLINK_MSG_ID_VFR_HUD: 0.25,
        }
        self._streams: dict[int, _Stream] = {k: (v, 0.0) for k, v in self._default_intervals.items()}
        self._builders: dict[int, Callable[[], mavlink2.MAVLink_message]] = {
            m2.MAVLINK_MSG_ID_HEARTBEAT: self._msg_heartbeat,
            m2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position,
            m2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            m2.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            m2.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            m2.MAVLINK_MSG_ID_BATTERY_STATUS: self._msg_battery_status,
            m2.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            m2.MAVLINK_MSG_ID_MISSION_CURRENT: self._msg_mission_current,
            m2.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw,
            m2.MAVLINK_MSG_ID_VFR_HUD: self._msg_vfr_hud,
            m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
        }
        self._boot_wall = time.monotonic()
        #: Lockstep (sim_bridge.simulator): simulated seconds the vehicle may still fly; None runs
        #: free with the wall clock. Set under the vehicle's lock (:meth:`grant`, :meth:`hold`).
        self.sim_budget: float | None = None
        self._camera_hb_due = 0.0
        self._after_ack: list[Callable[[], None]] = []  # replies that must follow a COMMAND_ACK
        self._handlers: dict[str, Callable[[mavlink2.MAVLink_message, Sender], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "HEARTBEAT": self._on_heartbeat,
        }

    # ================================================================== lifecycle
    def start(self) -> MavlinkVehicle:
        """Bind the socket and start the vehicle thread; the first HEARTBEAT goes out at once."""
        with self._lock:
            if self._thread is not None:
                raise RuntimeError(f"vehicle {self.sysid} is already running")
            self._links = []
            for bind, client in self.instances:
                try:
                    self._links.append(
                        MavlinkLink(self.sysid, COMPID, bind, client, drop_rate=self.drop_rate, rng=self._rng,
                                       one_client=self.strict.one_client_per_port, signing_key=self.signing_key)
                    )  # fmt: skip
                except OSError as exc:  # say which vehicle and which port: "address in use" alone helps nobody
                    for link in self._links:
                        link.close()
                    self._links = []
                    raise OSError(
                        exc.errno, f"vehicle {self.sysid} cannot listen on {bind[0]}:{bind[1]}: {exc.strerror}"
                    ) from None
            self._link = self._links[0]
            self._boot_wall = time.monotonic()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"uav-{self.sysid}", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread and close the socket; idempotent."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout)
        if thread.is_alive():  # pragma: no cover - would be a bug in the loop
            raise RuntimeError(f"vehicle {self.sysid} thread did not stop within {timeout} s")
        with self._lock:
            self._thread = None
            for link in self._links:
                link.close()

    def __enter__(self) -> MavlinkVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def port(self) -> int:
        """The UDP port the vehicle listens on (the bound one once started)."""
        return self._link.address[1] if self._link is not None else self.bind[1]

    @property
    def connection_url(self) -> str:
        """What to give MAVSDK's ``add_any_connection`` (it listens where the vehicle sends)."""
        if self.client is None:
            raise RuntimeError("this vehicle sends to no client address; connect with udpout:// to its port")
        return f"udpin://{self.client[0]}:{self.client[1]}"

    def connection_help(self) -> str:
        """The connection strings that reach this vehicle, one per client kind (pymavlink and
        MAVProxy write ``udpout:host:port``; MAVSDK writes URLs; ``udp:`` in pymavlink *listens*)."""
        text = f"pymavlink/MAVProxy/planner udpout:127.0.0.1:{self.port}"
        if self.client is not None:
            text += f", MAVSDK udpin://0.0.0.0:{self.client[1]}"
        for (_, port), client in self.instances[1:]:
            if client is not None and client[1] == self.GCS_CLIENT_PORT:
                text += f"; GCS link {port} -> QGroundControl on UDP {client[1]}"
            else:
                text += f"; onboard link udpout:127.0.0.1:{port} (planner sim's bridge)"
        if self.strict.one_client_per_port:
            text += " (one client per port)"
        return text

    @property
    def link_stats(self):
        """Counters of the MAVLink link (``malformed``, drops, ...); None before the first start."""
        return None if self._link is None else self._link.stats

    @property
    def refused_unsigned(self) -> int:
        """With a signing key: frames refused, on every port, for a missing or wrong signature."""
        return sum(link.stats.refused_unsigned for link in self._links)

    @property
    def malformed_count(self) -> int:
        """Frames / byte stretches received that were not valid MAVLink (all ignored, none fatal)."""
        return 0 if self._link is None else self._link.stats.malformed

    def _run(self) -> None:
        by_fd = {link.fileno(): link for link in self._links}
        next_tick = time.monotonic()
        last_phys = next_tick
        while not self._stop.is_set():
            wait = max(0.0, next_tick - time.monotonic())
            try:
                ready, _, _ = select.select(list(by_fd), [], [], wait)
            except (OSError, ValueError):  # socket closed under us: only during shutdown
                break
            for fd in ready:
                link = by_fd[fd]
                with self._lock:
                    self._rx_link = link
                    try:
                        for rx in link.receive():
                            self._dispatch(rx)
                    finally:
                        self._rx_link = None
            now = time.monotonic()
            if now >= next_tick:
                with self._lock:
                    try:
                        want = min(now - last_phys, 1.0) * self.speedup
                        if self.sim_budget is not None:  # lockstep: only the time the world grants
                            want = min(want, self.sim_budget)
                            self.sim_budget -= want
                        self._advance(want)
                        self._wall_timers(now)
                        self.mission_server.poll()
                        self._send_streams(now)
                    except Exception:  # pragma: no cover - a bug; keep flying and say so
                        self.handler_errors += 1
                        log.exception("uav %d: tick failed", self.sysid)
                last_phys = now
                next_tick += self.tick_s
                if next_tick < now:  # fell behind (a loaded machine): skip, do not burst
                    next_tick = now + self.tick_s

    # ================================================================== Python-side API
    def hold(self) -> None:
        """Lockstep: stop simulated time for this vehicle (links, streams and commands go on)."""
        with self._lock:
            self.sim_budget = 0.0

    def grant(self, sim_seconds: float) -> None:
        """Lockstep: let the vehicle fly ``sim_seconds`` more of simulated time, at its speedup."""
        with self._lock:
            self.sim_budget = (self.sim_budget or 0.0) + max(0.0, sim_seconds)

    def run_free(self) -> None:
        """Leave lockstep: simulated time follows the wall clock again."""
        with self._lock:
            self.sim_budget = None

    @property
    def time_left(self) -> float:
        """Lockstep: granted simulated seconds not yet flown (0 when free-running)."""
        return self.sim_budget or 0.0

    @property
    def on_leg(self) -> bool:
        """Flying to a guided target (DO_REPOSITION, a guided go-to) it has not reached yet: what a
        lockstep slot waits for. Returns, landings and missions are not the planner's legs."""
        with self._lock:
            t = self._hold_target
            if self.on_ground or self.mode != FlightMode.HOLD or t is None:
                return False
            return math.dist((self.x, self.y, self.z), t) > 1e-3

    def advance(self, sim_seconds: float) -> None:
        """Step the flight model by ``sim_seconds`` of simulated time (for use without the thread)."""
        if self.running:
            raise RuntimeError("advance() steps a stopped vehicle; a running one advances on its own")
        with self._lock:
            self._advance(sim_seconds)

    def command(self, command: int, *params: float) -> int:
        """Execute a MAV_CMD as if it came in a COMMAND_LONG (params 1..7); returns the MAV_RESULT."""
        p = [float(v) for v in params] + [math.nan] * (7 - len(params))
        with self._lock:
            result = self._command(command, p[:4], p[4], p[5], p[6], m2.MAV_FRAME_GLOBAL, None)
            self._flush_after_ack()
            return result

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

    def state(self) -> UavState:
        """A consistent snapshot (taken under the vehicle's lock) of where it is and what it does."""
        with self._lock:
            lat, lon, alt = self.frame.to_wgs84(self.x, self.y, self.z)
            return UavState(
                self.sysid, self.sim_time, self.x, self.y, self.z, lat, lon, alt, self.armed, not self.on_ground,
                self.landed_state, self.mode, self.energy_used_j, self.battery_fraction,
                self.grid.cell_of_local(self.x, self.y), len(self.mission_server.items), self.current_seq,
                self.mission_state, len(self.captures), self.agl,
            )  # fmt: skip

    @property
    def landed_state(self) -> int:
        if self.on_ground:
            return m2.MAV_LANDED_STATE_ON_GROUND
        if self._landing:
            return m2.MAV_LANDED_STATE_LANDING
        if self._taking_off:
            return m2.MAV_LANDED_STATE_TAKEOFF
        return m2.MAV_LANDED_STATE_IN_AIR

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

    #: Whether a PARAM_SET must carry the parameter's own type (else its value is taken as sent).
    _PARAM_SET_TYPE_CHECKED = True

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

    # ================================================================== messages in
    def _send_to(self, msg: mavlink2.MAVLink_message, address: Address | None, compid: int | None = None) -> None:
        """Broadcast (``address`` None) on every instance; a reply on the instance it belongs to."""
        if address is None:
            for link in self._links:
                link.send(msg, None, compid)
            return
        link = next((k for k in self._links if k.heard(address)), self._rx_link or self._link)
        if link is not None:
            link.send(msg, address, compid)

    def _status(self, severity: int, text: str) -> None:
        log.info("uav %d: %s", self.sysid, text)
        self._send_to(self._enc.statustext_encode(severity, text.encode()[:50]), None)

    def _dispatch(self, rx: Received) -> None:
        sender = Sender(rx.address, rx.sysid, rx.compid)
        msg = rx.msg
        try:
            if self.mission_server.handle(msg, sender):
                return
            handler = self._handlers.get(msg.get_type())
            if handler is None:
                return
            target = getattr(msg, "target_system", None)
            if target is not None and target not in (0, self.sysid):
                return  # for another vehicle on the same network
            handler(msg, sender)
        except Exception:
            self.handler_errors += 1
            log.exception("uav %d: handling %s failed", self.sysid, msg.get_type())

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

    def _on_mission_set_current(self, msg, sender: Sender) -> None:
        if msg.target_component not in (0, COMPID):
            return
        if not self._set_current(msg.seq):
            self._status(m2.MAV_SEVERITY_WARNING, f"mission item {msg.seq} does not exist")
        self._send_to(self._msg_mission_current(), None)  # the answer, accepted or not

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

    def _on_ping(self, msg, sender: Sender) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request (a reply would carry our id)
            self._send_to(self._enc.ping_encode(msg.time_usec, msg.seq, sender.sysid, sender.compid), sender.address)

    def _on_timesync(self, msg, sender: Sender) -> None:
        if msg.tc1 == 0:
            self._send_to(self._enc.timesync_encode(time.monotonic_ns(), msg.ts1), sender.address)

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

    def _on_mission_finished(self) -> None:
        """After the last item: the personality's mode (ArduCopter stays in AUTO, loitering)."""

    def _on_disarmed_by_landing(self) -> None:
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

    # ================================================================== flight model
    def _step(self, dt: float) -> float:
        """One behaviour for up to ``dt`` simulated seconds; returns the time it used (0 = state change)."""
        if self.on_ground:
            return self._step_ground(dt)
        mode = self.mode
        if mode == FlightMode.TAKEOFF:
            self._taking_off = True
            arrived, used = self._fly_to(self.x, self.y, self._takeoff_z, dt)
            if arrived:
                self._taking_off = False
                self._set_mode(FlightMode.HOLD)
                self._status(m2.MAV_SEVERITY_INFO, "Takeoff complete")
            return used
        if mode == FlightMode.MISSION:
            return self._step_mission(dt)
        if mode == FlightMode.LAND:
            return self._descend(dt)
        if mode == FlightMode.RTL:
            return self._step_rtl(dt)
        if mode == FlightMode.OFFBOARD and self._offboard_sp is not None:
            return self._fly_to(*self._offboard_sp, dt)[1]
        if self._hold_target is not None:
            arrived, used = self._fly_to(*self._hold_target, dt)
            return used if not arrived else used + self._hover(dt - used)
        return self._hover(dt)

    def _step_ground(self, dt: float) -> float:
        self.vx = self.vy = self.vz = 0.0
        if not self.armed:
            return dt
        if self.mode == FlightMode.TAKEOFF:
            self._lift_off()
            return 0.0
        # Mission mode launches an armed vehicle, but not again after the mission itself landed it.
        mission = self.mission_server.items
        if self.mode == FlightMode.MISSION and mission and not self._mission_complete and self._landed_at is None:
            if mission[self.current_seq].command != m2.MAV_CMD_NAV_TAKEOFF:
                self._mission_takeoff_z = self.home[2] + self._p("takeoff_alt")
            self._mission_started = True
            self._lift_off()
            return 0.0
        if self._landed_at is not None:
            delay = self._p("disarm_land")
            if delay >= 0:
                left = self._landed_at + delay - self.sim_time
                if left <= 1e-9:
                    self._on_disarmed_by_landing()
                    self._disarm("Disarmed by landing")
                    return 0.0
                return min(dt, left)
        return dt

    def _lift_off(self) -> None:
        self.on_ground = False
        self._taking_off = True
        self._landed_at = None
        self._battery_failsafe = False
        self._send_to(self._msg_extended_sys_state(), None)

    def _touch_down(self, at: float) -> None:
        self.on_ground = True
        self._landing = self._taking_off = False
        self.z = self.ground_z
        self.vx = self.vy = self.vz = 0.0
        self._landed_at = at
        self._status(m2.MAV_SEVERITY_INFO, "Landing detected")
        self._send_to(self._msg_extended_sys_state(), None)

    def _descend(self, dt: float) -> float:
        self._landing = True
        slow_below = self.ground_z + 10.0  # PX4 slows to MPC_LAND_SPEED for the last metres
        if self.z > slow_below + 1e-9:
            return self._fly_to(self.x, self.y, slow_below, dt)[1]
        arrived, used = self._fly_to(self.x, self.y, self.ground_z, dt, down_rate=self._p("land_speed"))
        if arrived:
            self._touch_down(self.sim_time + used)
        return used

    def _step_rtl(self, dt: float) -> float:
        hx, hy, hz = self.home
        cruise_z = max(self.z, hz + self._p("rtl_alt"))
        if self._rtl_phase == "climb":
            arrived, used = self._fly_to(self.x, self.y, cruise_z, dt)
            if arrived:
                self._rtl_phase = "return"
            return used
        if self._rtl_phase == "return":
            arrived, used = self._fly_to(hx, hy, self.z, dt)
            if arrived:
                self._rtl_phase = "land"
            return used
        return self._descend(dt)

    # ================================================================== what the airframe asks of the autopilot
    def _climb_rate(self) -> float:
        return self._p("z_vel_up")

    def _descent_rate(self) -> float:
        return self._p("z_vel_dn")

    def _on_battery_empty(self) -> None:
        self._status(m2.MAV_SEVERITY_EMERGENCY, "battery empty: landing")
        self._set_mode(FlightMode.LAND)

    def _photo_taken(self, cap: Capture) -> None:
        self._send_to(
            self._enc.camera_image_captured_encode(
                self._boot_ms(), int(cap.wall_time * 1e6), 0, round(cap.lat_deg * 1e7), round(cap.lon_deg * 1e7),
                round(cap.alt_m * 1000), round((self.z - self.home[2]) * 1000), [1.0, 0.0, 0.0, 0.0], cap.index, 1, b"",
            ),
            None,
            compid=self._shutter_compid,
        )  # fmt: skip

    # ================================================================== wall-clock timers and streams
    def _wall_timers(self, now: float) -> None:
        self._check_data_link(now)
        if self.strict.photos_on_command and now >= self._camera_hb_due:
            hb = self._enc.heartbeat_encode(m2.MAV_TYPE_CAMERA, m2.MAV_AUTOPILOT_INVALID, 0, 0, m2.MAV_STATE_ACTIVE, 3)
            self._send_to(hb, None, compid=CAMERA_COMPID)  # the camera announces itself, as a MAVLink camera does
            self._camera_hb_due = now + 1.0
        if (
            self.armed
            and self.on_ground
            and not self._flew_since_arm
            and self._landed_at is None
            and 0 <= self._p("disarm_preflight") < now - self._armed_wall
        ):
            self._disarm("Disarmed by auto preflight disarming")
        if self.mode == FlightMode.OFFBOARD and now - self._offboard_sp_wall > self._p("offboard_loss"):
            self._status(m2.MAV_SEVERITY_WARNING, "offboard setpoints lost: Hold")
            self._set_mode(FlightMode.HOLD)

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

    _SENSORS = (
        m2.MAV_SYS_STATUS_SENSOR_3D_GYRO | m2.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m2.MAV_SYS_STATUS_SENSOR_3D_MAG
        | m2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m2.MAV_SYS_STATUS_SENSOR_GPS
        | m2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | m2.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | m2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | m2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | m2.MAV_SYS_STATUS_AHRS | m2.MAV_SYS_STATUS_SENSOR_BATTERY
    )  # fmt: skip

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


def _as_int(v: float, default: int = -1) -> int:
    """A float command / item parameter as an int; NaN, infinities and absurd values give ``default``."""
    return int(v) if math.isfinite(v) and abs(v) < 2**31 else default


def _cms(v: float) -> int:
    """m/s -> cm/s, clamped to int16 as GLOBAL_POSITION_INT needs."""
    return max(-32768, min(32767, round(v * 100)))


def launch_spots(n: int, spacing_m: float) -> list[tuple[float, float]]:
    """``n`` launch spots ``spacing_m`` apart on a grid (as square as it goes) centred on the launch
    cell's centre: the first spot nearest the centre; all on the centre when the spacing is 0."""
    if spacing_m <= 0:
        return [(0.0, 0.0)] * n
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    spots = [
        ((c - (cols - 1) / 2) * spacing_m, (r - (rows - 1) / 2) * spacing_m) for r in range(rows) for c in range(cols)
    ]
    return sorted(spots, key=lambda p: (math.hypot(*p), p))[:n]
