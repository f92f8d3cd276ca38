"""Missions over a bad link: a UDP proxy between a pymavlink ground station and a simulated
vehicle duplicates 5 % and reorders 5 % of the datagrams in both directions (seeded), and 50-item
missions still upload, download and come back exactly, for both autopilot personalities."""

from __future__ import annotations

import math
import random
import struct
import time
from dataclasses import astuple

import pytest
from mission_client import LossyProxy, MissionClient, m2

from sim_bridge.vehicles.ardupilot import ArduCopterUav
from sim_bridge.vehicles.mission_protocol import MissionItem
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.vehicles.vehicle import MavlinkVehicle

ROUNDS = 6
ITEMS = 50


def same(a: tuple[MissionItem, ...] | list[MissionItem], b: tuple[MissionItem, ...] | list[MissionItem]) -> bool:
    """Item for item equal, NaN equal to NaN, the ``current`` flag aside (a download sets it on the
    vehicle's current item, which is not part of the plan)."""

    def key(it: MissionItem) -> tuple:
        fields = list(astuple(it))
        del fields[3]  # current
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in fields)

    return len(a) == len(b) and all(key(x) == key(y) for x, y in zip(a, b, strict=True))


def plan(rng: random.Random, uav: MavlinkVehicle, ardupilot: bool) -> list[MissionItem]:
    """A 50-item survey: a take-off, waypoints (some with a delay), speed changes, a loiter, RTL.
    For ArduPilot, item 0 is a home placeholder and every item is in the form ArduPilot stores
    (float-era frames, unused parameters 0, altitudes in quarter metres, which survive its
    float-to-centimetre truncation), so it must come back unchanged."""
    lat0, lon0, _ = uav.frame.to_wgs84(*uav.home)
    rel = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT if ardupilot else m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    p4 = 0.0 if ardupilot else math.nan
    out: list[MissionItem] = []

    def add(frame, cmd, p1=0.0, p2=0.0, p3=0.0, p4_=0.0, x=0, y=0, z=0.0) -> None:
        z = struct.unpack("<f", struct.pack("<f", z))[0]  # what a float on the wire can hold
        out.append(MissionItem(len(out), frame, cmd, 0, 1, p1, p2, p3, p4_, x, y, z))

    if ardupilot:
        add(m2.MAV_FRAME_GLOBAL, m2.MAV_CMD_NAV_WAYPOINT, x=round(lat0 * 1e7), y=round(lon0 * 1e7), z=0.0)
    add(rel, m2.MAV_CMD_NAV_TAKEOFF, p4_=p4, z=30.0)
    while len(out) < ITEMS - 1:
        r = rng.random()
        if r < 0.1:
            add(m2.MAV_FRAME_GLOBAL, m2.MAV_CMD_DO_CHANGE_SPEED, 1.0, float(rng.randint(5, 15)), 0.0)
        elif r < 0.15:
            x, y = round((lat0 + rng.uniform(-0.002, 0.002)) * 1e7), round((lon0 + rng.uniform(-0.002, 0.002)) * 1e7)
            add(rel, m2.MAV_CMD_NAV_LOITER_TIME, float(rng.randint(1, 5)), 0.0, 1.0, 0.0, x, y, 40.0)
        else:
            x, y = round((lat0 + rng.uniform(-0.003, 0.003)) * 1e7), round((lon0 + rng.uniform(-0.003, 0.003)) * 1e7)
            delay, alt = float(rng.choice([0, 0, 2])), rng.randint(120, 320) / 4
            add(rel, m2.MAV_CMD_NAV_WAYPOINT, delay, 0.0, 0.0, p4, x, y, alt)
    add(m2.MAV_FRAME_GLOBAL, m2.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    return out


@pytest.mark.parametrize(
    ("personality", "vport", "pport", "seed"),
    [(Px4Uav, 32140, 32141, 1), (ArduCopterUav, 32142, 32143, 2)],
    ids=["px4", "arducopter"],
)
def test_missions_round_trip_through_a_duplicating_reordering_link(small, personality, vport, pport, seed) -> None:
    """A pilot on a link that duplicates and reorders packets uploads six different 50-item
    missions one after another, downloading each back: every one completes within a few tries
    and the vehicle holds, and returns, exactly the plan that was sent (ArduCopter: with its
    home, 30.37 m above the mission origin, in slot 0). Bounded: at most 4 tries per transfer,
    120 s in all."""
    ardupilot = personality is ArduCopterUav
    rng = random.Random(seed)
    uav = personality(small, 1, port=vport, send_to_client=False, strict=True, ground_alt_m=30.37).start()
    try:
        with LossyProxy(pport, vport, dup=0.05, reorder=0.05, seed=seed) as proxy:
            client = MissionClient(pport)
            try:
                assert client.heartbeat() is not None
                t0 = time.monotonic()
                tries = {"upload": 0, "download": 0}
                for _ in range(ROUNDS):
                    items = plan(rng, uav, ardupilot)
                    for _attempt in range(4):
                        tries["upload"] += 1
                        client.drain()
                        if client.upload(items, timeout=20.0) == m2.MAV_MISSION_ACCEPTED:
                            break
                    else:
                        pytest.fail(f"upload failed 4 times: {uav.mission_server.last_error}")
                    for _attempt in range(4):
                        tries["download"] += 1
                        got = client.download(timeout=20.0)
                        if got is not None:
                            break
                    else:
                        pytest.fail("download failed 4 times")
                    if ardupilot:
                        home = uav.mission_items[0]
                        assert got[0] == home and home.frame == m2.MAV_FRAME_GLOBAL
                        assert same(got[1:], items[1:])
                    else:
                        assert same(got, items)
                    assert same(got, uav.mission_items)
                    assert time.monotonic() - t0 < 120
                elapsed = time.monotonic() - t0
                stats = uav.mission_server.stats
                print(
                    f"{personality.__name__}: {ROUNDS} rounds of {ITEMS} items in {elapsed:.1f} s, "
                    f"tries {tries}, proxy {proxy.stats}, vehicle {stats}, "
                    f"client INVALID_SEQUENCE acks {client.invalid_sequence_acks}, count resends "
                    f"{client.count_resends}, request resends {client.request_resends}"
                )
                assert proxy.stats.duplicated > 0 and proxy.stats.reordered > 0  # the faults did happen
            finally:
                client.close()
    finally:
        uav.stop()


def test_mavsdk_missions_round_trip_through_the_same_link_on_px4(small) -> None:
    """The same faults with MAVSDK (mission_raw) as the ground station, the client of issue 12's
    report: six 50-item uploads to the PX4 personality succeed within 4 tries each (none failed
    when this was written), and each download equals its plan. Not asserted for ArduCopter:
    MAVSDK gives an upload up on the INVALID_SEQUENCE that ArduPilot sends for a duplicated item
    (docs/AUTOPILOTS.md)."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.mission_raw import MissionItem as RawItem
    from mavsdk.plugins.mission_raw import MissionRaw

    mavsdk.log_subscribe(lambda level, message, file, line: True)  # MAVSDK prints every debug line otherwise
    rng = random.Random(3)
    uav = Px4Uav(small, 1, port=32146, send_to_client=False, strict=True).start()
    try:
        with LossyProxy(32147, 32146, dup=0.05, reorder=0.05, seed=5) as proxy:
            sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
            try:
                sdk.add_any_connection("udpout://127.0.0.1:32147")
                system = sdk.first_autopilot(10.0)
                assert system is not None
                raw = MissionRaw(system)
                lat, lon, _ = uav.frame.to_wgs84(*uav.home)
                failures = 0
                for _ in range(ROUNDS):
                    items = [
                        RawItem(seq=k, frame=m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=m2.MAV_CMD_NAV_WAYPOINT,
                                current=int(k == 0), autocontinue=1, param1=0.0, param2=0.0, param3=0.0, param4=0.0,
                                x=round(lat * 1e7) + rng.randint(-20000, 20000),
                                y=round(lon * 1e7) + rng.randint(-20000, 20000), z=rng.randint(120, 320) / 4,
                                mission_type=0)
                        for k in range(ITEMS)
                    ]  # fmt: skip
                    for _attempt in range(4):
                        try:
                            raw.upload_mission(items)
                            break
                        except Exception:  # MAVSDK raises its MissionRaw result as an exception
                            failures += 1
                    else:
                        pytest.fail(f"MAVSDK upload failed 4 times: {uav.mission_server.last_error}")
                    got = raw.download_mission()
                    assert [(g.seq, g.x, g.y, g.z) for g in got] == [(i.seq, i.x, i.y, i.z) for i in items]
                print(f"MAVSDK/PX4: {ROUNDS} rounds, {failures} failed uploads, proxy {proxy.stats}")
                assert proxy.stats.duplicated > 0 and proxy.stats.reordered > 0  # the faults did happen
            finally:
                sdk.destroy()
    finally:
        mavsdk.log_unsubscribe()
        uav.stop()
