"""A hostile zenoh peer for the chaos tests: invalid payloads at a fixed rate on a mission's keys.

Run as a script in its own process (so its cost is not the planner's interpreter's)::

    python tests/flood.py --connect tcp/127.0.0.1:7447 --mission small --rate 5000 --duration 20

It cycles over the keys the planner subscribes to (status, a vehicle's telemetry and captures,
a user's report, and ids nobody has), sending garbage, wrong versions and well-formed JSON that
fails validation; it prints how many it sent. With ``--respell`` every message goes to a key
never used before that names vehicle 1 or 2 or user 0 in another spelling (``uav/0_1``,
``uav/001``, ...): what an intake that keeps state per key string cannot survive.
"""

from __future__ import annotations

import argparse
import itertools
import time

from sim_bridge.bus.contract import Keys, open_session

PAYLOADS = (
    b"\x00\xff not json",
    b'{"v": 2, "kind": "status"}',
    b'{"v": 1, "kind": "status", "source": "simulator", "slot": -5}',
    b'{"v": 1, "kind": "telemetry", "sysid": 1, "lat": 1000}',
    b"[" * 64,
    b'{"v": 1, "kind": "gu", "gu": 0, "slot": "soon"}',
)


def respelt(keys: Keys, i: int) -> str:
    """The i-th fresh spelling of vehicle 1, vehicle 2 or user 0 (each one read by ``int`` as that id)."""
    zeros = "0" * (1 + i % 100) + "_" + "0" * (i // 300)
    kind = i % 3
    return keys.gu_report(zeros + "0") if kind == 2 else keys.telemetry(zeros + str(1 + kind))


def flood(connect: str, mission: str, rate: float, duration: float, respell: bool = False) -> int:
    keys = Keys(mission)
    targets = [keys.status, keys.telemetry(1), keys.capture(1), keys.gu_report(0), keys.telemetry(77),
               keys.gu_report(99999)]  # fmt: skip
    sent = 0
    with open_session(connect=[connect]) as s:
        pubs = [s.declare_publisher(k) for k in targets]
        t0 = time.monotonic()
        batch = max(1, int(rate / 200))  # send in bursts 5 ms apart: steady on a busy machine
        for pub, payload in zip(itertools.cycle(pubs), itertools.cycle(PAYLOADS)):
            now = time.monotonic()
            if now - t0 >= duration:
                break
            if respell:
                s.put(respelt(keys, sent), payload)
            else:
                pub.put(payload)
            sent += 1
            if sent % batch == 0:
                ahead = sent / rate - (now - t0)
                if ahead > 0:
                    time.sleep(ahead)
        for p in pubs:
            p.undeclare()
    return sent


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--mission", required=True)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--respell", action="store_true", help="every message on a fresh spelling of a mission key")
    a = ap.parse_args()
    print(flood(a.connect, a.mission, a.rate, a.duration, a.respell), flush=True)
