"""The zenoh side of the system: session configuration, key expressions, wire messages.

This module is the contract between the simulator, the telemetry bridge and the planner
service (the planner imports it, and nothing else of ``sim_bridge`` but the world model).

* **Sessions** run embedded by default: peer mode, multicast scouting off, listening on or
  connecting to loopback endpoints; a router endpoint is a configuration option
  (:func:`open_session`). Always use them as context managers: an unclosed session keeps
  the interpreter from exiting.
* **Key expressions** (one mission per prefix, ``hdw/<mission>`` by default)::

      <prefix>/uav/<sysid>/telemetry     Telemetry        (bridge -> planner)
      <prefix>/uav/<sysid>/capture       Capture          (bridge -> planner)
      <prefix>/gu/<id>/report            GuReport         (GU/channel simulator -> planner)
      <prefix>/plan/<sysid>              Plan             (planner -> anyone)
      <prefix>/plan/slot                 Status + phase   (planner -> simulator: the slot handshake)
      <prefix>/status                    Status           (planner / simulator -> anyone)
      <prefix>/alive/uav/<sysid>         liveliness token of a vehicle (bridge)
      <prefix>/alive/gu/<id>             liveliness token of a ground user
      <prefix>/alive/planner/<zid>       liveliness token of the planner service (one per mission)
* **Payloads** are UTF-8 JSON objects with a ``"v"`` version field, validated by pydantic
  on receipt (:func:`decode`): unknown fields, wrong types, out-of-range values and other
  versions are refused and counted, never passed on.
"""

from __future__ import annotations

import functools
import json
import re
import threading
from collections import Counter
from collections.abc import Sequence
from typing import Annotated, Literal, TypeVar

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

VERSION = 1
DEFAULT_PREFIX = "hdw"
MAX_PAYLOAD = 16_384  # bytes; every message here is a few hundred

Lat = Annotated[float, Field(ge=-90, le=90, allow_inf_nan=False)]
Lon = Annotated[float, Field(ge=-180, le=180, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
SysId = Annotated[int, Field(ge=1, le=255)]
#: Counters on the wire stay well inside SQLite's and numpy's 64-bit integers.
Count = Annotated[int, Field(ge=0, le=2**31 - 1)]


# ------------------------------------------------------------------------ sessions
def session_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer", config_file: str | None = None
) -> zenoh.Config:
    """A zenoh configuration: a file if given, else embedded peer mode on the given endpoints."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if config_file is None:
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


class ZenohError(RuntimeError):
    """A session that cannot open (endpoint in use, bad endpoint, bad config file), in one line."""


def _one_line(exc: Exception) -> str:
    """zenoh's error text without its Rust source locations."""
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc)).strip()
    busy = re.search(r"bound to (\S+?):? \[.*Address already in use", text)
    if busy:
        return f"zenoh endpoint {busy.group(1)} is already in use (another simulator or planner?)"
    return f"cannot open a zenoh session: {text.splitlines()[0] if text else exc.__class__.__name__}"


def open_session(
    listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer", config_file: str | None = None
) -> zenoh.Session:
    """An open session; use it as a context manager. Raises :class:`ZenohError` when it cannot open."""
    try:
        return zenoh.open(session_config(listen, connect, mode, config_file))
    except zenoh.ZError as exc:
        raise ZenohError(_one_line(exc)) from None


class Keys:
    """Key expressions of one mission."""

    def __init__(self, mission: str, prefix: str = DEFAULT_PREFIX) -> None:
        self.root = f"{prefix}/{mission}"

    def telemetry(self, sysid: int | str = "*") -> str:
        return f"{self.root}/uav/{sysid}/telemetry"

    def capture(self, sysid: int | str = "*") -> str:
        return f"{self.root}/uav/{sysid}/capture"

    def gu_report(self, gu: int | str = "*") -> str:
        return f"{self.root}/gu/{gu}/report"

    def plan(self, sysid: int | str = "*") -> str:
        return f"{self.root}/plan/{sysid}"

    @property
    def status(self) -> str:
        return f"{self.root}/status"

    @property
    def handshake(self) -> str:
        """The planner's word on each slot (a Status with a ``phase``): under ``plan/``, which only
        the planner may write, and apart from the status stream, so that no rate limit on that
        stream drops one (every word counts: a lockstep simulator waits for it)."""
        return f"{self.root}/plan/slot"

    def alive_uav(self, sysid: int | str = "*") -> str:
        return f"{self.root}/alive/uav/{sysid}"

    def alive_gu(self, gu: int | str = "*") -> str:
        return f"{self.root}/alive/gu/{gu}"

    def alive_planner(self, zid: str = "*") -> str:
        """The planner service's token (one service per mission), named by its zenoh session id."""
        return f"{self.root}/alive/planner/{zid}"

    def input_kind(self, key: str) -> str | None:
        """Which of the planner's inputs a key carries ("telemetry", "capture", "gu", "status"),
        read off the formats above, or None for any other key (a plan, another mission's)."""
        if key == self.status:
            return "status"
        for kind, head, tail in self._input_patterns:
            if key.startswith(head) and key.endswith(tail) and "/" not in key[len(head) : len(key) - len(tail)]:
                return kind
        return None

    @functools.cached_property
    def _input_patterns(self) -> tuple[tuple[str, str, str], ...]:
        """(kind, text before the id, text after it) of each per-id input key, built once: the
        intake asks for every message it receives."""
        keys = (("telemetry", self.telemetry()), ("capture", self.capture()), ("gu", self.gu_report()))
        return tuple((kind, *pattern.split("*")) for kind, pattern in keys)

    def identity(self, key: str) -> tuple[str, int | None] | None:
        """(kind, id) of an input key, the id in its one canonical spelling ("7", never "007",
        "0_7" or " 7", which ``int`` would all read as 7): each id has one key, so that nothing
        kept per key can be multiplied by respelling it. None for any other key."""
        kind = self.input_kind(key)
        if kind is None:
            return None
        if kind == "status":
            return kind, None
        ident = self.canonical_id(key.split("/")[-2])
        return None if ident is None else (kind, ident)

    @staticmethod
    def canonical_id(text: str) -> int | None:
        """The integer a key segment names, only if written as ``str(n)`` would write it."""
        if not (text.isascii() and text.isdigit()) or len(text) > 10 or (text[0] == "0" and text != "0"):
            return None
        return int(text)

    @staticmethod
    def last_id(key: str, index: int) -> int | None:
        """The numeric id at position ``index`` from the end of a key, or None."""
        try:
            return int(str(key).split("/")[index])
        except (ValueError, IndexError):
            return None


# ------------------------------------------------------------------------ messages
class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    v: Literal[1] = VERSION


class Telemetry(_Msg):
    """One vehicle's state, republished by the bridge from its MAVLink stream."""

    kind: Literal["telemetry"] = "telemetry"
    sysid: SysId
    time_s: Annotated[float, Field(ge=0, allow_inf_nan=False)]  # bridge wall clock (time.time())
    lat: Lat
    lon: Lon
    alt_m: Finite  # AMSL
    rel_alt_m: Finite
    vx: Finite  # north, m/s
    vy: Finite  # east, m/s
    vz: Finite  # down, m/s
    heading_deg: Annotated[float, Field(ge=0, le=360)]
    battery_pct: Annotated[float, Field(ge=-1, le=100)]  # -1: unknown
    mode: str
    armed: bool
    landed: Literal["unknown", "on_ground", "in_air", "takeoff", "landing"]
    mission_seq: Annotated[int, Field(ge=-1, le=2**31 - 1)] = -1
    mission_reached: Annotated[int, Field(ge=-1, le=2**31 - 1)] = -1
    captures: Count = 0
    #: The GPS's horizontal accuracy (GPS_RAW_INT h_acc), where the vehicle reports one: how far
    #: the position above may be off. None: not reported (a simulated vehicle knows where it is).
    h_acc_m: Annotated[float, Field(ge=0, le=10_000, allow_inf_nan=False)] | None = None


class Capture(_Msg):
    """A CAMERA_IMAGE_CAPTURED of one vehicle."""

    kind: Literal["capture"] = "capture"
    sysid: SysId
    image_index: Count
    lat: Lat
    lon: Lon
    alt_m: Finite
    time_s: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    #: Height above home when the photo was taken (CAMERA_IMAGE_CAPTURED relative_alt); None:
    #: not reported, the planner derives it from alt_m and the vehicle's home altitude.
    rel_alt_m: Finite | None = None


class GuReport(_Msg):
    """A ground user's report, once per slot: where it is, what it still has to send."""

    kind: Literal["gu"] = "gu"
    gu: Count
    slot: Count
    x_m: Annotated[float, Field(ge=0, allow_inf_nan=False)]  # east of the mission origin
    y_m: Annotated[float, Field(ge=0, allow_inf_nan=False)]  # north of the mission origin
    lat: Lat
    lon: Lon
    data_bits: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    serving_sysid: Annotated[int, Field(ge=0, le=255)]  # 0: not served in this slot
    gain: Annotated[float, Field(ge=0, allow_inf_nan=False)]  # |h|^2 to the serving UAV


class Plan(_Msg):
    """The planner's decision for one vehicle and slot."""

    kind: Literal["plan"] = "plan"
    sysid: SysId
    slot: Count
    action: Annotated[int, Field(ge=-1, le=3)]  # -1: hold
    row: Count
    col: Count
    lat: Lat
    lon: Lon
    alt_m: Finite
    w_cov: Annotated[float, Field(ge=0, le=1)]
    w_comm: Annotated[float, Field(ge=0, le=1)]


class Status(_Msg):
    """Mission progress, from whoever keeps the truth (simulator) or the estimate (planner).

    ``phase`` is the slot handshake (docs/AUTOPILOTS.md, "The slot"): the simulator's status
    closes slot ``slot`` (phase ""); the planner's "commanded" says its targets for the next slot
    (decided after slot ``slot``) are acknowledged by the vehicles, "photographed" that the
    vehicles it moved have arrived and taken their photos (or that it stopped waiting), so the
    slot may close; "ended" that it commands no more slots (the fleet comes home). A lockstep
    simulator lets simulated time run only between "commanded" and "photographed"."""

    kind: Literal["status"] = "status"
    source: str
    phase: Literal["", "commanded", "photographed", "ended"] = ""
    slot: Count
    coverage: Annotated[float, Field(ge=0, le=1)]
    communication: Annotated[float, Field(ge=0, le=1)]
    completion_slot: Annotated[int, Field(ge=-1, le=2**31 - 1)]
    uavs: Count
    users: Count


M = TypeVar("M", bound=_Msg)


def encode(msg: _Msg) -> bytes:
    return msg.model_dump_json().encode()


class Decoder:
    """Validates payloads and counts what it refuses, by kind of fault.

    Thread-safe (zenoh calls back from its own threads). ``errors`` counts faults; the first
    of each kind is kept in ``first`` so a service can log it once.
    """

    def __init__(self) -> None:
        self.errors: Counter[str] = Counter()
        self.first: dict[str, str] = {}
        self._lock = threading.Lock()

    def fault(self, kind: str, detail: str) -> None:
        """Count one refused input (and keep the first of its kind, for the log)."""
        with self._lock:
            self.errors[kind] += 1
            self.first.setdefault(kind, detail)

    def decode(self, payload: bytes, model: type[M]) -> M | None:
        if len(payload) > MAX_PAYLOAD:
            self.fault("too_large", f"{model.__name__}: {len(payload)} bytes")
            return None
        try:
            data = json.loads(payload)
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, huge ints, deep nesting
            self.fault("not_json", f"{model.__name__}: {exc.__class__.__name__}")
            return None
        if not isinstance(data, dict) or data.get("v") != VERSION:
            got = data.get("v") if isinstance(data, dict) else type(data).__name__
            self.fault("bad_version", f"{model.__name__}: version {got!r}")
            return None
        try:
            return model.model_validate(data)
        except ValidationError as exc:  # (nesting is bounded: MAX_PAYLOAD keeps it below the recursion limit)
            e = exc.errors()[0]
            self.fault("invalid", f"{model.__name__}: {'.'.join(map(str, e['loc']))}: {e['msg']}")
            return None

    @property
    def total(self) -> int:
        return sum(self.errors.values())
