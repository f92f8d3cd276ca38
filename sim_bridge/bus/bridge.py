"""MAVLink -> zenoh telemetry bridge, for any MAVLink vehicle (ours, PX4 SITL or a real one).

For each connection the bridge runs one reader thread (pymavlink). It tracks every autopilot
it hears (by system id) and republishes, over zenoh:

* ``Telemetry`` on ``<prefix>/uav/<sysid>/telemetry`` at each GLOBAL_POSITION_INT (the
  vehicle's own rate, 10 Hz for PX4), combining the last HEARTBEAT (mode, armed),
  EXTENDED_SYS_STATE (landed state), SYS_STATUS / BATTERY_STATUS (battery) and
  MISSION_CURRENT / MISSION_ITEM_REACHED (progress);
* ``Capture`` on ``<prefix>/uav/<sysid>/capture`` for each CAMERA_IMAGE_CAPTURED (a MAVLink
  camera, PX4's camera_trigger) or CAMERA_FEEDBACK (ArduPilot's camera library);
* a liveliness token ``<prefix>/alive/uav/<sysid>`` from the first HEARTBEAT until heartbeats
  stop for ``heartbeat_timeout_s``, so subscribers learn at once that a vehicle is lost.

Malformed frames are counted (``bad_frames``) and skipped. Publishing happens on the reader
threads, never inside a zenoh callback.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported
from pymavlink import mavutil

from sim_bridge.bus.contract import Capture, Keys, Telemetry, encode
from sim_bridge.bus.mavlink import ConnectionFailed, open_connection, setup_signing

log = logging.getLogger(__name__)
mav = mavutil.mavlink

# PX4 custom main modes (px4_custom_mode.h) and AUTO sub-modes, for readable mode names.
_PX4_MAIN = {
    1: "manual",
    2: "altctl",
    3: "posctl",
    4: "auto",
    5: "acro",
    6: "offboard",
    7: "stabilized",
    8: "rattitude",
}
_PX4_AUTO = {1: "ready", 2: "takeoff", 3: "hold", 4: "mission", 5: "rtl", 6: "land", 8: "follow", 9: "precland"}
_LANDED = {
    mav.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    mav.MAV_LANDED_STATE_IN_AIR: "in_air",
    mav.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    mav.MAV_LANDED_STATE_LANDING: "landing",
}


#: ArduCopter's custom modes (ArduCopter/mode.h), the ones a planner meets.
_COPTER = {0: "stabilize", 2: "alt_hold", 3: "auto", 4: "guided", 5: "loiter", 6: "rtl", 9: "land", 17: "brake"}


def mode_name(autopilot: int, base_mode: int, custom_mode: int) -> str:
    """A readable mode name in the vehicle's own dialect (PX4's or ArduCopter's numbers)."""
    if autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return _COPTER.get(custom_mode, f"mode{custom_mode}")
    return px4_mode_name(base_mode, custom_mode)


def px4_mode_name(base_mode: int, custom_mode: int) -> str:
    if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return "unknown"
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = _PX4_MAIN.get(main, f"main{main}")
    return _PX4_AUTO.get(sub, f"auto{sub}") if main == 4 else name


#: What the bridge asks a vehicle to stream when it does not by itself: (message id, Hz).
STREAMS = (
    (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0),
    (mav.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
    (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
    (mav.MAVLINK_MSG_ID_MISSION_CURRENT, 1.0),
    (mav.MAVLINK_MSG_ID_GPS_RAW_INT, 1.0),
)


@dataclass
class VehicleTrack:
    sysid: int
    last_heartbeat: float = 0.0
    mode: str = "unknown"
    armed: bool = False
    landed: str = "unknown"
    battery_pct: float = -1.0
    mission_seq: int = -1
    mission_reached: int = -1
    captures: int = 0
    h_acc_m: float | None = None  # GPS_RAW_INT h_acc, where it reports one
    token: object | None = field(default=None, repr=False)
    lost: bool = False
    last_position: float = 0.0  # monotonic time of its last GLOBAL_POSITION_INT
    streams_asked: float = 0.0  # ... and of the bridge's last SET_MESSAGE_INTERVAL requests


class TelemetryBridge:
    """Republishes the vehicles behind ``connections`` (pymavlink connection strings)."""

    def __init__(
        self,
        session,
        keys: Keys,
        connections: list[str],
        heartbeat_timeout_s: float = 3.0,
        source_system: int = 250,
        signing_key: bytes | None = None,
    ) -> None:
        self.session = session
        self.signing_key = signing_key
        self.keys = keys
        self.connections = list(connections)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.source_system = source_system
        self.vehicles: dict[int, VehicleTrack] = {}
        self.bad_frames = 0
        self.no_fix = 0  # positions not republished: (0, 0), a vehicle without a fix yet
        self.published = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._publishers: dict[str, object] = {}

    # -- lifecycle
    def start(self) -> TelemetryBridge:
        """Opens every connection here, so that one that cannot be opened is said at once
        (``ConnectionFailed``, the others closed), then reads each on a thread of its own."""
        opened = []
        try:
            for url in self.connections:
                opened.append((url, self._open(url)))
        except ConnectionFailed:
            for _, conn in opened:
                conn.close()
            raise
        for url, conn in opened:
            t = threading.Thread(target=self._run, args=(conn,), name=f"bridge {url}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=3.0)
        with self._lock:
            for v in self.vehicles.values():
                self._drop_token(v)
            for p in self._publishers.values():
                p.undeclare()
            self._publishers.clear()

    def __enter__(self) -> TelemetryBridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def alive(self) -> list[int]:
        with self._lock:
            return sorted(s for s, v in self.vehicles.items() if not v.lost)

    # -- internals
    def _publisher(self, key: str):
        p = self._publishers.get(key)
        if p is None:
            p = self._publishers[key] = self.session.declare_publisher(key)
        return p

    def _drop_token(self, v: VehicleTrack) -> None:
        if v.token is not None:
            v.token.undeclare()
            v.token = None

    def _open(self, url: str):
        conn = open_connection(url, source_system=self.source_system, source_component=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        conn.mav.robust_parsing = True  # bad frames come back as BAD_DATA, never as exceptions
        if self.signing_key is not None:  # sign our heartbeats; frames not signed with the key are BAD_DATA
            setup_signing(conn.mav, self.signing_key, sign_outgoing=True)
        return conn

    def _run(self, conn) -> None:
        last_hb_out = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now - last_hb_out >= 1.0:  # udpout peers learn our address from this
                    with contextlib.suppress(OSError):
                        conn.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    last_hb_out = now
                try:
                    msg = conn.recv_match(blocking=True, timeout=0.1)
                except Exception:  # a garbled datagram can trip pymavlink's parser in odd ways
                    msg = None
                    self.bad_frames += 1
                if msg is not None:
                    self._handle(msg)
                    if msg.get_type() == "HEARTBEAT":  # once a second a vehicle: not on every message
                        self._ask_streams(conn, msg)
                self._check_lost()
        finally:
            conn.close()

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_frames += 1
            return
        sysid = msg.get_srcSystem()
        if sysid == self.source_system:
            return
        # The autopilot speaks for the vehicle; a camera is a component of its own (100 on PX4).
        if msg.get_srcComponent() != mav.MAV_COMP_ID_AUTOPILOT1 and kind != "CAMERA_IMAGE_CAPTURED":
            return
        with self._lock:
            v = self.vehicles.get(sysid)
            if v is None:
                if kind != "HEARTBEAT" or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                    return  # only an autopilot's heartbeat introduces a vehicle
                v = self.vehicles[sysid] = VehicleTrack(sysid)
            if kind == "HEARTBEAT":
                v.last_heartbeat = time.monotonic()
                v.mode = mode_name(msg.autopilot, msg.base_mode, msg.custom_mode)
                v.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                if v.token is None:
                    v.token = self.session.liveliness().declare_token(self.keys.alive_uav(sysid))
                    v.lost = False
            elif kind == "EXTENDED_SYS_STATE":
                v.landed = _LANDED.get(msg.landed_state, "unknown")
            elif kind in ("SYS_STATUS", "BATTERY_STATUS"):
                if msg.battery_remaining >= 0:
                    v.battery_pct = float(msg.battery_remaining)
            elif kind == "GPS_RAW_INT":
                h_acc = getattr(msg, "h_acc", 0)  # a MAVLink 2 extension: 0 where not sent
                v.h_acc_m = h_acc / 1e3 if 0 < h_acc <= 10_000_000 else None
            elif kind == "MISSION_CURRENT":
                v.mission_seq = int(msg.seq)
            elif kind == "MISSION_ITEM_REACHED":
                v.mission_reached = int(msg.seq)
            elif kind == "CAMERA_IMAGE_CAPTURED":
                if msg.capture_result != 1:  # a failed photo covers nothing
                    return
                self._photo(v, int(msg.image_index), msg.lat, msg.lon, msg.alt / 1e3, msg.relative_alt / 1e3)
            elif kind == "CAMERA_FEEDBACK":  # ArduPilot's report of each photo its camera took
                self._photo(v, int(msg.img_idx), msg.lat, msg.lng, float(msg.alt_msl), float(msg.alt_rel))
            elif kind == "GLOBAL_POSITION_INT":
                v.last_position = time.monotonic()
                if msg.lat == 0 and msg.lon == 0:  # no position yet (ArduPilot before its EKF has an origin)
                    self.no_fix += 1
                    return
                try:
                    tel = Telemetry(
                        sysid=sysid,
                        time_s=time.time(),
                        lat=msg.lat / 1e7,
                        lon=msg.lon / 1e7,
                        alt_m=msg.alt / 1e3,
                        rel_alt_m=msg.relative_alt / 1e3,
                        vx=msg.vx / 100,
                        vy=msg.vy / 100,
                        vz=msg.vz / 100,
                        heading_deg=(msg.hdg / 100) % 360 if msg.hdg != 65535 else 0.0,
                        battery_pct=v.battery_pct,
                        mode=v.mode,
                        armed=v.armed,
                        landed=v.landed,
                        mission_seq=v.mission_seq,
                        mission_reached=v.mission_reached,
                        captures=v.captures,
                        h_acc_m=v.h_acc_m,
                    )
                except ValueError:  # out-of-range values from a confused vehicle: skip the sample
                    self.bad_frames += 1
                    return
                self._publisher(self.keys.telemetry(sysid)).put(encode(tel))
                self.published += 1

    def _ask_streams(self, conn, msg) -> None:
        """Ask a vehicle heard on ``conn`` for the messages the bridge republishes when they do not
        come by themselves (ArduPilot streams nothing on a port until asked; PX4 streams at once):
        SET_MESSAGE_INTERVAL per message, every few seconds until positions flow."""
        with self._lock:
            v = self.vehicles.get(msg.get_srcSystem())
            now = time.monotonic()
            if v is None or now - v.last_position < 2.0 or now - v.streams_asked < 3.0:
                return
            v.streams_asked = now
        for msg_id, hz in STREAMS:
            with contextlib.suppress(OSError):
                conn.mav.command_long_send(v.sysid, mav.MAV_COMP_ID_AUTOPILOT1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           msg_id, 1e6 / hz, 0, 0, 0, 0, 0)  # fmt: skip

    def _photo(self, v: VehicleTrack, index: int, lat_e7: int, lon_e7: int, alt_m: float, rel_alt_m: float) -> None:
        """Publish one photo of vehicle ``v`` (under the lock): where and how high it was taken."""
        v.captures += 1
        # A camera that does not number its images (-1) gets numbers of our own, far from its.
        index = index if index >= 0 else 2**30 + v.captures
        try:
            cap = Capture(sysid=v.sysid, image_index=index, lat=lat_e7 / 1e7, lon=lon_e7 / 1e7, alt_m=alt_m,
                          time_s=time.time(), rel_alt_m=rel_alt_m)  # fmt: skip
        except ValueError:  # "unknown" positions (INT32_MAX) and the like: counted, skipped
            self.bad_frames += 1
            return
        self._publisher(self.keys.capture(v.sysid)).put(encode(cap))
        self.published += 1

    def _check_lost(self) -> None:
        now = time.monotonic()
        with self._lock:
            for v in self.vehicles.values():
                if not v.lost and now - v.last_heartbeat > self.heartbeat_timeout_s:
                    v.lost = True
                    self._drop_token(v)
                    log.warning("vehicle %d lost: no heartbeat for %.1f s", v.sysid, self.heartbeat_timeout_s)


def run_bridge(
    keys: Keys,
    connections: list[str],
    stop: threading.Event,
    *,
    listen: list[str] | tuple[str, ...] = (),
    connect: list[str] | tuple[str, ...] = (),
    config_file: str | None = None,
    report_every_s: float = 5.0,
    out=print,
    signing_key: bytes | None = None,
) -> int:
    """``planner bridge``: republish any MAVLink vehicles on zenoh until ``stop`` is set.

    For vehicles that ``planner sim`` did not start (PX4 SITL, a real fleet): give it a link the
    planner does not use (a vehicle's PX4 onboard instance, 14280 + i in SITL, or a router's
    extra endpoint), since a PX4 UDP port answers one client only.
    """
    from sim_bridge.bus.contract import open_session

    with open_session(listen=list(listen), connect=list(connect), config_file=config_file) as session:
        bridge = TelemetryBridge(session, keys, connections, signing_key=signing_key).start()  # ConnectionFailed
        try:
            out(f"bridging {len(connections)} MAVLink connection(s) to zenoh under {keys.telemetry()}", flush=True)
            while not stop.wait(report_every_s):
                out(f"bridge: vehicles alive {bridge.alive()}, {bridge.published} messages, "
                    f"{bridge.bad_frames} bad frames", flush=True)  # fmt: skip
        finally:
            bridge.stop()
    return 0
