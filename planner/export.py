"""Routes as QGroundControl ``.plan`` files (what MAVSDK's ``import_qgroundcontrol_mission`` reads).

A route is the cell each UAV was in, slot by slot: flown (from the service's SQLite decisions,
with the vehicles' homes and autopilots as the service met them) or planned (a rollout of the
policy in the world model, from the launch spots a simulated fleet stands on). Each becomes one
plan per UAV (:func:`qgc_plan`), flown as the service flew it: take-off over its own home to its
launch layer, the mission speed, per slot a waypoint at the point and height the service sent
it to (a planned route: the cell's centre at mission height) that holds until the slot's end (a
slot spent where it was holds a slot longer) and a photo there where one was taken,
then the way home on its own return layer and a landing at its home; its home is the plan's
home and a rally point, the survey area its geofence.
"""

from __future__ import annotations

import json
import math
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from sim_bridge.world.geo import Grid
from sim_bridge.world.mission import LAUNCH_SPACING_M, Mission

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_IMAGE_START_CAPTURE = 2000
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
SPEED_TYPE_GROUND = 1
#: QGC's firmwareType per autopilot, as the service names them (planner.mavlink_out dialects).
FIRMWARE = {"px4": MAV_AUTOPILOT_PX4, "arducopter": MAV_AUTOPILOT_ARDUPILOTMEGA}


@dataclass(frozen=True)
class Vehicle:
    """One UAV as a plan needs it: where its home is (WGS84, AMSL) and which autopilot flies it."""

    lat: float
    lon: float
    amsl_m: float
    autopilot: str = "px4"


@dataclass(frozen=True)
class Leg:
    """One slot's target of one UAV: the point it was sent to (a cell's centre, or a waiting
    point of the airspace rules), its height above home, and whether it photographed there."""

    lat: float
    lon: float
    rel_alt_m: float
    photo: bool = True


#: A UAV's slots, in order: its leg of each slot, None for a slot it stayed where it was.
Steps = list[Leg | None]


def simulated_fleet(mission: Mission, spacing_m: float = LAUNCH_SPACING_M) -> dict[int, Vehicle]:
    """The homes of a simulated fleet (``planner sim`` / ``demo``: launch spots ``spacing_m``
    apart in the launch cell), by system id: what a planned route takes off from."""
    from sim_bridge.vehicles.vehicle import launch_spots

    grid = Grid.from_mission(mission)
    r0, c0 = mission.uav.initial_cell
    cx, cy = grid.cell_center_local(r0, c0)
    out = {}
    for i, (dx, dy) in enumerate(launch_spots(mission.uav.count, spacing_m)):
        lat, lon, _ = grid.frame.to_wgs84(cx + dx, cy + dy, 0.0)
        out[i + 1] = Vehicle(float(lat), float(lon), mission.mission.origin.altitude_m)
    return out


def steps_from_cells(mission: Mission, cells: list[tuple[int, int]]) -> Steps:
    """A route of cells (the UAV's cell at the end of each slot) as steps: a leg to the cell's
    centre at mission height, photographed, where the cell changes; a stay where it does not."""
    grid = Grid.from_mission(mission)
    steps: Steps = []
    last = tuple(mission.uav.initial_cell)
    for cell in map(tuple, cells):
        if cell == last:
            steps.append(None)
            continue
        lat, lon, _ = grid.cell_center_wgs84(int(cell[0]), int(cell[1]))
        steps.append(Leg(float(lat), float(lon), mission.uav.altitude_m))
        last = cell
    return steps


def qgc_plan(mission: Mission, steps: Steps, index: int = 0, vehicle: Vehicle | None = None) -> dict:
    """A QGroundControl plan (JSON-ready dict) for UAV ``index`` flying ``steps`` (one per slot)
    from ``vehicle``'s home (default: the launch cell's centre, PX4).

    What a pilot gets: a take-off over its home to the UAV's own launch layer
    (``planner.airspace.rules``: UAVs wait over their launch spots at distinct heights), held there
    for the slots it waited in the launch queue; the mission ground speed (DO_CHANGE_SPEED: PX4
    and ArduPilot otherwise cruise at their defaults); per leg a waypoint at its point and
    height, holding until its slot is over (the slot's length less the leg's flight; a slot more
    for each slot it stayed), and one photo there where the service took one (IMAGE_START_CAPTURE,
    all cameras, one image: the camera model covers exactly the cell below); then the service's
    way home: a climb in place to its return layer, the point above its home at that layer, a
    landing there. Heights are relative to its home (AltitudeMode 1). ``cruiseSpeed`` and
    ``hoverSpeed`` are the mission speed (QGC's time estimate of a multicopter uses hoverSpeed);
    the geofence is the service's (the survey area and the home, wider by the stopping distance
    from the mission speed: ``fence_polygon``) as an inclusion polygon; its home is a rally point.
    """
    from planner.airspace.rules import fence_margin, fence_polygon, launch_layer, return_layer

    grid = Grid.from_mission(mission)
    alt = mission.uav.altitude_m
    if vehicle is None:
        lat0, lon0, _ = grid.cell_center_wgs84(*mission.uav.initial_cell)
        vehicle = Vehicle(float(lat0), float(lon0), mission.mission.origin.altitude_m)
    home = (vehicle.lat, vehicle.lon)
    speed, slot_s = mission.uav.speed_mps, mission.slot.total_s
    items = []

    def item(command: int, params: list, frame: int = MAV_FRAME_GLOBAL_RELATIVE_ALT, altitude: float = alt) -> None:
        geo = frame == MAV_FRAME_GLOBAL_RELATIVE_ALT
        items.append({
            "type": "SimpleItem", "autoContinue": True, "command": command, "doJumpId": len(items) + 1,
            "frame": frame, "params": params,
            **({"Altitude": altitude, "AltitudeMode": 1, "AMSLAltAboveTerrain": None} if geo else {}),
        })  # fmt: skip

    def local(lat: float, lon: float) -> tuple[float, float]:
        x, y, _ = grid.frame.to_local(lat, lon, 0.0)
        return float(x), float(y)

    steps = list(steps)
    while steps and steps[-1] is None:
        steps.pop()  # waiting out the last slots before the homecoming: no waypoint
    up = alt + launch_layer(index)
    item(MAV_CMD_NAV_TAKEOFF, [0, 0, 0, None, home[0], home[1], up], altitude=up)
    item(MAV_CMD_DO_CHANGE_SPEED, [SPEED_TYPE_GROUND, speed, -1, 0, 0, 0, 0], frame=MAV_FRAME_MISSION)
    waiting = 0
    while waiting < len(steps) and steps[waiting] is None:
        waiting += 1  # the launch queue: it waits over its home on its launch layer
    if waiting:
        item(MAV_CMD_NAV_WAYPOINT, [waiting * slot_s, 0, 0, None, home[0], home[1], up], altitude=up)
    here, last_wp = local(*home), None
    for leg in steps[waiting:]:
        if leg is None:  # a slot it stayed: its waypoint holds one slot longer
            items[last_wp]["params"][0] += slot_s
            continue
        there = local(leg.lat, leg.lon)
        hold = max(0.0, slot_s - math.dist(here, there) / speed)
        last_wp = len(items)
        item(MAV_CMD_NAV_WAYPOINT, [round(hold, 2), 0, 0, None, leg.lat, leg.lon, leg.rel_alt_m],
             altitude=leg.rel_alt_m)  # fmt: skip
        if leg.photo:
            item(MAV_CMD_IMAGE_START_CAPTURE, [0, 0, 1, 0, 0, 0, 0], frame=MAV_FRAME_MISSION)
        here = there
    back = return_layer(index, alt)
    if last_wp is not None:  # the homecoming as the service flies it: climb in place, over home, land
        lat, lon = items[last_wp]["params"][4:6]
        item(MAV_CMD_NAV_WAYPOINT, [0, 0, 0, None, lat, lon, back], altitude=back)
    item(MAV_CMD_NAV_WAYPOINT, [0, 0, 0, None, home[0], home[1], back], altitude=back)
    item(MAV_CMD_NAV_LAND, [0, 0, 0, None, home[0], home[1], 0], altitude=0.0)
    w, h = mission.area.width_m, mission.area.height_m
    fence = fence_polygon(w, h, [local(home[0], home[1])], fence_margin(speed))  # as the service uploads it
    corners = [grid.frame.to_wgs84(x, y, 0.0)[:2] for x, y in fence]
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "hdwdrl-planner",
        "mission": {
            "version": 2,
            "firmwareType": FIRMWARE.get(vehicle.autopilot, MAV_AUTOPILOT_PX4),
            "vehicleType": MAV_TYPE_QUADROTOR,
            "globalPlanAltitudeMode": 1,
            "cruiseSpeed": speed,
            "hoverSpeed": speed,
            "plannedHomePosition": [home[0], home[1], vehicle.amsl_m],
            "items": items,
        },
        "geoFence": {
            "circles": [],
            "polygons": [{"inclusion": True, "polygon": [[float(a), float(b)] for a, b in corners], "version": 1}],
            "version": 2,
        },
        "rallyPoints": {"points": [[home[0], home[1], back]], "version": 2},
    }


def flown_from_db(path: str | Path, mission: Mission) -> tuple[dict[int, Steps], dict[int, Vehicle]]:
    """What the service flew, from its database: each vehicle's steps slot by slot (its legs'
    targets as sent, ``Store.save_slot``'s legs; a slot without one: it stayed) and its home and
    autopilot (``Store.save_fleet``). A database written before legs were kept gives its
    decisions' cells instead, and the simulated fleet's homes."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        (last,) = db.execute("SELECT MAX(slot) FROM decisions").fetchone()
        slots = range(-1 if last is None else int(last) + 1)  # a slot missed (no decision): it stayed
        try:
            legs = db.execute("SELECT slot, sysid, lat, lon, rel_alt, photo FROM legs").fetchall()
            fleet_rows = db.execute("SELECT sysid, autopilot, home_lat, home_lon, home_amsl FROM fleet").fetchall()
        except sqlite3.OperationalError:  # an older database: no legs, no fleet
            legs, fleet_rows = [], []
        cells = db.execute("SELECT sysid, row, col FROM decisions ORDER BY slot, sysid").fetchall()
    finally:
        db.close()
    fleet = {int(s): Vehicle(lat, lon, amsl, autopilot) for s, autopilot, lat, lon, amsl in fleet_rows
             if lat is not None}  # fmt: skip
    fleet = {**simulated_fleet(mission), **fleet}
    if not legs:
        routes: dict[int, list[tuple[int, int]]] = {}
        for s, r, c in cells:
            routes.setdefault(int(s), []).append((int(r), int(c)))
        return {s: steps_from_cells(mission, route) for s, route in routes.items()}, fleet
    by = {(int(k), int(s)): Leg(lat, lon, rel, bool(photo)) for k, s, lat, lon, rel, photo in legs}
    sysids = sorted({s for _, s in by} | {int(s) for s, _, _ in cells})
    return {s: [by.get((k, s)) for k in slots] for s in sysids}, fleet


def routes_from_rollout(mission: Mission, planner, seed: int) -> dict[int, Steps]:
    """Each UAV's steps in one episode of the world model (system id = index + 1): its cell at
    the end of every slot, as legs to cell centres (``steps_from_cells``)."""
    from sim_bridge.world.model import World

    w = World(mission, 1, seed=seed)
    planner.reset(w)
    out: dict[int, list[tuple[int, int]]] = {m + 1: [] for m in range(mission.uav.count)}
    while not w.done[0]:
        w.step(planner.act(w))
        for m in range(mission.uav.count):
            out[m + 1].append(tuple(int(v) for v in w.state.cell[0, m]))
        if w.completion_slot[0] > 0:
            break
    return {s: steps_from_cells(mission, cells) for s, cells in out.items()}


def write_plans(mission: Mission, routes: dict[int, Steps], out_dir: str | Path,
                fleet: dict[int, Vehicle] | None = None) -> list[Path]:  # fmt: skip
    """One ``<mission>-uav<sysid>.plan`` per vehicle's steps in ``out_dir``; ``fleet``: the
    vehicles' homes and autopilots by system id (default: a simulated fleet's launch spots)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fleet = fleet or simulated_fleet(mission)
    files = []
    for sysid, steps in sorted(routes.items()):
        p = out / f"{mission.mission.name}-uav{sysid}.plan"
        p.write_text(json.dumps(qgc_plan(mission, steps, index=sysid - 1, vehicle=fleet.get(sysid)), indent=2))
        files.append(p)
    return files
