"""The planner against a vehicle built from MAVSDK's own server plugins, not our simulator.

TelemetryServer publishes the vehicle's position, ActionServer takes arming and take-off,
MissionRawServer receives missions: the vehicle side is MAVSDK C++ code nobody here wrote.
The planner must read its telemetry (through the bridge, over zenoh) and steer it.
"""

from __future__ import annotations

import logging
import math
import sqlite3
import threading

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import Mavsdk  # noqa: E402
from mavsdk.mavsdk import Configuration  # noqa: E402
from mavsdk.plugins import action_server as act  # noqa: E402
from mavsdk.plugins import mission_raw_server as mrs  # noqa: E402
from mavsdk.plugins import telemetry_server as tel  # noqa: E402

from planner.airspace.rules import launch_layer  # noqa: E402
from planner.service import PlannerService, ServiceOptions  # noqa: E402
from planner.store import Store  # noqa: E402
from policies.learner import checkpoint  # noqa: E402
from sim_bridge.bus.bridge import TelemetryBridge  # noqa: E402
from sim_bridge.bus.contract import Keys, open_session  # noqa: E402
from sim_bridge.world.geo import Grid  # noqa: E402

log = logging.getLogger(__name__)


class MavsdkServerVehicle:
    """A point-mass vehicle whose MAVLink side is entirely MAVSDK's server plugins."""

    def __init__(self, mission, sysid: int, port: int, speedup: float = 20.0) -> None:
        self.mission, self.sysid, self.speedup = mission, sysid, speedup
        self.grid = Grid.from_mission(mission)
        self.frame = self.grid.frame
        x, y = self.grid.cell_center_local(*mission.uav.initial_cell)
        self.x, self.y, self.z = float(x), float(y), 0.0
        self.target: tuple[float, float] | None = None
        self.armed = False
        self.took_off = False
        self.missions: list[list] = []
        self.fences: list[list] = []
        self.results: list = []
        self.sdk = Mavsdk(Configuration.create_manual(sysid, 1, True))
        self.sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        comp = self.sdk.server_component()
        self.tel = tel.TelemetryServer(comp)
        self.act = act.ActionServer(comp)
        self.mis = mrs.MissionRawServer(comp)
        self.act.set_armable(True, True)
        self.act.set_allow_takeoff(True)
        self.act.set_allowable_flight_modes(act.AllowableFlightModes(True, True, True, True, True, True, True))
        self.act.subscribe_arm_disarm(self._on_arm)
        self.act.subscribe_takeoff(self._on_takeoff)
        self.mis.subscribe_incoming_mission(self._on_mission)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_arm(self, result, arm, user_data) -> None:
        self.armed = bool(arm.arm)

    def _on_takeoff(self, result, takeoff, user_data) -> None:
        if takeoff:
            self.took_off = True

    def _on_mission(self, result, plan, user_data) -> None:
        items = list(plan.mission_items)
        self.results.append((str(result), len(items)))
        if not items:
            return
        if any(it.mission_type != 0 for it in items):  # MissionRawServer takes every plan type
            self.fences.append(items)  # the service's geofence (MAV_MISSION_TYPE_FENCE): no route to fly
            return
        self.missions.append(items)
        if items:
            x, y, _ = self.frame.to_local(items[-1].x * 1e-7, items[-1].y * 1e-7)
            self.target = (float(x), float(y))

    def _run(self) -> None:
        dt = 0.05
        # MAVSDK's ActionServer does not pass the take-off altitude on: climb to the highest
        # launch layer of the fleet, which is at least what the planner commanded.
        top = self.mission.uav.altitude_m + launch_layer(self.mission.uav.count - 1)
        while not self._stop.wait(dt):
            if self.took_off and self.z < top:
                self.z = min(top, self.z + 5.0 * dt * self.speedup)
            if self.target is not None and self.z > 1:
                dx, dy = self.target[0] - self.x, self.target[1] - self.y
                d = math.hypot(dx, dy)
                step = min(d, self.mission.uav.speed_mps * dt * self.speedup)
                if d > 0:
                    self.x, self.y = self.x + dx / d * step, self.y + dy / d * step
            lat, lon, alt = self.frame.to_wgs84(self.x, self.y, self.z)
            self.tel.publish_position(tel.Position(lat, lon, alt, self.z), tel.VelocityNed(0.0, 0.0, 0.0),
                                      tel.Heading(0.0))  # fmt: skip
            landed = tel.LandedState.IN_AIR if self.z > 1 else tel.LandedState.ON_GROUND
            self.tel.publish_extended_sys_state(tel.VtolState.MC, landed)
            self.tel.publish_battery(tel.Battery(16.0, 100.0))

    def start(self) -> MavsdkServerVehicle:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)
        self.sdk.destroy()


def test_planner_reads_and_steers_a_mavsdk_server_vehicle(small, tmp_path) -> None:
    """The bridge republishes the MAVSDK vehicles; the planner arms them, takes them off and
    sends each slot's target, which reaches them as a mission (they refuse DO_REPOSITION)."""
    mavsdk.log_subscribe(lambda level, message, file, line: level < mavsdk.LogLevel.WARN)
    ports = (25800, 25801)
    vehicles = [MavsdkServerVehicle(small, i + 1, p).start() for i, p in enumerate(ports)]
    keys = Keys("small")
    try:
        with open_session(listen=["tcp/127.0.0.1:27680"]) as a, open_session(connect=["tcp/127.0.0.1:27680"]) as b:
            bridge = TelemetryBridge(a, keys, [f"udpout:127.0.0.1:{p}" for p in ports]).start()
            agent, _ = checkpoint.load_policy(checkpoint.shipped(small), small)
            store = Store(tmp_path / "m.sqlite", small)
            conns = {i + 1: f"udpout:127.0.0.1:{p}" for i, p in enumerate(ports)}
            opts = ServiceOptions(speedup=20.0, sync="timer", max_slots=20, preflight_timeout_s=20)
            svc = PlannerService(small, agent, b, conns, store, opts, keys=keys)
            try:
                svc.start()
                summary = svc.run()
            finally:
                svc.close()
                store.close()
                bridge.stop()
    finally:
        for v in vehicles:
            v.stop()
    for v in vehicles:
        assert v.armed and v.took_off, "arming and take-off reached the MAVSDK vehicle"
        assert v.missions, f"the planner's targets reached the MAVSDK vehicle as missions {v.results}"
        assert v.fences and len(v.fences[0]) == 4, "the geofence reached it before the take-off"
    grid = Grid.from_mission(small)
    for v in vehicles:
        cells = [grid.cell_of_wgs84(m[-1].x * 1e-7, m[-1].y * 1e-7) for m in v.missions]
        assert all(c is not None for c in cells)
        r0, c0 = small.uav.initial_cell
        assert abs(cells[0][0] - r0) + abs(cells[0][1] - c0) == 1  # a neighbour of the launch cell
    # telemetry went MAVSDK -> bridge -> zenoh -> planner state
    assert all(u.alive and u.departed for u in svc.state.uavs.values())
    # it flew until the 20 slots it was given ran out, or until both vehicles had been sent home
    # (these vehicles report their battery, not the paper's energy model, and no camera)
    with sqlite3.connect(tmp_path / "m.sqlite") as db:
        rows = db.execute("SELECT detail FROM events WHERE kind = 'rtl' AND detail LIKE '%energy%'").fetchall()
    sent_home_for_energy = {int(d.split()[0]) for (d,) in rows}
    assert summary.slots == 20 or sent_home_for_energy == {1, 2}
    assert summary.slots >= 10
    assert summary.command_stats["goto_ok"] >= 10  # a target nearly every slot once steering by mission
    for v in vehicles:
        assert len(v.missions) >= 3  # several slots' targets, each as its own one-waypoint mission
        assert grid.cell_of_local(v.x, v.y) != tuple(small.uav.initial_cell)  # it flew where it was sent
