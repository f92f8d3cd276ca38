"""The intake stage: zenoh subscriptions that validate and queue, nothing more.

Zenoh calls back on its own threads, and a callback must neither block nor publish. So each
callback only puts the raw payload on a queue; the service's loop drains the queue, decodes
(:class:`~sim_bridge.bus.contract.Decoder` refuses and counts bad payloads) and applies the messages to
the mission state in its own thread. Keeping the callbacks this small also keeps them from
competing for the interpreter while the loop computes a decision.

Everything is bounded by the mission, never by what peers send, because anyone on the zenoh
network can publish on these keys. A key is read once into its identity, (kind, id) with the id
in its one canonical spelling and inside the mission (the fleet's system ids, the user count):
``uav/001/...`` or ``uav/0_1/...`` is not vehicle 1 but refused, like an id outside the mission,
and counted under one counter (``unknown_key``), never kept per spelling. Each identity has one
queue of at most ``per_key`` payloads (the oldest is dropped when a new one does not fit) and
one token bucket of ``rate_per_key`` messages/s, far above any honest publisher's rate (it
bounds the decoding work, not who gets through: zenoh gives no publisher identity without
authentication, so a flood on one identity above the limit also drops its honest messages, see
docs/RELIABILITY.md); a payload over ``MAX_PAYLOAD`` is refused at the door, and all queued
payloads together never exceed ``max_bytes``. A payload whose own id is not its key's is
refused when drained. Every drop is counted in ``dropped`` or the decoder's ``errors``.

Order matters: the simulator publishes a slot's user reports and then its status, and the loop
decides as soon as the status is in, so the reports must be queued first. zenoh keeps one
publisher's messages in order on a link, but zenoh-python runs each subscriber's Python callback
on a thread of its own, so with one subscriber per kind a status could be queued before its
slot's reports (8 of 150 slots in ``test_a_slots_user_reports_are_queued_before_its_status``)
and the decision used last slot's data for those users. Hence one
subscriber for the whole mission (``<root>/**``), whose callback sorts by key: one thread, the
link's order. Payloads are decoded in arrival order per key; the keys are drained telemetry,
captures, users, then status, so a slot's status is applied after that slot's user reports.
Keys under the root that are not inputs (the plans, anything else) are counted in ``ignored``.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Iterable
from typing import Any

import zenoh

from sim_bridge.bus.contract import MAX_PAYLOAD, Capture, Decoder, GuReport, Keys, Status, Telemetry

#: Drained in this order, so that a slot's status comes after the user reports it closes.
KINDS = ("telemetry", "capture", "gu", "status")
MODELS = {"telemetry": Telemetry, "capture": Capture, "gu": GuReport, "status": Status}
#: Without a fleet given, the ids a vehicle key may name (MAVLink system ids) ...
SYSIDS = range(1, 256)
#: ... and without a user count, how many users' keys are kept apart.
MAX_USERS = 4096
#: All payloads queued at once, whatever their sizes: the intake's memory is bounded by this,
#: not by what peers send (a full drain of an honest 6-UAV, 400-user slot is about 150 kB).
MAX_QUEUED_BYTES = 16 * 2**20

Identity = tuple[str, int | None]  # (kind, id): the one queue and rate bucket of a mission input


class Intake:
    """Subscribes to one mission's telemetry, captures, GU reports, status and liveliness."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        sysids: Iterable[int] | None = None,
        users: int | None = None,
        per_key: int = 256,
        rate_per_key: float = 10_000.0,
        max_bytes: int = MAX_QUEUED_BYTES,
    ) -> None:
        self.session = session
        self.keys = keys
        self.decoder = Decoder()
        self.sysids = frozenset(SYSIDS if sysids is None else sysids)
        self.users = MAX_USERS if users is None else users
        self.per_key = per_key
        self.rate_per_key = rate_per_key
        self.max_bytes = max_bytes
        self._queues: dict[Identity, deque[bytes]] = {}
        self._bytes = 0  # payload bytes queued now (``max_bytes`` at most)
        self._events: deque[tuple[str, int]] = deque(maxlen=4 * per_key)  # liveliness changes
        self._buckets: dict[Identity, list[float]] = {}  # identity -> [tokens, monotonic time of the last refill]
        self._lock = threading.Lock()
        self.received: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.max_depth = 0  # the most payloads ever queued for one identity
        self._subs: list = []
        self.ignored = 0  # messages on keys under the root that are not inputs (plans, ...)
        self.last_status_arrival = 0.0
        self.wake = threading.Event()

    def _member(self, kind: str, ident: int | None) -> bool:
        """Does this id belong to the mission? (Cheap: before anything is queued.)"""
        if kind in ("telemetry", "capture", "uav"):
            return ident in self.sysids
        if kind == "gu":
            return ident is not None and 0 <= ident < self.users
        return True

    def _admit(self, who: Identity) -> bool:
        """Token bucket per identity: a flood beyond ``rate_per_key`` is dropped at the door."""
        now = time.monotonic()
        b = self._buckets.get(who)
        if b is None:
            b = self._buckets[who] = [self.rate_per_key, now]
        b[0] = min(self.rate_per_key, b[0] + (now - b[1]) * self.rate_per_key)
        b[1] = now
        if b[0] < 1.0:
            return False
        b[0] -= 1.0
        return True

    def _queue(self, who: Identity, payload: bytes) -> None:
        """Queue one payload (under the lock): the identity's oldest goes when its queue is full;
        one that would take the intake past ``max_bytes`` is dropped."""
        q = self._queues.get(who)
        if q is None:
            q = self._queues[who] = deque()
        if len(q) == self.per_key:
            self._bytes -= len(q.popleft())
            self.dropped["queue_full"] += 1
        if self._bytes + len(payload) > self.max_bytes:
            self.dropped["bytes_cap"] += 1
            return
        q.append(payload)
        self._bytes += len(payload)
        self.max_depth = max(self.max_depth, len(q))

    def offer(self, key: str, payload: bytes | zenoh.ZBytes) -> None:
        """One message as it arrives (the subscriber's callback, or a test): admitted and queued,
        or refused and counted. Never blocks beyond the lock, never publishes."""
        kind = self.keys.input_kind(key)
        if kind is None:
            self.ignored += 1
            return
        self.received[kind] += 1
        who = self.keys.identity(key)
        with self._lock:
            if who is None or not self._member(*who):  # a respelt id or one outside the mission
                self.dropped["unknown_key"] += 1
                return
            if not self._admit(who):
                self.dropped["rate_limited"] += 1
                return
            data = payload if isinstance(payload, bytes) else payload.to_bytes()
            if len(data) > MAX_PAYLOAD:  # the decoder would refuse it: never hold it
                self.decoder.fault("too_large", f"{key[-80:]}: {len(data)} bytes")
                return
            self._queue(who, data)
        if kind == "status":
            self.last_status_arrival = time.monotonic()  # for end-to-end latency
            self.wake.set()  # a slot may have closed: wake the loop now

    def start(self) -> Intake:
        s, k = self.session, self.keys

        def cb(sample: zenoh.Sample) -> None:
            self.offer(str(sample.key_expr), sample.payload)

        self._subs.append(s.declare_subscriber(f"{k.root}/**", cb))  # one subscriber: one thread, in order

        def alive(kind: str):
            def cb(sample: zenoh.Sample) -> None:
                ident = Keys.canonical_id(str(sample.key_expr).rsplit("/", 1)[-1])
                if ident is None or not self._member(kind, ident):
                    self.decoder.fault("bad_liveliness_key", str(sample.key_expr)[-80:])
                    return
                up = sample.kind == zenoh.SampleKind.PUT
                with self._lock:
                    if len(self._events) == self._events.maxlen:
                        self.dropped["queue_full"] += 1
                    self._events.append((f"{kind}_{'up' if up else 'down'}", ident))

            return cb

        live = s.liveliness()
        self._subs.append(live.declare_subscriber(k.alive_uav(), alive("uav"), history=True))
        self._subs.append(live.declare_subscriber(k.alive_gu(), alive("gu"), history=True))
        return self

    def stop(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()

    @property
    def depth(self) -> int:
        """Payloads and events queued now."""
        with self._lock:
            return len(self._events) + sum(len(q) for q in self._queues.values())

    @property
    def queued_bytes(self) -> int:
        with self._lock:
            return self._bytes

    def drain(self) -> list[tuple[str, Any]]:
        """Queued inputs, decoded: (kind, message) for payloads, (kind, id) for liveliness. A
        payload whose own id is not its key's (telemetry of vehicle 2 on vehicle 1's key) is
        refused and counted as ``key_mismatch``: a key's id and its payload's must agree."""
        with self._lock:
            raw = [(who, list(q)) for who, q in self._queues.items() if q]
            for q in self._queues.values():
                q.clear()
            self._bytes = 0
            events = list(self._events)
            self._events.clear()
        raw.sort(key=lambda item: _ORDER[item[0][0]])
        out: list[tuple[str, Any]] = []
        for (kind, ident), payloads in raw:
            model = MODELS[kind]
            for payload in payloads:
                msg = self.decoder.decode(payload, model)
                if msg is None:
                    continue
                if ident is not None and _payload_id(msg) != ident:
                    self.decoder.fault("key_mismatch", f"{kind} of id {_payload_id(msg)} on the key of {ident}")
                    continue
                out.append((kind, msg))
        out.extend(events)
        return out


_ORDER = {kind: n for n, kind in enumerate(KINDS)}


def _payload_id(msg: Telemetry | Capture | GuReport | Status) -> int | None:
    return msg.gu if isinstance(msg, GuReport) else getattr(msg, "sysid", None)
