"""The mission protocol and AUTO flight as PX4 and as ArduCopter do them, seen by a pymavlink
ground station: where a ground station written for one would go wrong on the other."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator

import pytest
from conftest import wait_until
from mission_client import MissionClient, m2

from sim_bridge.vehicles.ardupilot import AUTO, GUIDED, ArduCopterUav
from sim_bridge.vehicles.common import FlightMode
from sim_bridge.vehicles.mission_protocol import MissionItem
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.vehicles.vehicle import MavlinkVehicle

REL = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def wp(seq: int, uav: MavlinkVehicle, north_m: float, alt: float = 30.0, command: int = m2.MAV_CMD_NAV_WAYPOINT, **kw):
    """An item ``north_m`` north of the vehicle's home (lat/lon 0 for a take-off: "here")."""
    lat, lon, _ = uav.frame.to_wgs84(uav.home[0], uav.home[1] + north_m, 0.0)
    x, y = (0, 0) if command == m2.MAV_CMD_NAV_TAKEOFF else (round(lat * 1e7), round(lon * 1e7))
    p = {"param1": 0.0, "param2": 0.0, "param3": 0.0, "param4": math.nan} | kw
    return MissionItem(seq, REL, command, 0, 1, p["param1"], p["param2"], p["param3"], p["param4"], x, y, alt)


def survey(uav: MavlinkVehicle) -> list[MissionItem]:
    """Item 0 a waypoint 400 m away (PX4 flies it; ArduCopter takes it as home and never goes
    there), then a take-off to 20 m and two waypoints 30 and 60 m north."""
    return [
        wp(0, uav, 400.0),
        wp(1, uav, 0.0, 20.0, m2.MAV_CMD_NAV_TAKEOFF),
        wp(2, uav, 30.0),
        wp(3, uav, 60.0),
    ]


def command(c: MissionClient, cmd: int, *params: float, timeout: float = 2.0):
    p = [*params, *[0.0] * (7 - len(params))]
    c.conn.mav.command_long_send(1, 1, cmd, 0, *p)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = c.conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.2)
        if msg is not None and msg.get_type() == "STATUSTEXT":
            _TEXTS.append(msg.text)  # a refusal's reason comes just before its ACK
        elif msg is not None and msg.command == cmd:
            return msg.result
    return None


_TEXTS: list[str] = []


def recv(c: MissionClient, kind: str, timeout: float = 2.0, cond=None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = c.conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if msg is not None and (cond is None or cond(msg)):
            return msg
    return None


def statustext(c: MissionClient, words: str, timeout: float = 2.0) -> bool:
    """Whether the vehicle said ``words`` (seen while waiting for an ACK, or within ``timeout``)."""
    if any(words in t for t in _TEXTS):
        return True
    return recv(c, "STATUSTEXT", timeout, lambda m: words in m.text) is not None


def vehicle(cls, port: int) -> Iterator[tuple[MavlinkVehicle, MissionClient]]:
    uav = cls(_mission(), 1, port=port, send_to_client=False, strict=True, speedup=20.0).start()
    client = MissionClient(port)
    _TEXTS.clear()
    try:
        assert client.heartbeat() is not None
        yield uav, client
    finally:
        client.close()
        uav.stop()


_SMALL = None


def _mission():
    global _SMALL
    if _SMALL is None:
        from conftest import variant

        _SMALL = variant("small")
    return _SMALL


@pytest.fixture
def px4() -> Iterator[tuple[MavlinkVehicle, MissionClient]]:
    yield from vehicle(Px4Uav, 32150)


@pytest.fixture
def copter() -> Iterator[tuple[MavlinkVehicle, MissionClient]]:
    yield from vehicle(ArduCopterUav, 32152)


# ---------------------------------------------------------------------------------- slot 0


def test_px4_returns_item_0_as_uploaded(px4) -> None:
    """PX4: the plan comes back item for item; item 0 is the first waypoint, not home."""
    uav, c = px4
    items = survey(uav)
    assert c.upload(items) == m2.MAV_MISSION_ACCEPTED
    got = c.download()
    assert [(it.seq, it.command, it.x, it.y, it.z) for it in got] == [
        (it.seq, it.command, it.x, it.y, it.z) for it in items
    ]


def test_arducopter_returns_its_home_as_item_0(copter) -> None:
    """ArduCopter: MISSION_COUNT counts home, and item 0 of a download is the vehicle's home
    (a plain waypoint in MAV_FRAME_GLOBAL at its AMSL altitude), whatever was uploaded there;
    the other items come back as sent. An empty vehicle still answers a request for item 0."""
    uav, c = copter
    lat, lon, alt = uav.frame.to_wgs84(*uav.home)
    c.conn.mav.mission_request_int_send(1, 1, 0, 0)
    home = recv(c, "MISSION_ITEM_INT", cond=lambda m: m.seq == 0)
    assert home is not None and (home.x, home.y) == (round(lat * 1e7), round(lon * 1e7))
    items = survey(uav)
    assert c.upload(items) == m2.MAV_MISSION_ACCEPTED
    got = c.download()
    assert len(got) == 4
    assert (got[0].command, got[0].frame, got[0].x, got[0].y) == (
        m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_FRAME_GLOBAL, round(lat * 1e7), round(lon * 1e7),
    )  # fmt: skip
    assert got[0].z == pytest.approx(alt, abs=0.01)
    assert [(it.command, it.x, it.y, it.z) for it in got[1:]] == [(it.command, it.x, it.y, it.z) for it in items[1:]]
    assert list(uav.mission_items) == got


def test_arducopter_keeps_only_the_fields_a_command_uses(copter) -> None:
    """What a ground station gets back from ArduCopter is what it stored: unused parameters as
    0, float-era frames (GLOBAL_RELATIVE_ALT, not ..._INT), autocontinue 1, and the altitude cut
    to the centimetre below through a float (71.02 m comes back as 71.01 m)."""
    uav, c = copter
    items = [wp(0, uav, 0.0), wp(1, uav, 30.0, 71.02, param1=3.7, param2=5.0, param3=1.0)]
    assert c.upload(items) == m2.MAV_MISSION_ACCEPTED
    it = c.download()[1]
    assert it.frame == m2.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert (it.param1, it.param2, it.param3, it.param4, it.autocontinue) == (3.0, 0.0, 0.0, 0.0, 1)
    assert it.z == pytest.approx(71.01, abs=1e-4)


# ---------------------------------------------------------------------------------- AUTO


def _fly(uav: MavlinkVehicle, c: MissionClient, start: int) -> tuple[list[int], list]:
    """Start the uploaded mission and collect MISSION_ITEM_REACHED and MISSION_CURRENT until it completes."""
    reached: list[int] = []
    currents: list = []
    assert command(c, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    time.sleep(0.3)  # PX4 checks a new upload before it starts it (the test below)
    assert command(c, m2.MAV_CMD_MISSION_START, start, 0) == m2.MAV_RESULT_ACCEPTED
    end = time.monotonic() + 60
    while time.monotonic() < end:
        msg = c.conn.recv_match(type=["MISSION_ITEM_REACHED", "MISSION_CURRENT"], blocking=True, timeout=0.2)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ITEM_REACHED":
            reached.append(msg.seq)
        else:
            currents.append(msg)
            if msg.mission_state == m2.MISSION_STATE_COMPLETE:
                break
    return reached, currents


def test_px4_flies_item_0(px4) -> None:
    """PX4 in mission mode flies every item from 0: the waypoint 400 m away included, and its
    MISSION_CURRENT counts all four items."""
    uav, c = px4
    assert c.upload(survey(uav)) == m2.MAV_MISSION_ACCEPTED
    reached, currents = _fly(uav, c, 0)
    assert reached == [0, 1, 2, 3]
    assert {m.total for m in currents} == {4}


def test_px4_refuses_mission_start_until_it_has_checked_the_upload(px4) -> None:
    """A MISSION_START sent the moment the upload is acknowledged is DENIED with PX4's words
    ("No valid mission": its feasibility check has not run yet, as PX4 v1.14 SITL answers for
    about 60 ms); asked again a moment later it is ACCEPTED and the vehicle enters mission mode."""
    uav, c = px4
    uav.strict = dataclasses.replace(uav.strict, mission_check_s=2.0)  # ample on a busy machine
    assert command(c, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    assert c.upload(survey(uav)) == m2.MAV_MISSION_ACCEPTED
    assert command(c, m2.MAV_CMD_MISSION_START, 0, 0) == m2.MAV_RESULT_DENIED
    assert statustext(c, "No valid mission")
    assert uav.mode != FlightMode.MISSION
    time.sleep(2.1)
    assert command(c, m2.MAV_CMD_MISSION_START, 0, 0) == m2.MAV_RESULT_ACCEPTED
    assert uav.mode == FlightMode.MISSION


def test_arducopter_auto_skips_home_and_reports_items_as_arducopter_does(copter) -> None:
    """ArduCopter in AUTO flies from item 1 (item 0 is home: the waypoint 400 m away is never
    visited), says MISSION_ITEM_REACHED 1, 2, 3, and its MISSION_CURRENT counts the mission
    without home (total 3), reports seq 0 until the mission starts, then the item flown, with
    mission_mode 1 in AUTO and 0 outside it."""
    uav, c = copter
    assert c.upload(survey(uav)) == m2.MAV_MISSION_ACCEPTED
    before = recv(c, "MISSION_CURRENT")
    assert (before.seq, before.total, before.mission_state, before.mission_mode) == (
        0, 3, m2.MISSION_STATE_NOT_STARTED, 0,
    )  # fmt: skip
    assert command(c, m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED) == m2.MAV_RESULT_ACCEPTED
    reached, currents = _fly(uav, c, 0)
    assert reached == [1, 2, 3]
    flying = [m for m in currents if m.mission_state == m2.MISSION_STATE_ACTIVE]
    assert flying and {m.total for m in currents} == {3} and {m.mission_mode for m in flying} == {1}
    assert {m.seq for m in flying} <= {1, 2, 3}
    far = uav.frame.to_local(*uav.frame.to_wgs84(uav.home[0], uav.home[1] + 400.0, 0.0)[:2])
    assert math.hypot(uav.x - far[0], uav.y - far[1]) > 300  # it never went to item 0
    assert uav.copter_mode == AUTO


def test_arducopter_refuses_auto_without_a_mission_or_a_takeoff_and_arming_in_auto(copter) -> None:
    """ArduCopter refuses AUTO with no mission (home alone is none), and, armed on the ground,
    with a mission whose first navigation item is not a take-off ("Auto: Missing Takeoff Cmd");
    it refuses to arm in AUTO ("Mode not armable")."""
    uav, c = copter
    set_auto = (m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO)
    assert command(c, *set_auto) == m2.MAV_RESULT_FAILED
    assert c.upload([wp(0, uav, 0.0), wp(1, uav, 30.0)]) == m2.MAV_MISSION_ACCEPTED
    assert command(c, m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED) == m2.MAV_RESULT_ACCEPTED
    assert command(c, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    assert command(c, *set_auto) == m2.MAV_RESULT_FAILED
    assert statustext(c, "Missing Takeoff Cmd")
    assert command(c, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m2.MAV_RESULT_ACCEPTED
    assert c.upload(survey(uav)) == m2.MAV_MISSION_ACCEPTED
    assert command(c, *set_auto) == m2.MAV_RESULT_ACCEPTED  # disarmed: AUTO is fine ...
    assert command(c, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_FAILED  # ... arming in it is not
    assert statustext(c, "Mode not armable")


def test_arducopter_set_current_0_means_item_1_and_is_answered_with_mission_current(copter) -> None:
    """A ground station that sets the current item (MAVProxy `wp set`) waits for MISSION_CURRENT
    with that seq: ArduCopter answers with it even before the mission starts, and takes 0 (home)
    as "start over" at item 1; without a mission beyond home there is nothing to set."""
    uav, c = copter
    mav = c.conn.mav
    mav.mission_set_current_send(1, 1, 2)
    assert statustext(c, "does not exist")  # home alone: no item 2
    assert c.upload(survey(uav)) == m2.MAV_MISSION_ACCEPTED
    mav.mission_set_current_send(1, 1, 2)
    assert recv(c, "MISSION_CURRENT", cond=lambda m: m.seq == 2) is not None
    mav.mission_set_current_send(1, 1, 0)
    assert recv(c, "MISSION_CURRENT", cond=lambda m: m.seq == 1) is not None


# ---------------------------------------------------------------------------------- the upload protocol


def test_arducopter_requests_items_with_mission_request_and_shrugs_off_a_duplicate(copter) -> None:
    """ArduCopter asks for each item with the deprecated MISSION_REQUEST; an item sent twice
    gets MAV_MISSION_INVALID_SEQUENCE, and the upload goes on to ACCEPTED."""
    uav, c = copter
    items = survey(uav)
    mav = c.conn.mav

    def send(it: MissionItem) -> None:
        mav.mission_item_int_send(1, 1, it.seq, it.frame, it.command, 0, 1, it.param1, it.param2, it.param3,
                                  it.param4, it.x, it.y, it.z, 0)  # fmt: skip

    mav.mission_count_send(1, 1, len(items), 0)
    for it in items:
        req = recv(c, "MISSION_REQUEST", cond=lambda m, s=it.seq: m.seq == s)
        assert req is not None, f"no MISSION_REQUEST for {it.seq}"
        send(it)
        if it.seq == 1:
            send(it)  # the radio repeated it
            ack = recv(c, "MISSION_ACK")
            assert ack is not None and ack.type == m2.MAV_MISSION_INVALID_SEQUENCE
    ack = recv(c, "MISSION_ACK")
    assert ack is not None and ack.type == m2.MAV_MISSION_ACCEPTED
    assert len(uav.mission_items) == 4
    send(items[-1])  # once more after the end: ArduPilot says ERROR (PX4 would repeat the ACK)
    ack = recv(c, "MISSION_ACK")
    assert ack is not None and ack.type == m2.MAV_MISSION_ERROR


def test_a_failed_upload_leaves_px4_its_old_mission_and_arducopter_a_partial_one(px4, copter) -> None:
    """The third item of a new 4-item plan is refused (a local frame): PX4 still holds the old
    5-item plan, whole; ArduCopter, which truncated its mission to 4 at MISSION_COUNT and wrote
    items as they came, holds home, the new item 1, then old items 2 and 3. A ground station
    must download after a failed upload to ArduPilot to know what it will fly."""
    for uav, c in (px4, copter):
        old = [wp(k, uav, 10.0 * k) for k in range(5)]
        assert c.upload(old) == m2.MAV_MISSION_ACCEPTED
        new = [wp(k, uav, 100.0 + 10.0 * k) for k in range(4)]
        new[2] = MissionItem(2, m2.MAV_FRAME_LOCAL_NED, m2.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan, 0, 0, 30.0)
        assert c.upload(new) == m2.MAV_MISSION_UNSUPPORTED_FRAME
        got = c.download()
        if isinstance(uav, ArduCopterUav):
            assert [it.x for it in got[1:]] == [new[1].x, old[2].x, old[3].x]  # x: latitude, degE7
        else:
            assert [it.x for it in got] == [it.x for it in old]
        assert [(it.x, it.y, it.z) for it in uav.mission_items] == [(it.x, it.y, it.z) for it in got]


def test_arducopter_refuses_downloads_and_clears_during_an_upload_then_cancels_it(copter) -> None:
    """While an upload runs, ArduCopter denies a download (MISSION_REQUEST_LIST: DENIED) and a
    clear (ERROR), re-asks for the missing item after 1 s, and gives the upload up after its
    timeout with MAV_MISSION_OPERATION_CANCELLED to the uploader (the timeout is cut from 8 s to
    2 s here)."""
    uav, c = copter
    uav.mission_server.timeout_s = 2.0
    mav = c.conn.mav
    mav.mission_count_send(1, 1, 3, 0)
    first = recv(c, "MISSION_REQUEST", cond=lambda m: m.seq == 0)
    t0 = time.monotonic()
    assert first is not None
    mav.mission_request_list_send(1, 1, 0)
    ack = recv(c, "MISSION_ACK")
    assert ack is not None and ack.type == m2.MAV_MISSION_DENIED
    mav.mission_clear_all_send(1, 1, 0)
    ack = recv(c, "MISSION_ACK")
    assert ack is not None and ack.type == m2.MAV_MISSION_ERROR
    again = recv(c, "MISSION_REQUEST", 3.0, lambda m: m.seq == 0)
    assert again is not None and 0.7 < time.monotonic() - t0 < 2.0
    ack = recv(c, "MISSION_ACK", 5.0)
    assert ack is not None and ack.type == m2.MAV_MISSION_OPERATION_CANCELLED
    assert not uav.mission_server.uploading


def test_arducopter_flies_a_guided_mission_item_in_guided_only(copter) -> None:
    """A MISSION_ITEM_INT with current = 2 (MAVProxy's `guided`, old QGC "go to") is a go-to for
    ArduCopter in GUIDED, not a mission item: ACCEPTED and flown; in LOITER: MAV_MISSION_ERROR.
    The stored mission is untouched."""
    uav, c = copter
    mav = c.conn.mav
    target = wp(0, uav, 50.0, 40.0)

    def goto() -> int:
        mav.mission_item_int_send(1, 1, 0, REL, m2.MAV_CMD_NAV_WAYPOINT, 2, 0, 0, 0, 0, 0, target.x, target.y, 40.0, 0)
        ack = recv(c, "MISSION_ACK")
        return None if ack is None else ack.type

    assert goto() == m2.MAV_MISSION_ERROR  # LOITER, on the ground
    assert command(c, m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED) == m2.MAV_RESULT_ACCEPTED
    assert command(c, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    assert command(c, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 20.0) == m2.MAV_RESULT_ACCEPTED
    assert recv(c, "GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 19_000) is not None
    assert goto() == m2.MAV_MISSION_ACCEPTED
    arrived = recv(c, "GLOBAL_POSITION_INT", 30.0, lambda m: abs(m.lat - target.x) < 20 and m.relative_alt > 39_000)
    assert arrived is not None
    assert uav.mission_items == ()


# ---------------------------------------------------------------------------------- MAVSDK


def test_mavsdk_uploads_downloads_and_flies_an_arducopter_mission_from_item_1() -> None:
    """MAVSDK (mission_raw), which knows ArduPilot keeps home in slot 0: it uploads a plan whose
    item 0 is a stale home 4 km off, downloads the vehicle's real home in its place and the rest
    as sent, and flies it in AUTO: take-off, then items 2-4, is_mission_finished at the end, and
    the vehicle never heads for item 0."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission_raw import MissionItem as RawItem
    from mavsdk.plugins.mission_raw import MissionRaw

    mavsdk.log_subscribe(lambda level, message, file, line: True)  # MAVSDK prints every debug line otherwise
    uav = ArduCopterUav(_mission(), 1, port=32174, client=("127.0.0.1", 32175), strict=True, speedup=20.0)
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(uav.connection_url)
        uav.start()
        system = sdk.first_autopilot(5.0)
        assert system is not None
        raw, action = MissionRaw(system), Action(system)
        lat, lon, alt = uav.frame.to_wgs84(*uav.home)
        x0, y0 = round(lat * 1e7), round(lon * 1e7)

        def item(seq: int, frame: int, cmd: int, x: int, y: int, z: float) -> RawItem:
            return RawItem(seq=seq, frame=frame, command=cmd, current=int(seq == 0), autocontinue=1, param1=0.0,
                           param2=0.0, param3=0.0, param4=0.0, x=x, y=y, z=z, mission_type=0)  # fmt: skip

        items = [item(0, m2.MAV_FRAME_GLOBAL, m2.MAV_CMD_NAV_WAYPOINT, x0 + 400_000, y0, alt)]
        items.append(item(1, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 20.0))
        items += [
            item(k, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_CMD_NAV_WAYPOINT, x0 + 300 * k, y0, 30.0)
            for k in (2, 3, 4)
        ]
        for attempt in range(3):  # as a ground station's user would: MAVSDK's timeouts are short on a busy machine
            try:
                raw.upload_mission(items)
                break
            except Exception as exc:  # MissionRawError TIMEOUT (seen once beside two busy loops)
                if "TIMEOUT" not in str(exc) or attempt == 2:
                    raise
        got = raw.download_mission()
        assert [(g.seq, g.frame, g.x, g.y) for g in got] == [(0, m2.MAV_FRAME_GLOBAL, x0, y0)] + [
            (it.seq, it.frame, it.x, it.y) for it in items[1:]
        ]
        action.arm()
        raw.start_mission()
        assert wait_until(raw.is_mission_finished, 30.0, poll=0.05)
        assert uav.reached == [1, 2, 3, 4] and uav.copter_mode == AUTO
        assert abs(uav.y - uav.frame.to_local(lat + 400_000 * 1e-7, lon)[1]) > 3000
    finally:
        sdk.destroy()
        mavsdk.log_unsubscribe()
        uav.stop()
