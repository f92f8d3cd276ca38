"""Routes as QGroundControl ``.plan`` files (what MAVSDK's ``import_qgroundcontrol_mission`` reads).

A route is the sequence of cells a UAV was sent to: flown (from the service's SQLite
decisions) or planned (a rollout of the policy in the world model). Each becomes one plan per
UAV (:func:`qgc_plan`): take-off to its launch layer, the mission speed, a waypoint and a photo
per cell centre at mission altitude (relative to home, QGC's ``AltitudeMode`` 1), a return to
launch, and the survey area as a geofence.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np

from sim_bridge.geo import Grid
from sim_bridge.mission import Mission

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_IMAGE_START_CAPTURE = 2000
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
SPEED_TYPE_GROUND = 1


def qgc_plan(mission: Mission, cells: list[tuple[int, int]], index: int = 0) -> dict:
    """A QGroundControl plan (JSON-ready dict) for UAV ``index`` flying through ``cells`` in order.

    What a pilot gets: a take-off to the UAV's own launch layer (``planner.airspace``: UAVs wait
    over the launch point at distinct heights), the mission ground speed (DO_CHANGE_SPEED: PX4
    and ArduPilot otherwise cruise at their defaults), then per cell a waypoint at the centre at
    mission height and one photo there (IMAGE_START_CAPTURE, all cameras, one image: the camera
    model covers exactly the cell below), and a return to launch. ``cruiseSpeed`` and
    ``hoverSpeed`` are the mission speed (QGC's time estimate of a multicopter uses hoverSpeed);
    the geofence is the survey area as an inclusion polygon.
    """
    from planner.airspace import launch_layer

    grid = Grid.from_mission(mission)
    alt = mission.uav.altitude_m
    home = grid.cell_center_wgs84(*mission.uav.initial_cell)
    speed = mission.uav.speed_mps
    items = []

    def item(command: int, params: list, frame: int = MAV_FRAME_GLOBAL_RELATIVE_ALT, altitude: float = alt) -> None:
        geo = frame == MAV_FRAME_GLOBAL_RELATIVE_ALT
        items.append({
            "type": "SimpleItem", "autoContinue": True, "command": command, "doJumpId": len(items) + 1,
            "frame": frame, "params": params,
            **({"Altitude": altitude, "AltitudeMode": 1, "AMSLAltAboveTerrain": None} if geo else {}),
        })  # fmt: skip

    up = alt + launch_layer(index)
    item(MAV_CMD_NAV_TAKEOFF, [0, 0, 0, None, home[0], home[1], up], altitude=up)
    item(MAV_CMD_DO_CHANGE_SPEED, [SPEED_TYPE_GROUND, speed, -1, 0, 0, 0, 0], frame=MAV_FRAME_MISSION)
    for r, c in cells:
        lat, lon, _ = grid.cell_center_wgs84(int(r), int(c))
        item(MAV_CMD_NAV_WAYPOINT, [0, 0, 0, None, lat, lon, alt])
        item(MAV_CMD_IMAGE_START_CAPTURE, [0, 0, 1, 0, 0, 0, 0], frame=MAV_FRAME_MISSION)
    item(MAV_CMD_NAV_RETURN_TO_LAUNCH, [0, 0, 0, 0, 0, 0, 0], frame=MAV_FRAME_MISSION)
    w, h = mission.area.width_m, mission.area.height_m
    corners = [grid.frame.to_wgs84(x, y, 0.0)[:2] for x, y in ((0, 0), (w, 0), (w, h), (0, h))]
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "hdwdrl-planner",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT_PX4,
            "vehicleType": MAV_TYPE_QUADROTOR,
            "globalPlanAltitudeMode": 1,
            "cruiseSpeed": speed,
            "hoverSpeed": speed,
            "plannedHomePosition": [home[0], home[1], mission.mission.origin.altitude_m],
            "items": items,
        },
        "geoFence": {
            "circles": [],
            "polygons": [{"inclusion": True, "polygon": [[float(a), float(b)] for a, b in corners], "version": 1}],
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
    }


def routes_from_db(path: str | Path) -> dict[int, list[tuple[int, int]]]:
    """Cells each vehicle was sent to, per slot, from a service database (holds dropped)."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = db.execute("SELECT sysid, row, col FROM decisions WHERE action >= 0 ORDER BY slot, sysid").fetchall()
    finally:
        db.close()
    out: dict[int, list[tuple[int, int]]] = {}
    for s, r, c in rows:
        out.setdefault(int(s), []).append((int(r), int(c)))
    return out


def routes_from_rollout(mission: Mission, planner, seed: int) -> dict[int, list[tuple[int, int]]]:
    """Cells each UAV moves to in one episode of the world model (system id = index + 1)."""
    from sim_bridge.world import World

    w = World(mission, 1, seed=seed)
    planner.reset(w)
    out: dict[int, list[tuple[int, int]]] = {m + 1: [] for m in range(mission.uav.count)}
    while not w.done[0]:
        before = w.state.cell[0].copy()
        w.step(planner.act(w))
        for m in np.nonzero((w.state.cell[0] != before).any(axis=1))[0]:
            out[int(m) + 1].append(tuple(int(v) for v in w.state.cell[0, m]))
        if w.completion_slot[0] > 0:
            break
    return out


def write_plans(mission: Mission, routes: dict[int, list[tuple[int, int]]], out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for sysid, cells in sorted(routes.items()):
        p = out / f"{mission.mission.name}-uav{sysid}.plan"
        p.write_text(json.dumps(qgc_plan(mission, cells, index=sysid - 1), indent=2))
        files.append(p)
    return files
