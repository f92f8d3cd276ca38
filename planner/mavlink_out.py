"""The MAVLink output stage: the planner's command link to each vehicle.

One :class:`VehicleLink` per vehicle owns a pymavlink connection and one thread, which does all
sending and receiving (pymavlink connections are not thread-safe). The decision loop only
enqueues: :meth:`VehicleLink.goto` replaces any guided target not yet sent, so a late ACK never
delays the next slot. Every command is checked by its COMMAND_ACK and re-sent on silence
(``retries`` times, ``ack_timeout_s`` apart: MAVSDK's command sender uses 0.5 s and 3 retries); outcomes are counted.

Guided targets are DO_REPOSITION as COMMAND_INT in the global frame (AMSL), PX4's guided
"go to" that MAVSDK's ``goto_location`` also uses, each carrying the mission's ground speed:
PX4 flies a reposition without one at its default cruise (MPC_XY_CRUISE, 5 m/s), not at the
20 m/s the slot timing needs. A vehicle that refuses DO_REPOSITION as
unsupported (MAVSDK's server plugins, some autopilots) is steered by mission upload instead:
each target becomes a one-waypoint mission (MISSION_COUNT / MISSION_REQUEST_INT /
MISSION_ITEM_INT / MISSION_ACK, with retries) followed by MISSION_START.
"""

from __future__ import annotations

import logging
import os
import queue
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported
from pymavlink import mavutil

from sim_bridge.bus.bridge import mode_name
from sim_bridge.bus.mavlink import SIGNING_ENV, open_connection, setup_signing

log = logging.getLogger(__name__)
mav = mavutil.mavlink
PLANNER_SYSID = 190
PX4_TAKEOFF = (2 << 24) | (4 << 16)  # AUTO.TAKEOFF custom mode
#: How a photo is asked for, in this order, each tried until a vehicle refuses it (UNSUPPORTED)
#: or never answers it: the autopilot's camera by IMAGE_START_CAPTURE (ArduPilot 4.6 with a
#: camera configured), by DO_DIGICAM_CONTROL "shoot" (PX4's camera_trigger: v1.14 refuses
#: IMAGE_START_CAPTURE as unsupported), then a MAVLink camera component of its own (100).
CAPTURE_WAYS: tuple[tuple[str, int, tuple[float, ...], int], ...] = (
    ("IMAGE_START_CAPTURE to the autopilot", mav.MAV_CMD_IMAGE_START_CAPTURE, (0, 0, 1, 0, 0, 0, 0),
     mav.MAV_COMP_ID_AUTOPILOT1),
    ("DO_DIGICAM_CONTROL to the autopilot", mav.MAV_CMD_DO_DIGICAM_CONTROL, (0, 0, 0, 0, 1, 0, 0),
     mav.MAV_COMP_ID_AUTOPILOT1),
    ("IMAGE_START_CAPTURE to its camera", mav.MAV_CMD_IMAGE_START_CAPTURE, (0, 0, 1, 0, 0, 0, 0),
     mav.MAV_COMP_ID_CAMERA),
)  # fmt: skip


#: How long a MISSION_START refused right after an upload is asked again (PX4 checks the mission
#: first; its SITL refuses for about 60 ms).
MISSION_CHECK_WAIT_S = 2.0
_NOT_YET = (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_TEMPORARILY_REJECTED)


@dataclass(frozen=True)
class Dialect:
    """How the service flies one autopilot: the one place that knows what differs between them."""

    name: str
    #: DO_SET_MODE params (base mode, custom mode, sub mode) that allow take-off and go-to; None
    #: where no mode change is needed (PX4: NAV_TAKEOFF and DO_REPOSITION switch modes themselves).
    guided_mode: tuple[float, float, float] | None
    #: NAV_TAKEOFF's altitude (COMMAND_LONG param7): above home (ArduCopter) or AMSL (PX4).
    takeoff_above_home: bool
    #: The return altitude parameter above home and its unit per metre.
    return_alt_param: tuple[str, float]
    #: The modes (sim_bridge.bus.bridge.mode_name) the service flies a vehicle in: one seen
    #: in any other mode was switched by a pilot or a failsafe, and is left alone.
    flown_modes: frozenset[str] = frozenset()
    #: Mission item 0 is the vehicle's home (ArduPilot): an upload starts with a placeholder for
    #: it, which the autopilot replaces by its own home and never flies.
    home_in_mission: bool = False


PX4 = Dialect("px4", None, False, ("RTL_RETURN_ALT", 1.0), frozenset({"takeoff", "hold", "mission"}))
ARDUCOPTER = Dialect("arducopter", (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 0.0), True, ("RTL_ALT", 100.0),
                     frozenset({"guided", "auto"}), home_in_mission=True)  # fmt: skip
DIALECTS = {mav.MAV_AUTOPILOT_PX4: PX4, mav.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUCOPTER}


@dataclass
class _Cmd:
    name: str
    command: int
    params: tuple[float, ...]
    as_int: bool = False  # COMMAND_INT with x, y as degE7 (params[4], params[5])
    frame: int = mav.MAV_FRAME_GLOBAL
    done: threading.Event | None = None
    result: int | None = None
    stamp: float | None = None
    compid: int = mav.MAV_COMP_ID_AUTOPILOT1  # target component (the camera's for IMAGE_START_CAPTURE)
    param_id: str | None = None  # a PARAM_SET of this parameter (params[0] the value), not a command
    #: goto: held until this holds (the aircraft at its destination have left), for at most
    #: ``after_s``; past that it goes ``over_m`` higher with the camera off (see ``goto``)
    after: Callable[[], bool] | None = None
    after_s: float = 0.0
    over_m: float = 0.0
    held_since: float | None = None
    seq: int = 0  # goto: its number on this link (``VehicleLink.accepted``)
    way: int = 0  # capture: which of CAPTURE_WAYS asked for it
    fence: list[tuple[float, float]] | None = None  # a geofence upload: its polygon's vertices (lat, lon)


class VehicleLink:
    def __init__(
        self,
        connection: str,
        target_sysid: int,
        source_system: int = PLANNER_SYSID,
        ack_timeout_s: float = 0.5,
        retries: int = 3,
        speed_mps: float = -1.0,
        tlog: str | Path | None = None,
        tlog_append: bool = False,
        signing_key: bytes | None = None,
    ) -> None:
        self.connection = connection
        # A telemetry log of the link (both directions), readable by MAVExplorer and QGroundControl.
        self.tlog = Path(tlog) if tlog is not None else None
        self.tlog_append = tlog_append
        self.signing_key = signing_key  # MAVLink 2 signing: everything sent is signed with it
        self._tlog_lock = threading.Lock()
        self._tlog_file = None
        self.speed_mps = speed_mps  # ground speed of every guided target; -1 = the vehicle's default
        self.target = target_sysid
        self.source_system = source_system
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self.stats: Counter[str] = Counter()
        self._queue: queue.Queue[_Cmd | None] = queue.Queue()  # None: a guided target is pending
        self._pending_goto: _Cmd | None = None
        self._goto_seq = 0  # the number of the last goto asked for ...
        self._goto_accepted = 0  # ... and of the last one the vehicle accepted
        self._goto_answered = 0  # ... and of the last one that was answered at all (or given up on)
        self.went_over: set[int] = set()  # gotos that went a layer higher, camera off (a wait ran out)
        self.unanswered: set[int] = set()  # gotos never acknowledged, after every retry
        #: CAMERA_IMAGE_CAPTURED of the vehicle as heard on this link: (image index, lat, lon,
        #: alt AMSL, height above home), taken off by the service (``take_photos``).
        self._photos: queue.SimpleQueue[tuple[int, float, float, float, float]] = queue.SimpleQueue()
        self.photos_heard = 0
        self._goto_lock = threading.Lock()
        self._stop = threading.Event()
        #: Set when a pilot or a failsafe has the vehicle: no guided target goes out any more, not
        #: even the retry of one sent before (a late DO_REPOSITION would switch its mode back).
        self.hands_off = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self.latencies: list[float] = []  # input arrival -> first transmission of a guided target (s)
        self.steering = "reposition"  # or "mission" once the vehicle refused DO_REPOSITION
        # What the vehicle says of itself, kept from whatever arrives (set on the link thread).
        self.home_amsl_m: float | None = None  # HOME_POSITION altitude: heights are flown relative to it
        self.home_latlon: tuple[float, float] | None = None  # ... and where it is: where the vehicle lands
        self.home_seen = threading.Event()
        self.autopilot: int | None = None  # HEARTBEAT autopilot field: picks the dialect
        self.mode = "unknown"  # the vehicle's mode from its last HEARTBEAT (telemetry_bridge.mode_name)
        self.mode_seen = 0.0  # monotonic time of that HEARTBEAT
        #: Every change of mode heard, (monotonic time, name, base_mode, custom_mode), taken off
        #: by the service (``mode_changes``): a pilot's switch undone within a second by a target
        #: already on its way (PX4 turns a DO_REPOSITION in Position into Hold) is seen all the same.
        self._mode_log: deque[tuple[float, str, int, int]] = deque(maxlen=64)
        self.last_goto_sent = 0.0  # monotonic time a guided target last went out on the link
        self.identified = threading.Event()  # set at the first autopilot HEARTBEAT
        # How the cells get photographed: "arrival" (IMAGE_START_CAPTURE when the service sees the
        # vehicle over its target, planner.service._fly_slot), or "off".
        self.camera = "off"
        self._last_capture: _Cmd | None = None
        self.capture_way = 0  # CAPTURE_WAYS[capture_way]: how this vehicle's photos are asked for
        self._position_seen = self._positions_asked = 0.0  # monotonic times (see _ask_positions)

    # -- lifecycle
    def start(self) -> VehicleLink:
        self._conn = open_connection(  # ConnectionFailed: one line naming the URL
            self.connection, source_system=self.source_system, source_component=mav.MAV_COMP_ID_MISSIONPLANNER
        )
        self._conn.mav.robust_parsing = True
        if self.signing_key is not None:  # frames not signed with the key arrive as BAD_DATA (counted)
            setup_signing(self._conn.mav, self.signing_key, sign_outgoing=True)
        if self.tlog is not None:
            self.tlog.parent.mkdir(parents=True, exist_ok=True)
            self._tlog_file = open(self.tlog, "ab" if self.tlog_append else "wb")  # noqa: SIM115 - closed in stop()
            self._conn.message_hooks.append(lambda _conn, msg: self._log(msg))  # what arrives
            self._conn.mav.set_send_callback(lambda msg, *_: self._log(msg))  # and what the planner sends
        self._conn.message_hooks.append(self._observe)
        self._thread = threading.Thread(target=self._run, name=f"link {self.target}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        if self._conn is not None:
            self._conn.close()
            with self._tlog_lock:
                if self._tlog_file is not None:
                    self._tlog_file.close()

    def flush_tlog(self) -> None:
        """Push the flight log to disk (to read it while the link is still up)."""
        with self._tlog_lock:
            if self._tlog_file is not None and not self._tlog_file.closed:
                self._tlog_file.flush()

    def _log(self, msg) -> None:
        """One message into the tlog, in the format QGroundControl and MAVProxy write: 8-byte
        big-endian microseconds since the epoch, then the MAVLink frame as it was on the wire."""
        if msg.get_type() == "BAD_DATA":
            return
        with self._tlog_lock:
            f = self._tlog_file
            if f is not None and not f.closed:
                f.write(struct.pack(">Q", int(time.time() * 1e6) & ~3) + bytes(msg.get_msgbuf()))

    def _observe(self, conn, msg) -> None:
        """pymavlink calls this for every message it decodes, whichever wait consumed it."""
        if msg.get_srcSystem() != self.target:
            return
        if msg.get_type() == "COMMAND_ACK" and msg.command in (mav.MAV_CMD_IMAGE_START_CAPTURE,
                                                                mav.MAV_CMD_DO_DIGICAM_CONTROL):  # fmt: skip
            if msg.result != mav.MAV_RESULT_ACCEPTED:
                self.stats["capture_refused"] += 1
                if self.stats["capture_refused"] == 1:
                    log.warning(
                        "vehicle %d: its camera refuses a photo (command %d, result %d)",
                        self.target,
                        msg.command,
                        msg.result,
                    )
            return
        if msg.get_type() == "CAMERA_IMAGE_CAPTURED":  # from the camera or the autopilot component
            if msg.capture_result == 1:
                self._photos.put((int(msg.image_index), msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3,
                                  msg.relative_alt / 1e3))  # fmt: skip
                self.photos_heard += 1
            return
        if msg.get_type() == "CAMERA_FEEDBACK":  # ArduPilot's camera library: one per photo taken
            self._photos.put((int(msg.img_idx), msg.lat / 1e7, msg.lng / 1e7, float(msg.alt_msl), float(msg.alt_rel)))
            self.photos_heard += 1
            return
        if msg.get_srcComponent() != mav.MAV_COMP_ID_AUTOPILOT1:
            return
        if msg.get_type() == "GLOBAL_POSITION_INT":
            self._position_seen = time.monotonic()
        elif msg.get_type() == "HEARTBEAT" and msg.autopilot != mav.MAV_AUTOPILOT_INVALID:
            self.autopilot = int(msg.autopilot)
            mode, self.mode_seen = mode_name(msg.autopilot, msg.base_mode, msg.custom_mode), time.monotonic()
            if mode != self.mode:
                self._mode_log.append((self.mode_seen, mode, int(msg.base_mode), int(msg.custom_mode)))
            self.mode = mode
            self.identified.set()
        elif msg.get_type() == "HOME_POSITION":
            alt = msg.altitude / 1e3
            lat, lon = msg.latitude / 1e7, msg.longitude / 1e7
            if -1000.0 < alt < 10000.0:  # a home at an absurd altitude is no home
                self.home_amsl_m = alt
                if abs(lat) <= 90.0 and abs(lon) <= 180.0 and (lat, lon) != (0.0, 0.0):  # (0, 0): no fix
                    self.home_latlon = (lat, lon)
                self.home_seen.set()

    @property
    def dialect(self) -> Dialect:
        """The vehicle's autopilot dialect from its HEARTBEAT; PX4's until one is heard, or for an
        autopilot this service does not know (said once)."""
        d = DIALECTS.get(self.autopilot) if self.autopilot is not None else PX4
        if d is None:
            if not self.stats["unknown_autopilot"]:
                log.warning("vehicle %d: autopilot %d unknown, flying it as PX4", self.target, self.autopilot)
            self.stats["unknown_autopilot"] = 1
            return PX4
        return d

    # -- commands (thread-safe)
    def command(self, name: str, command: int, *params: float, wait: bool = True, timeout: float = 5.0) -> int | None:
        """Send a COMMAND_LONG; with ``wait``, block for its result (None if never acknowledged)."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        cmd = _Cmd(name, command, p, done=threading.Event() if wait else None)
        self._queue.put(cmd)
        if cmd.done is None:
            return None
        cmd.done.wait(timeout)
        return cmd.result

    def arm(self) -> int | None:
        return self.command("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def takeoff(self, alt_amsl_m: float) -> int | None:
        """NAV_TAKEOFF to an altitude above mean sea level (PX4 reads param7 of COMMAND_LONG so)."""
        return self.command(
            "takeoff", mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), alt_amsl_m
        )

    def request_home(self) -> int | None:
        """REQUEST_MESSAGE HOME_POSITION: the answer lands in ``home_amsl_m``."""
        return self.command("request_home", mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION, wait=False)

    def trigger_distance(self, distance_m: float, once: bool = True, wait: bool = True) -> int | None:
        """DO_SET_CAM_TRIGG_DIST: a photo every ``distance_m`` of travel (0: off), one now if ``once``."""
        return self.command(
            "camera_trigger", mav.MAV_CMD_DO_SET_CAM_TRIGG_DIST, distance_m, 0, 1 if once else 0, wait=wait
        )

    def capture(self) -> threading.Event:
        """One photo, now; never blocks. The event is set once it is answered or given up on
        (``capture_result`` then holds the result). It is asked for the way this vehicle takes
        (``CAPTURE_WAYS``): a vehicle that refuses one as unsupported, or never answers it, has
        its photos asked for the next way from then on."""
        _, command, params, compid = CAPTURE_WAYS[self.capture_way]
        cmd = _Cmd("capture", command, tuple(map(float, params)), compid=compid, done=threading.Event())
        cmd.way = self.capture_way
        self._last_capture = cmd
        self._queue.put(cmd)
        return cmd.done

    @property
    def capture_result(self) -> int | None:
        return None if self._last_capture is None else self._last_capture.result

    def take_photos(self) -> list[tuple[int, float, float, float, float]]:
        """The photos heard since the last call (link thread -> caller, thread-safe)."""
        out = []
        while True:
            try:
                out.append(self._photos.get_nowait())
            except queue.Empty:
                return out

    def set_param(self, name: str, value: float, timeout: float = 5.0) -> int | None:
        """PARAM_SET (a float parameter), confirmed by the PARAM_VALUE the vehicle answers with:
        MAV_RESULT_ACCEPTED when it reports the new value, FAILED when it keeps another."""
        cmd = _Cmd(f"param {name}", 0, (float(value),) + (0.0,) * 6, param_id=name, done=threading.Event())
        self._queue.put(cmd)
        cmd.done.wait(timeout)
        return cmd.result

    def _param_set(self, cmd: _Cmd) -> int | None:
        c, value = self._conn, cmd.params[0]
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retries"] += 1
            c.mav.param_set_send(self.target, 1, cmd.param_id.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
            deadline = time.monotonic() + self.ack_timeout_s
            while time.monotonic() < deadline and not self._stop.is_set():
                try:
                    msg = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
                except Exception:
                    self.stats["bad_frames"] += 1
                    continue
                if msg is not None and msg.get_srcSystem() == self.target and msg.param_id == cmd.param_id:
                    ok = abs(msg.param_value - value) <= 1e-3 * max(1.0, abs(value))
                    return mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_FAILED
        return None

    def set_speed(self, ground_speed_mps: float) -> int | None:
        """DO_CHANGE_SPEED (ground speed): the cruise of whatever the vehicle flies next."""
        return self.command("speed", mav.MAV_CMD_DO_CHANGE_SPEED, 1, ground_speed_mps, -1, 0)

    def rtl(self, wait: bool = False) -> int | None:
        return self.command("rtl", mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, wait=wait)

    def signing_problem(self) -> str | None:
        """Why MAVLink 2 signing keeps this link deaf or mute, read off pymavlink's counters, or
        None: with a key, every frame of the vehicle refused (signed with another key, or not
        signed) and none accepted; without one, a vehicle that signs and answers nothing."""
        if self._conn is None:
            return None
        sig = self._conn.mav.signing
        if self.signing_key is not None:
            if sig.reject_count and not self.identified.is_set():
                how = "signed with another key" if sig.badsig_count else "not signed"
                return (f"its frames fail the signature check ({sig.reject_count} refused: {how}) and none "
                        f"passed: the signing keys of the service and the vehicle probably differ "
                        f"(--signing-key or {SIGNING_ENV})")  # fmt: skip
            return None
        answered = any(k.endswith(("_ok", "_refused")) and v for k, v in self.stats.items())
        if sig.sig_count and not answered:
            return (f"it signs its frames and answers none of this service's unsigned commands: give "
                    f"the service the fleet's signing key (--signing-key or {SIGNING_ENV})")  # fmt: skip
        return None

    def land(self, wait: bool = False) -> int | None:
        """NAV_LAND where the vehicle is (no latitude/longitude: both autopilots land in place)."""
        nan = float("nan")
        return self.command("land", mav.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan, wait=wait)

    def goto(
        self,
        lat: float,
        lon: float,
        alt_amsl: float,
        stamp: float | None = None,
        after: Callable[[], bool] | None = None,
        after_s: float = 0.0,
        over_m: float = 0.0,
    ) -> int:
        """Guided target (DO_REPOSITION); replaces a target not yet sent. Never blocks.

        ``stamp`` (monotonic seconds) is when the input that caused it arrived: the time from
        there to the command on the wire is kept in ``latencies``. ``after``: the target waits
        on the link until it holds (polled, so it must be cheap and take no lock), at most
        ``after_s`` seconds; if it still does not, the target goes ``over_m`` higher with the
        camera off, vertically clear of whatever is still there. Returns the target's number
        on this link, for :meth:`accepted`.
        """
        cmd = _Cmd(
            "goto",
            mav.MAV_CMD_DO_REPOSITION,
            (self.speed_mps, float(mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), 0.0, float("nan"), lat, lon, alt_amsl),
            as_int=True,
            stamp=stamp,
            after=after,
            after_s=after_s,
            over_m=over_m,
        )
        with self._goto_lock:
            self._goto_seq += 1
            cmd.seq = self._goto_seq
            if self.hands_off.is_set():
                self.stats["goto_hands_off"] += 1
                return cmd.seq
            if self._pending_goto is not None:
                self.stats["goto_superseded"] += 1
            self._pending_goto = cmd
        self._queue.put(None)  # wake the link thread now
        return cmd.seq

    def accepted(self, seq: int) -> bool:
        """Whether the vehicle has accepted target ``seq`` or a later one: it is on its way."""
        return self._goto_accepted >= seq

    def answered(self, seq: int) -> bool:
        """Whether target ``seq`` (or a later one) is settled on the link: accepted, refused, or
        unanswered after every retry (or dropped because the vehicle is no longer ours)."""
        return self._goto_answered >= seq or self._goto_accepted >= seq

    def mode_changes(self) -> list[tuple[float, str, int, int]]:
        """The changes of mode heard since the last call: (monotonic time, name, base_mode,
        custom_mode), oldest first."""
        out = []
        while self._mode_log:
            out.append(self._mode_log.popleft())
        return out

    def restore_mode(self, custom_mode: int) -> None:
        """Put the vehicle back into a mode it reported (its HEARTBEAT's numbers), without waiting:
        DO_SET_MODE in the vehicle's dialect (PX4 takes main and sub mode apart, ArduPilot the
        mode number); of the HEARTBEAT's base mode only "custom mode" goes out, its armed and
        other flags are not the service's to set."""
        if self.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
            main, sub = float(custom_mode), 0.0
        else:
            main, sub = float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
        base = float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        self.command("restore_mode", mav.MAV_CMD_DO_SET_MODE, base, main, sub, wait=False)

    def let_go(self) -> None:
        """Stop steering the vehicle (someone else flies it): drop the pending target, stop retrying."""
        self.hands_off.set()
        with self._goto_lock:
            self._pending_goto = None

    # -- the link thread
    def _send(self, cmd: _Cmd) -> None:
        c = self._conn
        try:  # drop late ACKs of earlier commands first, so none is taken for this one's
            while c.recv_msg() is not None:
                pass
        except Exception:
            self.stats["bad_frames"] += 1
        if cmd.as_int:
            p = cmd.params
            c.mav.command_int_send(
                self.target, 1, cmd.frame, cmd.command, 0, 0, p[0], p[1], p[2], p[3],
                round(p[4] * 1e7), round(p[5] * 1e7), p[6],
            )  # fmt: skip
        else:
            c.mav.command_long_send(self.target, cmd.compid, cmd.command, 0, *cmd.params)

    def _await_ack(self, cmd: _Cmd) -> int | None:
        deadline = time.monotonic() + self.ack_timeout_s
        while not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                msg = self._conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=min(left, 0.05))
            except Exception:  # garbage on the link: counted, never fatal
                self.stats["bad_frames"] += 1
                continue
            if msg is None or msg.get_srcSystem() != self.target or msg.command != cmd.command:
                continue
            if msg.result == mav.MAV_RESULT_IN_PROGRESS:
                deadline = time.monotonic() + self.ack_timeout_s
                continue
            return int(msg.result)
        return None

    def _upload_waypoint(self, lat: float, lon: float, alt_amsl: float) -> int | None:
        """A one-waypoint mission by the MAVLink mission protocol (behind a home placeholder in
        slot 0 where the autopilot keeps its home there); returns the MAV_MISSION_RESULT."""
        c = self._conn
        items = []
        if self.dialect.home_in_mission:
            items.append(c.mav.mission_item_int_encode(
                self.target, 1, 0, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
                0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), alt_amsl, mav.MAV_MISSION_TYPE_MISSION,
            ))  # fmt: skip
        items.append(c.mav.mission_item_int_encode(
            self.target, 1, len(items), mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_NAV_WAYPOINT, 1, 1,
            0, 0, 0, float("nan"), round(lat * 1e7), round(lon * 1e7), alt_amsl, mav.MAV_MISSION_TYPE_MISSION,
        ))  # fmt: skip
        return self._upload(items, mav.MAV_MISSION_TYPE_MISSION)

    def _upload(self, items: list, mission_type: int) -> int | None:
        """The mission protocol's upload of ``items`` (encoded MISSION_ITEM_INTs) as a plan of
        ``mission_type``: count, the items as the vehicle asks for them, its ACK (retried as the
        link's commands are); returns the MAV_MISSION_RESULT, None if it never answered."""
        c = self._conn
        for attempt in range(self.retries + 1):
            if self._stop.is_set():
                return None
            if attempt:
                self.stats["retries"] += 1
            c.mav.mission_count_send(self.target, 1, len(items), mission_type)
            deadline = time.monotonic() + self.ack_timeout_s
            while time.monotonic() < deadline and not self._stop.is_set():
                try:
                    msg = c.recv_match(blocking=True, timeout=0.05)
                except Exception:
                    self.stats["bad_frames"] += 1
                    continue
                if msg is None or msg.get_srcSystem() != self.target:
                    continue
                if msg.get_type() not in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
                    continue
                if getattr(msg, "mission_type", mission_type) != mission_type:
                    continue  # an answer about another plan
                if msg.get_type() == "MISSION_ACK":
                    return int(msg.type)
                if 0 <= msg.seq < len(items):
                    c.mav.send(items[msg.seq])
                    deadline = time.monotonic() + self.ack_timeout_s
        return None

    def send_fence(self, polygon: list[tuple[float, float]]) -> _Cmd:
        """Queue the geofence as one inclusion polygon (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
        its vertices (lat, lon) in order) for the mission protocol with MAV_MISSION_TYPE_FENCE;
        the returned command's ``done`` is set with its ``result`` (None: never answered)."""
        cmd = _Cmd("fence", 0, (0.0,) * 7, done=threading.Event(), fence=list(polygon))
        self._queue.put(cmd)
        return cmd

    def upload_fence(self, polygon: list[tuple[float, float]], timeout: float = 15.0) -> int | None:
        """``send_fence``, waited for: the MAV_MISSION_RESULT, None if never answered."""
        cmd = self.send_fence(polygon)
        cmd.done.wait(timeout)
        return cmd.result

    def _fence_items(self, polygon: list[tuple[float, float]]) -> list:
        n = len(polygon)
        return [self._conn.mav.mission_item_int_encode(
            self.target, 1, k, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1,
            float(n), 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0.0, mav.MAV_MISSION_TYPE_FENCE,
        ) for k, (lat, lon) in enumerate(polygon)]  # fmt: skip

    def _goto_by_mission(self, cmd: _Cmd) -> int | None:
        p = cmd.params
        result = self._upload_waypoint(p[4], p[5], p[6])
        if result != mav.MAV_MISSION_ACCEPTED:
            return None if result is None else mav.MAV_RESULT_FAILED
        start = _Cmd("mission_start", mav.MAV_CMD_MISSION_START, (0.0,) * 7)
        if self.stats["mission_start_no_ack"] and not self.stats["mission_start_ok"]:
            self._send(start)  # it never answers: send once, do not spend the retries every slot
            return mav.MAV_RESULT_ACCEPTED
        # PX4 refuses MISSION_START until its feasibility check of the new upload has run, some
        # tens of ms after the ACK ("No valid mission"): ask again for a while before giving up.
        end = time.monotonic() + MISSION_CHECK_WAIT_S
        self._execute(start)
        while start.result in _NOT_YET and time.monotonic() < end and not self.hands_off.is_set():
            time.sleep(0.1)
            self._execute(start)
        return mav.MAV_RESULT_ACCEPTED if start.result is None else start.result

    def _execute(self, cmd: _Cmd) -> None:
        if cmd.param_id is not None:
            self._finish(cmd, self._param_set(cmd))
            return
        if cmd.fence is not None:
            self._finish(cmd, self._upload(self._fence_items(cmd.fence), mav.MAV_MISSION_TYPE_FENCE))
            return
        if cmd.name == "goto" and self.hands_off.is_set():
            self._cancel(cmd)
            return
        if cmd.name == "goto" and self.steering == "mission":
            self.last_goto_sent = time.monotonic()
            if cmd.stamp is not None:
                self.latencies.append(time.monotonic() - cmd.stamp)
            self._finish(cmd, self._goto_by_mission(cmd))
            return
        result = None
        for attempt in range(self.retries + 1):
            if cmd.name == "goto" and self.hands_off.is_set():
                self._cancel(cmd)
                return
            if attempt:
                self.stats["retries"] += 1
            self._send(cmd)
            if cmd.name == "goto":
                self.last_goto_sent = time.monotonic()
            if attempt == 0 and cmd.stamp is not None:
                self.latencies.append(time.monotonic() - cmd.stamp)
            result = self._await_ack(cmd)
            if result is not None:
                break
        # UNSUPPORTED, or silence from a vehicle that acknowledges other commands but never a
        # DO_REPOSITION (MAVSDK's server plugins do not answer it): steer by missions instead.
        answers_others = any(k.endswith(("_ok", "_refused")) and not k.startswith("goto") for k in self.stats)
        never_repositioned = not (self.stats["goto_ok"] or self.stats["goto_refused"])
        if cmd.name == "goto" and (
            result == mav.MAV_RESULT_UNSUPPORTED or (result is None and answers_others and never_repositioned)
        ):
            log.info("vehicle %d does not take DO_REPOSITION: steering by mission upload", self.target)
            self.steering = "mission"
            result = self._goto_by_mission(cmd)
        self._finish(cmd, result)

    def _cancel(self, cmd: _Cmd) -> None:
        """A target dropped because the vehicle is no longer ours to steer (counted, not an error)."""
        self.stats[f"{cmd.name}_cancelled"] += 1
        if cmd.name == "goto":
            self._goto_answered = max(self._goto_answered, cmd.seq)
        if cmd.done is not None:
            cmd.done.set()

    def _finish(self, cmd: _Cmd, result: int | None) -> None:
        cmd.result = result
        if (cmd.name == "capture" and cmd.way == self.capture_way < len(CAPTURE_WAYS) - 1
                and result in (None, mav.MAV_RESULT_UNSUPPORTED)):  # fmt: skip
            self.capture_way += 1
            log.info("vehicle %d takes no %s: photos by %s", self.target, CAPTURE_WAYS[cmd.way][0],
                     CAPTURE_WAYS[self.capture_way][0])  # fmt: skip
        if result is None:
            self.stats[f"{cmd.name}_no_ack"] += 1
            if cmd.name == "goto":
                self.unanswered.add(cmd.seq)
            if self.stats[f"{cmd.name}_no_ack"] == 1:  # once per kind; the counter keeps the rest
                log.warning("vehicle %d: %s never acknowledged", self.target, cmd.name)
        elif result == mav.MAV_RESULT_ACCEPTED:
            self.stats[f"{cmd.name}_ok"] += 1
            if cmd.name == "goto":
                self._goto_accepted = max(self._goto_accepted, cmd.seq)
        else:
            self.stats[f"{cmd.name}_refused"] += 1
        if cmd.name == "goto":
            self._goto_answered = max(self._goto_answered, cmd.seq)
        if cmd.done is not None:
            cmd.done.set()

    def _may_go(self, cmd: _Cmd, now: float) -> bool:
        """Whether a held target may go now; past its wait, it goes over what is still there."""
        if cmd.after is None:
            return True
        try:
            clear = bool(cmd.after())
        except Exception:  # a predicate's failure must not stop the link: go over, to be safe
            log.exception("vehicle %d: the wait of a target failed", self.target)
            clear = False
        if cmd.held_since is None:
            cmd.held_since = now
            if not clear:
                self.stats["goto_waited"] += 1
        if clear:
            cmd.after = None
            return True
        if now - cmd.held_since < cmd.after_s:
            return False
        self.stats["goto_over"] += 1
        self.went_over.add(cmd.seq)
        p = cmd.params
        cmd.params = (*p[:6], p[6] + cmd.over_m)
        cmd.after = None  # the service flies this leg without its photo (``went_over``)
        return True

    def _ask_positions(self, now: float) -> None:
        """ArduPilot streams nothing on a port until asked (as MAVProxy asks): its positions at
        4 Hz on this link, for the flight log (the tracks of the flight plot), every 5 s until
        they come. The service's state comes from the telemetry bridge, not from this."""
        if (self.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and now - self._position_seen > 3.0
                and now - self._positions_asked > 5.0):  # fmt: skip
            self._positions_asked = now
            interval = (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 250_000, 0, 0, 0, 0, 0)
            self._conn.mav.command_long_send(self.target, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, *interval)

    def _run(self) -> None:
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hb >= 1.0:  # a GCS heartbeat: PX4 and our vehicles learn the link
                self._conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_hb = now
                self._ask_positions(now)
            with self._goto_lock:
                cmd, self._pending_goto = self._pending_goto, None
                held = cmd is not None and not self._may_go(cmd, now)
                if held:
                    self._pending_goto, cmd = cmd, None  # still waiting (a newer target replaces it)
            if cmd is None:
                try:
                    cmd = self._queue.get(timeout=0.005 if held else 0.05)
                except queue.Empty:
                    try:  # drain what the vehicle streams at us
                        while self._conn.recv_msg() is not None:
                            pass
                    except Exception:
                        self.stats["bad_frames"] += 1
                    continue
                if cmd is None:
                    continue  # the wake-up of goto(): take the pending target at the top
            self._execute(cmd)


_NET_SCHEMES = ("udpout", "udpin", "udp", "udpbcast", "tcp", "tcpin")


def connection_error(url: str) -> str | None:
    """Why a pymavlink connection string cannot work, or None. Checked before anything starts:
    pymavlink itself takes an unknown string for a serial device (and needs pyserial to fail),
    and a port above 65535 only fails inside its thread."""
    scheme, _, rest = url.partition(":")
    if scheme in _NET_SCHEMES:
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"expected {scheme}:HOST:PORT with a port in 1..65535"
        return None
    if url.startswith("/dev/") or url.upper().startswith("COM"):
        return None  # a serial device
    kinds = ", ".join(s + ":HOST:PORT" for s in _NET_SCHEMES[:3])
    return f"not a MAVLink connection ({kinds}, or a /dev/ serial device)"
