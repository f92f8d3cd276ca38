"""Routes exported as QGroundControl plans, read back by MAVSDK's own importer."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import MISSIONS, ROOT

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.mission_raw import MissionRaw  # noqa: E402

from sim_bridge.world.geo import Grid  # noqa: E402

jsonschema = pytest.importorskip("jsonschema")
SCHEMA = json.loads((ROOT / "tests" / "qgc_plan.schema.json").read_text())
from sim_bridge.vehicles.px4 import Px4Uav  # noqa: E402


def test_exported_plan_is_accepted_by_mavsdk_and_flies_the_route(small, tmp_path) -> None:
    """`planner export-plan` writes one .plan per UAV; MAVSDK imports it, and the waypoints are
    the cell centres of the route, which the vehicle then accepts as its mission."""
    cmd = [sys.executable, "-m", "planner.cli", "export-plan", "--mission", str(MISSIONS / "small.toml"), "--seed", "3"]
    p = subprocess.run([*cmd, "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    files = sorted(tmp_path.glob("*.plan"))
    assert [f.name for f in files] == ["small-uav1.plan", "small-uav2.plan"]
    plan = json.loads(files[0].read_text())
    assert plan["fileType"] == "Plan" and plan["mission"]["firmwareType"] == 12
    alt = small.uav.altitude_m  # the cells' waypoints; the others wait over home or come back
    route = [it for it in plan["mission"]["items"] if it["command"] == 16 and it["Altitude"] == alt]
    assert len(route) >= 5
    plans = [json.loads(f.read_text()) for f in files]
    for pl in plans:
        jsonschema.validate(pl, SCHEMA)
    mavsdk.log_subscribe(lambda level, message, file, line: level < mavsdk.LogLevel.WARN)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    uav = Px4Uav(small, 1, port=25900, client=("127.0.0.1", 25901))
    try:
        sdk.add_any_connection(uav.connection_url)
        uav.start()
        system = sdk.first_autopilot(5.0)
        assert system is not None
        raw = MissionRaw(system)
        imported = raw.import_qgroundcontrol_mission(str(files[0]))
        items = list(imported.mission_items)
        assert len(items) == len(plan["mission"]["items"])
        grid = Grid.from_mission(small)
        waypoints = [it for it in items if it.command == 16 and it.z == pytest.approx(alt)]
        for it, src in zip(waypoints, route, strict=True):
            cell = grid.cell_of_wgs84(it.x * 1e-7, it.y * 1e-7)
            lat, lon, _ = grid.cell_center_wgs84(*cell)
            assert abs(it.x * 1e-7 - lat) < 1e-6 and abs(it.y * 1e-7 - lon) < 1e-6
            assert abs(it.x * 1e-7 - src["params"][4]) < 1e-6
            assert it.z == pytest.approx(small.uav.altitude_m)
        raw.upload_mission(items)
        assert len(uav.mission_items) == len(items)
    finally:
        sdk.destroy()
        uav.stop()


def test_plans_from_a_service_database_are_the_flight_as_flown(small, tmp_path) -> None:
    """The routes flown, from the SQLite the service wrote, become one plan per vehicle as it
    flew: from its own home (distinct homes, each a rally point), for its own autopilot
    (ArduCopter's plan says ArduPilot), each target at the point and height the service sent
    it to (a waiting point a layer up is not photographed), a slot it stayed holding its
    waypoint a slot longer, and its own return layer home. An older database without legs
    still exports its decisions' cells; a missing one is one line."""
    import sqlite3

    from planner.airspace.rules import return_layer
    from planner.export import flown_from_db, write_plans
    from planner.state import MissionState
    from planner.store import Store

    grid, alt, slot_s = Grid.from_mission(small), small.uav.altitude_m, small.slot.total_s
    homes = {1: grid.frame.to_wgs84(40.0, 50.0, 0.0)[:2], 2: grid.frame.to_wgs84(70.0, 50.0, 0.0)[:2]}
    centre = {cell: grid.cell_center_wgs84(*cell)[:2] for cell in [(1, 0), (1, 1), (0, 0)]}
    db = tmp_path / "m.sqlite"
    store, st = Store(db, small), MissionState(small, [1, 2])
    store.save_fleet([(1, "px4", *homes[1], 100.0), (2, "arducopter", *homes[2], 102.0)])
    from planner.decide import Decision

    def decision(cells: list[tuple[int, int]]) -> Decision:
        n = len(cells)
        return Decision(np.zeros(n, np.int64), np.array(cells), np.zeros((n, 3)), np.full((n, 2), 0.5), 0.0)

    # slot 0: both to cell (1, 0), UAV 2 to its waiting point a layer up; slot 1: UAV 1 stays, 2 moves
    # on; slot 2: UAV 1 moves on, 2 stays (its last slot: no waypoint for it)
    store.save_slot(0, st, decision([(1, 0), (1, 0)]), set(), legs=[(1, *centre[1, 0], alt, True),
                    (2, *centre[1, 0], alt + 6.0, False)])  # fmt: skip
    store.save_slot(1, st, decision([(1, 0), (1, 1)]), set(), legs=[(2, *centre[1, 1], alt, True)])
    store.save_slot(2, st, decision([(0, 0), (1, 1)]), set(), legs=[(1, *centre[0, 0], alt, True)])
    store.close()
    routes, fleet = flown_from_db(db, small)
    assert routes[1][1] is None and routes[2][0].rel_alt_m == alt + 6.0 and not routes[2][0].photo
    files = write_plans(small, routes, tmp_path / "plans", fleet)
    plans = [json.loads(f.read_text()) for f in files]
    for k, plan in enumerate(plans):
        jsonschema.validate(plan, SCHEMA)
        m = plan["mission"]
        assert m["plannedHomePosition"][:2] == pytest.approx(list(homes[k + 1]))
        assert plan["rallyPoints"]["points"][0][:2] == pytest.approx(list(homes[k + 1]))
        land = m["items"][-1]
        assert land["command"] == 21 and land["params"][4:6] == pytest.approx(list(homes[k + 1]))
        assert m["items"][-2]["Altitude"] == return_layer(k, alt)  # over home on its own layer
    assert [p["mission"]["firmwareType"] for p in plans] == [12, 3]
    wp1 = [it for it in plans[0]["mission"]["items"] if it["command"] == 16]
    assert wp1[0]["params"][0] > slot_s  # it stayed a slot: its hold is that slot longer
    wp2 = [(it["Altitude"], it["params"][0]) for it in plans[1]["mission"]["items"] if it["command"] == 16]
    assert (
        wp2[0][0] == alt + 6.0 and wp2[1][0] == alt and wp2[1][1] == pytest.approx(slot_s - 100 / small.uav.speed_mps)
    )
    cmds2 = [it["command"] for it in plans[1]["mission"]["items"]]
    assert cmds2 == [22, 178, 16, 16, 2000, 16, 16, 21]  # no photo at the waiting point
    # an older database: decisions only
    old = tmp_path / "old.sqlite"
    c = sqlite3.connect(old)
    c.execute("CREATE TABLE decisions (slot, sysid, action, row, col, lat, lon, alt, w_cov, w_comm)")
    c.executemany("INSERT INTO decisions VALUES (?,?,?,?,?,0,0,0,0,0)",
                  [(0, 1, 2, 0, 1), (0, 2, 0, 1, 0), (1, 1, 2, 0, 2), (1, 2, -1, 1, 0)])  # fmt: skip
    c.commit()
    c.close()
    routes, fleet = flown_from_db(old, small)
    assert [step is None for step in routes[2]] == [False, True] and len(fleet) == 2
    cmd = [sys.executable, "-m", "planner.cli", "export-plan", "--mission", str(MISSIONS / "small.toml")]
    p = subprocess.run(
        [*cmd, "--db", str(tmp_path / "none.sqlite")], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2 and "no such database" in p.stderr


def test_exported_plans_carry_what_a_pilot_needs(small, tmp_path) -> None:
    """Each plan photographs every cell it visits, flies the mission speed from the start, waits at
    its own launch layer, stays inside the service's geofence, and tells QGC the real speed.

    Checked against QGroundControl's plan format (tests/qgc_plan.schema.json) and by hand."""
    from planner.airspace.rules import launch_layer, return_layer
    from planner.export import qgc_plan, steps_from_cells

    grid = Grid.from_mission(small)
    route = [(0, 1), (0, 2), (1, 2)]
    plans = [qgc_plan(small, steps_from_cells(small, route), index=k) for k in range(2)]
    for k, plan in enumerate(plans):
        jsonschema.validate(plan, SCHEMA)
        items = plan["mission"]["items"]
        cmds = [it["command"] for it in items]
        assert cmds == [22, 178] + [16, 2000] * len(route) + [16, 16, 21]  # climb in place, over home, land
        assert items[1]["params"][:2] == [1, small.uav.speed_mps]  # ground speed, the mission's
        assert all(it["params"][2] == 1 for it in items if it["command"] == 2000)  # one photo per cell
        assert items[0]["Altitude"] == small.uav.altitude_m + launch_layer(k)
        cells = [it for it in items if it["command"] == 16][: len(route)]
        assert all(it["Altitude"] == small.uav.altitude_m for it in cells)
        assert [it["Altitude"] for it in items[-3:-1]] == [return_layer(k, small.uav.altitude_m)] * 2
        assert plan["mission"]["hoverSpeed"] == plan["mission"]["cruiseSpeed"] == small.uav.speed_mps
        fence = plan["geoFence"]["polygons"][0]
        assert fence["inclusion"]
        # the fence is the one the service uploads: the survey area and the home (inside it here),
        # wider by the stopping distance from 20 m/s at 2 m/s^2, 100 m; its corners map back within 1 cm
        w, h, d = small.area.width_m, small.area.height_m, 100.0
        back = [grid.frame.to_local(lat, lon, small.mission.origin.altitude_m)[:2] for lat, lon in fence["polygon"]]
        assert np.allclose(back, [(-d, -d), (w + d, -d), (w + d, h + d), (-d, h + d)], atol=0.01)
    assert plans[0]["mission"]["items"][0]["Altitude"] != plans[1]["mission"]["items"][0]["Altitude"]
