"""The vehicle side of the MAVLink mission protocol (https://mavlink.io/en/services/mission.html).

Two dialects: :class:`MissionServer` is PX4's, :class:`ArduPilotMissionServer` ArduPilot's
(home in slot 0, MISSION_REQUEST, what it stores; its docstring lists the differences), so
that a ground station tested against the simulator meets each autopilot's habits.

:class:`MissionServer` is modelled on PX4's ``MavlinkMissionManager`` where the protocol leaves room:

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) -> MISSION_ITEM_INT each -> MISSION_ACK.
  The vehicle drives the transfer, so on a lossy link it is the vehicle that re-sends its
  request (every ``retry_s``, PX4's 250 ms) and gives up after ``timeout_s`` of silence
  (PX4's 5 s). The new mission replaces the old one only once the last item arrived, so a
  failed upload leaves the previous mission flyable. Items are validated as they arrive and
  the first bad one ends the transfer with the matching MAV_MISSION_RESULT.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_ITEM_INT per request; it keeps
  no state on the vehicle, so a lost final ACK or a client that wanders off blocks nothing.
* Only one upload at a time: a second client's MISSION_COUNT, or a MISSION_CLEAR_ALL from
  anyone, during an upload gets MAV_MISSION_DENIED and the running upload continues. A new
  MISSION_COUNT from the uploading client once items have arrived restarts the transfer from
  item 0 (the client gave up and began again), so a stored mission is never spliced from two
  uploads; before the first item, a repeated count only repeats the first request. Each item
  must arrive within ``timeout_s`` of the last, or the transfer is abandoned.
* Mission types: the mission and the geofence (MAV_MISSION_TYPE_FENCE: polygon and circle
  inclusion and exclusion items, ``fence``) are stored, uploaded, downloaded and cleared each
  on its own. Rally plans are always empty: their download answers count 0, their clear and an
  empty upload are accepted and a non-empty upload gets MAV_MISSION_UNSUPPORTED (so MAVSDK /
  QGC never stall on them).

The final ACCEPTED of an upload is the one message the client never asks for again (MAVSDK's
client does not re-send the last item on timeout), so on a link configured as lossy the
vehicle repeats it ``final_ack_repeats`` times, 50 ms apart, until the client's next mission
message shows it has moved on (a late copy would otherwise end its next upload early); a
duplicate of the last item after the transfer is answered with the ACK again, as PX4 does,
for clients that do re-send.
"""

from __future__ import annotations

import math
import struct
import time
import zlib
from collections.abc import Callable
from dataclasses import astuple, dataclass

from sim_bridge.vehicles.link import Sender, mavlink2

m2 = mavlink2

#: Frames a positional item may use (MISSION_ITEM_INT carries lat/lon as degE7 in all of them).
GLOBAL_FRAMES = {
    m2.MAV_FRAME_GLOBAL,
    m2.MAV_FRAME_GLOBAL_INT,
    m2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
}
RELATIVE_FRAMES = {m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
#: Navigation commands the vehicle flies; their frame must be one of GLOBAL_FRAMES.
NAV_COMMANDS = {
    m2.MAV_CMD_NAV_WAYPOINT,
    m2.MAV_CMD_NAV_LOITER_UNLIM,
    m2.MAV_CMD_NAV_LOITER_TIME,
    m2.MAV_CMD_NAV_LAND,
    m2.MAV_CMD_NAV_TAKEOFF,
}
#: Commands without a position; any global frame or MAV_FRAME_MISSION is fine for them.
DO_COMMANDS = {
    m2.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    m2.MAV_CMD_DO_JUMP,
    m2.MAV_CMD_DO_CHANGE_SPEED,
    m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    m2.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
    m2.MAV_CMD_DO_DIGICAM_CONTROL,
    m2.MAV_CMD_DO_MOUNT_CONTROL,
    m2.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    m2.MAV_CMD_IMAGE_START_CAPTURE,
    m2.MAV_CMD_IMAGE_STOP_CAPTURE,
    m2.MAV_CMD_VIDEO_START_CAPTURE,
    m2.MAV_CMD_VIDEO_STOP_CAPTURE,
}
SUPPORTED_COMMANDS = NAV_COMMANDS | DO_COMMANDS
#: The items of a geofence plan: polygon vertices (param1: the polygon's vertex count) and
#: circles (param1: radius, m), each inclusion or exclusion.
FENCE_COMMANDS = {
    m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
    m2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    m2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
}


@dataclass(frozen=True)
class MissionItem:
    """One stored item, field for field a MISSION_ITEM_INT (x, y: degE7 in global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = m2.MAV_MISSION_TYPE_MISSION

    @classmethod
    def from_msg(cls, msg: mavlink2.MAVLink_message) -> MissionItem:
        """From MISSION_ITEM_INT, or from the deprecated float MISSION_ITEM (converted to degE7)."""
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1e4  # degE7, or local metres * 1e4
            finite = math.isfinite(msg.x) and math.isfinite(msg.y)
            x, y = (round(msg.x * scale), round(msg.y * scale)) if finite else (0, 0)
        else:
            x, y = msg.x, msg.y
        return cls(
            msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
            msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z, msg.mission_type,
        )  # fmt: skip

    @property
    def is_nav(self) -> bool:
        return self.command in NAV_COMMANDS

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def has_position(self) -> bool:
        """PX4 reads lat = lon = 0 on a nav item as "here" (e.g. a takeoff without coordinates)."""
        return self.frame in GLOBAL_FRAMES and not (self.x == 0 and self.y == 0)

    def validate(self) -> int:
        """MAV_MISSION_ACCEPTED or the MAV_MISSION_RESULT explaining what is wrong with this item."""
        if self.mission_type == m2.MAV_MISSION_TYPE_FENCE:
            return self._validate_fence()
        if self.command not in SUPPORTED_COMMANDS:
            return m2.MAV_MISSION_UNSUPPORTED
        if self.is_nav:
            if self.frame not in GLOBAL_FRAMES:
                return m2.MAV_MISSION_UNSUPPORTED_FRAME
            if self.has_position:
                if not -900_000_000 <= self.x <= 900_000_000:
                    return m2.MAV_MISSION_INVALID_PARAM5_X
                if not -1_800_000_000 <= self.y <= 1_800_000_000:
                    return m2.MAV_MISSION_INVALID_PARAM6_Y
            if not math.isfinite(self.z) and self.command != m2.MAV_CMD_NAV_LAND:
                return m2.MAV_MISSION_INVALID_PARAM7
        elif self.frame not in GLOBAL_FRAMES and self.frame != m2.MAV_FRAME_MISSION:
            return m2.MAV_MISSION_UNSUPPORTED_FRAME
        if self.command == m2.MAV_CMD_NAV_LOITER_TIME and not (self.param1 >= 0):
            return m2.MAV_MISSION_INVALID_PARAM1
        if self.command == m2.MAV_CMD_DO_JUMP and not (self.param1 >= 0):
            return m2.MAV_MISSION_INVALID_PARAM1
        return m2.MAV_MISSION_ACCEPTED

    def _validate_fence(self) -> int:
        if self.command not in FENCE_COMMANDS:
            return m2.MAV_MISSION_UNSUPPORTED
        if self.frame not in GLOBAL_FRAMES:
            return m2.MAV_MISSION_UNSUPPORTED_FRAME
        if not -900_000_000 <= self.x <= 900_000_000:
            return m2.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= self.y <= 1_800_000_000:
            return m2.MAV_MISSION_INVALID_PARAM6_Y
        polygon = self.command in (m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                   m2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)  # fmt: skip
        if not (self.param1 >= 3 if polygon else self.param1 > 0) or not math.isfinite(self.param1):
            return m2.MAV_MISSION_INVALID_PARAM1  # a polygon of under 3 vertices, a circle of no radius
        return m2.MAV_MISSION_ACCEPTED

    def to_msg(self, target: Sender, current: bool) -> mavlink2.MAVLink_mission_item_int_message:
        return m2.MAVLink_mission_item_int_message(
            target.sysid, target.compid, self.seq, self.frame, self.command, int(current), self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z, self.mission_type,
        )  # fmt: skip


def mission_id(items: tuple[MissionItem, ...]) -> int:
    """A stable 32-bit id of a plan (PX4 uses a CRC32 too); 0 means "no mission"."""
    if not items:
        return 0
    crc = 0
    for it in items:
        crc = zlib.crc32(repr(astuple(it)[1:]).encode(), crc)  # seq-independent fields, ``current`` included
    return crc or 1


@dataclass
class _Upload:
    partner: Sender
    mission_type: int
    count: int
    items: list[MissionItem]
    last_activity: float
    last_request: float

    @property
    def next_seq(self) -> int:
        return len(self.items)


@dataclass
class _Finished:
    """The last completed upload, to re-ACK a duplicate of its final item."""

    partner: Sender
    mission_type: int
    last_seq: int
    at: float


@dataclass
class MissionStats:
    uploads_ok: int = 0
    uploads_failed: int = 0
    downloads: int = 0
    denied: int = 0
    request_resends: int = 0
    rejected_messages: int = 0  # mission messages that got an error ACK
    restarts: int = 0  # a new MISSION_COUNT from the partner during its upload: started over


class MissionServer:
    """Mission storage and transfer protocol of one vehicle.

    ``send(msg, address)`` transmits a reply; ``on_change(items)`` tells the vehicle a new plan
    is in force (after a complete upload or a clear); ``get_current()`` is the vehicle's
    current item, reported in downloads as PX4 does. Not thread-safe: called from the
    vehicle's worker under its lock. Protocol timers run on the wall clock (they exist for
    links and clients, which live in real time), whatever the simulation's time warp.
    """

    HANDLED = frozenset(
        {
            "MISSION_COUNT",
            "MISSION_ITEM_INT",
            "MISSION_ITEM",
            "MISSION_REQUEST_LIST",
            "MISSION_REQUEST_INT",
            "MISSION_REQUEST",
            "MISSION_ACK",
            "MISSION_CLEAR_ALL",
        }
    )

    def __init__(
        self,
        sysid: int,
        send: Callable[[mavlink2.MAVLink_message, tuple[str, int]], None],
        on_change: Callable[[tuple[MissionItem, ...]], None],
        get_current: Callable[[], int],
        *,
        max_items: int = 500,
        retry_s: float = 0.25,
        timeout_s: float = 5.0,
        final_ack_repeats: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.sysid = sysid
        self._send = send
        self._on_change = on_change
        self._get_current = get_current
        self.max_items = max_items
        self.retry_s = retry_s
        self.timeout_s = timeout_s
        self.final_ack_repeats = final_ack_repeats
        self._clock = clock
        self.items: tuple[MissionItem, ...] = ()
        self.fence: tuple[MissionItem, ...] = ()  # the geofence plan (MAV_MISSION_TYPE_FENCE)
        self.on_fence: Callable[[tuple[MissionItem, ...]], None] = lambda items: None
        self.stats = MissionStats()
        self._upload: _Upload | None = None
        self._finished: _Finished | None = None
        self._pending_acks: list[tuple[float, Sender, int]] = []  # (due, partner, mission_type)
        self.last_error: str = ""

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # ------------------------------------------------------------------ replies
    def _ack(self, to: Sender, result: int, mission_type: int) -> None:
        if result != m2.MAV_MISSION_ACCEPTED:
            self.stats.rejected_messages += 1
        self._send(m2.MAVLink_mission_ack_message(to.sysid, to.compid, result, mission_type), to.address)

    def _request(self, up: _Upload) -> None:
        p = up.partner
        self._send(m2.MAVLink_mission_request_int_message(p.sysid, p.compid, up.next_seq, up.mission_type), p.address)
        up.last_request = self._clock()

    def _timed_out(self, up: _Upload) -> None:
        """An upload was abandoned for silence. PX4 tells the client nothing (it only logs)."""

    def download_items(self) -> tuple[MissionItem, ...]:
        """The plan as a download returns it (PX4: exactly what was uploaded)."""
        return self.items

    def _fail(self, result: int, why: str) -> None:
        up = self._upload
        assert up is not None
        self._upload = None
        self.stats.uploads_failed += 1
        self.last_error = why
        self._ack(up.partner, result, up.mission_type)

    # ------------------------------------------------------------------ entry points
    def handle(self, msg: mavlink2.MAVLink_message, sender: Sender) -> bool:
        """Process one mission-protocol message; False if it is not one (or not addressed to us)."""
        kind = msg.get_type()
        if kind not in self.HANDLED:
            return False
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, m2.MAV_COMP_ID_AUTOPILOT1):
            return False
        if self._pending_acks:
            # The client has moved on, so it has its ACK: a late copy could end its next transfer early.
            self._pending_acks = [a for a in self._pending_acks if a[1].key != sender.key]
        getattr(self, "_on_" + kind.lower())(msg, sender)
        return True

    def poll(self) -> None:
        """Timers: re-send a lost request, abandon a silent upload, repeat final ACKs."""
        now = self._clock()
        up = self._upload
        if up is not None:
            if now - up.last_activity > self.timeout_s:
                self._upload = None
                self.stats.uploads_failed += 1
                self.last_error = f"upload from {up.partner.address} timed out at item {up.next_seq}/{up.count}"
                self._timed_out(up)
            elif now - up.last_request >= self.retry_s:
                self.stats.request_resends += 1
                self._request(up)
        if self._pending_acks:
            due = [a for a in self._pending_acks if a[0] <= now]
            self._pending_acks = [a for a in self._pending_acks if a[0] > now]
            for _, partner, mtype in due:
                self._ack(partner, m2.MAV_MISSION_ACCEPTED, mtype)

    # ------------------------------------------------------------------ upload
    def _on_mission_count(self, msg, sender: Sender) -> None:
        mtype = msg.mission_type
        up = self._upload
        if up is not None:
            if up.partner.key != sender.key:
                self.stats.denied += 1
                self._ack(sender, m2.MAV_MISSION_DENIED, mtype)
                return
            if msg.count == up.count and mtype == up.mission_type and up.next_seq == 0:
                # The partner did not hear our first request and re-sent its count.
                up.last_activity = self._clock()
                self._request(up)
                return
            # The same client starts over (a new plan, or the same size after it gave up on the
            # old one): restart from item 0. Carrying on would splice two plans into one mission.
            self._upload = None
            self.stats.uploads_failed += 1
            self.stats.restarts += 1
            self.last_error = f"upload from {up.partner.address} restarted at item {up.next_seq}/{up.count}"
        if mtype not in (m2.MAV_MISSION_TYPE_MISSION, m2.MAV_MISSION_TYPE_FENCE, m2.MAV_MISSION_TYPE_RALLY):
            self._ack(sender, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if mtype == m2.MAV_MISSION_TYPE_RALLY:
            # No rally storage: an empty plan is what we already have.
            self._ack(sender, m2.MAV_MISSION_ACCEPTED if msg.count == 0 else m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count > self.max_items:
            self.last_error = f"{msg.count} items exceed the {self.max_items} this vehicle stores"
            self._ack(sender, m2.MAV_MISSION_NO_SPACE, mtype)
            return
        if msg.count == 0:
            self._commit((), sender, mtype)
            return
        now = self._clock()
        self._upload = _Upload(sender, mtype, msg.count, [], now, now)
        self._request(self._upload)

    def _on_mission_item_int(self, msg, sender: Sender) -> None:
        up = self._upload
        if up is None or up.partner.key != sender.key:
            fin = self._finished
            if (
                fin is not None
                and fin.partner.key == sender.key
                and msg.seq == fin.last_seq
                and self._clock() - fin.at < self.timeout_s
            ):
                self._ack(sender, m2.MAV_MISSION_ACCEPTED, fin.mission_type)  # our final ACK was lost
            elif up is None:
                self._ack(sender, m2.MAV_MISSION_ERROR, msg.mission_type)  # no upload in progress
            return  # an item from a third party during someone's upload: not theirs to send
        up.last_activity = self._clock()
        if msg.seq < up.next_seq:
            return  # a duplicate of an item we already hold; the retry timer asks for the next one
        if msg.seq > up.next_seq:
            self._fail(m2.MAV_MISSION_INVALID_SEQUENCE, f"item {msg.seq} arrived, {up.next_seq} was requested")
            return
        if msg.mission_type != up.mission_type:
            why = f"item {msg.seq} of mission type {msg.mission_type} in a type {up.mission_type} upload"
            self._fail(m2.MAV_MISSION_ERROR, why)
            return
        item = MissionItem.from_msg(msg)
        result = item.validate()
        if result != m2.MAV_MISSION_ACCEPTED:
            self._fail(result, f"item {msg.seq} (command {item.command}, frame {item.frame}) rejected: result {result}")
            return
        up.items.append(item)
        if up.next_seq < up.count:
            self._request(up)
            return
        self._upload = None
        self._commit(tuple(up.items), sender, up.mission_type, last_seq=up.count - 1)

    _on_mission_item = _on_mission_item_int

    def _commit(self, items: tuple[MissionItem, ...], sender: Sender, mtype: int, last_seq: int = -1) -> None:
        if mtype == m2.MAV_MISSION_TYPE_FENCE:
            self.fence = items
            self.on_fence(items)
        else:
            self.items = items
        self.stats.uploads_ok += 1
        self._finished = _Finished(sender, mtype, last_seq, self._clock()) if last_seq >= 0 else None
        if mtype != m2.MAV_MISSION_TYPE_FENCE:
            self._on_change(items)
        self._ack(sender, m2.MAV_MISSION_ACCEPTED, mtype)
        now = self._clock()
        for k in range(self.final_ack_repeats):
            self._pending_acks.append((now + 0.05 * (k + 1), sender, mtype))

    # ------------------------------------------------------------------ download
    def _on_mission_request_list(self, msg, sender: Sender) -> None:
        mtype = msg.mission_type
        count = len(self._plan(mtype))
        if mtype not in (m2.MAV_MISSION_TYPE_MISSION, m2.MAV_MISSION_TYPE_FENCE, m2.MAV_MISSION_TYPE_RALLY):
            self._ack(sender, m2.MAV_MISSION_UNSUPPORTED, mtype)
            return
        self.stats.downloads += 1
        self._send(m2.MAVLink_mission_count_message(sender.sysid, sender.compid, count, mtype), sender.address)

    def _plan(self, mtype: int) -> tuple[MissionItem, ...]:
        """The stored plan of a mission type (rally plans: always empty)."""
        return {m2.MAV_MISSION_TYPE_MISSION: self.items, m2.MAV_MISSION_TYPE_FENCE: self.fence}.get(mtype, ())

    def _on_mission_request_int(self, msg, sender: Sender) -> None:
        plan = self._plan(msg.mission_type)
        if not 0 <= msg.seq < len(plan):
            self._ack(sender, m2.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        current = msg.mission_type == m2.MAV_MISSION_TYPE_MISSION and msg.seq == self._get_current()
        self._send(plan[msg.seq].to_msg(sender, current=current), sender.address)

    _on_mission_request = _on_mission_request_int  # the deprecated request gets the INT item, per the spec

    def _on_mission_ack(self, msg, sender: Sender) -> None:
        up = self._upload
        if up is not None and up.partner.key == sender.key and msg.type != m2.MAV_MISSION_ACCEPTED:
            self._upload = None  # the client cancelled (MAV_MISSION_OPERATION_CANCELLED) or failed
            self.stats.uploads_failed += 1
            self.last_error = f"upload cancelled by the client (result {msg.type})"
        # An ACK ending a download needs nothing: downloads keep no state here.

    # ------------------------------------------------------------------ clear
    def _on_mission_clear_all(self, msg, sender: Sender) -> None:
        mtype = msg.mission_type
        if self._upload is not None:
            self.stats.denied += 1
            self._ack(sender, m2.MAV_MISSION_DENIED, mtype)
            return
        if mtype in (m2.MAV_MISSION_TYPE_MISSION, m2.MAV_MISSION_TYPE_ALL):
            self.items = ()
            self._finished = None
            self._on_change(())
            self._ack(sender, m2.MAV_MISSION_ACCEPTED, mtype)
        if mtype in (m2.MAV_MISSION_TYPE_FENCE, m2.MAV_MISSION_TYPE_ALL):
            self.fence = ()
            self.on_fence(())
        if mtype == m2.MAV_MISSION_TYPE_FENCE or mtype == m2.MAV_MISSION_TYPE_RALLY:
            self._ack(sender, m2.MAV_MISSION_ACCEPTED, mtype)
        elif mtype not in (m2.MAV_MISSION_TYPE_MISSION, m2.MAV_MISSION_TYPE_ALL):
            self._ack(sender, m2.MAV_MISSION_UNSUPPORTED, mtype)


# ====================================================================== ArduPilot
#: Commands ArduPilot stores with a location (AP_Mission copies x / y / z for them).
AP_LOCATION_COMMANDS = {
    m2.MAV_CMD_NAV_WAYPOINT,
    m2.MAV_CMD_NAV_LOITER_UNLIM,
    m2.MAV_CMD_NAV_LOITER_TIME,
    m2.MAV_CMD_NAV_LAND,
    m2.MAV_CMD_NAV_TAKEOFF,
}
#: Frames ArduPilot takes for a location (terrain frames need terrain data, which we do not model).
AP_LOCATION_FRAMES = GLOBAL_FRAMES | {m2.MAV_FRAME_MISSION}
#: ArduPilot returns every location in a float-era frame, even inside MISSION_ITEM_INT.
_AP_FRAME_ON_DOWNLOAD = {
    m2.MAV_FRAME_GLOBAL_INT: m2.MAV_FRAME_GLOBAL,
    m2.MAV_FRAME_MISSION: m2.MAV_FRAME_GLOBAL,
    m2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: m2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
}
#: Items AP_Mission completes by itself: they never produce a MISSION_ITEM_REACHED.
AP_SILENT_COMMANDS = {m2.MAV_CMD_DO_JUMP, m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST, m2.MAV_CMD_DO_DIGICAM_CONTROL}
#: Altitudes ArduPilot refuses (LOCATION_ALT_MAX_M).
_AP_ALT_MAX_M = 83000.0


def _u16(v: float) -> float:
    """A float parameter stored in one of AP_Mission's uint16 fields (C truncation, then wrap)."""
    return float(int(v) & 0xFFFF) if math.isfinite(v) else 0.0


def _f32(v: float) -> float:
    """A parameter stored as a C float (what a download gives back)."""
    return struct.unpack("<f", struct.pack("<f", v))[0] if math.isfinite(v) else 0.0


def ardupilot_validate(item: MissionItem, count: int) -> int:
    """MAV_MISSION_ACCEPTED, or the result ArduPilot's ``mavlink_int_to_mission_cmd`` (and the
    DO_JUMP check of MissionItemProtocol_Waypoints) gives this item of a ``count``-item upload."""
    if item.command not in SUPPORTED_COMMANDS:
        return m2.MAV_MISSION_UNSUPPORTED
    nan_ok_p4 = item.command in (m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_NAV_LAND, m2.MAV_CMD_NAV_TAKEOFF)
    params = (item.param1, item.param2, item.param3, item.param4)
    results = (
        m2.MAV_MISSION_INVALID_PARAM1,
        m2.MAV_MISSION_INVALID_PARAM2,
        m2.MAV_MISSION_INVALID_PARAM3,
        m2.MAV_MISSION_INVALID_PARAM4,
    )
    for k, (v, bad) in enumerate(zip(params, results, strict=True)):
        if math.isinf(v) or (math.isnan(v) and not (k == 3 and nan_ok_p4)):
            return bad
    if item.command in AP_LOCATION_COMMANDS:
        if not -900_000_000 <= item.x <= 900_000_000:
            return m2.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            return m2.MAV_MISSION_INVALID_PARAM6_Y
        if not (math.isfinite(item.z) and abs(item.z) < _AP_ALT_MAX_M):
            return m2.MAV_MISSION_INVALID_PARAM7
        if item.frame not in AP_LOCATION_FRAMES:
            return m2.MAV_MISSION_UNSUPPORTED_FRAME
    if item.command == m2.MAV_CMD_DO_JUMP and (int(item.param1) == 0 or int(item.param1) >= count):
        return m2.MAV_MISSION_ERROR  # slot 0 is home: a jump there, or past the end, is refused
    return m2.MAV_MISSION_ACCEPTED


def ardupilot_stored(item: MissionItem) -> MissionItem:
    """What ArduPilot keeps of an uploaded item, i.e. what a download returns: AP_Mission stores
    only the fields a command uses (15 bytes), so the others come back as 0, altitudes in whole
    centimetres, frames without the ``_INT`` suffix, autocontinue 1, and no ``current`` flag."""
    cmd = item.command
    p = [0.0, 0.0, 0.0, 0.0]
    if cmd in (m2.MAV_CMD_NAV_WAYPOINT, m2.MAV_CMD_NAV_TAKEOFF):
        p[0] = _u16(item.param1)  # delay at the waypoint, s / minimum pitch
    elif cmd == m2.MAV_CMD_NAV_LOITER_UNLIM:
        p[2] = math.copysign(_u16(abs(item.param3)), -1.0 if item.param3 < 0 else 1.0)
    elif cmd == m2.MAV_CMD_NAV_LOITER_TIME:
        p[0] = _u16(item.param1)
        p[2] = -1.0 if item.param3 < 0 else 1.0
        p[3] = 1.0 if item.param4 > 0 else 0.0
    elif cmd == m2.MAV_CMD_NAV_LAND:
        p[0] = _u16(item.param1)
        p[3] = -1.0 if item.param4 < 0 else 1.0
    elif cmd == m2.MAV_CMD_DO_JUMP:
        p[0], p[1] = _u16(item.param1), float(int(item.param2))
    elif cmd == m2.MAV_CMD_DO_CHANGE_SPEED:
        p[0], p[1], p[2] = float(int(item.param1) & 0xFF), _f32(item.param2), _f32(item.param3)
    elif cmd == m2.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
        p[0] = _f32(item.param1)
    elif cmd != m2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        p = [_f32(v) for v in (item.param1, item.param2, item.param3, item.param4)]  # camera, gimbal, video
    if cmd in AP_LOCATION_COMMANDS:
        frame = _AP_FRAME_ON_DOWNLOAD.get(item.frame, item.frame)
        x, y, z = item.x, item.y, _f32(int(_f32(item.z * 100.0)) / 100)  # int32 cm, from a float32 product
    elif cmd == m2.MAV_CMD_DO_DIGICAM_CONTROL:
        frame, x, y, z = m2.MAV_FRAME_GLOBAL, item.x, item.y, 0.0
    else:
        frame, x, y, z = m2.MAV_FRAME_GLOBAL, 0, 0, 0.0
    return MissionItem(item.seq, frame, cmd, 0, 1, *p, x, y, z, item.mission_type)


class ArduPilotMissionServer(MissionServer):
    """The mission protocol as ArduPilot's ``MissionItemProtocol_Waypoints`` and ``AP_Mission``
    run it, where that differs from PX4's (a ground station that works with one must cope with
    the other):

    * Slot 0 is home. An upload's item 0 is stored but never flown; a download's item 0 is the
      vehicle's home (NAV_WAYPOINT, MAV_FRAME_GLOBAL, AMSL altitude), and it can be read even
      when the mission is empty. MISSION_COUNT counts home; an empty (cleared) mission is 0.
    * The vehicle requests items with the deprecated MISSION_REQUEST (a client answers with
      MISSION_ITEM_INT), re-sends after 1 s of silence and gives up after 8 s, telling the
      client MAV_MISSION_OPERATION_CANCELLED.
    * An item other than the one requested gets MAV_MISSION_INVALID_SEQUENCE and the transfer
      goes on (a duplicate included); an item while no upload runs gets MAV_MISSION_ERROR (so a
      re-sent last item after a lost final ACK is an error, not a second ACK).
    * While an upload runs, downloads (MISSION_REQUEST_LIST, MISSION_REQUEST_INT) are DENIED and
      MISSION_CLEAR_ALL gets MAV_MISSION_ERROR; clearing a mission that is running is an error too.
    * Only the fields a command uses are stored (:func:`ardupilot_stored`): a download returns
      what the vehicle will fly, which is not always byte for byte what was sent.
    * A MISSION_ITEM_INT with ``current`` = 2 is not a mission item but a guided go-to ("fly
      here", MAVProxy's ``guided``), accepted in GUIDED only.
    * No all-or-nothing upload: ArduPilot truncates its stored mission at MISSION_COUNT and
      writes each item as it arrives, so a failed, cancelled or abandoned upload leaves the new
      items up to the failure followed by what is left of the old mission. Here the vehicle
      takes that partial mission when the transfer ends (it flies the old one until then), so a
      running AUTO mission never sees an item disappear under it.
    """

    def __init__(
        self,
        sysid: int,
        send: Callable[[mavlink2.MAVLink_message, tuple[str, int]], None],
        on_change: Callable[[tuple[MissionItem, ...]], None],
        get_current: Callable[[], int],
        home: Callable[[], MissionItem],
        *,
        guided: Callable[[MissionItem], bool] | None = None,
        running: Callable[[], bool] | None = None,
        status: Callable[[str], None] | None = None,
        retry_s: float = 1.0,
        timeout_s: float = 8.0,
        **kwargs,
    ) -> None:
        super().__init__(sysid, send, on_change, get_current, retry_s=retry_s, timeout_s=timeout_s, **kwargs)
        self._home = home
        self._guided = guided
        self._running = running or (lambda: False)
        self._text = status or (lambda text: None)
        #: ArduPilot's storage while an upload runs: truncated at MISSION_COUNT, written item by item.
        self._storage: list[MissionItem] | None = None

    def download_items(self) -> tuple[MissionItem, ...]:
        """What a download returns: home in slot 0, then the stored items."""
        if not self.items:
            return ()
        return (self._home(), *self.items[1:])

    # -- upload
    def _on_mission_count(self, msg, sender: Sender) -> None:
        before = self._upload
        super()._on_mission_count(msg, sender)
        if msg.mission_type == m2.MAV_MISSION_TYPE_FENCE:
            return  # the fence has its own storage (AC_PolyFence_loader): the mission is untouched
        up = self._upload
        if up is not None and up is not before:  # a transfer (re)started: ArduPilot truncates now
            kept = self._storage if self._storage is not None else list(self.items)
            self._storage = kept[: up.count]
        elif up is None and before is not None:  # the uploader started over with a count refused
            self._take_partial()

    def _store(self, item: MissionItem) -> None:
        assert self._storage is not None
        if item.seq < len(self._storage):
            self._storage[item.seq] = item
        else:
            self._storage.append(item)

    def _take_partial(self) -> None:
        """The transfer ended without completing: the vehicle now holds what storage holds."""
        if self._storage is None:
            return
        items, self._storage = tuple(self._storage), None
        if items != self.items:
            self.items = items
            self._on_change(items)

    def _fail(self, result: int, why: str) -> None:
        super()._fail(result, why)
        self._take_partial()

    def _on_mission_ack(self, msg, sender: Sender) -> None:
        had = self._upload
        super()._on_mission_ack(msg, sender)
        if had is not None and self._upload is None:
            self._take_partial()

    def _commit(self, items: tuple[MissionItem, ...], sender: Sender, mtype: int, last_seq: int = -1) -> None:
        self._storage = None
        super()._commit(items, sender, mtype, last_seq)

    def _request(self, up: _Upload) -> None:
        p = up.partner
        self._send(m2.MAVLink_mission_request_message(p.sysid, p.compid, up.next_seq, up.mission_type), p.address)
        up.last_request = self._clock()

    def _timed_out(self, up: _Upload) -> None:
        self._text("Mission upload timeout")
        self._ack(up.partner, m2.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
        self._take_partial()

    def _on_mission_item_int(self, msg, sender: Sender) -> None:
        if msg.current == 2 and msg.mission_type == m2.MAV_MISSION_TYPE_MISSION:
            ok = self._guided is not None and self._guided(MissionItem.from_msg(msg))
            self._ack(sender, m2.MAV_MISSION_ACCEPTED if ok else m2.MAV_MISSION_ERROR, msg.mission_type)
            return
        up = self._upload
        if up is None or msg.mission_type != up.mission_type:
            self._ack(sender, m2.MAV_MISSION_ERROR, msg.mission_type)  # that protocol is not receiving
            return
        if msg.seq != up.next_seq:
            self._ack(sender, m2.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)  # and the upload goes on
            return
        if sender.key != up.partner.key:
            self._ack(sender, m2.MAV_MISSION_DENIED, msg.mission_type)
            return
        up.last_activity = self._clock()
        item = MissionItem.from_msg(msg)
        fence = up.mission_type == m2.MAV_MISSION_TYPE_FENCE
        result = item.validate() if fence else ardupilot_validate(item, up.count)
        if result != m2.MAV_MISSION_ACCEPTED:
            self._fail(result, f"item {msg.seq} (command {item.command}, frame {item.frame}) rejected: result {result}")
            return
        up.items.append(item if fence else ardupilot_stored(item))
        if not fence:
            self._store(up.items[-1])
        if up.next_seq < up.count:
            self._request(up)
            return
        self._upload = None
        self._text("Fence received" if fence else "Flight plan received")
        self._commit(tuple(up.items), sender, up.mission_type)

    _on_mission_item = _on_mission_item_int

    # -- download
    def _on_mission_request_list(self, msg, sender: Sender) -> None:
        if self._upload is not None:
            self.stats.denied += 1
            self._ack(sender, m2.MAV_MISSION_DENIED, msg.mission_type)
            return
        super()._on_mission_request_list(msg, sender)

    def _item_for(self, msg, sender: Sender) -> MissionItem | None:
        """The item a request asks for, or None once the error is answered (as ``get_item``)."""
        if msg.mission_type == m2.MAV_MISSION_TYPE_FENCE and 0 <= msg.seq < len(self.fence):
            return self.fence[msg.seq]
        if msg.mission_type != m2.MAV_MISSION_TYPE_MISSION:
            self._ack(sender, m2.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return None
        if msg.seq != 0 and msg.seq >= len(self.items):
            # ArduPilot tells the client the real size of the mission, then refuses.
            count = m2.MAVLink_mission_count_message(sender.sysid, sender.compid, len(self.items), 0)
            self._send(count, sender.address)
            self._ack(sender, m2.MAV_MISSION_ERROR, msg.mission_type)
            return None
        return self._home() if msg.seq == 0 else self.items[msg.seq]

    def _on_mission_request_int(self, msg, sender: Sender) -> None:
        if self._upload is not None:
            self.stats.denied += 1
            self._ack(sender, m2.MAV_MISSION_DENIED, msg.mission_type)
            return
        if (item := self._item_for(msg, sender)) is not None:
            self._send(item.to_msg(sender, current=msg.seq == self._get_current()), sender.address)

    def _on_mission_request(self, msg, sender: Sender) -> None:
        """The deprecated request gets the deprecated float MISSION_ITEM back (not denied during
        an upload: ArduPilot checks that for MISSION_REQUEST_INT only)."""
        if (item := self._item_for(msg, sender)) is None:
            return
        scale = 1e-7 if item.command != m2.MAV_CMD_DO_DIGICAM_CONTROL else 1.0
        self._send(
            m2.MAVLink_mission_item_message(
                sender.sysid, sender.compid, item.seq, item.frame, item.command, int(msg.seq == self._get_current()),
                item.autocontinue, item.param1, item.param2, item.param3, item.param4,
                item.x * scale, item.y * scale, item.z, item.mission_type,
            ),
            sender.address,
        )  # fmt: skip

    # -- clear
    def _on_mission_clear_all(self, msg, sender: Sender) -> None:
        mtype = msg.mission_type
        if mtype in (m2.MAV_MISSION_TYPE_MISSION, m2.MAV_MISSION_TYPE_ALL) and (
            self._upload is not None or self._running()
        ):
            self._ack(sender, m2.MAV_MISSION_ERROR, mtype)
            return
        super()._on_mission_clear_all(msg, sender)
