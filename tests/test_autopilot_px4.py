"""The strict software UAV behaves like PX4 where the service depends on it, and the service copes.

Each test drives a strict vehicle (``Px4Uav(strict=True)``) over real MAVLink on loopback,
with the service's own command link (:class:`planner.mavlink_out.VehicleLink`) as the peer.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

from conftest import MISSIONS, ROOT, serve_mission, wait_until

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from planner.mavlink_out import VehicleLink
from planner.service import PlannerService
from sim_bridge.bus.contract import Decoder, Keys, Telemetry, open_session
from sim_bridge.simulator import SimulatedWorld
from sim_bridge.vehicles.common import FlightMode
from sim_bridge.vehicles.px4 import PX4_XY_CRUISE_MPS, PX4_XY_VEL_MAX_MPS, Px4Uav
from sim_bridge.vehicles.vehicle import MavlinkVehicle

m2 = mavutil.mavlink
OK = m2.MAV_RESULT_ACCEPTED


def _wait(pred, timeout: float) -> bool:
    return wait_until(pred, timeout, poll=0.01)


def _airborne(uav: Px4Uav, link: VehicleLink, rel_alt: float) -> None:
    assert link.arm() == OK
    assert link.takeoff(uav.frame.alt0_m + rel_alt) == OK
    assert _wait(lambda: uav.state().mode == FlightMode.HOLD and uav.state().in_air and not uav._taking_off, 20.0)


def _ground_speed_on_the_way(uav: Px4Uav) -> float:
    """The horizontal speed the airframe flies at, sampled while it travels."""
    assert _wait(lambda: math.hypot(uav.vx, uav.vy) > 0.1, 10.0)
    time.sleep(0.1)  # past the tick that took the command
    with uav._lock:
        return math.hypot(uav.vx, uav.vy)


def test_strict_vehicle_cruises_at_px4_default_until_the_planner_sets_the_mission_speed(small) -> None:
    """A pilot flying a fresh PX4 with a plain go-to sees 5 m/s; the planner's targets carry the
    mission's 20 m/s (and it sends DO_CHANGE_SPEED), so its vehicles fly 20 m/s."""
    uav = Px4Uav(small, 1, port=26100, client=("127.0.0.1", 26101), speedup=10, strict=True)
    assert uav.param("MPC_XY_CRUISE") == PX4_XY_CRUISE_MPS and uav.cruise_speed == PX4_XY_CRUISE_MPS
    uav.set_param("MPC_XY_VEL_MAX", small.uav.speed_mps)  # the user's set-up for this mission
    with uav:
        planner = VehicleLink("udpout:127.0.0.1:26100", 1).start()  # speed -1: the vehicle's default
        try:
            _airborne(uav, planner, small.uav.altitude_m)
            lat, lon, _ = uav.grid.cell_center_wgs84(3, 3)
            planner.goto(lat, lon, uav.frame.alt0_m + small.uav.altitude_m)
            assert abs(_ground_speed_on_the_way(uav) - PX4_XY_CRUISE_MPS) < 1e-6
            planner.speed_mps = small.uav.speed_mps  # what the service does
            assert planner.set_speed(small.uav.speed_mps) == OK
            lat, lon, _ = uav.grid.cell_center_wgs84(4, 4)
            planner.goto(lat, lon, uav.frame.alt0_m + small.uav.altitude_m)
            assert _wait(lambda: planner.stats["goto_ok"] == 1, 5.0)
            assert abs(_ground_speed_on_the_way(uav) - small.uav.speed_mps) < 1e-6
        finally:
            planner.stop()


def test_strict_vehicle_never_flies_faster_than_its_speed_limit(small) -> None:
    """As on PX4, a commanded speed above MPC_XY_VEL_MAX (12 m/s by default) is flown at the limit:
    a user must raise the limit for the paper's 20 m/s (docs/AUTOPILOTS.md)."""
    uav = Px4Uav(small, 1, strict=True)
    assert uav.command(m2.MAV_CMD_DO_CHANGE_SPEED, 1, 20.0, -1) == OK
    assert uav.cruise_speed == PX4_XY_VEL_MAX_MPS
    uav.set_param("MPC_XY_VEL_MAX", 20.0)
    assert uav.command(m2.MAV_CMD_DO_CHANGE_SPEED, 1, 20.0, -1) == OK
    assert uav.cruise_speed == 20.0


def test_vehicle_with_a_higher_home_still_flies_the_mission_height_above_its_ground(small, tmp_path) -> None:
    """UAV 2 stands on ground 30 m above the mission origin: the planner reads its HOME_POSITION
    and flies it 50 m above that ground (80 m above the origin), where its photos cover a cell."""
    base, zport = 26120, 27710
    sim = SimulatedWorld(small, speedup=25, seed=1, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True, ground_alt_m=(0.0, 30.0))  # fmt: skip
    with sim:
        svc, s = serve_mission(small, base, zport, tmp_path)
    origin = small.mission.origin.altitude_m
    assert svc.flight_amsl == {1: origin + 50.0, 2: origin + 80.0}
    assert s.success
    caps = [c for c in sim.fleet.captures if c.sysid == 2]
    at_height = [abs(c.alt_m - (origin + 80.0)) < 0.5 for c in caps]
    # Every photo that covers a cell was taken at 80 m; one taken lower (a photo commanded while
    # the vehicle was still climbing: seen once beside two busy loops, 1.5 m above its ground)
    # is reported but covers nothing, as a real camera's would.
    assert sum(c.covers for c in caps) >= 3
    assert all(ok for c, ok in zip(caps, at_height, strict=True) if c.covers)


class _Gcs:
    """A plain pymavlink ground station on one vehicle's port."""

    def __init__(self, port: int) -> None:
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=245, source_component=190)
        self.c.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def command(self, cmd: int, *p: float, compid: int = 1) -> None:
        p = tuple(p) + (0.0,) * (7 - len(p))
        self.c.mav.command_long_send(1, compid, cmd, 0, *p)

    def recv(self, kind: str, timeout: float, cond=lambda m: True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.c.recv_match(type=kind, blocking=True, timeout=0.05)
            if m is not None and cond(m):
                return m
        return None

    def close(self) -> None:
        self.c.close()


def test_strict_vehicle_photographs_only_when_commanded(small) -> None:
    """Flying over cell centres takes no picture by itself; IMAGE_START_CAPTURE to the camera
    (component 100) takes one, answered by the camera; DO_SET_CAM_TRIGG_DIST at the cell size
    then photographs each centre the vehicle reaches."""
    uav = Px4Uav(small, 1, port=26130, client=("127.0.0.1", 26131), speedup=10, strict=True, gcs_port=26132)
    uav.set_param("MPC_XY_VEL_MAX", 20.0)
    with uav:
        link = VehicleLink("udpout:127.0.0.1:26130", 1, speed_mps=20.0).start()
        gcs = _Gcs(26132)  # the GCS link: the API link answers the planner only
        try:
            assert gcs.recv("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 100 and m.type == m2.MAV_TYPE_CAMERA)
            _airborne(uav, link, small.uav.altitude_m)
            alt = uav.frame.alt0_m + small.uav.altitude_m
            lat, lon, _ = uav.grid.cell_center_wgs84(0, 1)
            link.goto(lat, lon, alt)
            assert _wait(lambda: uav.state().cell == (0, 1) and math.hypot(uav.vx, uav.vy) == 0, 10.0)
            assert uav.captures == []  # over two centres at 50 m, and no photo
            gcs.command(m2.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1, 0, compid=100)
            ack = gcs.recv("COMMAND_ACK", 3.0, lambda m: m.command == m2.MAV_CMD_IMAGE_START_CAPTURE)
            assert ack is not None and ack.result == OK and ack.get_srcComponent() == 100
            cap = gcs.recv("CAMERA_IMAGE_CAPTURED", 3.0)
            assert cap is not None and cap.get_srcComponent() == 100 and cap.capture_result == 1
            assert [(c.row, c.col, c.covers) for c in uav.captures] == [(0, 1, True)]
            assert link.trigger_distance(100.0, once=False) == OK
            for cell in ((0, 2), (1, 2)):
                lat, lon, _ = uav.grid.cell_center_wgs84(*cell)
                link.goto(lat, lon, alt)
                assert _wait(lambda c=cell: uav.state().cell == c and math.hypot(uav.vx, uav.vy) == 0, 10.0)
            assert [(c.row, c.col, c.covers) for c in uav.captures][1:] == [(0, 2, True), (1, 2, True)]
        finally:
            gcs.close()
            link.stop()


def test_planner_commands_the_photos_of_a_strict_fleet(small, tmp_path) -> None:
    """Against vehicles that photograph only on command, the planner sends IMAGE_START_CAPTURE when
    a vehicle's telemetry shows it over its target at the mission height: the mission reaches both
    thresholds, and every photo that covers a cell was taken within 1.5 m of its centre and of the
    mission height (a descending vehicle is photographed once it is that close)."""
    from planner.service import ARRIVAL_ALT_M, ARRIVAL_M

    base, zport = 26140, 27720
    sim = SimulatedWorld(small, speedup=25, seed=2, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True)  # fmt: skip
    with sim:
        svc, s = serve_mission(small, base, zport, tmp_path)
    assert s.success and s.coverage >= 0.8 and s.missed_photos == 0
    assert all(link.stats["capture_ok"] >= 1 and not link.stats["camera_trigger_ok"] for link in svc.links.values())
    covering = [c for c in sim.fleet.captures if c.covers]
    photographed = sim.fleet.captured_cells | {small.uav.initial_cell}  # the model counts the launch cell
    assert len(photographed) >= 0.8 * small.area.rows * small.area.cols
    for c in covering:
        x, y, z = sim.fleet[0].frame.to_local(c.lat_deg, c.lon_deg, c.alt_m)
        cx, cy = sim.fleet[0].grid.cell_center_local(c.row, c.col)
        assert math.hypot(x - cx, y - cy) <= ARRIVAL_M and abs(z - small.uav.altitude_m) <= ARRIVAL_ALT_M + 0.1


def test_each_port_answers_its_first_client_only(small) -> None:
    """As PX4 SITL: the API port (14580 + i) serves the first client that talks to it; a second
    client there is heard but never answered, while the GCS port (18570 + i) and the onboard port
    (14280 + i) each serve a client of their own."""
    uav = Px4Uav(small, 1, port=26150, client=("127.0.0.1", 26151), strict=True, gcs_port=26152,
                      onboard_port=26153)  # fmt: skip
    with uav:
        first, second, gcs, onboard = _Gcs(26150), _Gcs(26150), _Gcs(26152), _Gcs(26153)
        try:
            assert first.recv("HEARTBEAT", 3.0, lambda m: m.autopilot == m2.MAV_AUTOPILOT_PX4)
            for peer in (first, second, gcs, onboard):
                peer.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            for peer in (first, gcs, onboard):
                assert peer.recv("AUTOPILOT_VERSION", 3.0) is not None
            assert second.recv("HEARTBEAT", 1.0) is None  # nothing at all comes back to it
            assert uav.link_stats.unanswered_messages >= 1
        finally:
            for peer in (first, second, gcs, onboard):
                peer.close()


def test_standalone_bridge_and_planner_share_a_strict_vehicle_on_separate_ports(small) -> None:
    """`planner bridge` on a vehicle's onboard port republishes it on zenoh while the planner
    commands it on the API port: the telemetry shows it armed by the planner; Ctrl-C stops the
    bridge cleanly."""
    zport = 27740
    uav = Px4Uav(small, 1, port=26160, client=("127.0.0.1", 26161), strict=True, onboard_port=26162)
    got: list[Telemetry] = []
    dec = Decoder()
    cmd = [sys.executable, "-m", "planner.cli", "bridge", "--mission", str(MISSIONS / "small.toml"), "--vehicles",
           "udpout:127.0.0.1:26162", "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--zenoh-connect"]  # fmt: skip
    with uav:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            with open_session(connect=[f"tcp/127.0.0.1:{zport}"]) as session:
                sub = session.declare_subscriber(
                    Keys("small").telemetry(), lambda s: got.append(dec.decode(s.payload.to_bytes(), Telemetry))
                )
                assert _wait(lambda: len(got) >= 3, 30.0)
                link = VehicleLink("udpout:127.0.0.1:26160", 1).start()
                try:
                    assert link.arm() == OK
                    assert _wait(lambda: got[-1] is not None and got[-1].armed, 5.0)
                finally:
                    link.stop()
                sub.undeclare()
        finally:
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 130 and "Traceback" not in out, out  # Ctrl-C: the CLI's 130, cleanly


def _landed_at_home(sim: SimulatedWorld) -> None:
    """Every vehicle is on the ground within 1 m of its own home, landed by the planner (LAND),
    not by its battery failsafe, with energy to spare."""
    for v in sim.fleet:
        st = v.state()
        assert not st.in_air and math.dist((st.x_m, st.y_m), v.home[:2]) < 1.0, (st.sysid, st)
        assert st.battery_fraction > 0.05, (st.sysid, st.battery_fraction)


def test_fleet_keeps_separation_from_launch_to_landing(paper, tmp_path) -> None:
    """Six strict vehicles launched 30 m apart fly the paper's mission to both thresholds and
    land, and no two airborne ever come within 20 m horizontally and 5 m vertically at once.
    Their homes are apart, so they come home together: each climbs to its own layer, flies over
    its home and lands there, all within the energy they have (one at a time, the last two ran
    their batteries empty waiting for their turn)."""
    base, zport = 26180, 27750
    sim = SimulatedWorld(paper, speedup=50, seed=0, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True, launch_spacing_m=30.0)  # fmt: skip
    with sim:
        _, s = serve_mission(paper, base, zport, tmp_path)
        assert _wait(lambda: all(not v.state().in_air for v in sim.fleet), 30.0)  # all down again
        _landed_at_home(sim)
    sep = sim.separation
    assert s.success, s.text()
    assert sep.violations == 0, sep.first_breaches
    assert sep.samples > 100 and math.isfinite(sep.min_3d_m)


def test_a_fleet_sharing_one_landing_spot_lands_one_after_another(small, tmp_path) -> None:
    """Two strict vehicles that stand on one spot: at the end each climbs to its own layer and
    waits over the spot; the lower lands first, the other only once it is down, so the
    separation holds to the ground."""
    from planner.airspace.rules import LAYER_M, plan_homecoming

    plan = plan_homecoming({1: 150.0, 2: 150.0}, {1: (0.0, 0.0), 2: (0.0, 0.0)}, 150.0)
    assert plan.after == {1: frozenset(), 2: frozenset({1})} and plan.layer_amsl[2] - plan.layer_amsl[1] == LAYER_M
    base, zport = 26270, 27795
    sim = SimulatedWorld(small, speedup=25, seed=3, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True)  # fmt: skip
    with sim:
        _, s = serve_mission(small, base, zport, tmp_path)
        assert _wait(lambda: all(not v.state().in_air for v in sim.fleet), 30.0)
        _landed_at_home(sim)
    assert s.success, s.text()
    assert sim.separation.violations == 0, sim.separation.first_breaches


def test_a_vehicle_already_returning_lands_first_and_the_other_waits(small, tmp_path, monkeypatch, caplog) -> None:
    """UAV 2 is sent home for energy near the end (its RTL, at its own return layer) and is still
    on its way when the mission completes: UAV 1 waits at the mission height below the return
    layers until UAV 2 is over the shared landing spot, climbs above it, and lands only once UAV 2
    is down. Both end at home, with no breach of the separation floor."""
    import logging

    from policies.registry import make_planner

    # Two cells before the coverage threshold: its way home and its descent outlast the mission
    # (the lawnmower: UAV 1 goes on sweeping alone, as the shipped policy for two may not).
    monkeypatch.setattr(PlannerService, "_needs_home", lambda self, s: s == 2 and self.state.coverage >= 0.72)
    base, zport = 26330, 27796
    sim = SimulatedWorld(small, speedup=25, seed=5, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True)  # fmt: skip
    with caplog.at_level(logging.INFO, logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path, planner=make_planner(small, "lawnmower")[0])
        assert _wait(lambda: all(not v.state().in_air for v in sim.fleet), 30.0)
        _landed_at_home(sim)
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("vehicle 2: return to launch (energy") for m in messages), messages
    assert s.success, s.text()
    assert sim.separation.violations == 0, sim.separation.first_breaches
    assert "coming home: vehicles [2] are returning already; the others wait for them" in messages
    assert [m for m in messages if "landing at home" in m] == ["vehicle 1: landing at home (mission complete)"]


def test_a_target_held_for_a_leader_goes_when_it_has_left_or_else_a_layer_up(small) -> None:
    """A vehicle sent into the spot another one is leaving: its DO_REPOSITION waits on the link
    until the other is on its way, then goes as planned; if the other never leaves within the
    wait, it goes anyway one layer higher, marked on the link as flown without its photo."""
    from planner.airspace.rules import LAYER_M

    uav = Px4Uav(small, 1, port=26122, client=("127.0.0.1", 26123), speedup=10, strict=True)
    with uav:
        link = VehicleLink("udpout:127.0.0.1:26122", 1, speed_mps=small.uav.speed_mps).start()
        try:
            _airborne(uav, link, small.uav.altitude_m)
            link.camera = "arrival"  # as the service sets it up
            alt = uav.frame.alt0_m + small.uav.altitude_m
            gone = {"leader": False}
            lat, lon, _ = uav.grid.cell_center_wgs84(1, 1)
            seq = link.goto(lat, lon, alt, after=lambda: gone["leader"], after_s=30.0, over_m=LAYER_M)
            assert _wait(lambda: link.stats["goto_waited"] == 1, 5.0)
            time.sleep(0.3)
            assert link.stats["goto_ok"] == 0 and uav.state().cell == (0, 0)  # still waiting
            assert not link.accepted(seq)  # what a vehicle following this one would wait on
            gone["leader"] = True
            assert _wait(lambda: link.stats["goto_ok"] == 1, 5.0) and link.accepted(seq)
            assert uav._hold_target is not None and abs(uav._hold_target[2] - small.uav.altitude_m) < 0.5
            assert seq not in link.went_over  # its photo, as planned
            lat, lon, _ = uav.grid.cell_center_wgs84(2, 2)
            over = link.goto(lat, lon, alt, after=lambda: False, after_s=0.3, over_m=LAYER_M)
            assert _wait(lambda: link.stats["goto_ok"] == 2, 5.0)
            assert link.stats["goto_over"] == 1 and link.stats["goto_waited"] == 2
            assert abs(uav._hold_target[2] - (small.uav.altitude_m + LAYER_M)) < 0.5
            assert over in link.went_over  # the service flies that leg without its photo
        finally:
            link.stop()


def test_connection_strings_printed_by_planner_sim_reach_the_vehicle(small) -> None:
    """The string `planner sim --strict` prints for pymavlink / MAVProxy gets a PX4 heartbeat and
    answers a parameter read, as a user pasting it would see."""
    cmd = [sys.executable, "-m", "planner.cli", "sim", "--mission", str(MISSIONS / "small.toml"), "--strict",
           "--base-port", "26300", "--base-client-port", "26340", "--zenoh-listen", "tcp/127.0.0.1:27770",
           "--duration", "30"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = ""
        for line in proc.stdout:
            if line.strip().startswith("UAV 1:"):
                break
        conn = line.split("pymavlink/MAVProxy/planner ")[1].split(",")[0]
        assert conn == "udpout:127.0.0.1:26300"
        c = mavutil.mavlink_connection(conn, source_system=255)
        try:
            c.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = None
            end = time.monotonic() + 5.0
            while time.monotonic() < end and (hb is None or hb.get_srcComponent() != 1):  # not the camera's
                hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            assert hb is not None and hb.autopilot == m2.MAV_AUTOPILOT_PX4
            c.mav.param_request_read_send(1, 1, b"MPC_XY_CRUISE", -1)
            pv = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
            assert pv is not None and pv.param_id == "MPC_XY_CRUISE" and pv.param_value == PX4_XY_CRUISE_MPS
        finally:
            c.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 130 and "Traceback" not in out, out  # Ctrl-C: the CLI's 130, cleanly


def test_arducopter_takes_off_in_guided_to_an_altitude_above_home(small) -> None:
    """An ArduCopter personality: HEARTBEAT autopilot 3 in LOITER; NAV_TAKEOFF is refused outside
    GUIDED; in GUIDED its altitude is above home (20 m up from ground 30 m above the origin); a
    SET_POSITION_TARGET_GLOBAL_INT is a guided go-to; RTL_ALT reads in centimetres."""
    from sim_bridge.vehicles.ardupilot import GUIDED, LOITER, ArduCopterUav

    uav = ArduCopterUav(small, 1, port=26190, client=("127.0.0.1", 26191), strict=True, ground_alt_m=30.0, speedup=10)
    with uav:
        gcs = _Gcs(26190)
        try:
            hb = gcs.recv("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
            assert hb.autopilot == m2.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == LOITER
            gcs.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert gcs.recv("COMMAND_ACK", 3.0, lambda m: m.command == m2.MAV_CMD_COMPONENT_ARM_DISARM).result == OK
            gcs.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 20.0)
            ack = gcs.recv("COMMAND_ACK", 3.0, lambda m: m.command == m2.MAV_CMD_NAV_TAKEOFF)
            assert ack.result == m2.MAV_RESULT_FAILED  # not in GUIDED
            gcs.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            assert gcs.recv("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1 and m.custom_mode == GUIDED)
            gcs.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 20.0)
            assert gcs.recv("COMMAND_ACK", 3.0, lambda m: m.command == m2.MAV_CMD_NAV_TAKEOFF).result == OK
            assert gcs.recv("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt >= 19_900) is not None
            assert abs(uav.state().agl_m - 20.0) < 0.2 and uav.copter_mode == GUIDED
            lat, lon, _ = uav.grid.cell_center_wgs84(1, 0)
            gcs.c.mav.set_position_target_global_int_send(
                0, 1, 1, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, round(lat * 1e7), round(lon * 1e7),
                20.0, 0, 0, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
            assert _wait(lambda: uav.state().cell == (1, 0), 60.0)
            gcs.c.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
            pv = gcs.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == "RTL_ALT")
            assert pv is not None and pv.param_value == small.uav.altitude_m * 100
        finally:
            gcs.close()


def test_arducopter_steered_by_mission_gets_a_home_placeholder_in_slot_0(small) -> None:
    """A vehicle that does not take DO_REPOSITION is steered by one-waypoint missions; on
    ArduCopter, whose mission slot 0 is its home, the upload puts a placeholder there: the
    vehicle keeps its own home in slot 0, holds the target in slot 1, and flies to it in AUTO."""
    from planner.mavlink_out import ARDUCOPTER
    from sim_bridge.vehicles.ardupilot import AUTO, ArduCopterUav

    uav = ArduCopterUav(small, 1, port=26196, client=("127.0.0.1", 26197), strict=True, speedup=10)
    with uav:
        link = VehicleLink("udpout:127.0.0.1:26196", 1, speed_mps=small.uav.speed_mps).start()
        try:
            assert link.identified.wait(5.0) and link.dialect is ARDUCOPTER
            assert link.command("guided", m2.MAV_CMD_DO_SET_MODE, *ARDUCOPTER.guided_mode) == OK
            assert link.arm() == OK and link.takeoff(small.uav.altitude_m) == OK  # above home
            assert _wait(lambda: uav.state().agl_m >= small.uav.altitude_m - 0.5, 30.0)
            link.steering = "mission"  # as after a refused DO_REPOSITION
            lat, lon, _ = uav.grid.cell_center_wgs84(1, 0)
            link.goto(float(lat), float(lon), uav.frame.alt0_m + small.uav.altitude_m)
            assert _wait(lambda: uav.state().cell == (1, 0), 60.0)
            items = uav.mission_server.items
            assert len(items) == 2 and uav.copter_mode == AUTO
            assert abs(items[1].x * 1e-7 - lat) < 1e-6 and abs(items[1].y * 1e-7 - lon) < 1e-6
            assert link.stats["goto_ok"] >= 1
        finally:
            link.stop()


def test_px4_steered_by_mission_is_asked_again_while_it_checks_the_upload(small) -> None:
    """Steered by one-waypoint missions, the service's MISSION_START reaches PX4 before its
    feasibility check of the upload has run and is DENIED ("No valid mission", as PX4 v1.14
    SITL answers); the link asks again until it is accepted, and the vehicle flies to the cell."""
    from dataclasses import replace

    from sim_bridge.vehicles.px4 import Px4Uav

    uav = Px4Uav(small, 1, port=26198, client=("127.0.0.1", 26199), strict=True, speedup=10)
    uav.strict = replace(uav.strict, mission_check_s=0.5)  # longer than a loopback round trip, on any load
    with uav:
        link = VehicleLink("udpout:127.0.0.1:26198", 1, speed_mps=small.uav.speed_mps).start()
        try:
            assert link.identified.wait(5.0)
            assert link.arm() == OK and link.takeoff(uav.frame.alt0_m + small.uav.altitude_m) == OK
            assert _wait(lambda: uav.state().agl_m >= small.uav.altitude_m - 0.5, 30.0)
            link.steering = "mission"  # as after a refused DO_REPOSITION
            lat, lon, _ = uav.grid.cell_center_wgs84(1, 0)
            link.goto(float(lat), float(lon), uav.frame.alt0_m + small.uav.altitude_m)
            assert _wait(lambda: uav.state().cell == (1, 0), 60.0)
            assert link.stats["mission_start_refused"] >= 1 and link.stats["mission_start_ok"] == 1
            assert link.stats["goto_ok"] == 1
        finally:
            link.stop()


def test_planner_flies_a_mixed_px4_and_arducopter_fleet(small, tmp_path) -> None:
    """One PX4 and one ArduCopter vehicle: the planner tells them apart by their HEARTBEAT, puts
    the ArduCopter in GUIDED for take-off, sets each one's return altitude in its own parameter,
    and the mission reaches both thresholds."""
    base, zport = 26210, 27780
    sim = SimulatedWorld(small, speedup=25, seed=3, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True, autopilot="mixed",
                         launch_spacing_m=30.0)  # fmt: skip
    with sim:
        svc, s = serve_mission(small, base, zport, tmp_path)
        px4, copter = sim.fleet[0], sim.fleet[1]
        assert svc.links[1].dialect.name == "px4" and svc.links[2].dialect.name == "arducopter"
        assert svc.links[2].stats["guided_ok"] == 1 and svc.links[1].stats["guided_ok"] == 0
        assert px4.param("RTL_RETURN_ALT") == 56.0 and copter.param("RTL_ALT") == 6200.0
    assert s.success, s.text()
    assert sim.separation.violations == 0, sim.separation.first_breaches


def test_strict_fleet_on_a_lossy_link_still_completes(small, tmp_path) -> None:
    """5 % of MAVLink packets lost both ways, strict vehicles: retries and the per-leg camera
    trigger still get the small mission to both thresholds, with the separation kept."""
    base, zport = 26230, 27790
    sim = SimulatedWorld(small, speedup=10, seed=4, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True, drop_rate=0.05,
                         launch_spacing_m=30.0)  # fmt: skip
    with sim:
        _, s = serve_mission(small, base, zport, tmp_path, timeout=240)
    assert s.success, s.text()
    assert sim.separation.violations == 0, sim.separation.first_breaches


def test_a_camera_the_autopilot_does_not_trigger_is_asked_itself(small, tmp_path, monkeypatch, caplog) -> None:
    """Vehicles whose autopilot refuses IMAGE_START_CAPTURE as unsupported (a MAVLink camera of
    its own takes the photos): one log line each, then the planner asks the camera (component
    100), at once for the refused photo and at every cell after, and no photo is missed."""
    refused = MavlinkVehicle._command

    def no_capture(self, cmd, *args):
        return m2.MAV_RESULT_UNSUPPORTED if cmd == m2.MAV_CMD_IMAGE_START_CAPTURE else refused(self, cmd, *args)

    monkeypatch.setattr(MavlinkVehicle, "_command", no_capture)
    base, zport = 26250, 27800
    sim = SimulatedWorld(small, speedup=25, seed=5, base_port=base, base_client_port=base + 50,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), strict=True, launch_spacing_m=30.0)  # fmt: skip
    with caplog.at_level("INFO", logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path)
    assert s.success, s.text()
    lines = [r.getMessage() for r in caplog.records if "takes no IMAGE_START_CAPTURE" in r.getMessage()]
    assert sorted(int(t.split()[1].rstrip(":")) for t in lines) == [1, 2]  # once per vehicle
    assert s.missed_photos == 0  # the refused first photo was asked again of the camera at once
    assert sum(c.covers for c in sim.fleet.captures) >= 5  # each one taken by the camera component
