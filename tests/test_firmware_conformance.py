"""Our software autopilots against the real ones: the same scripted MAVLink exchange, the same answer.

Each row of docs/AUTOPILOTS.md's conformance table is one probe here: it speaks to a vehicle over
pymavlink exactly as a ground station would and returns what came back, reduced to what the
service relies on. It runs against our personality (``Px4Uav`` / ``ArduCopterUav``, strict) and
against the firmware (PX4 v1.14 SITL, ArduCopter 4.6 SITL, configured as sim_bridge.vehicles.firmware
starts them), and the two answers must be equal, or differ only as the table says and why.
Without the firmware (``HDWDRL_PX4_SITL`` / ``HDWDRL_ARDUPILOT_SITL``) the tests skip.
"""

from __future__ import annotations

import math
import os
import struct
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import ClassVar

import pytest
from conftest import variant

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from sim_bridge.vehicles.ardupilot import ArduCopterUav
from sim_bridge.vehicles.firmware import ARDUPILOT, PX4, FirmwareVehicle, available, locate
from sim_bridge.vehicles.px4 import Px4Uav

m2 = mavutil.mavlink
OURS_PORT, REAL_BASE = 39180, 39580  # this module's ports (tests/conftest.py OWN_PORTS)


class Peer:
    """A ground station's view of one vehicle: commands with their ACK, parameters, messages."""

    def __init__(self, url: str, bytewise_ints: bool) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=190)
        self.bytewise_ints = bytewise_ints  # PX4 carries INT32 parameters' bytes in the float
        self.target = 1

    def close(self) -> None:
        self.conn.close()

    def recv(self, kinds: list[str] | str, timeout: float, cond: Callable | None = None):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.conn.recv_match(type=kinds, blocking=True, timeout=0.1)
            if msg is not None and msg.get_srcSystem() == self.target and (cond is None or cond(msg)):
                return msg
        return None

    def heartbeat(self, timeout: float = 30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.conn.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = self.recv("HEARTBEAT", 0.5, lambda m: m.get_srcComponent() == 1)
            if hb is not None:
                return hb
        return None

    def command(self, cmd: int, *params: float, timeout: float = 3.0) -> int | None:
        p = [*map(float, params), *[0.0] * (7 - len(params))]
        for _ in range(3):
            self.conn.mav.command_long_send(self.target, 1, cmd, 0, *p)
            ack = self.recv("COMMAND_ACK", timeout / 3, lambda m: m.command == cmd)
            if ack is not None:
                return int(ack.result)
        return None

    def param(self, name: str) -> tuple[float, int] | None:
        for _ in range(3):
            self.conn.mav.param_request_read_send(self.target, 1, name.encode(), -1)
            msg = self.recv("PARAM_VALUE", 1.0, lambda m: m.param_id == name)
            if msg is not None:
                value = msg.param_value
                if self.bytewise_ints and msg.param_type == m2.MAV_PARAM_TYPE_INT32:
                    value = struct.unpack("<i", struct.pack("<f", value))[0]
                return float(value), int(msg.param_type)
        return None


def _real(kind: str, speedup: float) -> Iterator[Peer]:
    mission = variant("small")
    with tempfile.TemporaryDirectory(prefix="conformance-") as tmp:
        v = FirmwareVehicle(kind, locate(kind), mission, 0, REAL_BASE, speedup, (0.0, 0.0), Path(tmp), sysid=1)
        v.start()
        peer = Peer(v.bridge_url if kind == ARDUPILOT else v.service_url, bytewise_ints=kind == PX4)
        try:
            assert peer.heartbeat() is not None, v.failure()
            yield peer
        finally:
            peer.close()
            v.stop()


def _ours(cls) -> Iterator[Peer]:
    uav = cls(variant("small"), 1, port=OURS_PORT, send_to_client=False, strict=True, speedup=5.0).start()
    peer = Peer(f"udpout:127.0.0.1:{OURS_PORT}", bytewise_ints=cls is Px4Uav)
    try:
        assert peer.heartbeat() is not None
        yield peer
    finally:
        peer.close()
        uav.stop()


@pytest.fixture(scope="module")
def real_px4() -> Iterator[Peer]:
    if not available(PX4):
        pytest.skip("no PX4 SITL: set HDWDRL_PX4_SITL (docs/AUTOPILOTS.md)")
    yield from _real(PX4, 1.0)


@pytest.fixture(scope="module")
def real_ardupilot() -> Iterator[Peer]:
    if not available(ARDUPILOT):
        pytest.skip("no ArduCopter SITL: set HDWDRL_ARDUPILOT_SITL (docs/AUTOPILOTS.md)")
    yield from _real(ARDUPILOT, 5.0)


@pytest.fixture(params=["px4", "ardupilot"])
def vehicles(request) -> Iterator[tuple[Peer, Peer]]:
    real = request.getfixturevalue(f"real_{request.param}")
    cls = Px4Uav if request.param == "px4" else ArduCopterUav
    for ours in _ours(cls):
        yield ours, real


# ------------------------------------------------------------------ probes: what comes back


def identity(peer: Peer) -> dict:
    hb = peer.heartbeat()
    return {"autopilot": hb.autopilot, "type": hb.type, "custom_mode": bool(hb.base_mode & 1)}


def unknown_command(peer: Peer) -> dict:
    return {"result": peer.command(31999)}


def failsafe_params(peer: Peer) -> dict:
    names = ("NAV_DLL_ACT", "COM_DL_LOSS_T") if peer.bytewise_ints else ("FS_GCS_ENABLE",)
    return {n: peer.param(n) for n in names}


#: Parameters both personalities publish under the autopilot's own names (ours' SIM_* are ours).
SHARED_PARAMS = {
    "px4": ("MAV_SYS_ID", "MPC_XY_CRUISE", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN",
            "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "NAV_DLL_ACT", "COM_DL_LOSS_T", "COM_FAIL_ACT_T"),
    "ardupilot": ("SYSID_THISMAV", "FRAME_CLASS", "WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN",
                  "LAND_SPEED", "RTL_ALT", "DISARM_DELAY", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "SYSID_MYGCS"),
}  # fmt: skip


def param_types(peer: Peer) -> dict:
    """How each shared parameter is stored (PARAM_VALUE's type): what a ground station's
    PARAM_SET must carry. The values are the vehicles' own (ours fly the mission's tuning)."""
    names = SHARED_PARAMS["px4" if peer.bytewise_ints else "ardupilot"]
    return {n: (got[1] if (got := peer.param(n)) else None) for n in names}


def missing_param(peer: Peer) -> dict:
    """A parameter the vehicle does not have: no PARAM_VALUE (both autopilots stay silent)."""
    return {"NO_SUCH_PARAM": peer.param("NO_SUCH_PARAM")}


def home_position(peer: Peer) -> dict:
    """REQUEST_MESSAGE HOME_POSITION once the vehicle has a position: accepted and answered."""
    result, home = None, None
    end = time.monotonic() + 60
    while time.monotonic() < end and home is None:
        result = peer.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_HOME_POSITION)
        home = peer.recv("HOME_POSITION", 2.0)
    return {"result": result, "answered": home is not None}


def camera(peer: Peer) -> dict:
    return {
        "image_start_capture": peer.command(m2.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1),
        "digicam_control": peer.command(m2.MAV_CMD_DO_DIGICAM_CONTROL, 0, 0, 0, 0, 1),
    }


def param_set_as_float(peer: Peer) -> dict:
    """PARAM_SET of an integer parameter sent as REAL32 (what a ground station that always sends
    floats does), then read back: ArduPilot stores the value in the parameter's own type."""
    name, value = ("NAV_DLL_ACT", 1.0) if peer.bytewise_ints else ("RTL_ALT", 6200.0)
    before = peer.param(name)
    peer.conn.mav.param_set_send(peer.target, 1, name.encode(), value, m2.MAV_PARAM_TYPE_REAL32)
    echo = peer.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == name)
    after = peer.param(name)
    if before is not None:  # leave the vehicle as it was
        peer.conn.mav.param_set_send(peer.target, 1, name.encode(), before[0], before[1])
        peer.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == name)
    return {"echoed": echo is not None, "after": after}


def _upload(peer: Peer, count: int, mtype: int, send: Callable[[int], None]) -> int | None:
    """The mission protocol's upload as a ground station runs it: MISSION_COUNT (again while no
    item was asked for), each requested item by ``send(seq)``, until the MISSION_ACK (its type)."""
    peer.conn.mav.mission_count_send(peer.target, 1, count, mtype)
    sent: set[int] = set()
    end = time.monotonic() + 15
    while time.monotonic() < end:
        msg = peer.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 1.0,
                        lambda m: m.mission_type == mtype)  # fmt: skip
        if msg is None:
            if not sent:
                peer.conn.mav.mission_count_send(peer.target, 1, count, mtype)
        elif msg.get_type() == "MISSION_ACK":
            return msg.type
        elif msg.seq < count:
            send(msg.seq)
            sent.add(msg.seq)
    return None


def mission_round_trip(peer: Peer) -> dict:
    """Upload three waypoints (MISSION_COUNT, MISSION_REQUEST_INT answered item by item), then
    download them: the ACK, the count that comes back, and whether item 0 is what was sent (PX4)
    or the vehicle's home in its place (ArduPilot)."""
    home = None
    end = time.monotonic() + 60
    while home is None and time.monotonic() < end:  # item 0 is compared with it: a home first
        peer.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_HOME_POSITION)
        home = peer.recv("HOME_POSITION", 2.0)
    lat0, lon0 = home.latitude, home.longitude
    items = [(lat0 + 4000 * (k + 1), lon0, 30.0) for k in range(3)]  # 44 m apart, north of home
    frame, mtype = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_MISSION_TYPE_MISSION

    def send(seq: int) -> None:
        lat, lon, alt = items[seq]
        peer.conn.mav.mission_item_int_send(peer.target, 1, seq, frame, m2.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                            0, 0, 0, math.nan, lat, lon, alt, mtype)  # fmt: skip

    ack = _upload(peer, len(items), mtype, send)
    peer.conn.mav.mission_request_list_send(peer.target, 1, mtype)
    count = peer.recv("MISSION_COUNT", 3.0)
    first = None
    if count is not None and count.count:
        for _ in range(3):
            peer.conn.mav.mission_request_int_send(peer.target, 1, 0, mtype)
            if (first := peer.recv("MISSION_ITEM_INT", 1.0, lambda m: m.seq == 0)) is not None:
                break
        peer.conn.mav.mission_ack_send(peer.target, 1, m2.MAV_MISSION_ACCEPTED, mtype)
    item0 = None if first is None else ("as sent" if abs(first.x - items[0][0]) < 10 else
                                        "home" if abs(first.x - lat0) < 10 else f"other {first.x}")  # fmt: skip
    return {"ack": ack, "count": None if count is None else count.count, "item0": item0}


def fence_round_trip(peer: Peer) -> dict:
    """The service's geofence upload as a ground station makes it: a four-vertex inclusion
    polygon 300 m around home by the mission protocol (MAV_MISSION_TYPE_FENCE); the ACK, the
    count a download gives back, and the settings that decide what a breach does (PX4:
    GF_ACTION; ArduCopter: FENCE_ENABLE, FENCE_TYPE, FENCE_ACTION)."""
    home = None
    end = time.monotonic() + 60
    while home is None and time.monotonic() < end:
        peer.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_HOME_POSITION)
        home = peer.recv("HOME_POSITION", 2.0)
    d = round(300.0 / 111_320.0 * 1e7)  # degE7: about 300 m of latitude
    corners = [(home.latitude - d, home.longitude - 2 * d), (home.latitude - d, home.longitude + 2 * d),
               (home.latitude + d, home.longitude + 2 * d), (home.latitude + d, home.longitude - 2 * d)]  # fmt: skip
    mtype, vertex = m2.MAV_MISSION_TYPE_FENCE, m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION

    def send(seq: int) -> None:
        lat, lon = corners[seq]
        peer.conn.mav.mission_item_int_send(peer.target, 1, seq, m2.MAV_FRAME_GLOBAL, vertex, 0, 1,
                                            len(corners), 0, 0, 0, lat, lon, 0, mtype)  # fmt: skip

    ack = _upload(peer, len(corners), mtype, send)
    peer.conn.mav.mission_request_list_send(peer.target, 1, mtype)
    count = peer.recv("MISSION_COUNT", 3.0, lambda m: m.mission_type == mtype)
    if count is not None:
        peer.conn.mav.mission_ack_send(peer.target, 1, m2.MAV_MISSION_ACCEPTED, mtype)
    names = ("GF_ACTION",) if peer.bytewise_ints else ("FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION")
    return {"ack": ack, "count": None if count is None else count.count, **{n: peer.param(n) for n in names}}


def guided_mode(peer: Peer) -> dict:
    """DO_SET_MODE to the mode the service flies in (ArduCopter GUIDED, PX4 Hold), on the ground,
    and the mode the next HEARTBEAT names; then NAV_TAKEOFF while still disarmed."""
    from sim_bridge.bus.bridge import mode_name

    px4 = peer.bytewise_ints
    custom = (4, 3) if px4 else (4, 0)  # PX4: AUTO (4) . LOITER (3); ArduCopter: GUIDED (4)
    result = peer.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *custom)
    time.sleep(0.5)
    hb = peer.heartbeat()
    name = mode_name(hb.autopilot, hb.base_mode, hb.custom_mode)
    takeoff = peer.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 20.0)
    time.sleep(0.5)
    hb = peer.heartbeat()
    after = mode_name(hb.autopilot, hb.base_mode, hb.custom_mode)
    peer.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *custom)  # as it was, for the next probe
    return {"set_mode": result, "mode": name, "takeoff_disarmed": takeoff, "mode_after": after,
            "armed_after": bool(hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED)}  # fmt: skip


def change_speed(peer: Peer) -> dict:
    return {"result": peer.command(m2.MAV_CMD_DO_CHANGE_SPEED, 1, 15, -1)}


class Watch:
    """What a ground station sees while a vehicle flies: its position, mode names in the order
    they came (repeats folded), the mission items it reached and the ones it named current."""

    KINDS: ClassVar[list[str]] = [
        "HEARTBEAT",
        "GLOBAL_POSITION_INT",
        "MISSION_ITEM_REACHED",
        "MISSION_CURRENT",
        "COMMAND_ACK",
    ]

    def __init__(self, peer: Peer) -> None:
        self.peer, self.pos, self.armed = peer, None, False
        self.modes: list[str] = []
        self.reached: list[int] = []
        self.current: list[int] = []
        self._beat = 0.0
        for msgid, hz in ((m2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10), (m2.MAVLINK_MSG_ID_MISSION_CURRENT, 2)):
            peer.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / hz)

    def until(self, done: Callable[[], bool], timeout: float, tick: Callable[[], None] | None = None) -> bool:
        """Read until ``done()`` (True) or ``timeout`` (False); ``tick`` is called about 5 times
        a second meanwhile (a setpoint stream)."""
        from sim_bridge.bus.bridge import mode_name

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if time.monotonic() - self._beat > 1.0:  # a ground station's heartbeat, once a second
                self.peer.conn.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self._beat = time.monotonic()
            if tick is not None:
                tick()
            msg = self.peer.recv(self.KINDS, 0.2)
            kind = None if msg is None else msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.armed = bool(msg.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED)
                name = mode_name(msg.autopilot, msg.base_mode, msg.custom_mode)
                if not self.modes or self.modes[-1] != name:
                    self.modes.append(name)
            elif kind == "GLOBAL_POSITION_INT":
                self.pos = msg
            elif kind == "MISSION_ITEM_REACHED" and (not self.reached or self.reached[-1] != msg.seq):
                self.reached.append(msg.seq)
            elif kind == "MISSION_CURRENT" and (not self.current or self.current[-1] != msg.seq):
                self.current.append(msg.seq)
            if done():
                return True
        return False

    def metres_from(self, lat: int, lon: int) -> float:
        if self.pos is None:
            return math.inf
        north = (self.pos.lat - lat) * 1.113195e-2
        east = (self.pos.lon - lon) * 1.113195e-2 * math.cos(math.radians(lat * 1e-7))
        return math.hypot(north, east)

    def phase(self) -> list[str]:
        """The modes seen since the last call (the one it was in first)."""
        out, self.modes = self.modes, self.modes[-1:]
        return out


def flight(peer: Peer) -> dict:
    """A sortie flown as the service flies one (planner/mavlink_out.py): take-off to the mission
    height, a DO_REPOSITION 40 m north, a SET_POSITION_TARGET_GLOBAL_INT stream 40 m east (in
    the vehicle's mode, then PX4 in Offboard), a two-waypoint mission started by MISSION_START (the
    service's fallback steering, MISSION_START asked again while PX4 is still checking the upload),
    then RTL until landed and disarmed. What is compared: each
    command's ACK, whether the vehicle got where it was sent, the modes it named on the way, the
    mission items it reported reached and current (numbered from the first uploaded waypoint),
    and where it landed."""
    px4 = peer.bytewise_ints
    height = variant("small").uav.altitude_m
    home = None
    end = time.monotonic() + 60
    while home is None and time.monotonic() < end:
        peer.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_HOME_POSITION)
        home = peer.recv("HOME_POSITION", 2.0)
    lat0, lon0, alt0 = home.latitude, home.longitude, home.altitude / 1000.0
    w = Watch(peer)
    out: dict = {}
    if not px4:
        peer.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
    arm, end = None, time.monotonic() + 90
    while arm != m2.MAV_RESULT_ACCEPTED and time.monotonic() < end:  # the firmware's estimator converging
        arm = peer.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if arm != m2.MAV_RESULT_ACCEPTED:
            time.sleep(1.0)
    w.until(lambda: w.armed, 5)
    w.phase()
    takeoff_alt = height if not px4 else alt0 + height  # above home (ArduCopter), AMSL (PX4)
    takeoff = peer.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, takeoff_alt)
    # PX4 SIH ends its take-off about 2 m short of the target (the estimator's height above home)
    up = lambda: w.pos is not None and w.pos.relative_alt > (height - 3.0) * 1000  # noqa: E731
    climbed = w.until(lambda: up() and w.modes[-1] != "takeoff", 90)  # PX4 names Hold at the top
    out["takeoff"] = {"arm": arm, "ack": takeoff, "climbed": climbed, "modes": w.phase()}

    lat1 = lat0 + 3600  # 40 m north
    peer.conn.mav.command_int_send(peer.target, 1, m2.MAV_FRAME_GLOBAL, m2.MAV_CMD_DO_REPOSITION, 0, 0,
                                   10.0, float(m2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), 0, math.nan,
                                   lat1, lon0, alt0 + height)  # fmt: skip
    ack = peer.recv("COMMAND_ACK", 3.0, lambda m: m.command == m2.MAV_CMD_DO_REPOSITION)
    there = w.until(lambda: w.metres_from(lat1, lon0) < 2.0, 60)
    held = w.pos is not None and abs(w.pos.relative_alt / 1000 - height) < 2.0
    out["reposition"] = {"ack": None if ack is None else ack.result, "arrived": there, "height_held": held,
                         "modes": w.phase()}  # fmt: skip

    # SET_POSITION_TARGET_GLOBAL_INT, a position-only stream at 5 Hz, 40 m east: first in the mode
    # the vehicle is in (PX4 Hold ignores it; ArduCopter GUIDED flies it), then PX4 in Offboard.
    lon2 = lon0 + round(3600 / math.cos(math.radians(lat1 * 1e-7)))
    mask = 0b110111111000  # position only (velocity, acceleration, yaw, yaw rate ignored)

    def setpoint() -> None:
        target = (lat1, lon2, alt0 + height, 0, 0, 0, 0, 0, 0, 0, 0)
        peer.conn.mav.set_position_target_global_int_send(0, peer.target, 1, m2.MAV_FRAME_GLOBAL_INT, mask, *target)

    moved = w.until(lambda: w.metres_from(lat1, lon0) > 10.0, 4.0, tick=setpoint)
    offboard = None
    if px4 and not moved:
        offboard = peer.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)  # OFFBOARD
    arrived = w.until(lambda: w.metres_from(lat1, lon2) < 2.0, 30.0, tick=setpoint)
    # the stream goes on past a heartbeat: the mode it flew in is named whether the 40 m took
    # more or less than one heartbeat period (a fast leg on an idle machine named none)
    w.until(lambda: False, 2.0, tick=setpoint)
    out["position_target"] = {"moved_in_its_mode": moved, "offboard": offboard, "arrived": arrived,
                              "modes": w.phase()}  # fmt: skip
    if px4:  # back to Hold for the mission part, as the service would find it
        peer.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
        w.until(lambda: w.modes[-1] == "hold", 3.0)
        w.phase()

    offset = 0 if px4 else 1  # ArduPilot's item 0 is home: the waypoints follow it
    points = [(lat1 + 3600, lon0), (lat1 + 3600, lon0 + 4800)]
    items = [(lat0, lon0)] * offset + points
    mtype, frame = m2.MAV_MISSION_TYPE_MISSION, m2.MAV_FRAME_GLOBAL_INT
    peer.conn.mav.mission_count_send(peer.target, 1, len(items), mtype)
    upload, end = None, time.monotonic() + 15
    while upload is None and time.monotonic() < end:
        msg = peer.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 1.0)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            upload = msg.type
        elif msg.seq < len(items):
            lat, lon = items[msg.seq]
            peer.conn.mav.mission_item_int_send(peer.target, 1, msg.seq, frame, m2.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                0, 0, 0, math.nan, lat, lon, alt0 + height, mtype)  # fmt: skip
    w.reached, w.current = [], []
    start, end = None, time.monotonic() + 2.0  # PX4 refuses it until it has checked the upload
    while start != m2.MAV_RESULT_ACCEPTED and time.monotonic() < end:
        start = peer.command(m2.MAV_CMD_MISSION_START, 0, 0)
    last = len(items) - 1
    flown = w.until(lambda: last in w.reached and w.metres_from(*points[-1]) < 3.0, 90)
    w.until(lambda: False, 2)
    out["mission"] = {"upload": upload, "start": start, "flown": flown, "modes": w.phase(),
                      "reached": [s - offset for s in w.reached if s >= offset],
                      "current": [s - offset for s in w.current if s >= offset]}  # fmt: skip

    rtl = peer.command(m2.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    landed = w.until(lambda: not w.armed, 180)
    w.until(lambda: False, 2)  # the mode it names once disarmed
    out["rtl"] = {"ack": rtl, "disarmed": landed, "home_within_3m": w.metres_from(lat0, lon0) < 3.0,
                  "modes": w.phase()}  # fmt: skip
    return out


#: A deliberate difference: PX4 stores a mistyped PARAM_SET's float bytes as the integer (1.0 as
#: REAL32 makes NAV_DLL_ACT 1065353216: the firmware README saw TRIG_INTERFACE so); ours refuses it
#: with a STATUSTEXT, so that a test double never hides a ground station's encoding bug.
DELIBERATE_PX4_MISTYPED_SET = "PX4 takes a mistyped PARAM_SET's bytes; ours refuses it (deliberate)"

PROBES = [identity, unknown_command, failsafe_params, param_types, missing_param, home_position, camera, change_speed,
          guided_mode, param_set_as_float, mission_round_trip, fence_round_trip, flight]  # fmt: skip


@pytest.mark.parametrize("probe", PROBES, ids=[p.__name__ for p in PROBES])
def test_our_autopilot_answers_as_the_firmware_does(vehicles, probe) -> None:
    """The probe's answer from our personality equals the firmware's (docs/AUTOPILOTS.md,
    'Conformance': each row, and each deliberate difference with its reason)."""
    ours, real = vehicles
    if probe is param_set_as_float and ours.bytewise_ints:
        pytest.xfail(DELIBERATE_PX4_MISTYPED_SET)
    got_ours, got_real = probe(ours), probe(real)
    print(f"CONFORMANCE {probe.__name__}: ours {got_ours} real {got_real}")
    assert got_ours == got_real
