"""Persistence of a running mission in SQLite, so a restarted planner resumes where it stopped.

Every slot is written in one transaction: the decisions, the coverage map, the captures seen
(by vehicle and image index, so a capture replayed after a restart is not counted twice), the
users' last reports and the vehicles' state. On start, :meth:`Store.restore` loads all of it
back into a :class:`~planner.state.MissionState`. The database is the embedded default; its
path is configurable (``:memory:`` for throw-away runs).
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np

from planner.decide import Decision
from planner.state import MissionState
from sim_bridge.world.mission import Mission, mission_to_dict

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS slots (
    slot INTEGER PRIMARY KEY, wall_time REAL NOT NULL, coverage REAL NOT NULL,
    communication REAL NOT NULL, latency_s REAL NOT NULL);
CREATE TABLE IF NOT EXISTS decisions (
    slot INTEGER NOT NULL, sysid INTEGER NOT NULL, action INTEGER NOT NULL, row INTEGER NOT NULL,
    col INTEGER NOT NULL, lat REAL NOT NULL, lon REAL NOT NULL, alt REAL NOT NULL,
    w_cov REAL NOT NULL, w_comm REAL NOT NULL, PRIMARY KEY (slot, sysid));
CREATE TABLE IF NOT EXISTS commands (
    slot INTEGER NOT NULL, sysid INTEGER NOT NULL, flying INTEGER NOT NULL, PRIMARY KEY (slot, sysid));
CREATE TABLE IF NOT EXISTS legs (
    slot INTEGER NOT NULL, sysid INTEGER NOT NULL, lat REAL NOT NULL, lon REAL NOT NULL, rel_alt REAL NOT NULL,
    photo INTEGER NOT NULL, PRIMARY KEY (slot, sysid));
CREATE TABLE IF NOT EXISTS fleet (
    sysid INTEGER PRIMARY KEY, autopilot TEXT NOT NULL, home_lat REAL, home_lon REAL, home_amsl REAL NOT NULL);
CREATE TABLE IF NOT EXISTS coverage (row INTEGER NOT NULL, col INTEGER NOT NULL, PRIMARY KEY (row, col));
CREATE TABLE IF NOT EXISTS captures (sysid INTEGER NOT NULL, image_index INTEGER NOT NULL,
    PRIMARY KEY (sysid, image_index));
CREATE TABLE IF NOT EXISTS users (
    gu INTEGER PRIMARY KEY, slot INTEGER NOT NULL, x REAL NOT NULL, y REAL NOT NULL,
    data_bits REAL NOT NULL, assoc INTEGER NOT NULL, gain REAL NOT NULL, present INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS vehicles (
    sysid INTEGER PRIMARY KEY, departed INTEGER NOT NULL, lost INTEGER NOT NULL, rtl INTEGER NOT NULL,
    target_row INTEGER, target_col INTEGER);
CREATE TABLE IF NOT EXISTS events (wall_time REAL NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS captured_at (row INTEGER NOT NULL, col INTEGER NOT NULL, slot INTEGER NOT NULL,
    PRIMARY KEY (row, col));
CREATE TABLE IF NOT EXISTS fleet_slots (
    slot INTEGER NOT NULL, sysid INTEGER NOT NULL, x REAL, y REAL, rel_alt REAL, battery REAL NOT NULL,
    mode TEXT NOT NULL, link TEXT NOT NULL, PRIMARY KEY (slot, sysid));
"""


class StoreError(RuntimeError):
    """A database that belongs to another mission, is held by another service, or cannot be
    opened; one line."""


def _make_folder(db: str) -> None:
    """The database's folder, or one line on why it cannot be there (a file in the path, no rights)."""
    try:
        Path(db).parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"{db}: cannot create the database there ({exc.strerror}: {exc.filename})") from None


class DatabaseLock:
    """An exclusive lock on ``<db>.lock`` while a service flies the database's mission.

    flock, not a pid file: the kernel drops it when its process dies, even by kill -9, so a
    crashed service never blocks its own ``--resume``. Taken before ``--fresh`` deletes anything,
    so a second service can neither fly the same mission nor delete a live database.
    """

    def __init__(self, db: str | Path) -> None:
        self.db = str(db)
        self.path = Path(f"{db}.lock")
        self._fd: int | None = None

    def acquire(self) -> DatabaseLock:
        if self.db == ":memory:":
            return self
        _make_folder(self.db)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"{self.db}: cannot create the database there ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise StoreError(f"{self.db} is in use by another planner service (pid {holder})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock; the file stays (removing it would race)
            self._fd = None


def stored_mission(path: str | Path) -> Mission:
    """The mission a database was flown for (its ``meta`` row), or a one-line StoreError."""
    from sim_bridge.world.mission import MissionError, mission_from_dict

    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            row = db.execute("SELECT value FROM meta WHERE key = 'mission'").fetchone()
        finally:
            db.close()
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{path}: not a planner database ({exc})") from None
    if row is None:
        raise StoreError(f"{path}: not a planner database (no mission recorded)")
    try:
        return mission_from_dict(json.loads(row[0]), source=f"{path}'s mission")
    except (MissionError, ValueError) as exc:
        raise StoreError(f"{path}: its stored mission is unreadable ({exc})") from None


class Store:
    def __init__(self, path: str | Path, mission: Mission, read_only: bool = False) -> None:
        self.path = str(path)
        try:
            if read_only:
                self.db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, check_same_thread=False)
            else:
                if self.path != ":memory:":
                    _make_folder(self.path)
                self.db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.execute("PRAGMA synchronous=NORMAL")
                self.db.executescript(SCHEMA)
            row = self.db.execute("SELECT value FROM meta WHERE key = 'mission'").fetchone()
        except sqlite3.OperationalError as exc:  # a folder we may not write, a path that is a file
            raise StoreError(f"{self.path}: cannot open the database ({exc})") from None
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a planner database ({exc})") from None
        self._lock = threading.Lock()
        here = json.dumps(mission_to_dict(mission), sort_keys=True)
        if row is None and not read_only:
            self.db.execute("INSERT INTO meta VALUES ('mission', ?)", (here,))
        elif row is None:
            raise StoreError(f"{self.path}: not a planner database (no mission recorded)")
        elif row[0] != here:
            name = json.loads(row[0])["mission"]["name"]
            raise StoreError(f"{self.path}: holds mission '{name}', not this one")

    @property
    def completed_slot(self) -> int | None:
        """The slot at which this database's mission met both thresholds, if it did."""
        row = self.db.execute("SELECT value FROM meta WHERE key = 'completed'").fetchone()
        return None if row is None else int(row[0])

    def mark_completed(self, slot: int) -> None:
        with self._lock:
            self.db.execute("INSERT OR REPLACE INTO meta VALUES ('completed', ?)", (str(int(slot)),))

    def close(self) -> None:
        self.db.close()

    @property
    def last_slot(self) -> int:
        row = self.db.execute("SELECT MAX(slot) FROM slots").fetchone()
        return -1 if row[0] is None else int(row[0])

    def event(self, kind: str, detail: str) -> None:
        with self._lock:
            self.db.execute("INSERT INTO events VALUES (?, ?, ?)", (time.time(), kind, detail))

    def save_slot(
        self,
        slot: int,
        state: MissionState,
        decision: Decision | None,
        rtl: set[int],
        at_close: tuple[float, float] | None = None,
        legs: list[tuple[int, float, float, float, bool]] = (),
    ) -> None:
        """One transaction: everything a restart needs to continue from this slot. The slot's row
        keeps C and R as they were when slot ``slot`` closed (``at_close``; default: now), so that
        C(t) is the model's even when the state already holds the next slot's photos. ``legs``:
        (sysid, lat, lon, height above home, photographed) of each target the slot sent, as
        flown (for plans of the flight, ``planner.export``)."""
        with self._lock, state._lock:
            cur = self.db.cursor()
            cur.execute("BEGIN")
            try:
                lat = decision.latency_s if decision is not None else 0.0
                cov, comm = at_close if at_close is not None else (state.coverage, state.comm_ratio)
                cur.execute("INSERT OR REPLACE INTO slots VALUES (?, ?, ?, ?, ?)", (slot, time.time(), cov, comm, lat))
                cur.executemany("INSERT OR REPLACE INTO legs VALUES (?, ?, ?, ?, ?, ?)",
                                [(slot, s, la, lo, h, int(ph)) for s, la, lo, h, ph in legs])  # fmt: skip
                if decision is not None:
                    cur.executemany("INSERT OR REPLACE INTO decisions VALUES (?,?,?,?,?,?,?,?,?,?)",
                                    _decision_rows(slot, state.sysids, decision))  # fmt: skip
                r, c = np.nonzero(state.captured)
                cur.executemany(
                    "INSERT OR IGNORE INTO coverage VALUES (?, ?)", zip(r.tolist(), c.tolist(), strict=True)
                )
                # ... and the slot each cell was first seen photographed in (planner report's replay)
                cur.executemany("INSERT OR IGNORE INTO captured_at VALUES (?, ?, ?)",
                                [(rr, cc, slot) for rr, cc in zip(r.tolist(), c.tolist(), strict=True)])  # fmt: skip
                cur.executemany("INSERT OR IGNORE INTO captures VALUES (?, ?)", sorted(state.captures_seen))
                users = [
                    (
                        n,
                        int(state.gu_slot[n]),
                        float(state.gu_pos[n, 0]),
                        float(state.gu_pos[n, 1]),
                        float(state.gu_data[n]),
                        int(state.gu_assoc[n]),
                        float(state.gu_gain[n]),
                        int(state.gu_present[n]),
                    )
                    for n in range(len(state.gu_data))
                ]
                cur.executemany("INSERT OR REPLACE INTO users VALUES (?,?,?,?,?,?,?,?)", users)
                vehicles = [
                    (s, int(u.departed), int(u.lost), int(s in rtl), *state.commanded.get(s, (None, None)))
                    for s, u in state.uavs.items()
                ]
                cur.executemany("INSERT OR REPLACE INTO vehicles VALUES (?,?,?,?,?,?)", vehicles)
                cur.executemany("INSERT OR REPLACE INTO fleet_slots VALUES (?,?,?,?,?,?,?,?)", [
                    (slot, s, _finite(u.x), _finite(u.y), _finite(u.rel_alt), float(u.battery_pct), u.mode,
                     "lost" if u.lost else "lost for now" if u.link_lost else "ok" if u.alive else "waiting")
                    for s, u in state.uavs.items()])  # fmt: skip
                cur.execute("COMMIT")
            except BaseException:
                cur.execute("ROLLBACK")
                raise

    def save_fleet(self, vehicles: list[tuple[int, str, float | None, float | None, float]]) -> None:
        """The vehicles as the service met them: (sysid, autopilot, home latitude, longitude
        (None: it reported none), home altitude AMSL)."""
        with self._lock:
            self.db.executemany("INSERT OR REPLACE INTO fleet VALUES (?, ?, ?, ?, ?)", vehicles)

    def save_commanded(self, slot: int, sysids: list[int], decision: Decision, flying: np.ndarray) -> None:
        """The slot's decision, before any of it is sent (a write-ahead record): a service killed
        while the slot flies resumes by finishing this slot with this decision (:meth:`pending`),
        never by deciding it again from where the vehicles have got to meanwhile."""
        with self._lock:
            cur = self.db.cursor()
            cur.execute("BEGIN")
            try:
                cur.executemany("INSERT OR REPLACE INTO decisions VALUES (?,?,?,?,?,?,?,?,?,?)",
                                _decision_rows(slot, sysids, decision))  # fmt: skip
                cur.executemany("INSERT OR REPLACE INTO commands VALUES (?, ?, ?)",
                                [(slot, s, int(bool(flying[m]))) for m, s in enumerate(sysids)])  # fmt: skip
                cur.execute("COMMIT")
            except BaseException:
                cur.execute("ROLLBACK")
                raise

    def pending(self, sysids: list[int]) -> tuple[int, Decision, np.ndarray] | None:
        """The slot after the last saved one, if it was decided and commanded but never closed:
        (slot, its decision, which vehicles it flew); None when there is none."""
        slot = self.last_slot + 1
        query = (
            "SELECT d.sysid, d.action, d.row, d.col, d.lat, d.lon, d.alt, d.w_cov, d.w_comm, c.flying FROM decisions d "
            "JOIN commands c ON c.slot = d.slot AND c.sysid = d.sysid WHERE d.slot = ?"
        )
        rows = {s: r for s, *r in self.db.execute(query, (slot,))}
        if sorted(rows) != sorted(sysids):  # none, or written for another fleet: decided afresh
            return None
        r = np.array([rows[s] for s in sysids], dtype=float)
        decision = Decision(actions=r[:, 0].astype(np.int64), cells=r[:, 1:3].astype(np.int64), waypoints=r[:, 3:6],
                            weights=r[:, 6:8], latency_s=0.0)  # fmt: skip
        return slot, decision, r[:, 8].astype(bool)

    def restore(self, state: MissionState) -> tuple[int, set[int]]:
        """Load a previous run into ``state``; returns (last slot, vehicles already sent home)."""
        with state._lock:
            for r, c in self.db.execute("SELECT row, col FROM coverage"):
                state.captured[r, c] = True
            state.captures_seen |= {(s, i) for s, i in self.db.execute("SELECT sysid, image_index FROM captures")}
            for n, slot, x, y, data, assoc, gain, present in self.db.execute("SELECT * FROM users"):
                if n < len(state.gu_data):
                    state.gu_slot[n], state.gu_pos[n] = slot, (x, y)
                    state.gu_data[n] = min(state.gu_data[n], data)
                    state.gu_assoc[n], state.gu_gain[n], state.gu_present[n] = assoc, gain, bool(present)
                    state.gu_reported[n] = slot >= 0
            rtl = set()
            rows = self.db.execute("SELECT sysid, departed, rtl, target_row, target_col FROM vehicles")
            for s, departed, home, tr, tc in rows:  # liveness is re-learnt live
                if s in state.uavs:
                    state.uavs[s].departed = bool(departed)
                    if tr is not None:
                        state.commanded[s] = (int(tr), int(tc))  # plan on from where it was sent
                    if home:
                        rtl.add(s)
        return self.last_slot, rtl

    def decisions(self) -> list[tuple]:
        return self.db.execute("SELECT * FROM decisions ORDER BY slot, sysid").fetchall()

    def slots(self) -> list[tuple]:
        return self.db.execute("SELECT * FROM slots ORDER BY slot").fetchall()


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _decision_rows(slot: int, sysids: list[int], d: Decision) -> list[tuple]:
    """A decision as rows of the ``decisions`` table, one per vehicle."""
    cells, actions = d.cells.astype(int).tolist(), d.actions.astype(int).tolist()
    return [(slot, s, actions[m], *cells[m], *map(float, d.waypoints[m]), *map(float, d.weights[m]))
            for m, s in enumerate(sysids)]  # fmt: skip
