"""The software UAV's flight, energy and camera model, stepped by hand (no sockets, no threads).

These pin the numbers a planner relies on: the paper's speeds and altitude, energy = power x
airborne time, one photo per cell-centre arrival, and that the time warp changes nothing but
how fast the wall clock runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sim_bridge.vehicles.common import FlightMode
from sim_bridge.vehicles.fleet import Fleet
from sim_bridge.vehicles.link import mavlink2 as m2
from sim_bridge.vehicles.mission_protocol import MissionItem
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.world.mission import load_mission

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
MISSION = load_mission(MISSIONS / "paper-default.toml")
P = MISSION.uav.propulsion_power_w
ALT = MISSION.uav.altitude_m
ARM, TAKEOFF, LAND, RTL = (
    m2.MAV_CMD_COMPONENT_ARM_DISARM,
    m2.MAV_CMD_NAV_TAKEOFF,
    m2.MAV_CMD_NAV_LAND,
    m2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
)
OK = m2.MAV_RESULT_ACCEPTED


def waypoint(uav: Px4Uav, seq: int, row: int, col: int, hold_s: float = 0.0) -> MissionItem:
    lat, lon, _ = uav.grid.cell_center_wgs84(row, col)
    return MissionItem(
        seq, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m2.MAV_CMD_NAV_WAYPOINT, int(seq == 0), 1,
        hold_s, 1.0, 0.0, math.nan, round(lat * 1e7), round(lon * 1e7), ALT,
    )  # fmt: skip


def airborne(uav: Px4Uav) -> Px4Uav:
    assert uav.command(ARM, 1) == OK
    assert uav.command(TAKEOFF) == OK
    uav.advance(ALT / uav.param("MPC_Z_VEL_MAX_UP") + 0.01)
    assert uav.mode == FlightMode.HOLD and not uav.on_ground
    return uav


def test_takeoff_climbs_at_the_climb_rate_to_mission_altitude_and_holds() -> None:
    uav = Px4Uav(MISSION)
    assert uav.command(ARM, 1) == OK
    assert uav.command(TAKEOFF) == OK
    uav.advance(5.0)
    assert uav.z == pytest.approx(15.0) and uav.landed_state == m2.MAV_LANDED_STATE_TAKEOFF
    uav.advance(20.0)
    assert uav.z == pytest.approx(ALT) and uav.mode == FlightMode.HOLD
    assert uav.landed_state == m2.MAV_LANDED_STATE_IN_AIR
    assert (uav.x, uav.y) == uav.grid.cell_center_local(*MISSION.uav.initial_cell)


def test_energy_is_propulsion_power_times_airborne_seconds() -> None:
    uav = Px4Uav(MISSION)
    uav.command(ARM, 1)
    uav.advance(3.0)  # armed on the ground: the paper's model spends nothing
    assert uav.energy_used_j == 0.0
    uav.command(TAKEOFF)
    uav.advance(100.0)
    assert uav.energy_used_j == pytest.approx(P * 100.0)
    assert uav.battery_fraction == pytest.approx(1 - P * 100.0 / MISSION.uav.energy_budget_j)
    assert uav._battery_percent() == math.ceil(100 * uav.battery_fraction)


def test_empty_battery_forces_a_landing_and_blocks_arming() -> None:
    uav = airborne(Px4Uav(MISSION))
    flight_s = MISSION.uav.energy_budget_j / P
    uav.advance(flight_s - uav.sim_time + 1.0)
    assert uav.battery_fraction == 0.0 and uav.mode == FlightMode.LAND
    uav.advance(120.0)
    assert uav.on_ground and not uav.armed
    assert uav.command(ARM, 1) == m2.MAV_RESULT_DENIED


def test_a_takeoff_sent_disarmed_waits_in_takeoff_mode_until_armed() -> None:
    """PX4 v1.14 takes NAV_TAKEOFF on the ground while disarmed (its SITL answers ACCEPTED and
    names Takeoff): nothing moves until the pilot arms, then it climbs at once."""
    uav = Px4Uav(MISSION)
    assert uav.command(TAKEOFF) == OK
    uav.advance(10.0)
    assert uav.mode == FlightMode.TAKEOFF and uav.on_ground and uav.z == pytest.approx(uav.ground_z)
    assert uav.command(ARM, 1) == OK
    uav.advance(5.0)
    assert uav.z == pytest.approx(15.0) and not uav.on_ground


def test_the_launch_cell_is_photographed_on_reaching_altitude() -> None:
    uav = airborne(Px4Uav(MISSION))
    assert [(c.row, c.col) for c in uav.captures] == [tuple(MISSION.uav.initial_cell)]
    uav.advance(30.0)  # hovering does not take more photos
    assert len(uav.captures) == 1


def test_a_row_sweep_photographs_each_cell_once_at_its_centre() -> None:
    uav = airborne(Px4Uav(MISSION))
    uav.set_mission([waypoint(uav, k, 0, k) for k in range(10)])
    assert uav.command(m2.MAV_CMD_MISSION_START, 0, 0) == OK
    uav.advance(9 * 100.0 / MISSION.uav.speed_mps + 1.0)
    assert uav.mission_state == m2.MISSION_STATE_COMPLETE
    assert uav.reached == list(range(10))
    assert [(c.row, c.col) for c in uav.captures] == [(0, k) for k in range(10)]
    assert [c.index for c in uav.captures] == list(range(10))
    for c in uav.captures:
        x, y, z = uav.frame.to_local(c.lat_deg, c.lon_deg, c.alt_m)
        cx, cy = uav.grid.cell_center_local(c.row, c.col)
        assert math.hypot(x - cx, y - cy) <= uav.capture_radius_m and z == pytest.approx(ALT)


def test_time_warp_changes_only_the_step_size() -> None:
    """One big step or many small ones: same place, same energy, same photos (the warp is exact)."""
    a, b = airborne(Px4Uav(MISSION)), airborne(Px4Uav(MISSION))
    for uav in (a, b):
        uav.set_mission([waypoint(uav, 0, 3, 0), waypoint(uav, 1, 3, 6, hold_s=7.0), waypoint(uav, 2, 8, 6)])
        uav.command(m2.MAV_CMD_MISSION_START, 0, 0)
    a.advance(60.0)
    for _ in range(600):
        b.advance(0.1)
    assert (a.x, a.y, a.z) == pytest.approx((b.x, b.y, b.z), abs=1e-6)
    assert a.energy_used_j == pytest.approx(b.energy_used_j)
    assert [(c.row, c.col) for c in a.captures] == [(c.row, c.col) for c in b.captures]


def test_waypoint_hold_time_is_simulated_seconds() -> None:
    uav = airborne(Px4Uav(MISSION))
    uav.set_mission([waypoint(uav, 0, 0, 1, hold_s=10.0), waypoint(uav, 1, 0, 2)])
    uav.command(m2.MAV_CMD_MISSION_START, 0, 0)
    uav.advance(5.0 + 9.9)  # 100 m at 20 m/s, then 9.9 of the 10 s hold
    assert uav.reached == [] and uav.x == pytest.approx(150.0, abs=0.01)
    uav.advance(0.2)
    assert uav.reached == [0]


def test_reposition_flies_there_at_cruise_speed() -> None:
    uav = airborne(Px4Uav(MISSION))
    lat, lon, alt = uav.grid.cell_center_wgs84(5, 0, ALT)
    assert uav.command(m2.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, alt) == OK
    uav.advance(500.0 / MISSION.uav.speed_mps - 0.5)
    assert uav.y < 550.0 - 1.0
    uav.advance(1.0)
    assert (uav.x, uav.y) == pytest.approx(uav.grid.cell_center_local(5, 0), abs=1e-6)


def test_rtl_returns_at_rtl_altitude_lands_and_disarms() -> None:
    uav = airborne(Px4Uav(MISSION))
    lat, lon, _ = uav.grid.cell_center_wgs84(4, 4)
    uav.command(m2.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, MISSION.mission.origin.altitude_m + 30)
    uav.advance(60.0)
    assert uav.z == pytest.approx(30.0)
    assert uav.command(RTL) == OK
    uav.advance(10.0)
    assert uav.z == pytest.approx(ALT)  # climbed to RTL_RETURN_ALT first
    uav.advance(200.0)
    assert uav.on_ground and not uav.armed
    assert (uav.x, uav.y, uav.z) == pytest.approx(uav.home, abs=1e-6)


def test_land_descends_and_auto_disarms_after_com_disarm_land() -> None:
    uav = airborne(Px4Uav(MISSION))
    assert uav.command(LAND) == OK
    uav.advance(40.0 / 1.5 + 10.0 / 0.7 + 0.01)
    assert uav.on_ground and uav.armed
    uav.advance(uav.param("COM_DISARM_LAND") + 0.01)
    assert not uav.armed


def test_disarm_in_the_air_needs_the_force_code() -> None:
    uav = airborne(Px4Uav(MISSION))
    assert uav.command(ARM, 0) == m2.MAV_RESULT_DENIED and uav.armed
    assert uav.command(ARM, 0, 21196) == OK and not uav.armed and uav.on_ground


def test_mission_mode_on_the_ground_takes_off_first() -> None:
    uav = Px4Uav(MISSION)
    uav.set_mission([waypoint(uav, 0, 0, 3)])
    uav.command(ARM, 1)
    assert uav.command(m2.MAV_CMD_MISSION_START, 0, 0) == OK
    uav.advance(ALT / 3.0 + 300.0 / MISSION.uav.speed_mps + 0.01)
    assert uav.mission_state == m2.MISSION_STATE_COMPLETE
    assert (uav.x, uav.y, uav.z) == pytest.approx((350.0, 50.0, ALT), abs=0.01)  # degE7: ~1 cm


def test_do_jump_repeats_a_leg() -> None:
    uav = airborne(Px4Uav(MISSION))
    jump = MissionItem(2, m2.MAV_FRAME_MISSION, m2.MAV_CMD_DO_JUMP, 0, 1, 0, 2, 0, 0, 0, 0, 0.0)
    uav.set_mission([waypoint(uav, 0, 0, 1), waypoint(uav, 1, 0, 2), jump, waypoint(uav, 3, 0, 0)])
    uav.command(m2.MAV_CMD_MISSION_START, 0, 0)
    uav.advance(200.0)
    assert uav.reached == [0, 1, 0, 1, 0, 1, 2, 3]


def test_mission_mode_without_a_mission_is_denied() -> None:
    uav = Px4Uav(MISSION)
    assert uav.command(m2.MAV_CMD_DO_SET_MODE, 1, 4, 4) == m2.MAV_RESULT_DENIED
    assert uav.command(m2.MAV_CMD_DO_SET_MODE, 1, 4, 5) == OK and uav.mode == FlightMode.RTL
    assert uav.command(m2.MAV_CMD_DO_SET_MODE, 1, 8, 0) == m2.MAV_RESULT_DENIED  # RATTITUDE: not flown here
    assert uav.command(31010) == m2.MAV_RESULT_UNSUPPORTED


def test_set_param_checks_like_param_set() -> None:
    uav = Px4Uav(MISSION)
    uav.set_param("MPC_XY_CRUISE", 10)
    assert uav.cruise_speed == 10.0
    with pytest.raises(ValueError, match="outside"):
        uav.set_param("MPC_XY_CRUISE", 0)
    with pytest.raises(KeyError):
        uav.set_param("NOPE", 1)


def test_fleet_follows_px4_sitl_numbering() -> None:
    fleet = Fleet(MISSION)
    assert [v.sysid for v in fleet] == list(range(1, MISSION.uav.count + 1))
    assert [v.bind[1] for v in fleet] == [14580 + i for i in range(MISSION.uav.count)]
    assert fleet.connection_urls == [f"udpin://127.0.0.1:{14540 + i}" for i in range(MISSION.uav.count)]
    assert all(v.home == fleet[0].home for v in fleet)


def test_a_landed_vehicle_that_stays_armed_can_take_off_again() -> None:
    uav = airborne(Px4Uav(MISSION))
    uav.set_param("COM_DISARM_LAND", -1)  # auto-disarm off
    uav.command(LAND)
    uav.advance(120.0)
    assert uav.on_ground and uav.armed
    assert uav.command(TAKEOFF) == OK
    uav.advance(30.0)
    assert uav.z == pytest.approx(ALT) and uav.mode == FlightMode.HOLD
