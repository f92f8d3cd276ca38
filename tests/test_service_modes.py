"""Served missions where a vehicle stops being the service's: a pilot takes it, a failsafe takes
it, or it never leaves the ground. What the operator sees: one line per vehicle, that vehicle left
alone (never switched back), flown around, and the mission carried on by the others.

Each test serves the `small` mission in this process against a strict :class:`SimulatedWorld`
(PX4-like vehicles on loopback). Ports: MAVLink 31300-31399 (vehicles' clients and extra
instances 31350-31399 and 32200-32451), zenoh 31500-31509.
"""

from __future__ import annotations

import logging
import math
import time

import pytest
from conftest import serve_mission, wait_until

from planner.service import PlannerService
from sim_bridge.simulator import SimulatedWorld
from sim_bridge.vehicles.common import FlightMode
from sim_bridge.vehicles.link import mavlink2 as m2
from sim_bridge.vehicles.vehicle import MavlinkVehicle


@pytest.fixture(autouse=True)
def _own_instance_ports(monkeypatch) -> None:
    """Strict vehicles get PX4's GCS and onboard instances at PX4's offsets from the API port
    (+500, -300, sending to -30 and -550): here they move to +900 and +1100, sending to +950
    and +1050, inside this module's port range (clear of test_lockstep's onboard links, 300
    below its base)."""
    ports = staticmethod(lambda strict, base: {"base_gcs_port": base + 900, "gcs_client_port": base + 950,
                                               "base_onboard_port": base + 1100,
                                               "base_onboard_client_port": base + 1050})  # fmt: skip
    monkeypatch.setattr(SimulatedWorld, "_instance_ports", ports)


def _world(mission, base: int, zport: int, speedup: float, seed: int, **kw) -> SimulatedWorld:
    zenoh = (f"tcp/127.0.0.1:{zport}",)
    return SimulatedWorld(mission, speedup=speedup, seed=seed, base_port=base, base_client_port=base + 50,
                          zenoh_listen=zenoh, strict=True, launch_spacing_m=30.0, **kw)  # fmt: skip


def _lines(caplog, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


def test_a_pilot_who_takes_a_vehicle_keeps_it_and_the_mission_goes_on(small, tmp_path, caplog) -> None:
    """At slot 3 the pilot of UAV 2 flips its RC mode switch to Position. The operator reads one
    line, 'vehicle 2 left hold for posctl (pilot or failsafe): no longer commanded, planned
    around'; UAV 2 stays in Position for the rest of the flight (the service neither re-commands
    its mode nor sends it home), its cell keeps blocking while it hovers, UAV 1 completes the
    mission alone without coming close to it, and the summary names UAV 2."""
    base, zport = 31300, 31500
    sim = _world(small, base, zport, speedup=10, seed=11)
    pilot_took: list[float] = []

    def pilot(svc: PlannerService) -> None:
        assert wait_until(lambda: svc.last_slot >= 3, 60.0)
        uav2 = sim.fleet[1]
        assert uav2.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0) == 0  # POSCTL
        pilot_took.append(time.monotonic())
        assert wait_until(lambda: svc.state.uavs[2].released, 5.0)
        _, can_fly, blocking = svc.state.fleet_state()
        assert not can_fly[0, 1] and blocking[0, 1]

    with caplog.at_level(logging.INFO, logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path, during=pilot)
        assert sim.fleet[1].mode == FlightMode.POSCTL and sim.fleet[1].state().in_air  # still the pilot's
        separation = sim.separation
    lines = _lines(caplog, "vehicle 2 left")
    assert lines == ["vehicle 2 left hold for posctl (pilot or failsafe): no longer commanded, planned around"]
    assert not _lines(caplog, "vehicle 1 left")
    assert s.success, s.text()
    assert s.released == {2: "hold -> posctl"} and "vehicle 2 (hold -> posctl)" in s.text()
    assert separation.violations == 0, separation.first_breaches
    assert not any("vehicle 2: return to launch" in m for m in _lines(caplog, "return to launch"))


def test_a_target_on_its_way_as_the_pilot_switches_does_not_undo_the_switch(small, tmp_path, caplog) -> None:
    """The pilot of UAV 2 flips to Position just as the slot's target reaches it: PX4 takes that
    DO_REPOSITION as "fly there and Hold", so the vehicle is back in Hold a millisecond after the
    pilot's switch and its HEARTBEATs say posctl, then hold. The operator reads 'vehicle 2 left
    hold for posctl', then 'a target sent as it switched put it in hold; back to posctl': the
    service puts the pilot's mode back, commands UAV 2 no more, and UAV 1 completes alone. (The
    late target is sent here by hand right after the switch, so the race happens every time.)"""
    base, zport = 31345, 31506
    sim = _world(small, base, zport, speedup=10, seed=11)

    def pilot(svc: PlannerService) -> None:
        assert wait_until(lambda: svc.last_slot >= 3, 60.0)
        link, uav2 = svc.links[2], sim.fleet[1]
        sent = link.last_goto_sent
        assert wait_until(lambda: link.last_goto_sent > sent, 10.0)  # the next slot's target went out
        assert uav2.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0) == 0  # POSCTL
        flag = m2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        assert uav2.command(m2.MAV_CMD_DO_REPOSITION, -1, flag, 0, math.nan, math.nan, math.nan, math.nan) == 0
        assert uav2.mode == FlightMode.HOLD  # the late target undid the switch
        assert wait_until(lambda: svc.state.uavs[2].released, 5.0)
        assert wait_until(lambda: uav2.mode == FlightMode.POSCTL, 5.0)

    with caplog.at_level(logging.INFO, logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path, during=pilot)
        assert sim.fleet[1].mode == FlightMode.POSCTL and sim.fleet[1].state().in_air
    assert _lines(caplog, "vehicle 2 left") == [
        "vehicle 2 left hold for posctl (pilot or failsafe): no longer commanded, planned around"
    ]
    restored = "vehicle 2: a target sent as it switched put it in hold; back to posctl"
    assert _lines(caplog, "back to posctl") == [restored]
    assert s.success, s.text()
    assert s.released == {2: "hold -> posctl"}


def test_every_vehicle_gets_the_missions_geofence_before_take_off(small, tmp_path) -> None:
    """Before any take-off the service uploads the mission's geofence to each vehicle of a mixed
    fleet (UAV 1 PX4, UAV 2 ArduCopter): the rectangle around the area and the homes, wider on
    each side by the stopping distance from the mission's 20 m/s at 2 m/s^2 (100 m); the
    ArduCopter also gets it switched on (FENCE_TYPE 4, the polygon only; FENCE_ENABLE 1). The
    mission then flies to success inside it: no breach."""
    from planner.airspace.rules import fence_margin, fence_polygon

    base, zport = 31325, 31507
    sim = _world(small, base, zport, speedup=10, seed=15, autopilot="mixed")
    seen: dict[int, list] = {}

    def look(svc: PlannerService) -> None:
        assert wait_until(lambda: svc.last_slot >= 1, 60.0)
        for v in sim.fleet:
            seen[v.sysid] = [list(p) for p in v.fence_shapes[0]]

    with sim:
        svc, s = serve_mission(small, base, zport, tmp_path, during=look)
        homes = list(svc.home_xy.values())
        breaches = [v.fence_breaches for v in sim.fleet]
        copter = sim.fleet[1]
        enabled = (copter.param("FENCE_ENABLE"), copter.param("FENCE_TYPE"))
    w, h = small.area.width_m, small.area.height_m
    expected = fence_polygon(w, h, homes, fence_margin(small.uav.speed_mps))
    assert expected[0][0] == -100.0 and expected[2][1] == h + 100.0  # homes inside the area here
    for sysid in (1, 2):
        assert len(seen[sysid]) == 1, seen
        got = seen[sysid][0]
        assert len(got) == 4 and all(math.dist(a, b) < 0.05 for a, b in zip(got, expected, strict=True)), got
    assert enabled == (1, 4)
    assert s.success, s.text()
    assert breaches == [0, 0]


def test_an_arducopter_switched_to_loiter_is_left_alone(small, tmp_path, caplog) -> None:
    """A mixed fleet (UAV 1 PX4, UAV 2 ArduCopter): the pilot of the ArduCopter switches it from
    GUIDED to LOITER at slot 3. The service reads ArduCopter's mode numbers: 'vehicle 2 left
    guided for loiter'; UAV 2 stays in LOITER (mode 5) and airborne, UAV 1 completes the mission."""
    from sim_bridge.vehicles.ardupilot import LOITER

    base, zport = 31330, 31503
    sim = _world(small, base, zport, speedup=10, seed=14, autopilot="mixed")

    def pilot(svc: PlannerService) -> None:
        assert wait_until(lambda: svc.last_slot >= 3, 60.0)
        assert sim.fleet[1].command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER) == 0
        assert wait_until(lambda: svc.state.uavs[2].released, 5.0)

    with caplog.at_level(logging.INFO, logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path, during=pilot)
        assert sim.fleet[1].copter_mode == LOITER and sim.fleet[1].state().in_air
    assert _lines(caplog, "vehicle 2 left") == [
        "vehicle 2 left guided for loiter (pilot or failsafe): no longer commanded, planned around"
    ]
    assert s.success, s.text()
    assert s.released == {2: "guided -> loiter"}


def test_a_failsafe_return_is_not_fought_when_the_link_comes_back(small, tmp_path, caplog) -> None:
    """UAV 2 is set up as a user should (NAV_DLL_ACT 2, COM_DL_LOSS_T 5 s; COM_FAIL_ACT_T 2 s
    here, PX4's default is 5). At slot 2 the planner's radio to it is cut (its telemetry still
    reaches the service through the companion link): 5 s later the vehicle says the link is lost
    and holds, 2 s more and it returns; the service logs 'vehicle 2 left hold for rtl', stops
    commanding it and carries on with UAV 1. When the radio comes back the service does not take
    UAV 2 back out of its return: it lands at home in RTL. (The failsafe's timers run on the wall
    clock, so the mission flies at 6x: the return comes about 7 slots after the cut, long before
    UAV 1 alone completes; tests/test_vehicle_failsafe.py times PX4's defaults.)"""
    base, zport = 31310, 31501
    sim = _world(small, base, zport, speedup=6, seed=12)
    uav2 = sim.fleet[1]
    uav2.set_param("NAV_DLL_ACT", 2)
    uav2.set_param("COM_DL_LOSS_T", 5)
    uav2.set_param("COM_FAIL_ACT_T", 2.0)
    cut_at: list[float] = []

    def radio_cut(svc: PlannerService) -> None:
        assert wait_until(lambda: svc.last_slot >= 2, 60.0)
        uav2._link.drop_rate = 0.999999  # the API link (the planner's) loses everything, both ways
        cut_at.append(time.monotonic())
        assert wait_until(lambda: uav2.data_link_lost, 10.0)
        assert uav2.mode == FlightMode.HOLD and not svc.state.uavs[2].released  # the delay: no mode change yet
        assert wait_until(lambda: uav2.mode == FlightMode.RTL, 10.0)
        after = time.monotonic() - uav2._gcs_seen
        assert 7.0 - 0.05 <= after <= 7.0 + 1.5, after  # COM_DL_LOSS_T + COM_FAIL_ACT_T (+ a slow tick)
        assert wait_until(lambda: svc.state.uavs[2].released, 10.0)
        uav2._link.drop_rate = 0.0  # the radio is back

    with caplog.at_level(logging.INFO, logger="planner"), sim:
        svc, s = serve_mission(small, base, zport, tmp_path, during=radio_cut)
        assert wait_until(lambda: not uav2.state().in_air, 60.0)
        # landed in RTL; PX4 names Hold once the landing has disarmed it (as its SITL does)
        assert (
            uav2.mode == FlightMode.RTL or (uav2.mode == FlightMode.HOLD and not uav2.armed)
        ) and uav2.dll_events == 1
        home = uav2.home
        assert math.hypot(uav2.x - home[0], uav2.y - home[1]) < 1.0
    assert _lines(caplog, "vehicle 2 left") == [
        "vehicle 2 left hold for rtl (pilot or failsafe): no longer commanded, planned around"
    ]
    assert s.released == {2: "hold -> rtl"}
    assert svc.state.uavs[1].released == "" and svc.links[1].stats["goto_ok"] > svc.links[2].stats["goto_ok"]
    assert s.success, s.text()


def test_a_vehicle_that_takes_the_take_off_but_stays_down_is_flown_around(small, tmp_path, caplog, monkeypatch) -> None:
    """UAV 2 acknowledges NAV_TAKEOFF and then never leaves the ground (a check after the ACK, a
    stuck motor): after the pre-flight wait, one line 'vehicle 2 accepted take-off but did not
    take off within N s: not flown, the mission goes on without it', a LAND to keep it down,
    and UAV 1 flies the mission to both thresholds alone."""
    real = MavlinkVehicle._cmd_takeoff
    monkeypatch.setattr(
        MavlinkVehicle,
        "_cmd_takeoff",
        lambda self, z, **kw: m2.MAV_RESULT_ACCEPTED if self.sysid == 2 else real(self, z, **kw),
    )
    base, zport = 31340, 31505
    sim = _world(small, base, zport, speedup=25, seed=14, start_timeout_s=2.0)
    with caplog.at_level(logging.INFO, logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path, preflight_timeout_s=5.0)
        assert not sim.fleet[1].state().in_air
    stayed = [m for m in _lines(caplog, "vehicle 2 accepted take-off")]
    assert len(stayed) == 1 and stayed[0].endswith("not flown, the mission goes on without it"), stayed
    assert s.success, s.text()
    assert list(s.released) == [2] and s.released[2].startswith("did not take off within")
    assert not _lines(caplog, "vehicle 2: return to launch") and not _lines(caplog, "vehicle 2: landing at home")


def test_a_vehicle_that_refuses_take_off_is_flown_around_at_once(small, tmp_path, caplog, monkeypatch) -> None:
    """UAV 2 denies NAV_TAKEOFF (a pre-arm check, a switch): one line 'vehicle 2 refused take-off
    (MAV_RESULT 2): it never left its mode; not flown, the mission goes on without it', no wait
    for it to climb, UAV 1 flies the mission to both thresholds, UAV 2 is never sent home (it
    never left), and the summary names it."""
    real = MavlinkVehicle._cmd_takeoff
    monkeypatch.setattr(
        MavlinkVehicle,
        "_cmd_takeoff",
        lambda self, z, **kw: m2.MAV_RESULT_DENIED if self.sysid == 2 else real(self, z, **kw),
    )
    base, zport = 31320, 31502
    # The simulator starts its slot clock when the whole fleet is up, or start_timeout_s after the
    # first take-off: with one vehicle on the ground for good, that timeout is what starts it.
    sim = _world(small, base, zport, speedup=25, seed=13, start_timeout_s=2.0)
    started = time.monotonic()
    first_slot: list[float] = []

    def watch(svc: PlannerService) -> None:
        assert wait_until(lambda: svc.last_slot >= 1, 60.0)
        first_slot.append(time.monotonic())

    with caplog.at_level(logging.INFO, logger="planner"), sim:
        _, s = serve_mission(small, base, zport, tmp_path, during=watch)
        assert not sim.fleet[1].state().in_air
    refusals = [m for m in _lines(caplog, "vehicle 2") if "refused" in m or "did not" in m]
    assert refusals == [
        "vehicle 2 refused take-off (MAV_RESULT 2): it never left its mode; not flown, the mission goes on without it"
    ]
    assert first_slot[0] - started < 20.0  # not the 60 s preflight timeout
    assert s.success, s.text()
    assert s.released == {2: "refused take-off (MAV_RESULT 2)"}
    assert not _lines(caplog, "vehicle 2: return to launch")
