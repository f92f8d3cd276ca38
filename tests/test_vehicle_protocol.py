"""The software UAV's MAVLink, seen by a raw pymavlink peer: identity, commands, parameters and
every error path of the mission protocol, as a ground-station developer would probe them."""

from __future__ import annotations

import itertools
import math
import select
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from sim_bridge.vehicles.common import FlightMode
from sim_bridge.vehicles.link import mavlink2 as m2
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.world.geo import Grid
from sim_bridge.world.mission import load_mission

MISSION = load_mission(Path(__file__).resolve().parents[1] / "missions" / "paper-default.toml")
_PORTS = itertools.count(24700)  # this module's share of 24500-24999: 24700-24849


class RawPeer:
    """A bare UDP MAVLink 2 client (what a home-made ground station looks like)."""

    def __init__(self, vehicle: tuple[str, int], port: int | None = None, sysid: int = 255, compid: int = 190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port or 0))
        self.vehicle = vehicle
        self.sysid, self.compid = sysid, compid
        self.mav = m2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.backlog: list = []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.vehicle)
        self.mav.seq = (self.mav.seq + 1) % 256

    def hello(self) -> None:
        """Announce ourselves (a heartbeat) so the vehicle adds us to its peers."""
        self.send(self.mav.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def recv(self, kind: str, timeout: float = 2.0, cond: Callable | None = None):
        """The first ``kind`` message (optionally matching ``cond``) within ``timeout`` s, else None."""
        deadline = time.monotonic() + timeout
        while True:
            for i, msg in enumerate(self.backlog):
                if msg.get_type() == kind and (cond is None or cond(msg)):
                    del self.backlog[i]
                    return msg
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if select.select([self.sock], [], [], left)[0]:
                data, _ = self.sock.recvfrom(65535)
                self.backlog.extend(m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
                del self.backlog[:-500]

    def drain(self) -> None:
        while select.select([self.sock], [], [], 0)[0]:
            self.sock.recvfrom(65535)
        self.backlog.clear()

    def command(self, cmd: int, *params: float, target: int = 1) -> None:
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(self.mav.command_long_encode(target, 1, cmd, 0, *p))

    def ack(self, cmd: int, timeout: float = 2.0):
        return self.recv("COMMAND_ACK", timeout, lambda m: m.command == cmd)

    def mission_ack(self, timeout: float = 2.0):
        return self.recv("MISSION_ACK", timeout)

    def close(self) -> None:
        self.sock.close()


def item(seq: int, frame: int = m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command: int = m2.MAV_CMD_NAV_WAYPOINT, col=0):
    """MISSION_ITEM_INT fields of a waypoint over cell (0, col) at 50 m, addressed to vehicle 1."""
    lat, lon, _ = GRID.cell_center_wgs84(0, col)
    x, y = round(lat * 1e7), round(lon * 1e7)
    return (1, 1, seq, frame, command, int(seq == 0), 1, 0.0, 1.0, 0.0, math.nan, x, y, 50.0)


GRID = Grid.from_mission(MISSION)


@pytest.fixture
def uav() -> Iterator[Px4Uav]:
    """A vehicle on its own ports, sending to a client port the ``gcs`` fixture listens on."""
    vport, cport = next(_PORTS), next(_PORTS)
    with Px4Uav(MISSION, 1, port=vport, client=("127.0.0.1", cport), speedup=20.0) as v:
        yield v


@pytest.fixture
def gcs(uav: Px4Uav) -> Iterator[RawPeer]:
    peer = RawPeer(("127.0.0.1", uav.port), port=uav.client[1])
    peer.hello()
    yield peer
    peer.close()


@pytest.fixture
def other(uav: Px4Uav) -> Iterator[RawPeer]:
    """A second client (another sysid and port), e.g. a person's script beside the planner."""
    peer = RawPeer(("127.0.0.1", uav.port), port=next(_PORTS), sysid=254, compid=191)
    peer.hello()
    yield peer
    peer.close()


def upload(peer: RawPeer, n: int, expect_result: int = m2.MAV_MISSION_ACCEPTED) -> None:
    peer.send(peer.mav.mission_count_encode(1, 1, n, 0))
    for seq in range(n):
        req = peer.recv("MISSION_REQUEST_INT", 2.0, lambda m, s=seq: m.seq == s)
        assert req is not None, f"no request for item {seq}"
        peer.send(peer.mav.mission_item_int_encode(*item(seq, col=seq % 10)))
    ack = peer.mission_ack()
    assert ack is not None and ack.type == expect_result


# ---------------------------------------------------------------------------------- identity


def test_vehicle_announces_itself_as_a_px4_quadrotor(uav: Px4Uav, gcs: RawPeer) -> None:
    """A ground station sees a PX4 quad, system 1 component 1, in Hold, disarmed."""
    hb = gcs.recv("HEARTBEAT", 2.0)
    assert hb is not None
    hdr = hb.get_header()
    assert (hdr.srcSystem, hdr.srcComponent) == (1, 1)
    assert hb.autopilot == m2.MAV_AUTOPILOT_PX4 and hb.type == m2.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == (3 << 24) | (4 << 16)  # AUTO.LOITER
    assert not hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 on the wire


def test_streams_reach_every_client_that_talks_to_the_vehicle(uav: Px4Uav, gcs: RawPeer, other: RawPeer) -> None:
    """Planner, bridge and a person's script share one vehicle: each gets the telemetry."""
    for peer in (gcs, other):
        for kind in ("GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "SYS_STATUS", "BATTERY_STATUS", "HOME_POSITION"):
            assert peer.recv(kind, 2.5) is not None, kind


def test_autopilot_version_via_request_message(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    ack = gcs.ack(m2.MAV_CMD_REQUEST_MESSAGE)
    assert ack is not None and ack.result == m2.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (gcs.sysid, gcs.compid)
    ver = gcs.recv("AUTOPILOT_VERSION", 2.0)
    assert ver is not None
    need = m2.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    need |= m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & need == need


def test_request_message_of_something_we_do_not_produce_is_denied(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.command(m2.MAV_CMD_REQUEST_MESSAGE, m2.MAVLINK_MSG_ID_CAMERA_INFORMATION)
    ack = gcs.ack(m2.MAV_CMD_REQUEST_MESSAGE)
    assert ack is not None and ack.result == m2.MAV_RESULT_DENIED


@pytest.mark.parametrize("as_int", [False, True], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_unknown_command_is_unsupported_within_half_a_second(uav: Px4Uav, gcs: RawPeer, as_int: bool) -> None:
    gcs.drain()
    t0 = time.monotonic()
    if as_int:
        gcs.send(gcs.mav.command_int_encode(1, 1, m2.MAV_FRAME_GLOBAL_INT, 31010, 0, 0, 1, 2, 3, 4, 5, 6, 7.0))
    else:
        gcs.command(31010, 1, 2, 3)
    ack = gcs.ack(31010, timeout=0.5)
    assert ack is not None and time.monotonic() - t0 < 0.5
    assert ack.result == m2.MAV_RESULT_UNSUPPORTED


def test_commands_for_another_system_are_ignored(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7)
    assert gcs.ack(m2.MAV_CMD_COMPONENT_ARM_DISARM, timeout=0.5) is None
    assert not uav.armed


def test_mode_change_shows_in_the_heartbeat(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 5)  # AUTO.RTL
    ack = gcs.ack(m2.MAV_CMD_DO_SET_MODE)
    assert ack is not None and ack.result == m2.MAV_RESULT_ACCEPTED
    assert gcs.recv("HEARTBEAT", 2.0, lambda m: m.custom_mode == FlightMode.RTL.custom_mode) is not None
    gcs.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)  # mission: there is none
    ack = gcs.ack(m2.MAV_CMD_DO_SET_MODE)
    assert ack is not None and ack.result == m2.MAV_RESULT_DENIED


def test_message_interval_can_silence_and_restore_a_stream(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_HOME_POSITION, -1)
    assert gcs.ack(m2.MAV_CMD_SET_MESSAGE_INTERVAL).result == m2.MAV_RESULT_ACCEPTED
    time.sleep(0.1)
    gcs.drain()
    assert gcs.recv("HOME_POSITION", 1.3) is None
    gcs.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_HOME_POSITION, 200_000)
    assert gcs.ack(m2.MAV_CMD_SET_MESSAGE_INTERVAL).result == m2.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    n = sum(gcs.recv("HOME_POSITION", 1.2 - (time.monotonic() - t0)) is not None for _ in range(10))
    assert n >= 3  # 5 Hz for a second (slack for a loaded machine; the default is 1 Hz)
    gcs.command(m2.MAV_CMD_SET_MESSAGE_INTERVAL, m2.MAVLINK_MSG_ID_HEARTBEAT, -1)
    assert gcs.ack(m2.MAV_CMD_SET_MESSAGE_INTERVAL).result == m2.MAV_RESULT_DENIED  # never go silent


# ---------------------------------------------------------------------------------- parameters


def _decode_int(raw: float) -> int:
    return struct.unpack("<i", struct.pack("<f", raw))[0]


def test_param_read_set_and_list(uav: Px4Uav, gcs: RawPeer, other: RawPeer) -> None:
    gcs.send(gcs.mav.param_request_read_encode(1, 1, b"MPC_XY_CRUISE", -1))
    pv = gcs.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "MPC_XY_CRUISE")
    assert pv is not None and pv.param_value == pytest.approx(MISSION.uav.speed_mps)
    assert pv.param_type == m2.MAV_PARAM_TYPE_REAL32

    gcs.send(gcs.mav.param_set_encode(1, 1, b"MPC_XY_CRUISE", 12.5, m2.MAV_PARAM_TYPE_REAL32))
    pv = gcs.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "MPC_XY_CRUISE")
    assert pv is not None and pv.param_value == pytest.approx(12.5)
    assert other.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "MPC_XY_CRUISE") is not None  # broadcast
    assert uav.cruise_speed == pytest.approx(12.5)

    gcs.send(gcs.mav.param_request_read_encode(1, 1, b"SYS_AUTOSTART", -1))
    pv = gcs.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "SYS_AUTOSTART")
    assert pv.param_type == m2.MAV_PARAM_TYPE_INT32 and _decode_int(pv.param_value) == 4001  # bytewise, as PX4

    gcs.send(gcs.mav.param_request_list_encode(1, 1))
    first = gcs.recv("PARAM_VALUE", 2.0)
    names = {first.param_id} | {gcs.recv("PARAM_VALUE", 2.0).param_id for _ in range(first.param_count - 1)}
    assert {"MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "RTL_RETURN_ALT", "SYS_AUTOSTART"} <= names
    assert len(names) == first.param_count


def test_param_out_of_range_or_unknown_is_refused_with_a_reason(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.send(gcs.mav.param_set_encode(1, 1, b"MPC_XY_CRUISE", -3.0, m2.MAV_PARAM_TYPE_REAL32))
    pv = gcs.recv("PARAM_VALUE", 2.0, lambda m: m.param_id == "MPC_XY_CRUISE")
    assert pv is not None and pv.param_value == pytest.approx(MISSION.uav.speed_mps)  # unchanged
    assert gcs.recv("STATUSTEXT", 2.0, lambda m: "MPC_XY_CRUISE" in m.text) is not None
    gcs.send(gcs.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, m2.MAV_PARAM_TYPE_REAL32))
    assert gcs.recv("STATUSTEXT", 2.0, lambda m: "NO_SUCH_PARAM" in m.text) is not None


# ---------------------------------------------------------------------------------- mission protocol


def test_raw_upload_download_set_current_and_clear(uav: Px4Uav, gcs: RawPeer) -> None:
    upload(gcs, 3)
    assert len(uav.mission_items) == 3
    gcs.send(gcs.mav.mission_request_list_encode(1, 1, 0))
    count = gcs.recv("MISSION_COUNT", 2.0)
    assert count is not None and count.count == 3
    for seq in range(3):
        gcs.send(gcs.mav.mission_request_int_encode(1, 1, seq, 0))
        got = gcs.recv("MISSION_ITEM_INT", 2.0, lambda m, s=seq: m.seq == s)
        assert (got.x, got.y, got.z, got.command) == (*item(seq, col=seq)[11:14], m2.MAV_CMD_NAV_WAYPOINT)
    gcs.send(gcs.mav.mission_ack_encode(1, 1, m2.MAV_MISSION_ACCEPTED, 0))
    gcs.send(gcs.mav.mission_set_current_encode(1, 1, 2))
    assert gcs.recv("MISSION_CURRENT", 2.0, lambda m: m.seq == 2) is not None
    gcs.send(gcs.mav.mission_clear_all_encode(1, 1, 0))
    ack = gcs.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_ACCEPTED and uav.mission_items == ()


def test_too_many_items_get_no_space(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.send(gcs.mav.mission_count_encode(1, 1, uav.mission_server.max_items + 1, 0))
    ack = gcs.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_NO_SPACE


def test_out_of_sequence_item_gets_invalid_sequence(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.send(gcs.mav.mission_count_encode(1, 1, 3, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 0) is not None
    gcs.send(gcs.mav.mission_item_int_encode(*item(2)))
    ack = gcs.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_INVALID_SEQUENCE


def test_local_frame_item_gets_unsupported_frame(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.send(gcs.mav.mission_count_encode(1, 1, 1, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0) is not None
    gcs.send(gcs.mav.mission_item_int_encode(*item(0, frame=m2.MAV_FRAME_LOCAL_NED)))
    ack = gcs.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_UNSUPPORTED_FRAME


def test_unknown_mission_command_gets_unsupported(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.send(gcs.mav.mission_count_encode(1, 1, 2, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0) is not None
    gcs.send(gcs.mav.mission_item_int_encode(*item(0)))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 1) is not None
    gcs.send(gcs.mav.mission_item_int_encode(*item(1, command=31000)))
    ack = gcs.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_UNSUPPORTED


def test_a_failed_upload_keeps_the_previous_mission(uav: Px4Uav, gcs: RawPeer) -> None:
    upload(gcs, 4)
    before = uav.mission_items
    gcs.send(gcs.mav.mission_count_encode(1, 1, 2, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0) is not None
    gcs.send(gcs.mav.mission_item_int_encode(*item(0, frame=m2.MAV_FRAME_LOCAL_NED)))
    assert gcs.mission_ack().type == m2.MAV_MISSION_UNSUPPORTED_FRAME
    assert uav.mission_items == before


def test_second_uploader_is_denied_while_the_first_finishes(uav: Px4Uav, gcs: RawPeer, other: RawPeer) -> None:
    """Two clients must never interleave one plan: the second gets DENIED, the first completes."""
    gcs.send(gcs.mav.mission_count_encode(1, 1, 2, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 0) is not None
    other.send(other.mav.mission_count_encode(1, 1, 5, 0))
    ack = other.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_DENIED
    assert (ack.target_system, ack.target_component) == (other.sysid, other.compid)
    gcs.send(gcs.mav.mission_item_int_encode(*item(0)))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 1) is not None
    gcs.send(gcs.mav.mission_item_int_encode(*item(1, col=1)))
    assert gcs.mission_ack().type == m2.MAV_MISSION_ACCEPTED
    assert len(uav.mission_items) == 2


def test_abandoned_upload_then_one_of_the_same_size_stores_only_the_new(uav: Px4Uav, gcs: RawPeer) -> None:
    """A client gives up an upload after 3 of 5 items and starts again with another plan of the
    same size: the vehicle restarts the transfer, and the mission it keeps is exactly the new
    one, never 3 old items followed by 2 new ones."""
    gcs.send(gcs.mav.mission_count_encode(1, 1, 5, 0))
    for seq in range(3):  # old plan: columns 0..2, then the client wanders off
        assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m, s=seq: m.seq == s) is not None
        gcs.send(gcs.mav.mission_item_int_encode(*item(seq, col=seq)))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 3) is not None
    gcs.drain()
    gcs.send(gcs.mav.mission_count_encode(1, 1, 5, 0))  # new plan: columns 5..9
    seq = 0
    while seq < 5:
        req = gcs.recv("MISSION_REQUEST_INT", 2.0)
        assert req is not None, f"no request after item {seq}"
        seq = req.seq  # a request left over from the old transfer is answered from the new plan
        gcs.send(gcs.mav.mission_item_int_encode(*item(req.seq, col=5 + req.seq)))
        if req.seq == 4:
            break
    ack = gcs.recv("MISSION_ACK", 2.0, lambda m: m.type == m2.MAV_MISSION_ACCEPTED)
    assert ack is not None
    want = [round(GRID.cell_center_wgs84(0, 5 + k)[1] * 1e7) for k in range(5)]
    assert [it.y for it in uav.mission_items] == want
    assert uav.mission_server.stats.restarts == 1


def test_clear_during_an_upload_is_denied(uav: Px4Uav, gcs: RawPeer, other: RawPeer) -> None:
    upload(gcs, 2)
    gcs.send(gcs.mav.mission_count_encode(1, 1, 3, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0) is not None
    other.send(other.mav.mission_clear_all_encode(1, 1, 0))
    ack = other.mission_ack()
    assert ack is not None and ack.type == m2.MAV_MISSION_DENIED
    assert len(uav.mission_items) == 2 and uav.mission_server.uploading


def test_vehicle_resends_its_request_when_an_item_is_lost(uav: Px4Uav, gcs: RawPeer) -> None:
    """Like PX4 every 250 ms: the vehicle drives the upload, so it is the one that retries."""
    gcs.send(gcs.mav.mission_count_encode(1, 1, 2, 0))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 0) is not None
    t0 = time.monotonic()
    assert gcs.recv("MISSION_REQUEST_INT", 1.5, lambda m: m.seq == 0) is not None  # we "lost" item 0
    assert 0.15 < time.monotonic() - t0 < 1.0  # PX4's 0.25 s, give or take a loaded machine


def test_rally_points_are_always_empty(uav: Px4Uav, gcs: RawPeer) -> None:
    """Rally plans: a download counts 0, an empty upload and a clear are accepted, a non-empty
    upload is unsupported (so no client stalls on them)."""
    mtype = m2.MAV_MISSION_TYPE_RALLY
    gcs.send(gcs.mav.mission_request_list_encode(1, 1, mtype))
    count = gcs.recv("MISSION_COUNT", 2.0, lambda m: m.mission_type == mtype)
    assert count is not None and count.count == 0
    gcs.send(gcs.mav.mission_count_encode(1, 1, 0, mtype))
    assert gcs.mission_ack().type == m2.MAV_MISSION_ACCEPTED
    gcs.send(gcs.mav.mission_count_encode(1, 1, 3, mtype))
    assert gcs.mission_ack().type == m2.MAV_MISSION_UNSUPPORTED
    gcs.send(gcs.mav.mission_clear_all_encode(1, 1, mtype))
    assert gcs.mission_ack().type == m2.MAV_MISSION_ACCEPTED


def _fence_item(seq: int, lat: float, lon: float, n: float = 4) -> object:
    vertex, fence = m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, m2.MAV_MISSION_TYPE_FENCE
    x, y = round(lat * 1e7), round(lon * 1e7)
    return m2.MAVLink_mission_item_int_message(1, 1, seq, m2.MAV_FRAME_GLOBAL, vertex, 0, 1, n, 0, 0, 0, x, y, 0, fence)


def test_a_geofence_is_stored_beside_the_mission_and_comes_back(uav: Px4Uav, gcs: RawPeer) -> None:
    """A fence plan (an inclusion polygon of four vertices, MAV_MISSION_TYPE_FENCE) is uploaded by
    the mission protocol, leaves the mission alone, downloads as sent, and clears on its own; a
    polygon of two vertices is refused (MAV_MISSION_INVALID_PARAM1) and the stored one stays."""
    lat0, lon0 = uav.frame.lat0_deg, uav.frame.lon0_deg
    corners = [(lat0, lon0), (lat0, lon0 + 0.005), (lat0 + 0.004, lon0 + 0.005), (lat0 + 0.004, lon0)]
    mission_before = uav.mission_server.items
    gcs.send(gcs.mav.mission_count_encode(1, 1, 4, m2.MAV_MISSION_TYPE_FENCE))
    for k, (la, lo) in enumerate(corners):
        req = gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m, k=k: m.seq == k and m.mission_type == 1)
        assert req is not None, k
        gcs.send(_fence_item(k, la, lo))
    assert gcs.mission_ack().type == m2.MAV_MISSION_ACCEPTED
    assert len(uav.mission_server.fence) == 4 and uav.mission_server.items == mission_before
    inc, exc, circles = uav.fence_shapes
    assert len(inc) == 1 and len(inc[0]) == 4 and not exc and not circles
    gcs.send(gcs.mav.mission_request_list_encode(1, 1, m2.MAV_MISSION_TYPE_FENCE))
    count = gcs.recv("MISSION_COUNT", 2.0, lambda m: m.mission_type == m2.MAV_MISSION_TYPE_FENCE)
    assert count is not None and count.count == 4
    gcs.send(gcs.mav.mission_request_int_encode(1, 1, 2, m2.MAV_MISSION_TYPE_FENCE))
    item = gcs.recv("MISSION_ITEM_INT", 2.0, lambda m: m.mission_type == m2.MAV_MISSION_TYPE_FENCE)
    assert item is not None and (item.x, item.y) == (round(corners[2][0] * 1e7), round(corners[2][1] * 1e7))
    gcs.send(gcs.mav.mission_count_encode(1, 1, 2, m2.MAV_MISSION_TYPE_FENCE))
    assert gcs.recv("MISSION_REQUEST_INT", 2.0, lambda m: m.seq == 0 and m.mission_type == 1) is not None
    gcs.send(_fence_item(0, *corners[0], n=2))  # a "polygon" of two vertices
    assert gcs.mission_ack().type == m2.MAV_MISSION_INVALID_PARAM1
    assert len(uav.mission_server.fence) == 4
    gcs.send(gcs.mav.mission_clear_all_encode(1, 1, m2.MAV_MISSION_TYPE_FENCE))
    assert gcs.mission_ack().type == m2.MAV_MISSION_ACCEPTED
    assert uav.mission_server.fence == () and uav.fence_shapes == ([], [], [])


def test_item_without_an_upload_is_an_error(uav: Px4Uav, gcs: RawPeer) -> None:
    gcs.send(gcs.mav.mission_item_int_encode(*item(0)))
    assert gcs.mission_ack().type == m2.MAV_MISSION_ERROR


# ---------------------------------------------------------------------------------- flight over the wire


def fly_up(gcs: RawPeer) -> None:
    gcs.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert gcs.ack(m2.MAV_CMD_COMPONENT_ARM_DISARM).result == m2.MAV_RESULT_ACCEPTED
    gcs.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    assert gcs.ack(m2.MAV_CMD_NAV_TAKEOFF).result == m2.MAV_RESULT_ACCEPTED
    landed = m2.MAV_LANDED_STATE_IN_AIR
    assert gcs.recv("EXTENDED_SYS_STATE", 5.0, lambda m: m.landed_state == landed) is not None
    assert gcs.recv("GLOBAL_POSITION_INT", 5.0, lambda m: m.relative_alt > 49_500) is not None


def test_camera_reports_each_photo(uav: Px4Uav, gcs: RawPeer) -> None:
    """Reaching 50 m over the launch cell takes its photo; a commanded photo is the next index."""
    fly_up(gcs)
    cap = gcs.recv("CAMERA_IMAGE_CAPTURED", 3.0)
    assert cap is not None and cap.capture_result == 1 and cap.image_index == 0
    lat, lon, _ = uav.grid.cell_center_wgs84(*MISSION.uav.initial_cell)
    assert (cap.lat, cap.lon) == (round(lat * 1e7), round(lon * 1e7))
    assert cap.relative_alt == pytest.approx(50_000, abs=250)  # mm: at mission altitude
    gcs.command(m2.MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1, 0)
    assert gcs.ack(m2.MAV_CMD_IMAGE_START_CAPTURE).result == m2.MAV_RESULT_ACCEPTED
    cap = gcs.recv("CAMERA_IMAGE_CAPTURED", 3.0)
    assert cap is not None and cap.image_index == 1
    assert [c.index for c in uav.captures] == [0, 1]


def test_offboard_follows_position_setpoints_and_holds_when_they_stop(uav: Px4Uav, gcs: RawPeer) -> None:
    """As on PX4: OFFBOARD needs a setpoint stream first, follows it, and falls back to Hold without it."""
    fly_up(gcs)
    offboard = (m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    gcs.command(m2.MAV_CMD_DO_SET_MODE, *offboard)
    assert gcs.ack(m2.MAV_CMD_DO_SET_MODE).result == m2.MAV_RESULT_DENIED  # no setpoints yet
    lat, lon, _ = uav.grid.cell_center_wgs84(1, 0)
    setpoint = gcs.mav.set_position_target_global_int_encode(
        0, 1, 1, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, round(lat * 1e7), round(lon * 1e7), 40.0,
        *[0.0] * 8,
    )  # fmt: skip
    gcs.send(setpoint)
    gcs.command(m2.MAV_CMD_DO_SET_MODE, *offboard)
    assert gcs.ack(m2.MAV_CMD_DO_SET_MODE).result == m2.MAV_RESULT_ACCEPTED
    t_end = time.monotonic() + 5.0
    while time.monotonic() < t_end and not (uav.grid.cell_of_local(uav.x, uav.y) == (1, 0) and abs(uav.z - 40) < 0.01):
        gcs.send(setpoint)
        time.sleep(0.1)
    assert uav.mode == FlightMode.OFFBOARD and (uav.x, uav.y) == pytest.approx((50.0, 150.0), abs=0.02)
    hold = FlightMode.HOLD.custom_mode
    assert gcs.recv("HEARTBEAT", 3.0, lambda m: m.custom_mode == hold) is not None  # setpoints stopped


def test_fleet_runs_several_vehicles_and_frees_its_ports() -> None:
    from sim_bridge.vehicles.fleet import Fleet

    base, client_base = next(_PORTS), next(_PORTS) + 10
    for _ in range(12):
        next(_PORTS)
    peers = [RawPeer(("127.0.0.1", base + i), port=client_base + i) for i in range(2)]
    try:
        with Fleet(MISSION, count=2, base_port=base, base_client_port=client_base) as fleet:
            for i, peer in enumerate(peers):
                hb = peer.recv("HEARTBEAT", 2.0)
                assert hb is not None and hb.get_srcSystem() == i + 1
            assert not any(v.handler_errors for v in fleet)
        for i in range(2):  # the vehicles' sockets are closed: the ports bind again
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", base + i))
            s.close()
        assert not any(v.running for v in fleet)
    finally:
        for peer in peers:
            peer.close()
