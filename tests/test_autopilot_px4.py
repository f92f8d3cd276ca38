"""The strict software UAV behaves like PX4 where the service depends on it, and the service copes.

Each test drives a strict vehicle (``SoftwareUav(strict=True)``) over real MAVLink on loopback,
with the service's own command link (:class:`planner.mavlink_out.VehicleLink`) as the peer.
"""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from planner.mavlink_out import VehicleLink  # noqa: E402
from sim_bridge.vehicle import PX4_XY_CRUISE_MPS, PX4_XY_VEL_MAX_MPS, FlightMode, SoftwareUav  # noqa: E402

m2 = mavutil.mavlink
OK = m2.MAV_RESULT_ACCEPTED


def _wait(pred, timeout: float, poll: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return pred()


def _airborne(uav: SoftwareUav, link: VehicleLink, rel_alt: float) -> None:
    assert link.arm() == OK
    assert link.takeoff(uav.frame.alt0_m + rel_alt) == OK
    assert _wait(lambda: uav.state().mode == FlightMode.HOLD and uav.state().in_air and not uav._taking_off, 20.0)


def _ground_speed_on_the_way(uav: SoftwareUav) -> float:
    """The horizontal speed the airframe flies at, sampled while it travels."""
    assert _wait(lambda: math.hypot(uav.vx, uav.vy) > 0.1, 10.0)
    time.sleep(0.1)  # past the tick that took the command
    with uav._lock:
        return math.hypot(uav.vx, uav.vy)


def test_strict_vehicle_cruises_at_px4_default_until_the_planner_sets_the_mission_speed(small) -> None:
    """A pilot flying a fresh PX4 with a plain go-to sees 5 m/s; the planner's targets carry the
    mission's 20 m/s (and it sends DO_CHANGE_SPEED), so its vehicles fly 20 m/s."""
    uav = SoftwareUav(small, 1, port=26100, client=("127.0.0.1", 26101), speedup=10, strict=True)
    assert uav.param("MPC_XY_CRUISE") == PX4_XY_CRUISE_MPS and uav.cruise_speed == PX4_XY_CRUISE_MPS
    uav.set_param("MPC_XY_VEL_MAX", small.uav.speed_mps)  # the user's set-up for this mission
    with uav:
        plain = VehicleLink("udpout:127.0.0.1:26100", 1).start()  # speed -1: the vehicle's default
        try:
            _airborne(uav, plain, small.uav.altitude_m)
            lat, lon, _ = uav.grid.cell_center_wgs84(3, 3)
            plain.goto(lat, lon, uav.frame.alt0_m + small.uav.altitude_m)
            assert abs(_ground_speed_on_the_way(uav) - PX4_XY_CRUISE_MPS) < 1e-6
        finally:
            plain.stop()
        planner = VehicleLink("udpout:127.0.0.1:26100", 1, speed_mps=small.uav.speed_mps).start()
        try:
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
    uav = SoftwareUav(small, 1, strict=True)
    assert uav.command(m2.MAV_CMD_DO_CHANGE_SPEED, 1, 20.0, -1) == OK
    assert uav.cruise_speed == PX4_XY_VEL_MAX_MPS
    uav.set_param("MPC_XY_VEL_MAX", 20.0)
    assert uav.command(m2.MAV_CMD_DO_CHANGE_SPEED, 1, 20.0, -1) == OK
    assert uav.cruise_speed == 20.0
