"""The intake stage: zenoh subscriptions that validate and queue, nothing more.

Zenoh calls back on its own threads, and a callback must neither block nor publish. So each
callback only puts the raw payload on a queue; the service's loop drains the queue, decodes
(:class:`~sim_bridge.bus.Decoder` refuses and counts bad payloads) and applies the messages to
the mission state in its own thread. Keeping the callbacks this small also keeps them from
competing for the interpreter while the loop computes a decision.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter
from typing import Any

import zenoh

from sim_bridge.bus import Capture, Decoder, GuReport, Keys, Status, Telemetry


class Intake:
    """Subscribes to one mission's telemetry, captures, GU reports, status and liveliness."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session = session
        self.keys = keys
        self.decoder = Decoder()
        self.inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.received: Counter[str] = Counter()
        self._subs: list = []
        self._models: dict[str, type] = {}
        self.last_status_arrival = 0.0
        self.wake = threading.Event()

    def start(self) -> Intake:
        s, k = self.session, self.keys

        def sub(key: str, kind: str, model) -> None:
            self._models[kind] = model

            def cb(sample: zenoh.Sample) -> None:
                self.received[kind] += 1
                self.inbox.put((kind, sample.payload.to_bytes()))
                if kind == "status":
                    self.last_status_arrival = time.monotonic()  # for end-to-end latency
                    self.wake.set()  # a slot may have closed: wake the loop now

            self._subs.append(s.declare_subscriber(key, cb))

        sub(k.telemetry(), "telemetry", Telemetry)
        sub(k.capture(), "capture", Capture)
        sub(k.gu_report(), "gu", GuReport)
        sub(k.status, "status", Status)

        def alive(kind: str, index: int):
            def cb(sample: zenoh.Sample) -> None:
                ident = Keys.last_id(str(sample.key_expr), index)
                if ident is None:
                    self.decoder.errors["bad_liveliness_key"] += 1
                    return
                up = sample.kind == zenoh.SampleKind.PUT
                self.inbox.put((f"{kind}_{'up' if up else 'down'}", ident))

            return cb

        live = s.liveliness()
        self._subs.append(live.declare_subscriber(k.alive_uav(), alive("uav", -1), history=True))
        self._subs.append(live.declare_subscriber(k.alive_gu(), alive("gu", -1), history=True))
        return self

    def stop(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()

    def drain(self, limit: int = 100_000) -> list[tuple[str, Any]]:
        """Queued inputs, decoded: (kind, message) for payloads, (kind, id) for liveliness."""
        out = []
        for _ in range(limit):
            try:
                kind, item = self.inbox.get_nowait()
            except queue.Empty:
                break
            model = self._models.get(kind)
            if model is not None:
                item = self.decoder.decode(item, model)
                if item is None:
                    continue
            out.append((kind, item))
        return out
