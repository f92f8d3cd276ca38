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

The class is one, its capabilities are not: each lives in a module of its own, as a mixin this
class is made of (MAVSDK-Python's one module per capability): ``commands`` (COMMAND_LONG/INT,
arming, take-off, reposition, modes, the camera), ``params`` (parameters and PARAM_*), ``auto``
(the mission server's wiring and mission execution), ``failsafe`` (the GCS-loss failsafe) and
``streams`` (heartbeat and telemetry messages); ``common`` holds what they share. Here: the
links and their receive loop, the dispatch table, the clock and the flight step.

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
import logging
import math
import random
import select
import threading
import time
from collections.abc import Callable
from typing import ClassVar

from sim_bridge.vehicles.airframe import Airframe, Capture
from sim_bridge.vehicles.auto import MissionFlight
from sim_bridge.vehicles.commands import Commands
from sim_bridge.vehicles.common import (
    CAMERA_COMPID,
    COMPID,
    FlightMode,
    Param,
    Strict,
    UavState,
    m2,
)
from sim_bridge.vehicles.failsafe import DataLinkFailsafe, Geofence
from sim_bridge.vehicles.link import Address, MavlinkLink, Received, Sender, mavlink2
from sim_bridge.vehicles.params import Parameters
from sim_bridge.vehicles.streams import Streams
from sim_bridge.world.mission import Mission

__all__ = ["MavlinkVehicle", "launch_spots"]

log = logging.getLogger(__name__)


_Stream = tuple[float | None, float]  # (interval_s or None when off, next due on the wall clock)


class MavlinkVehicle(Commands, Parameters, MissionFlight, DataLinkFailsafe, Geofence, Streams, Airframe, abc.ABC):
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
        gcs_client_port, onboard_client_port: where those links send (default: PX4's, 14550 and
            14030 + instance; sim_bridge.vehicles.px4.port_layout moves them with the base port).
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
        gcs_client_port: int | None = None,
        onboard_client_port: int | None = None,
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
        self.gcs_instance: int | None = None  # which of ``instances`` is the GCS link
        if gcs_port is not None:
            gcs_to = self.GCS_CLIENT_PORT if gcs_client_port is None else gcs_client_port
            self.gcs_instance = len(self.instances)
            self.instances.append(((host, gcs_port), ("127.0.0.1", gcs_to)))
        if onboard_port is not None:
            onboard_to = onboard_client_port
            if onboard_to is None:
                onboard_to = self.ONBOARD_CLIENT_PORT + self.instance
            self.instances.append(((host, onboard_port), ("127.0.0.1", onboard_to)))
        self._enc = m2.MAVLink(None, srcSystem=sysid, srcComponent=COMPID)  # message factory only
        self.handler_errors = 0  # messages whose handling raised (a bug, logged; the vehicle carries on)

        self.params: dict[str, Param] = {p.name: p for p in self._param_table()}
        self._param_values: dict[str, float] = {p.name: p.default for p in self.params.values()}
        self.cruise_speed = self._p("xy_cruise")

        self.mission_server = self._make_mission_server(
            max_mission_items, (2 if drop_rate > 0 else 0) if final_ack_repeats is None else final_ack_repeats
        )
        #: The geofence as uploaded (failsafe.Geofence): (inclusion polygons, exclusion polygons,
        #: circles as (inclusion, x, y, radius)), local metres; breaches counted.
        self.fence_shapes: tuple[list, list, list] = ([], [], [])
        self.fence_breached = False
        self.fence_breaches = 0
        self.mission_server.on_fence = self._on_fence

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
        for k, ((_, port), client) in enumerate(self.instances[1:], start=1):
            if client is not None and k == self.gcs_instance:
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

    #: Whether a PARAM_SET must carry the parameter's own type (else its value is taken as sent).
    _PARAM_SET_TYPE_CHECKED = True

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

    def _on_ping(self, msg, sender: Sender) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request (a reply would carry our id)
            self._send_to(self._enc.ping_encode(msg.time_usec, msg.seq, sender.sysid, sender.compid), sender.address)

    def _on_timesync(self, msg, sender: Sender) -> None:
        if msg.tc1 == 0:
            self._send_to(self._enc.timesync_encode(time.monotonic_ns(), msg.ts1), sender.address)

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
        self._check_fence()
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

    _SENSORS = (
        m2.MAV_SYS_STATUS_SENSOR_3D_GYRO | m2.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m2.MAV_SYS_STATUS_SENSOR_3D_MAG
        | m2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m2.MAV_SYS_STATUS_SENSOR_GPS
        | m2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | m2.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | m2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | m2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | m2.MAV_SYS_STATUS_AHRS | m2.MAV_SYS_STATUS_SENSOR_BATTERY
    )  # fmt: skip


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
