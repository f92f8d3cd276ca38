"""The ground users and the radio channel, behind zenoh, driven by the vehicles' true positions.

:class:`GuChannelSim` keeps one episode of the world model (``World`` with B = 1) and, once
per slot, reads where the software UAVs really are, snaps each to the cell it is over, and
runs the rest of the slot with :meth:`World.advance`: the users move (Gauss-Markov), the
channel is drawn, users are associated and their queues drain. The physics is therefore the
training environment's, to the bit: the same seed and the same moves give the same C(t),
R(t) and D_n(t) whether the UAVs are the training environment's integers or MAVLink
vehicles (tested).

Coverage truth C^t is kept from the vehicles' camera captures only (:meth:`capture`); a UAV
counts as departed once it has been over a cell other than the launch cell, as in the model,
and serves users only while it is in the air at mission altitude.
Each slot, every user publishes a :class:`~sim_bridge.bus.contract.GuReport` and the simulator a
:class:`~sim_bridge.bus.contract.Status`; every user holds a liveliness token while it takes part.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from sim_bridge.bus.contract import GuReport, Keys, Status, encode
from sim_bridge.world.geo import LocalFrame
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import World

#: A vehicle position source: (M, 3) array of (x east m, y north m, height m) per UAV, and
#: an (M,) bool array "airborne" (in the air at mission altitude).
Positions = Callable[[], tuple[np.ndarray, np.ndarray]]


class GuChannelSim:
    def __init__(
        self, mission: Mission, positions: Positions, seed: int = 0, session=None, keys: Keys | None = None
    ) -> None:
        self.mission = mission
        self.positions = positions
        self.world = World(mission, 1, seed=seed)
        self.frame = LocalFrame.from_mission(mission)
        self.session = session
        self.keys = keys or Keys(mission.mission.name)
        self.slot = 0
        self._lock = threading.Lock()
        self._tokens: list = []
        self._pubs: list = []
        self._status_pub = None
        self._last_close: tuple[list[bytes], bytes] | None = None  # the last slot's reports and status, encoded
        if session is not None:
            live = session.liveliness()
            self._tokens = [live.declare_token(self.keys.alive_gu(n)) for n in range(mission.users.count)]
            self._pubs = [session.declare_publisher(self.keys.gu_report(n)) for n in range(mission.users.count)]
            self._status_pub = session.declare_publisher(self.keys.status)

    def close(self) -> None:
        for t in self._tokens:
            t.undeclare()
        for p in self._pubs:
            p.undeclare()
        if self._status_pub is not None:
            self._status_pub.undeclare()
        self._tokens, self._pubs, self._status_pub = [], [], None

    def __enter__(self) -> GuChannelSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- inputs
    def capture(self, x_m: float, y_m: float) -> bool:
        """A camera capture at local (x, y): marks the cell below; returns whether it was new."""
        L = self.mission.area.cell_m
        row, col = int(y_m // L), int(x_m // L)
        if not (0 <= row < self.world.H and 0 <= col < self.world.W):
            return False
        with self._lock:
            cap = self.world.state.captured[0]
            new = not cap[row, col]
            cap[row, col] = True
            return new

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) cells the vehicles are over now (clipped to the grid) and (M,) airborne flags."""
        xyz, airborne = self.positions()
        L = self.mission.area.cell_m
        rows = np.clip((xyz[:, 1] // L).astype(np.int64), 0, self.world.H - 1)
        cols = np.clip((xyz[:, 0] // L).astype(np.int64), 0, self.world.W - 1)
        return np.stack([rows, cols], axis=1), np.asarray(airborne, bool)

    # -- the slot
    def step_slot(self) -> dict[str, float]:
        """Close the current slot at the vehicles' present cells; publish reports and status."""
        cells, airborne = self.cells()
        with self._lock:
            w = self.world
            prev = w.state.cell[0].copy()
            moved = airborne & (cells != prev).any(axis=1)
            # A grounded vehicle keeps the cell it is on (it does not fly, and cannot serve).
            new = np.where(airborne[:, None], cells, prev)
            w.advance(new[None], moved[None], flying=airborne[None], capture=False)
            self.slot = int(w.state.t[0])
            reports = self._reports() if self.session is not None else []
            m = w.metrics()
        status = Status(
            source="simulator",
            slot=self.slot,
            coverage=float(m["coverage"][0]),
            communication=float(np.clip(m["communication"][0], 0.0, 1.0)),
            completion_slot=int(m["completion_slot"][0]),
            uavs=self.mission.uav.count,
            users=self.mission.users.count,
        )
        self._last_close = ([encode(r) for r in reports], encode(status))
        self.republish()
        return status.model_dump()

    def republish(self) -> None:
        """The last closed slot's reports and status again, unchanged: what a planner that
        came back (a restart, a resume) starts the open slot from. Reports before the status,
        as at the close, so the status never overtakes its users' reports."""
        if self._last_close is None:
            return
        reports, status = self._last_close
        for pub, rep in zip(self._pubs, reports, strict=True):
            pub.put(rep)
        if self._status_pub is not None:
            self._status_pub.put(status)

    def publish_start(self) -> None:
        """The users as they are before the first slot (slot 0): where each starts, with all its
        data. The planner's first decision needs them as the model's does; the simulator repeats
        them until its first slot, so that a planner that connects late still hears them."""
        with self._lock:
            reports = self._reports() if self.session is not None and self.slot == 0 else []
        for pub, rep in zip(self._pubs, reports, strict=False):
            pub.put(encode(rep))

    def _reports(self) -> list[GuReport]:
        s = self.world.state
        xy = s.gu_pos[0]
        lat, lon, _ = self.frame.to_wgs84(xy[:, 0], xy[:, 1], np.zeros(len(xy)))
        size = (self.mission.area.width_m, self.mission.area.height_m)
        return [
            GuReport(
                gu=n,
                slot=self.slot,
                x_m=float(min(max(xy[n, 0], 0.0), size[0])),
                y_m=float(min(max(xy[n, 1], 0.0), size[1])),
                lat=float(lat[n]),
                lon=float(lon[n]),
                data_bits=float(s.gu_data[0, n]),
                serving_sysid=int(s.assoc[0, n]) + 1,  # UAV index m is system id m + 1
                gain=float(s.gain[0, n]),
            )
            for n in range(self.mission.users.count)
        ]

    @property
    def done(self) -> bool:
        return bool(self.world.done[0])
