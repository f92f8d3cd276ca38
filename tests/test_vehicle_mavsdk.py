"""The software UAV through MAVSDK (the ctypes binding of MAVSDK C++, ``mavsdk`` >= 4): what a
pilot or a MAVSDK script sees when it connects to the simulator as if it were PX4 SITL."""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk, System, Vehicle  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.mission import Mission as MissionPlugin  # noqa: E402
from mavsdk.plugins.mission import MissionItem as PlanItem  # noqa: E402
from mavsdk.plugins.mission import MissionPlan  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem as RawItem  # noqa: E402
from mavsdk.plugins.mission_raw import MissionRaw  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode as TelemetryFlightMode  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

from sim_bridge.vehicles.px4 import Px4Uav  # noqa: E402
from sim_bridge.world.geo import haversine_m  # noqa: E402
from sim_bridge.world.mission import load_mission  # noqa: E402

MISSION = load_mission(Path(__file__).resolve().parents[1] / "missions" / "paper-default.toml")
ALT = MISSION.uav.altitude_m
ORIGIN_ALT = MISSION.mission.origin.altitude_m
_PORTS = itertools.count(24500)  # this module's share of 24500-24999: 24500-24699
log = logging.getLogger(__name__)


@dataclass
class Link:
    """A vehicle and a MAVSDK instance connected to it, with the plugins a script would use."""

    uav: Px4Uav
    sdk: Mavsdk
    system: System
    telemetry: Telemetry
    action: Action
    mission_raw: MissionRaw
    mission: MissionPlugin
    param: Param


def wait_for(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module", autouse=True)
def quiet_mavsdk() -> Iterator[None]:
    """MAVSDK prints every debug line to stdout; keep its warnings, in Python's logging."""

    def forward(level, message, file, line) -> bool:
        if level >= mavsdk.LogLevel.WARN:
            log.warning("mavsdk: %s", message)
        return True

    mavsdk.log_subscribe(forward)
    yield
    mavsdk.log_unsubscribe()


@pytest.fixture
def connect() -> Iterator[Callable[..., Link]]:
    """``connect(speedup=..., drop_rate=...)``: start a vehicle, have MAVSDK discover it; all torn down after."""
    made: list[tuple[Mavsdk, Px4Uav]] = []

    def make(speedup: float = 50.0, drop_rate: float = 0.0, seed: int = 7) -> Link:
        vport, cport = next(_PORTS), next(_PORTS)
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        # MAVSDK listens where the vehicle sends first, exactly as with PX4 SITL on 14540.
        uav = Px4Uav(
            MISSION, 1, port=vport, client=("127.0.0.1", cport), speedup=speedup, drop_rate=drop_rate, seed=seed
        )
        made.append((sdk, uav))
        sdk.add_any_connection(uav.connection_url)
        uav.start()
        system = sdk.first_autopilot(5.0)
        assert system is not None, "MAVSDK did not discover the vehicle"
        link = Link(
            uav,
            sdk,
            system,
            Telemetry(system),
            Action(system),
            MissionRaw(system),
            MissionPlugin(system),
            Param(system),
        )
        wait_for(lambda: math.isfinite(link.telemetry.position().latitude_deg), 3.0, "a first position")
        return link

    yield make
    for sdk, uav in made:
        sdk.destroy()
        uav.stop()


def raw_item(uav: Px4Uav, seq: int, row: int, col: int) -> RawItem:
    lat, lon, _ = uav.grid.cell_center_wgs84(row, col)
    return RawItem(
        seq=seq, frame=6, command=16, current=int(seq == 0), autocontinue=1, param1=0.0, param2=1.0, param3=0.0,
        param4=float("nan"), x=round(lat * 1e7), y=round(lon * 1e7), z=ALT, mission_type=0,
    )  # fmt: skip


def sweep(uav: Px4Uav, n: int) -> list[RawItem]:
    """A boustrophedon over the grid, n waypoints long."""
    cols = uav.grid.cols
    return [raw_item(uav, k, k // cols, k % cols if (k // cols) % 2 == 0 else cols - 1 - k % cols) for k in range(n)]


def same_items(a: list[RawItem], b: list[RawItem]) -> bool:
    fields = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3", "x", "y", "z")
    return len(a) == len(b) and all(
        all(getattr(p, f) == getattr(q, f) for f in fields) and math.isnan(p.param4) == math.isnan(q.param4)
        for p, q in zip(a, b, strict=True)
    )


def take_off(link: Link) -> None:
    link.action.arm()
    link.action.takeoff()
    wait_for(
        lambda: link.telemetry.in_air() and link.telemetry.position().relative_altitude_m > ALT - 0.5, 10, "takeoff"
    )
    wait_for(lambda: link.telemetry.flight_mode() == TelemetryFlightMode.HOLD, 5, "Hold after takeoff")


def distance_to(link: Link, lat: float, lon: float) -> float:
    p = link.telemetry.position()
    return haversine_m(p.latitude_deg, p.longitude_deg, lat, lon)


# ---------------------------------------------------------------------------------- tests


def test_mavsdk_discovers_a_px4_multicopter(connect) -> None:
    """The pilot's MAVSDK script finds system 1, an autopilot of type PX4, a multicopter."""
    link = connect()
    assert link.system.has_autopilot() and link.system.is_connected()
    assert link.system.get_system_id() == 1
    assert link.system.autopilot_type() == Autopilot.PX4
    assert link.system.vehicle_type() == Vehicle.MULTICOPTER


def test_telemetry_shows_a_parked_vehicle_at_its_launch_cell(connect) -> None:
    """Before flight: at the launch cell centre on the ground, battery full, disarmed, landed, in Hold."""
    link = connect()
    t = link.telemetry
    lat, lon, _ = link.uav.grid.cell_center_wgs84(*MISSION.uav.initial_cell)
    wait_for(lambda: t.battery().remaining_percent == 100.0, 3.0, "battery status")
    p = t.position()
    assert haversine_m(p.latitude_deg, p.longitude_deg, lat, lon) < 0.05
    assert p.absolute_altitude_m == pytest.approx(ORIGIN_ALT, abs=0.01) and p.relative_altitude_m == pytest.approx(0)
    assert t.battery().voltage_v == pytest.approx(16.8, abs=0.01)
    assert not t.armed() and not t.in_air()
    assert t.flight_mode() == TelemetryFlightMode.HOLD
    wait_for(lambda: math.isfinite(t.home().latitude_deg), 3.0, "home position")
    assert haversine_m(t.home().latitude_deg, t.home().longitude_deg, lat, lon) < 0.05


def test_parameters_read_and_write(connect) -> None:
    """Parameters behave as on PX4: floats as floats, integers bytewise, writes take effect."""
    link = connect()
    assert link.param.get_param_float("MPC_XY_CRUISE") == pytest.approx(MISSION.uav.speed_mps)
    assert link.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(ALT)
    assert link.param.get_param_int("SYS_AUTOSTART") == 4001
    link.param.set_param_float("MPC_XY_CRUISE", 12.0)
    assert link.param.get_param_float("MPC_XY_CRUISE") == pytest.approx(12.0)
    assert link.uav.cruise_speed == pytest.approx(12.0)


def test_mission_raw_upload_download_and_clear(connect) -> None:
    """A 10-waypoint plan goes up, comes back identical, and can be cleared."""
    link = connect()
    items = sweep(link.uav, 10)
    link.mission_raw.upload_mission(items)
    assert len(link.uav.mission_items) == 10
    assert same_items(link.mission_raw.download_mission(), items)
    link.mission_raw.clear_mission()
    assert link.uav.mission_items == ()
    assert link.mission_raw.download_mission() == []


def test_mission_flies_to_the_end_and_photographs_the_cells(connect) -> None:
    """Arm, take off, start: progress goes 0..10 of 10, the mission finishes and the vehicle
    holds (PX4 names Hold once a mission is done, as its SITL does), each cell photographed."""
    link = connect(speedup=50.0)
    items = sweep(link.uav, 10)
    link.mission_raw.upload_mission(items)
    progress: list[tuple[int, int]] = []
    link.mission_raw.subscribe_mission_progress(lambda p, _ud: progress.append((p.current, p.total)))
    take_off(link)
    link.mission_raw.start_mission()
    wait_for(link.mission_raw.is_mission_finished, 15.0, "mission finished")
    wait_for(lambda: link.telemetry.flight_mode() == TelemetryFlightMode.HOLD, 3.0, "hold after the mission")
    wait_for(lambda: progress and progress[-1] == (10, 10), 2.0, "final progress")
    currents = [c for c, total in progress if total == 10]
    assert currents == sorted(currents) and currents[-1] == 10
    assert link.uav.captured_cells >= {(0, k) for k in range(10)}
    # The battery gauge follows the paper's energy model (power x airborne time), as of its last report.
    reported = link.telemetry.battery().remaining_percent
    used_now = link.uav.energy_used_j
    lag_j = MISSION.uav.propulsion_power_w * link.uav.speedup * 2.5  # a 1 Hz report, a little late

    def percent(used_j: float) -> float:
        return math.ceil(100 * (1 - used_j / MISSION.uav.energy_budget_j))

    assert percent(used_now) <= reported <= percent(used_now - lag_j)
    assert reported < 100


def test_mission_plugin_round_trip_with_speed_and_photo(connect) -> None:
    """The higher-level Mission plugin's items (speed change, photo) are stored and read back."""
    link = connect()
    grid = link.uav.grid
    plan = []
    for k, (r, c) in enumerate([(0, 1), (1, 1), (1, 2)]):
        lat, lon, _ = grid.cell_center_wgs84(r, c)
        plan.append(
            PlanItem(
                latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALT, speed_m_s=10.0, is_fly_through=True,
                camera_action=PlanItem.CameraAction.TAKE_PHOTO if k == 1 else PlanItem.CameraAction.NONE,
            )
        )  # fmt: skip
    link.mission.upload_mission(MissionPlan(plan))
    back = link.mission.download_mission().mission_items
    assert len(back) == 3
    for a, b in zip(plan, back, strict=True):
        assert (b.latitude_deg, b.longitude_deg) == pytest.approx((a.latitude_deg, a.longitude_deg), abs=2e-7)
        assert b.relative_altitude_m == pytest.approx(ALT) and b.speed_m_s == pytest.approx(10.0)
    assert back[1].camera_action == PlanItem.CameraAction.TAKE_PHOTO


def test_goto_location_flies_the_vehicle_there(connect) -> None:
    """``goto_location`` (Hold + DO_REPOSITION) takes the vehicle to another cell and holds there."""
    link = connect(speedup=40.0)
    take_off(link)
    lat, lon, _ = link.uav.grid.cell_center_wgs84(3, 4)
    link.action.goto_location(lat, lon, ORIGIN_ALT + ALT, 0.0)
    wait_for(lambda: distance_to(link, lat, lon) < 0.5, 10.0, "arrival at cell (3, 4)")
    assert link.telemetry.flight_mode() == TelemetryFlightMode.HOLD
    assert link.telemetry.position().relative_altitude_m == pytest.approx(ALT, abs=0.1)
    assert link.uav.grid.cell_of_local(link.uav.x, link.uav.y) == (3, 4)


def test_return_to_launch_lands_at_home_and_disarms(connect) -> None:
    """After flying away, RTL brings the vehicle home, it lands and disarms by itself."""
    link = connect(speedup=50.0)
    take_off(link)
    lat, lon, _ = link.uav.grid.cell_center_wgs84(2, 3)
    link.action.goto_location(lat, lon, ORIGIN_ALT + ALT, 0.0)
    wait_for(lambda: distance_to(link, lat, lon) < 0.5, 10.0, "arrival at cell (2, 3)")
    link.action.return_to_launch()
    wait_for(lambda: link.telemetry.flight_mode() == TelemetryFlightMode.RETURN_TO_LAUNCH, 3.0, "RTL mode")
    wait_for(lambda: not link.telemetry.in_air(), 15.0, "landing")
    wait_for(lambda: not link.telemetry.armed(), 5.0, "auto-disarm")
    home = link.telemetry.home()
    assert distance_to(link, home.latitude_deg, home.longitude_deg) < 0.5
    # on the ground by the next position report (the last one MAVSDK holds may be from the final
    # metres of the descent: at 50x beside busy loops it read 0.12 m just after the disarm)
    wait_for(lambda: abs(link.telemetry.position().relative_altitude_m) <= 0.05, 3.0, "height 0 after landing")


def test_mission_transfer_survives_a_lossy_link(connect) -> None:
    """With 5 % of datagrams lost each way, 30-item uploads and downloads still succeed."""
    link = connect(drop_rate=0.05, seed=11)
    for n in (30, 30):
        items = sweep(link.uav, n)
        link.mission_raw.upload_mission(items)
        assert same_items(link.mission_raw.download_mission(), items)
    stats = link.uav.link_stats
    assert stats.rx_dropped + stats.tx_dropped > 0  # the loss was real
