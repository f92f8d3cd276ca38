"""``planner report``: one self-contained HTML page of a stored mission, to look at after the flight.

The page is the live view's (``planner.web``), fed with one snapshot per slot rebuilt from the
service's database instead of the event stream, and a slider to go through them: the cells as
they were photographed (``captured_at``: the slot each cell was first counted in), each vehicle
where the service's telemetry put it at the end of the slot, its height, mode, battery and link
(``fleet_slots``), its commanded target and weights (``decisions``), its track so far, the homes,
C(t) and R(t). A first frame shows the fleet at its homes before take-off, a last one where each
vehicle ended (``ended_at`` events) and whether all landed. plotly.js and the data are inlined:
the file opens in any browser, offline, and can be mailed.

A database written before those tables existed still gives a page: cells from the photographed
legs, positions from the legs' targets, no battery or mode.
"""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path
from typing import Any

from planner.store import Store
from planner.web import axis_ticks, page
from sim_bridge.world.geo import Grid
from sim_bridge.world.mission import Mission


def _rows(db: sqlite3.Connection, sql: str) -> list[tuple]:
    try:
        return db.execute(sql).fetchall()
    except sqlite3.OperationalError:  # a table an older database does not have
        return []


def snapshots_from_db(path: str | Path, mission: Mission) -> list[dict[str, Any]]:
    """The stored mission as the live view's snapshots: before take-off, one per slot, the end.
    Raises StoreError for a file that is not this mission's database."""
    Store(path, mission, read_only=True).close()  # another mission's database: refused, one line
    grid = Grid.from_mission(mission)
    H, W, L = mission.area.rows, mission.area.cols, mission.area.cell_m
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        slots = _rows(db, "SELECT slot, coverage, communication, latency_s FROM slots ORDER BY slot")
        decisions = _rows(db, "SELECT slot, sysid, row, col, w_cov, w_comm FROM decisions")
        legs = _rows(db, "SELECT slot, sysid, lat, lon, rel_alt, photo FROM legs")
        fleet = _rows(db, "SELECT sysid, home_lat, home_lon FROM fleet")
        captured_at = _rows(db, "SELECT row, col, slot FROM captured_at")
        coverage = _rows(db, "SELECT row, col FROM coverage")
        states = _rows(db, "SELECT slot, sysid, x, y, rel_alt, battery, mode, link FROM fleet_slots")
        users = _rows(db, "SELECT x, y, data_bits, present FROM users ORDER BY gu")
        events = _rows(db, "SELECT kind, detail FROM events ORDER BY wall_time")
        completed = _rows(db, "SELECT value FROM meta WHERE key = 'completed'")
    finally:
        db.close()
    sysids = sorted({int(s) for s, *_ in fleet} | {int(r[1]) for r in decisions} | {int(r[1]) for r in legs}
                    | set(range(1, mission.uav.count + 1)))  # fmt: skip
    index = {s: k for k, s in enumerate(sysids)}
    homes = {}
    for s, lat, lon in fleet:
        if lat is not None and lon is not None:
            x, y, _ = grid.frame.to_local(lat, lon)
            homes[int(s)] = [round(float(x), 2), round(float(y), 2)]
    first_seen = {(int(r), int(c)): int(k) for r, c, k in captured_at}
    if not first_seen:  # an older database: the photographed legs' cells, then the final map
        for k, _s, lat, lon, _h, photo in sorted(legs):
            x, y, _ = grid.frame.to_local(lat, lon)
            cell = grid.cell_of_local(float(x), float(y))
            if photo and cell is not None:
                first_seen.setdefault(cell, int(k))
    final = {(int(r), int(c)) for r, c in coverage} | set(first_seen)
    by_decision = {(int(k), int(s)): (int(r), int(c), float(a), float(b)) for k, s, r, c, a, b in decisions}
    by_state = {(int(k), int(s)): row for k, s, *row in states}
    by_leg = {}
    for k, s, lat, lon, h, _photo in legs:
        x, y, _ = grid.frame.to_local(lat, lon)
        by_leg[(int(k), int(s))] = (round(float(x), 2), round(float(y), 2), round(float(h), 2))
    data0 = mission.users.initial_data_mbit * 1e6
    user_rows = [[round(float(x), 1), round(float(y), 1), round(float(d) / data0, 3), bool(p)] for x, y, d, p in users]
    released = {}
    for kind, detail in events:
        if kind == "released":
            s, _, why = detail.partition(" ")
            released.setdefault(int(s), why)
    ended = {}
    for kind, detail in events:
        if kind == "ended_at":
            parts = detail.split()
            ended[int(parts[0])] = (float(parts[1]), float(parts[2]), float(parts[3]), parts[4])
    landing = next((detail for kind, detail in reversed(events) if kind in ("landed", "not_landed")), None)
    landed_all = any(kind == "landed" for kind, _ in events)
    base = {
        "mission": mission.mission.name, "grid": [H, W], "cell_m": L, "rho_c": mission.task.rho_c,
        "rho_r": mission.task.rho_r, "users": user_rows, "tiles": [],
        "launch": [(mission.uav.initial_cell[1] + 0.5) * L, (mission.uav.initial_cell[0] + 0.5) * L],
        "ticks": axis_ticks(grid.frame, W * L, H * L),
    }  # fmt: skip
    history: list[list[float]] = []
    tracks: dict[str, list[list[float]]] = {str(s): [] for s in sysids}
    out: list[dict[str, Any]] = []

    def uav(s: int, k: int | None, pos, alt, battery, mode, link, airborne: bool) -> dict[str, Any]:
        d = by_decision.get((k, s)) if k is not None else None
        leg = by_leg.get((k, s)) if k is not None else None
        state = f"flown by its pilot ({released[s]})" if s in released and k is not None else ""
        return {"sysid": s, "index": index[s], "x": pos[0], "y": pos[1], "alt": alt, "mode": mode,
                "battery": battery, "link": link, "airborne": airborne, "state": state,
                "cell": None if d is None else [d[0], d[1]], "weights": None if d is None else [d[2], d[3]],
                "target": None if leg is None else [leg[0], leg[1]], "home": homes.get(s)}  # fmt: skip

    def frame(phase: str, slot: int | None, c: float, r: float, cells: set, fleet_now: list, ms=None) -> None:
        captured = "".join("1" if (rr, cc) in cells else "0" for rr in range(H) for cc in range(W))
        out.append({**base, "phase": phase, "slot": slot, "captured": captured, "coverage": round(c, 4),
                    "communication": round(min(max(r, 0.0), 1.0), 4), "uavs": fleet_now, "decision_ms": ms,
                    "history": [list(h) for h in history],
                    "tracks": {s: [list(p) for p in t] for s, t in tracks.items()}})  # fmt: skip

    frame(
        "pre-flight",
        None,
        0.0,
        0.0,
        set(),
        [uav(s, None, homes.get(s, [None, None]), 0.0, None, "-", "-", False) for s in sysids],
    )
    for k, c, r, latency in slots:
        k = int(k)
        history.append([k, round(float(c), 4), round(float(min(max(r, 0.0), 1.0)), 4)])
        fleet_now = []
        for s in sysids:
            st = by_state.get((k, s))
            leg = by_leg.get((k, s))
            if st is not None:
                x, y, alt, battery, mode, link = st
            elif leg is not None:
                x, y, alt, battery, mode, link = leg[0], leg[1], leg[2], None, "-", "-"
            else:
                x = y = alt = battery = None
                mode, link = "-", "-"
            if x is not None and y is not None:
                t = tracks[str(s)]
                if not t or math.dist(t[-1][:2], (x, y)) >= 2.0:
                    t.append([round(x, 2), round(y, 2), None if alt is None else round(alt, 2)])
            pos = [None if x is None else round(x, 2), None if y is None else round(y, 2)]
            airborne = alt is not None and alt > 1.0
            fleet_now.append(uav(s, k, pos, None if alt is None else round(alt, 2),
                                 None if battery is None else round(battery, 1), mode, link, airborne))  # fmt: skip
        cells = {cell for cell, at in first_seen.items() if at <= k}
        frame("mission", k, float(c), float(r), cells, fleet_now, round(float(latency) * 1e3, 2) if latency else None)
    if slots:
        k = int(slots[-1][0])
        c, r = float(slots[-1][1]), float(slots[-1][2])
        fleet_end = []
        for s in sysids:
            x, y, alt, landed = ended.get(s, (math.nan, math.nan, math.nan, "unknown"))
            ok = math.isfinite(x)
            fleet_end.append(uav(s, None, [round(x, 2) if ok else None, round(y, 2) if ok else None],
                                 round(alt, 2) if ok else None, None, landed.replace("_", " "), "-",
                                 landed != "on_ground" and ok))  # fmt: skip
        phase = "landed" if landed_all else "homecoming"
        frame(phase, k, c, r, final, fleet_end)
        out[-1]["note"] = landing or ("mission completed at slot " + completed[0][0] if completed else "")
    return out


def write_report(path: str | Path, mission: Mission, out: str | Path) -> Path:
    """The report page of database ``path`` at ``out`` (its folder made); returns ``out``."""
    snaps = snapshots_from_db(path, mission)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page(report=snaps), encoding="utf-8")
    return out
