"""Routes as QGroundControl ``.plan`` files (what MAVSDK's ``import_qgroundcontrol_mission`` reads).

A route is the sequence of cells a UAV was sent to: flown (from the service's SQLite
decisions) or planned (a rollout of the policy in the world model). Each becomes one plan per
UAV: a take-off at the launch cell, one waypoint per cell centre at mission altitude
(relative to home, QGC's default ``AltitudeMode`` 1), and a return to launch.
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
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2


def qgc_plan(mission: Mission, cells: list[tuple[int, int]]) -> dict:
    """A QGroundControl plan (JSON-ready dict) flying through ``cells`` in order."""
    grid = Grid.from_mission(mission)
    alt = mission.uav.altitude_m
    home = grid.cell_center_wgs84(*mission.uav.initial_cell)
    items = []

    def item(command: int, params: list, frame: int = MAV_FRAME_GLOBAL_RELATIVE_ALT) -> None:
        items.append({
            "type": "SimpleItem", "autoContinue": True, "command": command, "doJumpId": len(items) + 1,
            "frame": frame, "params": params, "Altitude": alt, "AltitudeMode": 1, "AMSLAltAboveTerrain": None,
        })  # fmt: skip

    item(MAV_CMD_NAV_TAKEOFF, [0, 0, 0, None, home[0], home[1], alt])
    for r, c in cells:
        lat, lon, _ = grid.cell_center_wgs84(int(r), int(c))
        item(MAV_CMD_NAV_WAYPOINT, [0, 0, 0, None, lat, lon, alt])
    item(MAV_CMD_NAV_RETURN_TO_LAUNCH, [0, 0, 0, 0, 0, 0, 0], frame=2)
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "hdwdrl-planner",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT_PX4,
            "vehicleType": MAV_TYPE_QUADROTOR,
            "cruiseSpeed": mission.uav.speed_mps,
            "hoverSpeed": 5,
            "plannedHomePosition": [home[0], home[1], mission.mission.origin.altitude_m],
            "items": items,
        },
        "geoFence": {"circles": [], "polygons": [], "version": 2},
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
        p.write_text(json.dumps(qgc_plan(mission, cells), indent=2))
        files.append(p)
    return files
