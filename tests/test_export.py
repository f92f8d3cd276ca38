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

from sim_bridge.geo import Grid  # noqa: E402

jsonschema = pytest.importorskip("jsonschema")
SCHEMA = json.loads((ROOT / "tests" / "qgc_plan.schema.json").read_text())
from sim_bridge.px4 import Px4Uav  # noqa: E402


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
    route = [it for it in plan["mission"]["items"] if it["command"] == 16]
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
        waypoints = [it for it in items if it.command == 16]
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


def test_export_from_a_service_database(tmp_path) -> None:
    """The routes flown, from the SQLite the service wrote, become plans too."""
    import sqlite3

    from planner.export import routes_from_db

    db = tmp_path / "m.sqlite"
    c = sqlite3.connect(db)
    c.execute("CREATE TABLE decisions (slot, sysid, action, row, col, lat, lon, alt, w_cov, w_comm)")
    c.executemany("INSERT INTO decisions VALUES (?,?,?,?,?,0,0,0,0,0)",
                  [(1, 1, 2, 0, 1), (1, 2, 0, 1, 0), (2, 1, 2, 0, 2), (2, 2, -1, 1, 0)])  # fmt: skip
    c.commit()
    c.close()
    assert routes_from_db(db) == {1: [(0, 1), (0, 2)], 2: [(1, 0)]}
    cmd = [sys.executable, "-m", "planner.cli", "export-plan", "--mission", str(MISSIONS / "small.toml")]
    p = subprocess.run(
        [*cmd, "--db", str(tmp_path / "none.sqlite")], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2 and "no such database" in p.stderr


def test_exported_plans_carry_what_a_pilot_needs(small, tmp_path) -> None:
    """Each plan photographs every cell it visits, flies the mission speed from the start, waits at
    its own launch layer, stays inside the survey area's fence, and tells QGC the real speed.

    Checked against QGroundControl's plan format (tests/qgc_plan.schema.json) and by hand."""
    from planner.airspace import launch_layer
    from planner.export import qgc_plan

    grid = Grid.from_mission(small)
    route = [(0, 1), (0, 2), (1, 2)]
    plans = [qgc_plan(small, route, index=k) for k in range(2)]
    for k, plan in enumerate(plans):
        jsonschema.validate(plan, SCHEMA)
        items = plan["mission"]["items"]
        cmds = [it["command"] for it in items]
        assert cmds == [22, 178] + [16, 2000] * len(route) + [20]
        assert items[1]["params"][:2] == [1, small.uav.speed_mps]  # ground speed, the mission's
        assert all(it["params"][2] == 1 for it in items if it["command"] == 2000)  # one photo per cell
        assert items[0]["Altitude"] == small.uav.altitude_m + launch_layer(k)
        assert all(it["Altitude"] == small.uav.altitude_m for it in items if it["command"] == 16)
        assert plan["mission"]["hoverSpeed"] == plan["mission"]["cruiseSpeed"] == small.uav.speed_mps
        fence = plan["geoFence"]["polygons"][0]
        assert fence["inclusion"]
        # the fence is the survey area: its corners map back to the area's corners, within 1 cm
        w, h = small.area.width_m, small.area.height_m
        back = [grid.frame.to_local(lat, lon, small.mission.origin.altitude_m)[:2] for lat, lon in fence["polygon"]]
        assert np.allclose(back, [(0, 0), (w, 0), (w, h), (0, h)], atol=0.01)
    assert plans[0]["mission"]["items"][0]["Altitude"] != plans[1]["mission"]["items"][0]["Altitude"]
