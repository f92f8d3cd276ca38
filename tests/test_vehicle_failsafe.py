"""The software UAV's data-link-loss failsafe and its client table, as a pilot would meet them.

PX4 (NAV_DLL_ACT / COM_DL_LOSS_T, commander's dataLinkCheck and failsafe.cpp) and ArduCopter
(FS_GCS_ENABLE / FS_GCS_TIMEOUT / SYSID_MYGCS, events.cpp failsafe_gcs_check): both off by
default, both armed only once a ground station has been heard, both on the wall clock. Network
tests run on 127.0.0.1, ports 31100-31199 of this project's share.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time

from conftest import wait_until

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from planner.mavlink_out import PLANNER_SYSID, VehicleLink
from sim_bridge.vehicles.ardupilot import ArduCopterUav
from sim_bridge.vehicles.common import FlightMode
from sim_bridge.vehicles.link import PEER_ACTIVE_S, MavlinkLink
from sim_bridge.vehicles.px4 import Px4Uav

m2 = mavutil.mavlink
OK = m2.MAV_RESULT_ACCEPTED


class _Observer:
    """A pymavlink client that watches a vehicle without being a ground station: it announces
    itself as an onboard controller, whose heartbeats keep no data link alive."""

    def __init__(self, port: int) -> None:
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, source_component=191)
        self.c.mav.heartbeat_send(m2.MAV_TYPE_ONBOARD_CONTROLLER, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.texts: list[str] = []
        self.modes: list[int] = []

    def pump(self, timeout: float = 0.05) -> None:
        m = self.c.recv_match(blocking=True, timeout=timeout)
        while m is not None:
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.modes.append(m.custom_mode)
            m = self.c.recv_match(blocking=False)

    def until(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump()
            if pred():
                return True
        return pred()

    def close(self) -> None:
        self.c.close()


def _airborne(uav: Px4Uav, link: VehicleLink) -> None:
    assert link.arm() == OK
    assert link.takeoff(uav.frame.alt0_m + 20.0) == OK
    assert wait_until(lambda: uav.state().in_air and uav.state().agl_m > 19.9, 20.0, poll=0.01)


def test_px4_failsafe_is_off_by_default_and_only_says_the_link_is_lost(small) -> None:
    """A fresh PX4 (NAV_DLL_ACT 0, COM_DL_LOSS_T 10 s) whose ground station goes quiet keeps
    flying what it was flying; it only reports 'Connection to ground station lost'."""
    uav = Px4Uav(small, 1, send_to_client=False)
    assert uav.param("NAV_DLL_ACT") == 0 and uav.param("COM_DL_LOSS_T") == 10
    uav.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    uav.command(m2.MAV_CMD_NAV_TAKEOFF)
    uav.advance(30.0)
    assert uav.mode == FlightMode.HOLD and not uav.on_ground
    uav._gcs_seen = 100.0
    uav._check_data_link(111.0)
    assert uav.data_link_lost and uav.mode == FlightMode.HOLD and uav.dll_events == 0


def test_px4_failsafe_acts_after_the_timeout_not_before_and_never_before_a_gcs_was_heard(small) -> None:
    """NAV_DLL_ACT 2: no ground station ever heard, nothing happens; heard once, the vehicle
    keeps its mode until COM_DL_LOSS_T has passed without a GCS heartbeat, holds COM_FAIL_ACT_T
    (5 s by default) for the pilot to notice, then returns; with COM_FAIL_ACT_T 0 it returns at
    once. In Land the loss is ignored (the landing goes on)."""
    uav = Px4Uav(small, 1, send_to_client=False)
    uav.set_param("NAV_DLL_ACT", 2)
    uav.set_param("COM_DL_LOSS_T", 5)
    uav.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    uav.command(m2.MAV_CMD_NAV_TAKEOFF)
    uav.advance(30.0)
    uav._check_data_link(time.monotonic() + 1000)
    assert not uav.data_link_lost  # no GCS yet: nothing to lose
    uav._gcs_seen = 100.0
    uav._check_data_link(104.99)
    assert uav.mode == FlightMode.HOLD and not uav.data_link_lost
    uav._check_data_link(105.01)
    assert uav.data_link_lost and uav.mode == FlightMode.HOLD and uav.dll_events == 1  # the delay
    uav._check_data_link(109.99)
    assert uav.mode == FlightMode.HOLD
    uav._check_data_link(110.02)
    assert uav.mode == FlightMode.RTL
    at_once = Px4Uav(small, 3, send_to_client=False)
    at_once.set_param("NAV_DLL_ACT", 2)
    at_once.set_param("COM_FAIL_ACT_T", 0)
    at_once.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    at_once.command(m2.MAV_CMD_NAV_TAKEOFF)
    at_once.advance(30.0)
    at_once._gcs_seen = 100.0
    at_once._check_data_link(110.01)
    assert at_once.mode == FlightMode.RTL
    landing = Px4Uav(small, 2, send_to_client=False)
    landing.set_param("NAV_DLL_ACT", 1)
    landing.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    landing.command(m2.MAV_CMD_NAV_TAKEOFF)
    landing.advance(30.0)
    landing.command(m2.MAV_CMD_NAV_LAND)
    landing._gcs_seen = 100.0
    landing._check_data_link(120.0)
    assert landing.data_link_lost and landing.mode == FlightMode.LAND and landing.dll_events == 0


def test_px4_returns_when_the_planner_falls_silent_and_says_so(small) -> None:
    """Over MAVLink: NAV_DLL_ACT and COM_DL_LOSS_T set by PARAM_SET, the planner's link flies the
    vehicle up and then stops (its GCS heartbeats stop); an observer on the GCS port sees the
    vehicle keep AUTO.LOITER for COM_DL_LOSS_T, then 'Connection to ground station lost' and
    'Failsafe activated: entering Hold for 5 seconds', and after COM_FAIL_ACT_T the HEARTBEAT
    switches to AUTO.RTL: 10 s after the last heartbeat. The observer's own heartbeats (an onboard
    controller) keep no link alive."""
    uav = Px4Uav(small, 1, port=31100, client=("127.0.0.1", 31101), gcs_port=31102, speedup=10, strict=True)
    with uav:
        link = VehicleLink("udpout:127.0.0.1:31100", 1).start()
        obs = _Observer(31102)
        try:
            for name, value in (("NAV_DLL_ACT", 2), ("COM_DL_LOSS_T", 5)):  # INT32, bytewise as PX4 wants them
                raw = struct.unpack("<f", struct.pack("<i", value))[0]
                obs.c.mav.param_set_send(1, 1, name.encode(), raw, m2.MAV_PARAM_TYPE_INT32)
            assert obs.until(lambda: uav.param("NAV_DLL_ACT") == 2 and uav.param("COM_DL_LOSS_T") == 5, 3.0)
            _airborne(uav, link)
        finally:
            link.stop()  # the planner goes quiet: no more GCS heartbeats
        try:
            last_hb = uav._gcs_seen
            assert last_hb is not None
            assert obs.until(lambda: uav.data_link_lost, 8.0)
            lost = time.monotonic()
            assert 5.0 - 0.05 <= lost - last_hb <= 5.0 + 1.5, lost - last_hb  # never before; late on a busy machine
            assert uav.mode == FlightMode.HOLD
            assert obs.until(lambda: uav.mode != FlightMode.HOLD, 8.0)
            changed = time.monotonic()
            assert uav.mode == FlightMode.RTL
            assert 10.0 - 0.05 <= changed - last_hb <= 10.0 + 1.5, changed - last_hb
            assert obs.until(lambda: FlightMode.RTL.custom_mode in obs.modes, 3.0)
            assert "Connection to ground station lost" in obs.texts, obs.texts
            assert "Failsafe activated: entering Hold for 5 seconds" in obs.texts, obs.texts
            print(f"data link lost {lost - last_hb:.3f} s, RTL {changed - last_hb:.3f} s after the last heartbeat")
            assert FlightMode.HOLD.custom_mode in obs.modes[: obs.modes.index(FlightMode.RTL.custom_mode)]
        finally:
            obs.close()


def test_px4_hold_failsafe_gives_the_mission_back_when_the_link_returns(small) -> None:
    """NAV_DLL_ACT 1 on a vehicle flying a mission: link lost -> Hold; a GCS heartbeat again ->
    'GCS connection regained' and back to Mission, as PX4 clears a Hold failsafe with its cause."""
    from sim_bridge.vehicles.mission_protocol import MissionItem

    uav = Px4Uav(small, 1, send_to_client=False)
    uav.set_param("NAV_DLL_ACT", 1)
    lat, lon, _ = uav.grid.cell_center_wgs84(3, 3)
    item = MissionItem(0, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan,
                       round(lat * 1e7), round(lon * 1e7), 50.0)  # fmt: skip
    uav.set_mission([item])
    uav.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    uav.command(m2.MAV_CMD_MISSION_START)
    uav.advance(5.0)
    assert uav.mode == FlightMode.MISSION and not uav.on_ground
    uav._gcs_seen = 100.0
    uav._check_data_link(111.0)
    assert uav.mode == FlightMode.HOLD
    gcs = type("S", (), {"sysid": 255, "compid": 190, "address": ("127.0.0.1", 1)})()
    uav._on_heartbeat(uav._enc.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0), gcs)
    assert not uav.data_link_lost and uav.mode == FlightMode.MISSION


def test_arducopter_gcs_failsafe_counts_only_its_gcs_and_returns(small) -> None:
    """ArduCopter: FS_GCS_ENABLE 0 by default; with 1 (RTL), heartbeats count only from
    SYSID_MYGCS (255 by default, so the planner, system 190, must be named there); after
    FS_GCS_TIMEOUT (5 s by default) without one: 'GCS Failsafe' and RTL (mode 6), which stays
    when the link returns ('GCS Failsafe Cleared')."""
    from sim_bridge.vehicles.ardupilot import GUIDED, RTL

    uav = ArduCopterUav(small, 1, send_to_client=False)
    assert uav.param("FS_GCS_ENABLE") == 0 and uav.param("FS_GCS_TIMEOUT") == 5 and uav.param("SYSID_MYGCS") == 255
    uav.set_param("FS_GCS_ENABLE", 1)
    planner = type("S", (), {"sysid": PLANNER_SYSID, "compid": 190, "address": ("127.0.0.1", 1)})()
    hb = uav._enc.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    uav._on_heartbeat(hb, planner)
    assert uav._gcs_seen is None  # not SYSID_MYGCS: does not count
    uav.set_param("SYSID_MYGCS", PLANNER_SYSID)
    uav._on_heartbeat(hb, planner)
    assert uav._gcs_seen is not None
    uav.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    uav.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    uav.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 20.0)
    uav.advance(20.0)
    assert uav.copter_mode == GUIDED and not uav.on_ground
    seen = uav._gcs_seen
    uav._check_data_link(seen + 4.9)
    assert uav.copter_mode == GUIDED
    uav._check_data_link(seen + 5.1)
    assert uav.copter_mode == RTL and uav.dll_events == 1
    uav._on_heartbeat(hb, planner)
    assert not uav.data_link_lost and uav.copter_mode == RTL  # ArduCopter stays in RTL


def _spoof(link: MavlinkLink, port: int) -> None:
    """One valid HEARTBEAT 'from' 127.0.0.1:port, fed to the link as if it had arrived."""
    mav = m2.MAVLink(None, srcSystem=200, srcComponent=1)
    frame = mav.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
    link._decode_datagram(frame, ("127.0.0.1", port))


def test_a_flood_of_spoofed_addresses_neither_grows_the_table_nor_evicts_an_active_client() -> None:
    """A forgiving vehicle answers up to 16 clients. 5,000 heartbeats from 5,000 forged source
    addresses leave the table at 16 and the bridge and the planner, both heard within the last
    second, still in it; the ones left out are counted. A client idle for longer than
    PEER_ACTIVE_S gives its place to a newcomer."""
    now = [0.0]
    link = MavlinkLink(1, 1, ("127.0.0.1", 0), ("127.0.0.1", 31110), max_peers=16, clock=lambda: now[0])
    try:
        _spoof(link, 31111)  # the telemetry bridge
        _spoof(link, 31112)  # the planner
        idle = 31113
        _spoof(link, idle)
        now[0] = PEER_ACTIVE_S + 0.5
        _spoof(link, 31111)
        _spoof(link, 31112)
        for k in range(5000):
            _spoof(link, 40000 + k)
            if k % 100 == 0:  # the two real clients keep talking at their pace
                now[0] += 0.5
                _spoof(link, 31111)
                _spoof(link, 31112)
        dynamic = [p for p in link.peers if not p.static]
        assert len(dynamic) == 16
        assert link.peer(("127.0.0.1", 31111)) is not None and link.peer(("127.0.0.1", 31112)) is not None
        assert link.peer(("127.0.0.1", idle)) is None  # idle: its place went to a newcomer
        assert link.peers_refused >= 4500  # a few newcomers took the places of idle forgers
    finally:
        link.close()


def test_strict_port_stays_with_its_silent_client_as_px4_does(small) -> None:
    """PX4's UDP link keeps its first partner for good (it never unsets _src_addr_initialized):
    when the planner goes silent past PEER_ACTIVE_S and another client talks, the newcomer's
    requests are heard but never answered, and the planner, talking again, is answered at once."""
    uav = Px4Uav(small, 1, port=31120, client=("127.0.0.1", 31121), strict=True)
    with uav:
        first = mavutil.mavlink_connection("udpout:127.0.0.1:31120", source_system=245)
        second = mavutil.mavlink_connection("udpout:127.0.0.1:31120", source_system=246)
        try:
            first.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert first.recv_match(type="HEARTBEAT", blocking=True, timeout=3.0) is not None
            time.sleep(PEER_ACTIVE_S + 0.5)  # the silence itself is what is tested
            for _ in range(3):
                second.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                second.mav.command_long_send(1, 1, m2.MAV_CMD_REQUEST_MESSAGE, 0, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                             0, 0, 0, 0, 0, 0)  # fmt: skip
            assert second.recv_match(blocking=True, timeout=1.5) is None
            assert uav.link_stats.unanswered_messages >= 6
            while first.recv_match(blocking=False) is not None:
                pass
            first.mav.command_long_send(1, 1, m2.MAV_CMD_REQUEST_MESSAGE, 0, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                        0, 0, 0, 0, 0, 0)  # fmt: skip
            assert first.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=3.0) is not None
            assert [p.address for p in uav._link.peers] == [uav._link.partner]
        finally:
            first.close()
            second.close()


def test_a_udp_flood_from_many_ports_keeps_the_bridge_fed(small) -> None:
    """Over real sockets: 40 extra clients on a forgiving vehicle, each talking every 0.2 s, while
    the bridge-like client heartbeats at 1 Hz: the bridge receives the vehicle's 10 Hz position
    stream the whole time, and the table never holds more than 16."""
    uav = Px4Uav(small, 1, port=31130, client=None, send_to_client=False)
    with uav:
        bridge = mavutil.mavlink_connection("udpout:127.0.0.1:31130", source_system=250)
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(40)]
        mav = m2.MAVLink(None, srcSystem=201, srcComponent=1)
        hb = mav.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
        try:
            bridge.mav.heartbeat_send(m2.MAV_TYPE_ONBOARD_CONTROLLER, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert bridge.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=3.0) is not None
            got, end, next_hb, next_flood = 0, time.monotonic() + 4.0, 0.0, 0.0
            while time.monotonic() < end:
                now = time.monotonic()
                if now >= next_hb:
                    bridge.mav.heartbeat_send(m2.MAV_TYPE_ONBOARD_CONTROLLER, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    next_hb = now + 1.0
                if now >= next_flood:
                    for s in socks:
                        s.sendto(hb, ("127.0.0.1", 31130))
                    next_flood = now + 0.2
                    assert len([p for p in uav._link.peers if not p.static]) <= 16
                m = bridge.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.05)
                got += m is not None
            assert got >= 20, got  # ~40 at 10 Hz over 4 s; 0 before the table kept active clients
            assert uav._link.peers_refused > 0
        finally:
            bridge.close()
            for s in socks:
                s.close()


def _fence_around(uav, half_m: float) -> list[tuple[float, float]]:
    """A square fence ``half_m`` each side of the vehicle's home: its corners (lat, lon)."""
    hx, hy, _ = uav.home
    square = ((-half_m, -half_m), (half_m, -half_m), (half_m, half_m), (-half_m, half_m))
    return [tuple(float(v) for v in uav.frame.to_wgs84(hx + dx, hy + dy, 0.0)[:2]) for dx, dy in square]


def _target_east(uav, east_m: float) -> tuple[float, float, float]:
    hx, hy, _ = uav.home
    lat, lon, _ = uav.frame.to_wgs84(hx + east_m, hy, 0.0)
    return float(lat), float(lon), uav.frame.alt0_m + 20.0


def test_px4_holds_at_its_geofence(small) -> None:
    """The planner's link uploads a square fence 100 m around home (`VehicleLink.upload_fence`,
    the service's own upload): ACCEPTED. A guided target 250 m east follows: the pilot sees the
    vehicle fly east, read 'Geofence violated' as it crosses the fence, and stop there (PX4's
    default GF_ACTION 2: Hold where it is), 100-110 m east of home instead of 250 m; one breach."""
    uav = Px4Uav(small, 1, port=31140, client=("127.0.0.1", 31141), gcs_port=31142, speedup=10, strict=True)
    assert uav.param("GF_ACTION") == 2
    with uav:
        link = VehicleLink("udpout:127.0.0.1:31140", 1).start()
        obs = _Observer(31142)
        try:
            assert link.upload_fence(_fence_around(uav, 100.0)) == m2.MAV_MISSION_ACCEPTED
            assert len(uav.fence_shapes[0]) == 1
            _airborne(uav, link)
            link.goto(*_target_east(uav, 250.0))
            assert obs.until(lambda: uav.fence_breaches == 1, 60.0)
            assert obs.until(lambda: math.hypot(uav.vx, uav.vy) < 0.2, 20.0)
            east = uav.x - uav.home[0]
            assert 100.0 <= east <= 110.0, east
            assert uav.mode == FlightMode.HOLD and not uav.on_ground and uav.fence_breaches == 1
            assert obs.until(lambda: "Geofence violated" in obs.texts, 3.0), obs.texts
        finally:
            obs.close()
            link.stop()


def test_arducopter_fence_is_off_until_enabled_then_returns_home(small) -> None:
    """ArduCopter stores the uploaded polygon but enforces nothing until FENCE_ENABLE 1 (its
    default 0): a guided target 250 m east, beyond a fence 100 m around home, is flown to. With
    FENCE_TYPE 4 (the polygon) and FENCE_ENABLE 1 set as the service sets them, the vehicle, now
    outside, says 'Fence Breached' and returns (its default FENCE_ACTION 1: RTL)."""
    uav = ArduCopterUav(small, 1, port=31150, client=("127.0.0.1", 31151), speedup=10, strict=True)
    assert uav.param("FENCE_ENABLE") == 0 and uav.param("FENCE_ACTION") == 1
    with uav:
        link = VehicleLink("udpout:127.0.0.1:31150", 1).start()
        try:
            assert link.identified.wait(5.0)
            assert link.upload_fence(_fence_around(uav, 100.0)) == m2.MAV_MISSION_ACCEPTED
            assert link.command("guided", m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == OK
            assert link.arm() == OK
            assert link.command("takeoff", m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20.0) == OK
            assert wait_until(lambda: uav.state().agl_m > 19.5, 30.0, poll=0.01)
            link.goto(*_target_east(uav, 250.0))
            assert wait_until(lambda: uav.x - uav.home[0] > 200.0, 60.0, poll=0.01)
            assert uav.fence_breaches == 0 and uav.mode != FlightMode.RTL  # not enforced yet
            assert link.set_param("FENCE_TYPE", 4) == OK and link.set_param("FENCE_ENABLE", 1) == OK
            assert wait_until(lambda: uav.mode == FlightMode.RTL, 5.0, poll=0.01)
            assert uav.fence_breaches == 1
        finally:
            link.stop()
