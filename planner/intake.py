"""The intake stage: zenoh subscriptions that validate and queue, nothing more.

Zenoh calls back on its own threads, and a callback must neither block nor publish. So each
callback only puts the raw payload on a queue; the service's loop drains the queue, decodes
(:class:`~sim_bridge.bus.Decoder` refuses and counts bad payloads) and applies the messages to
the mission state in its own thread. Keeping the callbacks this small also keeps them from
competing for the interpreter while the loop computes a decision.

Everything is bounded, because anyone on the zenoh network can publish on these keys: each key
has its own queue of at most ``per_key`` payloads (the oldest is dropped when a new one does not
fit), admission is rate-limited per key (a token bucket of ``rate_per_key`` messages/s, far above
any honest publisher's rate; it bounds the decoding work, not who gets through: zenoh gives no
publisher identity without authentication, so a flood on one key above the limit also drops
that key's honest messages, see docs/RELIABILITY.md), and with the fleet's system ids and the user count given, a key
naming an id outside the mission is refused before it is queued. Every drop is counted in
``dropped``.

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

from sim_bridge.bus import Capture, Decoder, GuReport, Keys, Status, Telemetry

#: Drained in this order, so that a slot's status comes after the user reports it closes.
KINDS = ("telemetry", "capture", "gu", "status")
MODELS = {"telemetry": Telemetry, "capture": Capture, "gu": GuReport, "status": Status}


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
    ) -> None:
        self.session = session
        self.keys = keys
        self.decoder = Decoder()
        self.sysids = None if sysids is None else frozenset(sysids)
        self.users = users
        self.per_key = per_key
        self.rate_per_key = rate_per_key
        self._queues: dict[str, dict[str, deque[bytes]]] = {k: {} for k in KINDS}
        self._events: deque[tuple[str, int]] = deque(maxlen=4 * per_key)  # liveliness changes
        self._buckets: dict[str, list[float]] = {}  # key -> [tokens, monotonic time of the last refill]
        self._lock = threading.Lock()
        self.received: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.max_depth = 0  # the most payloads ever queued on one key
        self._subs: list = []
        self.ignored = 0  # messages on keys under the root that are not inputs (plans, ...)
        self.last_status_arrival = 0.0
        self.wake = threading.Event()

    def _known(self, kind: str, key: str) -> bool:
        """Does the id in this key belong to the mission? (Cheap: before anything is queued.)"""
        if kind in ("telemetry", "capture") and self.sysids is not None:
            return Keys.last_id(key, -2) in self.sysids
        if kind == "gu" and self.users is not None:
            n = Keys.last_id(key, -2)
            return n is not None and 0 <= n < self.users
        return True

    def _admit(self, key: str) -> bool:
        """Token bucket per key: a flood beyond ``rate_per_key`` is dropped at the door."""
        now = time.monotonic()
        b = self._buckets.get(key)
        if b is None:
            b = self._buckets[key] = [self.rate_per_key, now]
        b[0] = min(self.rate_per_key, b[0] + (now - b[1]) * self.rate_per_key)
        b[1] = now
        if b[0] < 1.0:
            return False
        b[0] -= 1.0
        return True

    def start(self) -> Intake:
        s, k = self.session, self.keys

        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            kind = k.input_kind(key)
            if kind is None:
                self.ignored += 1
                return
            self.received[kind] += 1
            with self._lock:
                if not self._known(kind, key):
                    self.dropped["unknown_key"] += 1
                    return
                if not self._admit(key):
                    self.dropped["rate_limited"] += 1
                    return
                queues = self._queues[kind]
                q = queues.get(key)
                if q is None:
                    q = queues[key] = deque(maxlen=self.per_key)
                if len(q) == self.per_key:
                    self.dropped["queue_full"] += 1
                q.append(sample.payload.to_bytes())
                self.max_depth = max(self.max_depth, len(q))
            if kind == "status":
                self.last_status_arrival = time.monotonic()  # for end-to-end latency
                self.wake.set()  # a slot may have closed: wake the loop now

        self._subs.append(s.declare_subscriber(f"{k.root}/**", cb))  # one subscriber: one thread, in order

        def alive(kind: str, index: int):
            def cb(sample: zenoh.Sample) -> None:
                ident = Keys.last_id(str(sample.key_expr), index)
                if ident is None:
                    self.decoder.errors["bad_liveliness_key"] += 1
                    return
                up = sample.kind == zenoh.SampleKind.PUT
                with self._lock:
                    if len(self._events) == self._events.maxlen:
                        self.dropped["queue_full"] += 1
                    self._events.append((f"{kind}_{'up' if up else 'down'}", ident))

            return cb

        live = s.liveliness()
        self._subs.append(live.declare_subscriber(k.alive_uav(), alive("uav", -1), history=True))
        self._subs.append(live.declare_subscriber(k.alive_gu(), alive("gu", -1), history=True))
        return self

    def stop(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()

    @property
    def depth(self) -> int:
        """Payloads and events queued now."""
        with self._lock:
            return len(self._events) + sum(len(q) for qs in self._queues.values() for q in qs.values())

    def drain(self) -> list[tuple[str, Any]]:
        """Queued inputs, decoded: (kind, message) for payloads, (kind, id) for liveliness."""
        with self._lock:
            raw = [(kind, list(q)) for kind in KINDS for q in self._queues[kind].values() if q]
            for kind in KINDS:
                for q in self._queues[kind].values():
                    q.clear()
            events = list(self._events)
            self._events.clear()
        out: list[tuple[str, Any]] = []
        for kind, payloads in raw:
            model = MODELS[kind]
            for payload in payloads:
                msg = self.decoder.decode(payload, model)
                if msg is not None:
                    out.append((kind, msg))
        out.extend(events)
        return out
