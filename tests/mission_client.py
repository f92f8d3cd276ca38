"""Test helpers for the mission protocol: a ground station's mission client on pymavlink, and a
UDP proxy that duplicates and reorders datagrams (what a mesh radio or a cellular path does).

The client does what the MAVLink mission protocol asks of a ground station
(https://mavlink.io/en/services/mission.html) and nothing cleverer: on upload it answers every
MISSION_REQUEST / MISSION_REQUEST_INT with the item asked for (a repeat included) and re-sends
MISSION_COUNT only while no request has come; on download it asks for one item at a time and
asks again after a timeout. An error MISSION_ACK ends an upload, except
MAV_MISSION_INVALID_SEQUENCE, which ArduPilot sends for every duplicate item while the transfer
goes on (a client that gave up on it would fail every upload with one duplicated item).
"""

from __future__ import annotations

import os
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # after MAVLINK20 is set: pymavlink reads it on import

from sim_bridge.vehicles.mission_protocol import MissionItem

m2 = mavutil.mavlink


class MissionClient:
    """One pymavlink ``udpout`` connection to a vehicle, with upload and download."""

    def __init__(self, port: int, target: int = 1, sysid: int = 255, compid: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid)
        self.target = target
        self.invalid_sequence_acks = 0  # INVALID_SEQUENCE seen during uploads (ArduPilot: duplicates)
        self.count_resends = 0
        self.request_resends = 0

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self, timeout: float = 10.0):
        """Wake the vehicle up (udpout: it learns our address from what we send) and wait for its heartbeat."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.conn.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == self.target and msg.get_srcComponent() == 1:
                return msg
        return None

    def _recv(self, types: tuple[str, ...], timeout: float):
        msg = self.conn.recv_match(type=list(types), blocking=True, timeout=timeout)
        if msg is None or msg.get_srcSystem() != self.target:
            return None
        return msg

    def drain(self, for_s: float = 0.05) -> None:
        """Forget what is queued (late copies of an earlier transfer's messages)."""
        end = time.monotonic() + for_s
        while time.monotonic() < end:
            self.conn.recv_match(blocking=True, timeout=0.01)

    def upload(self, items: list[MissionItem], timeout: float = 20.0, quiet_s: float = 3.0) -> int | None:
        """Send ``items`` (seq 0..n-1); the MAV_MISSION_RESULT of the final ACK, or None on timeout."""
        mav = self.conn.mav
        n = len(items)
        mav.mission_count_send(self.target, 1, n, m2.MAV_MISSION_TYPE_MISSION)
        end = time.monotonic() + timeout
        requested = False
        last_heard = time.monotonic()
        while time.monotonic() < end:
            msg = self._recv(("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"), 0.2)
            now = time.monotonic()
            if msg is None:
                if now - last_heard > (quiet_s if requested else 0.5):
                    self.count_resends += 1
                    mav.mission_count_send(self.target, 1, n, m2.MAV_MISSION_TYPE_MISSION)
                    last_heard = now
                continue
            if msg.mission_type != m2.MAV_MISSION_TYPE_MISSION:
                continue
            last_heard = now
            if msg.get_type() == "MISSION_ACK":
                if msg.type == m2.MAV_MISSION_INVALID_SEQUENCE and requested:
                    self.invalid_sequence_acks += 1
                    continue
                return int(msg.type)
            requested = True
            if 0 <= msg.seq < n:
                it = items[msg.seq]
                mav.mission_item_int_send(
                    self.target, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
                    it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type,
                )  # fmt: skip
        return None

    def download(self, timeout: float = 20.0, item_timeout: float = 0.5) -> list[MissionItem] | None:
        """The vehicle's mission as MISSION_ITEM_INT gives it (``current`` flag as sent), or None."""
        mav = self.conn.mav
        end = time.monotonic() + timeout
        count = None
        while count is None and time.monotonic() < end:
            mav.mission_request_list_send(self.target, 1, m2.MAV_MISSION_TYPE_MISSION)
            msg = self._recv(("MISSION_COUNT",), item_timeout)
            if msg is not None and msg.mission_type == m2.MAV_MISSION_TYPE_MISSION:
                count = msg.count
        if count is None:
            return None
        got: list[MissionItem] = []
        while len(got) < count and time.monotonic() < end:
            seq = len(got)
            mav.mission_request_int_send(self.target, 1, seq, m2.MAV_MISSION_TYPE_MISSION)
            deadline = time.monotonic() + item_timeout
            while time.monotonic() < deadline:
                msg = self._recv(("MISSION_ITEM_INT",), deadline - time.monotonic())
                if msg is not None and msg.seq == seq and msg.mission_type == m2.MAV_MISSION_TYPE_MISSION:
                    got.append(MissionItem.from_msg(msg))
                    break
            else:
                self.request_resends += 1
        if len(got) < count:
            return None
        mav.mission_ack_send(self.target, 1, m2.MAV_MISSION_ACCEPTED, m2.MAV_MISSION_TYPE_MISSION)
        return got


@dataclass
class ProxyStats:
    forwarded: int = 0
    duplicated: int = 0
    reordered: int = 0
    by_direction: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})


class LossyProxy:
    """A UDP proxy on 127.0.0.1: clients talk to ``port``, the proxy talks to the vehicle at
    ``vehicle_port`` from a socket of its own. Each datagram, in either direction, is sent twice
    with probability ``dup``, and held back until the next one in its direction (or ``hold_s``)
    with probability ``reorder``, from a seeded generator: the same seed, the same faults."""

    def __init__(
        self, port: int, vehicle_port: int, *, dup: float = 0.05, reorder: float = 0.05, seed: int = 0,
        hold_s: float = 0.02,
    ) -> None:  # fmt: skip
        self.port = port
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.dup, self.reorder, self.hold_s = dup, reorder, hold_s
        self.rng = random.Random(seed)
        self.stats = ProxyStats()
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", port))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.client: tuple[str, int] | None = None
        self._held: dict[str, tuple[float, bytes] | None] = {"up": None, "down": None}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lossy-proxy", daemon=True)

    def __enter__(self) -> LossyProxy:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.front.close()
        self.back.close()

    def _out(self, direction: str, data: bytes) -> None:
        if direction == "up":
            self.back.sendto(data, self.vehicle)
        elif self.client is not None:
            self.front.sendto(data, self.client)
        self.stats.forwarded += 1
        self.stats.by_direction[direction] += 1

    def _forward(self, direction: str, data: bytes) -> None:
        held = self._held[direction]
        if held is None and self.rng.random() < self.reorder:
            self._held[direction] = (time.monotonic(), data)  # goes out after the next one
            self.stats.reordered += 1
            return
        copies = 2 if self.rng.random() < self.dup else 1
        self.stats.duplicated += copies - 1
        for _ in range(copies):
            self._out(direction, data)
        if held is not None:
            self._held[direction] = None
            self._out(direction, held[1])

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.005)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if sock is self.front:
                    self.client = addr
                    self._forward("up", data)
                else:
                    self._forward("down", data)
            now = time.monotonic()
            for direction, held in self._held.items():
                if held is not None and now - held[0] > self.hold_s:  # nothing came after it: let it go
                    self._held[direction] = None
                    self._out(direction, held[1])
