"""Hostile bytes on the vehicle's port: random datagrams, corrupted and truncated frames, and
CRC-valid frames with random payloads (well-formed MAVLink that says absurd things). Afterwards
the vehicle must still stream heartbeats, still answer a command, and have counted the junk."""

from __future__ import annotations

import math
import re
import select
import socket
import struct
import time
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.generator.mavcrc import x25crc

from sim_bridge.vehicles.link import mavlink2 as m2
from sim_bridge.vehicles.link import split_frames
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.world.mission import load_mission

MISSION = load_mission(Path(__file__).resolve().parents[1] / "missions" / "paper-default.toml")
VPORT, CPORT, FUZZ_PORT = 24850, 24851, 24852  # this module's share of 24500-24999: 24850-24899

_ENC = m2.MAVLink(None, srcSystem=250, srcComponent=190)
_TEMPLATES = [
    _ENC.heartbeat_encode(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0),
    _ENC.command_long_encode(1, 1, m2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
    _ENC.mission_count_encode(1, 1, 5, 0),
    _ENC.mission_item_int_encode(1, 1, 0, 6, 16, 1, 1, 0, 0, 0, math.nan, 473981917, 85462563, 50.0, 0),
    _ENC.param_set_encode(1, 1, b"MPC_XY_CRUISE", 5.0, m2.MAV_PARAM_TYPE_REAL32),
    _ENC.set_position_target_global_int_encode(0, 1, 1, 6, 0, 473981917, 85462563, 50.0, *[0.0] * 8),
]
_FRAMES = [t.pack(_ENC) for t in _TEMPLATES]
#: Messages the vehicle handles, for CRC-valid random payloads (the handlers must survive any values).
_HANDLED_IDS = [
    m2.MAVLINK_MSG_ID_COMMAND_LONG, m2.MAVLINK_MSG_ID_COMMAND_INT, m2.MAVLINK_MSG_ID_MISSION_COUNT,
    m2.MAVLINK_MSG_ID_MISSION_ITEM_INT, m2.MAVLINK_MSG_ID_MISSION_ITEM, m2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    m2.MAVLINK_MSG_ID_MISSION_REQUEST_INT, m2.MAVLINK_MSG_ID_MISSION_ACK, m2.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
    m2.MAVLINK_MSG_ID_MISSION_SET_CURRENT, m2.MAVLINK_MSG_ID_PARAM_SET, m2.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    m2.MAVLINK_MSG_ID_SET_MODE, m2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT, m2.MAVLINK_MSG_ID_PING,
    m2.MAVLINK_MSG_ID_TIMESYNC, m2.MAVLINK_MSG_ID_HEARTBEAT,
]  # fmt: skip


def crc_valid_frame(msgid: int, payload: bytes, target_us: bool) -> bytes:
    """A MAVLink 2 frame that passes every CRC check but carries arbitrary field values."""
    cls = m2.mavlink_map[msgid]
    body = bytearray(payload[: cls.unpacker.size].ljust(cls.unpacker.size, b"\0"))
    if target_us:  # aim it at the vehicle so that its handlers, not just its filters, run
        for name, offset in _field_offsets(cls).items():
            if name in ("target_system", "target_component"):
                body[offset] = 1
    header = struct.pack("<BBBBBBBHB", 0xFD, len(body), 0, 0, 0, 250, 190, msgid & 0xFFFF, msgid >> 16)
    crc = x25crc(header[1:] + bytes(body))
    crc.accumulate(bytes([cls.crc_extra]))
    return header + bytes(body) + struct.pack("<H", crc.crc)


def _field_offsets(cls) -> dict[str, int]:
    """Byte offset of each field in the wire-order payload (one struct code, maybe with a count, per field)."""
    codes = re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format)
    offsets, offset = {}, 0
    for name, (count, code) in zip(cls.ordered_fieldnames, codes, strict=True):
        offsets[name] = offset
        offset += struct.calcsize("<" + count + code)
    return offsets


frame_mutations = st.one_of(
    st.binary(min_size=0, max_size=600),  # random bytes
    st.tuples(st.sampled_from(_FRAMES), st.integers(0, 300), st.integers(1, 255)).map(
        lambda t: t[0][: t[1] % len(t[0])] + bytes([t[0][t[1] % len(t[0])] ^ t[2]]) + t[0][t[1] % len(t[0]) + 1 :]
    ),  # one corrupted byte (header, payload or CRC)
    st.tuples(st.sampled_from(_FRAMES), st.integers(1, 60)).map(lambda t: t[0][: max(1, len(t[0]) - t[1])]),
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=300)).map(
        lambda t: bytes([0xFD, t[0], t[1] & 1, 0, 0, 7, 7, 76, 0, 0]) + t[2]
    ),  # a plausible header, then anything
    st.tuples(st.sampled_from(_HANDLED_IDS), st.binary(min_size=0, max_size=260), st.booleans()).map(
        lambda t: crc_valid_frame(*t)
    ),
)
datagrams = st.lists(
    st.one_of(frame_mutations, st.lists(frame_mutations, min_size=2, max_size=4).map(b"".join)), min_size=1, max_size=12
)


def test_split_frames_is_linear_and_never_raises() -> None:
    frames, junk = split_frames(b"\x00" * 5 + _FRAMES[0] + b"\xfd\x05")
    assert frames == [_FRAMES[0]] and junk == 2
    assert split_frames(b"") == ([], 0)


def test_fuzzed_port_keeps_the_vehicle_alive_and_counts_the_junk() -> None:
    with Px4Uav(MISSION, 1, port=VPORT, client=("127.0.0.1", CPORT), speedup=10.0) as uav:
        fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fuzz.bind(("127.0.0.1", FUZZ_PORT))
        fuzz.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)  # replies pile up: we never read them
        sent = [0]

        @settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(datagrams)
        def blast(batch: list[bytes]) -> None:
            for d in batch:
                fuzz.sendto(d[:65000], ("127.0.0.1", VPORT))
                sent[0] += 1
            time.sleep(0.0005)  # let the vehicle keep up, so the datagrams are read rather than dropped

        t0 = time.monotonic()
        blast()
        assert time.monotonic() - t0 < 20
        assert sent[0] > 1000
        time.sleep(0.3)
        fuzz.close()

        assert uav.running and uav.handler_errors == 0
        assert uav.malformed_count > 100

        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", CPORT))
        try:
            mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
            got: dict[str, object] = {}
            mav_cmd = mav.command_long_encode(1, 1, 31010, 0, 0, 0, 0, 0, 0, 0, 0)
            gcs.sendto(mav_cmd.pack(mav), ("127.0.0.1", VPORT))
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and not {"HEARTBEAT", "COMMAND_ACK"} <= got.keys():
                if select.select([gcs], [], [], 0.2)[0]:
                    for msg in mav.parse_buffer(gcs.recvfrom(65535)[0]) or []:
                        if msg.get_type() != "COMMAND_ACK" or msg.command == 31010:
                            got[msg.get_type()] = msg
            assert "HEARTBEAT" in got, "the vehicle stopped streaming"
            assert got["COMMAND_ACK"].result == m2.MAV_RESULT_UNSUPPORTED
        finally:
            gcs.close()
