"""Faults and hostile peers on a served mission (issue 12): loopback only, every wait bounded.

Each test runs `planner sim` in its own process (so it can be stopped, frozen or killed) and the
planner service in this process (so the test can watch its state), on ports of its own.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS, ROOT, wait_until

from planner.demo import start_simulator, stop_process
from planner.intake import Intake
from planner.service import PlannerService, ServiceOptions, Summary
from planner.store import Store
from policies.learner import checkpoint
from sim_bridge.bus.auth import rate_limits, write_local_auth
from sim_bridge.bus.contract import Keys, Status, encode, open_session
from sim_bridge.simulator import SimulatedWorld
from sim_bridge.world.mission import load_mission

SMALL = str(MISSIONS / "small.toml")
#: This module's ports: MAVLink 29100-29499 (+700 for the vehicles' clients), zenoh 29700-29739.
_BASE, _ZENOH = 29100, 29700


@dataclass
class Served:
    svc: PlannerService
    sim: object  # the simulator's Popen
    thread: threading.Thread
    result: dict = field(default_factory=dict)
    finished_at: float = 0.0

    def summary(self, timeout: float) -> Summary:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the service did not stop"
        return self.result["s"]


@contextmanager
def in_thread(mission, session, vehicles: dict[int, str], store: Store, sim, **opts) -> Iterator[Served]:
    """The service with the shipped policy, its mission run in a thread; stopped and closed after."""
    agent, _ = checkpoint.load_policy(checkpoint.shipped(mission), mission)
    options = ServiceOptions(slot_timeout_s=30, **opts)
    svc = PlannerService(mission, agent, session, vehicles, store, options, keys=Keys(mission.mission.name))
    svc.start()
    run = Served(svc, sim, threading.Thread(target=lambda: None))

    def go() -> None:
        try:
            run.result["s"] = svc.run()
        finally:
            run.finished_at = time.monotonic()

    run.thread = threading.Thread(target=go, daemon=True)
    run.thread.start()
    try:
        yield run
    finally:
        svc.stop_event.set()
        run.thread.join(timeout=15)
        svc.close()


@contextmanager
def served(tmp_path, k: int, seed: int = 0, speedup: float = 20, auth: dict | None = None, **opts) -> Iterator[Served]:
    """The small mission: simulator process k, service in a thread of this process (with
    ``auth``, the configs of :func:`~sim_bridge.bus.auth.write_local_auth` for both)."""
    mission = load_mission(SMALL)
    base, zport = _BASE + 40 * k, _ZENOH + k
    extra = ["--zenoh-config", str(auth["sim"])] if auth else []
    proc = start_simulator(SMALL, speedup, seed, base, zport, extra)
    store = Store(tmp_path / f"m{k}.sqlite", mission)
    try:
        with open_session(connect=[f"tcp/127.0.0.1:{zport}"], config_file=auth and str(auth["planner"])) as session:
            vehicles = {i + 1: f"udpout:127.0.0.1:{base + i}" for i in range(mission.uav.count)}
            with in_thread(mission, session, vehicles, store, proc, **opts) as run:
                yield run
    finally:
        store.close()
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
        stop_process(proc)


def test_a_forged_completion_does_not_end_the_mission(tmp_path, caplog) -> None:
    """Someone on the zenoh network publishes a Status claiming completion while a third of the
    area is photographed: the operator sees one warning line ('claims completion ... not ending
    the mission'), the database is not marked completed, and the mission flies on to its real
    completion."""
    caplog.set_level(logging.WARNING, logger="planner")
    with served(tmp_path, 0) as run:
        svc = run.svc
        assert wait_until(lambda: svc.last_slot >= 3 and svc.state.sim_slot >= 3, 90)
        forged_at = svc.last_slot + 1
        with open_session(connect=[f"tcp/127.0.0.1:{_ZENOH}"]) as rogue:

            def forge() -> bool:  # until it is heard (a new session needs a moment to be routed)
                slot = svc.last_slot + 1
                rogue.put(svc.keys.status, encode(Status(source="simulator", slot=slot, coverage=1.0,
                          communication=1.0, completion_slot=forged_at, uavs=2, users=10)))  # fmt: skip
                return svc.state.refused["completion_disputed"] >= 1

            assert wait_until(forge, 20, poll=0.05)
            coverage = svc.state.coverage
        assert svc.store.completed_slot is None
        assert run.thread.is_alive() or run.result["s"].completion_slot != forged_at
        s = run.summary(120)
        completed = svc.store.completed_slot
    assert coverage < 0.8
    assert s.success and s.completion_slot > forged_at
    assert s.coverage >= 0.8 and s.disputed_completions == 1
    assert completed == s.completion_slot
    lines = [r.getMessage() for r in caplog.records if "claims completion" in r.getMessage()]
    assert len(lines) == 1 and "not ending the mission" in lines[0]


def test_a_forged_picture_on_the_open_default_gives_no_success(tmp_path) -> None:
    """Someone on the open zenoh forges the whole picture at slot 3: a photo of every cell by
    both vehicles (50 captures, well-formed, at the mission height), every user's report saying
    all its data was delivered, and a completion Status. The photos are not believed (the
    vehicles' own MAVLink links never reported them: ``capture_unreported``), nor a delivery
    beyond what the channel carries in the slots since a user's last report (100 Mbit in one
    slot: ``gu_delivery_implausible``), nor the completion (disputed); the mission ends only
    where the simulator's own count meets both thresholds."""
    from sim_bridge.bus.contract import Capture, GuReport

    with served(tmp_path, 9, speedup=2.5) as run:  # 2 s a slot: the forgery is heard mid-mission
        svc, mission = run.svc, run.svc.mission
        assert wait_until(lambda: svc.last_slot >= 3 and svc.state.sim_slot >= 3, 90)
        forged_at, coverage_before = svc.last_slot + 1, svc.state.coverage
        grid = svc.state.grid
        with open_session(connect=[f"tcp/127.0.0.1:{_ZENOH + 9}"]) as rogue:

            def forge() -> bool:  # until it is heard (a new session needs a moment to be routed)
                slot = max(svc.state.sim_slot, svc.last_slot)
                for k, (r, c) in enumerate(np.ndindex(mission.area.rows, mission.area.cols)):
                    lat, lon, alt = grid.cell_center_wgs84(r, c, mission.uav.altitude_m)
                    sysid = 1 + k % 2
                    rogue.put(svc.keys.capture(sysid), encode(Capture(sysid=sysid, image_index=5000 + k, lat=lat,
                              lon=lon, alt_m=alt, time_s=time.time(), rel_alt_m=mission.uav.altitude_m)))  # fmt: skip
                for n in range(mission.users.count):
                    x, y = svc.state.gu_pos[n]
                    lat, lon, _ = grid.frame.to_wgs84(float(x), float(y))
                    rogue.put(svc.keys.gu_report(n), encode(GuReport(gu=n, slot=slot + 1, x_m=float(x), y_m=float(y),
                              lat=float(lat), lon=float(lon), data_bits=0.0, serving_sysid=1, gain=1.0)))  # fmt: skip
                done = Status(source="simulator", slot=slot + 1, coverage=1.0, communication=1.0,
                              completion_slot=forged_at, uavs=2, users=mission.users.count)  # fmt: skip
                rogue.put(svc.keys.status, encode(done))
                refused = svc.state.refused
                return refused["capture_unreported"] >= 25 and refused["gu_delivery_implausible"] >= 5

            assert wait_until(forge, 30, poll=0.5), (dict(svc.state.refused), dict(svc.intake.dropped))
            assert svc.state.coverage < mission.task.rho_c  # not one forged photo counted
        s = run.summary(120)
    print(
        f"forged at slot {forged_at} (C {coverage_before:.2f}); ended at {s.completion_slot}; "
        f"refused {dict(s.refused_inputs)}"
    )
    assert s.completion_slot != forged_at and s.disputed_completions >= 1
    if s.success:  # only where the world's own count agrees
        truth = {int(k): (c, r) for k, c, r in s.truth}
        c, r = truth[s.completion_slot]
        assert c >= mission.task.rho_c and r >= mission.task.rho_r, (s.completion_slot, c, r)
    assert s.refused_inputs["capture_unreported"] >= 25 and s.refused_inputs["gu_delivery_implausible"] >= 5


def test_a_frozen_simulator_is_link_loss_not_vehicle_loss(tmp_path) -> None:
    """The simulator (vehicles, bridge, users) is frozen for 4 s mid-mission (SIGSTOP): the
    vehicles are shown 'link lost', the service waits instead of giving up, reinstates them when
    their telemetry returns, and completes the mission with no vehicle lost. The world does not
    run through the slots it lost to catch up: after the thaw its slots close no faster than
    one every half slot length."""
    with served(tmp_path, 1) as run:
        svc = run.svc
        assert wait_until(lambda: svc.last_slot >= 3, 90)
        os.kill(run.sim.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            assert wait_until(lambda: not svc.state.flying().any(), 10)  # planned around
            assert wait_until(lambda: time.monotonic() - stopped >= 4.0, 5)
            assert run.thread.is_alive()
        finally:
            os.kill(run.sim.pid, signal.SIGCONT)
            thawed = time.time()
        assert wait_until(lambda: svc.state.flying().all(), 20)  # reinstated
        s = run.summary(120)
        # each slot's row is saved once it is flown; the completing slot's row when it is judged
        saved = [t for k, t, *_ in svc.store.slots() if t > thawed and k < s.completion_slot]
    assert s.success and s.coverage >= 0.8
    assert s.lost_vehicles == []
    gaps = np.diff(saved)
    assert len(gaps) >= 3 and gaps.min() >= 0.5 * svc.mission.slot.total_s / 20, gaps  # no catch-up burst


def test_when_the_simulator_dies_the_service_sends_all_home_and_stops_truthfully(tmp_path, caplog) -> None:
    """The simulator is killed mid-mission: within 10 s the service gives up, commands RTL to
    every vehicle, and its summary reports the users as left with R as it last saw it, never as
    served (no R = 1.000 from an empty set of users)."""
    caplog.set_level(logging.INFO, logger="planner")
    with served(tmp_path, 2) as run:
        svc = run.svc
        assert wait_until(lambda: svc.last_slot >= 3, 90)
        slot_killed, r_before = svc.last_slot, svc.state.comm_ratio
        run.sim.kill()
        killed = time.monotonic()
        s = run.summary(30)
        took = run.finished_at - killed
    print(
        f"simulator killed at slot {slot_killed}: service stopped after {took:.1f} s, "
        f"R {r_before:.3f} -> {s.communication:.3f} at slot {s.slots}"
    )
    assert took < 10.0, took
    assert not s.success
    assert svc.rtl == set(svc.state.sysids)
    assert s.users_left == svc.mission.users.count
    # The simulator closes a slot only once the planner has commanded the last one, so it can be
    # one slot ahead when killed (its reports in flight, read after the kill): that slot, no more.
    assert s.slots <= slot_killed + 1, (slot_killed, s.slots)
    # R is what the users last reported, the users that left counted with the data they held:
    # never recomputed over an empty set of users.
    assert s.communication == pytest.approx(svc.state.comm_ratio_all)
    assert r_before <= s.communication < svc.mission.task.rho_r
    assert s.lost_vehicles == sorted(svc.state.sysids)
    assert sum("return to launch" in r.getMessage() for r in caplog.records) >= len(svc.state.sysids)


def test_a_flood_while_the_loop_is_busy_stays_bounded_and_counted() -> None:
    """8,000 invalid messages on each of two keys arrive while the service's loop is not draining
    (say, during a take-off): at most 256 wait per key, the older ones are dropped and counted, a
    key naming a vehicle outside the mission is refused at the door, and the honest message sent
    after the flood still gets through."""
    keys = Keys("small")
    endpoint = f"tcp/127.0.0.1:{_ZENOH + 30}"
    with open_session(listen=[endpoint]) as a, open_session(connect=[endpoint]) as b:
        intake = Intake(a, keys, sysids=[1, 2], users=10).start()
        try:
            pub, gu = b.declare_publisher(keys.status), b.declare_publisher(keys.gu_report(3))
            stranger = b.declare_publisher(keys.telemetry(77))
            assert wait_until(lambda: (pub.put(b"warm-up"), intake.received["status"] > 0)[1], 10)
            warm = intake.received["status"]
            for _ in range(8_000):
                pub.put(b"\x00 not json")
                gu.put(b"[[[")
            for _ in range(100):
                stranger.put(b"{}")
            honest = Status(source="simulator", slot=1, coverage=0.1, communication=0.1, completion_slot=-1,
                            uavs=2, users=10)  # fmt: skip
            pub.put(encode(honest))
            assert wait_until(lambda: intake.received["status"] >= warm + 8_001 and intake.received["gu"] >= 8_000, 30)
            assert wait_until(lambda: intake.received["telemetry"] >= 100, 10)
            assert intake.depth <= 2 * 256 and intake.max_depth <= 256
            got = intake.drain()
            for p in (pub, gu, stranger):
                p.undeclare()
        finally:
            intake.stop()
    assert ("status", honest) in got
    assert intake.dropped["queue_full"] + intake.dropped["rate_limited"] >= 2 * (8_000 - 256)
    assert intake.dropped["unknown_key"] == 100
    assert intake.depth == 0


def _rss_mb() -> float:
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.fixture(scope="module")
def unflooded(tmp_path_factory) -> Summary:
    """The small mission, seed 1, at 2.5x (0.3 s of slack per slot on a busy machine), no flood:
    what the flooded runs are held to."""
    with served(tmp_path_factory.mktemp("baseline"), 3, seed=1, speedup=2.5) as run:
        baseline = run.summary(120)
    assert baseline.success
    return baseline


@pytest.mark.parametrize(
    ("flood", "k", "budget_mb"),
    [([], 4, 100), (["--respell"], 8, 50)],
    ids=["invalid-payloads", "fresh-key-spellings"],
)
def test_a_flood_costs_at_most_a_slot(tmp_path, unflooded: Summary, flood: list[str], k: int, budget_mb: int) -> None:
    """5,000 hostile zenoh messages per second through the whole mission (up to 120 s) on the
    open default: invalid payloads on the mission's keys, or every message on a key never seen
    before that respells vehicle 1, 2 or user 0 (``uav/0_1``, ``uav/001``, ...). Every one is
    refused or dropped and counted, T stays within one slot of the same mission without the
    flood, and memory stays within the budget of where it started (50 MB for the spellings,
    which once cost an intake a queue each: +850 MB and a failed mission)."""
    with served(tmp_path, k, seed=1, speedup=2.5) as run:
        rss0 = _rss_mb()
        proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("flood.py")), "--connect",
                                 f"tcp/127.0.0.1:{_ZENOH + k}", "--mission", "small", "--rate", "5000",
                                 "--duration", "120", *flood], cwd=ROOT, stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            s = run.summary(120)
            grown = _rss_mb() - rss0
        finally:
            proc.kill()
            proc.wait(10)
        refused = sum(s.refused_inputs.values())
        intake = run.svc.intake
    print(f"T {unflooded.completion_slot} -> {s.completion_slot}, {refused} refused, RSS +{grown:.0f} MB")
    # One-sided: the flood may not cost more than a slot. The same seed served twice varies by
    # up to 3 slots either way on a busy machine (a late decision holds a vehicle for a slot), so
    # a flooded run faster than its baseline is timing, not a fault (seen: T 13 -> 10).
    assert s.success and s.completion_slot <= unflooded.completion_slot + 1
    assert refused >= 1000 and intake.max_depth <= 256
    assert len(intake._queues) <= len(run.svc.state.sysids) * 2 + run.svc.mission.users.count + 1
    assert grown < budget_mb


def test_with_mutual_tls_only_the_missions_certificates_connect(tmp_path) -> None:
    """`planner zenoh-auth --tls` on one hub: the planner's certificate connects and its
    messages arrive; a client without a certificate, or with one from another mission's CA, gets
    no link; an observer's certificate connects, but what it publishes is dropped at the hub, and
    so is telemetry published with the planner's certificate (each role writes its own keys)."""
    endpoint = f"tls/127.0.0.1:{_ZENOH + 31}"
    auth = write_local_auth(tmp_path / "tls", endpoint, "small", tls=True)
    other = write_local_auth(tmp_path / "other", endpoint, "small", tls=True)  # another mission CA
    keys, heard = Keys("small"), []
    with open_session(config_file=str(auth["sim"])) as hub:
        sub = hub.declare_subscriber(keys.status, lambda sample: heard.append(bytes(sample.payload)))
        with open_session(connect=[endpoint]) as stranger, open_session(config_file=str(other["planner"])) as foreign:
            time.sleep(1.5)
            assert list(stranger.info.peers_zid()) == [] and list(foreign.info.peers_zid()) == []
        with open_session(config_file=str(auth["observer"])) as observer:
            assert wait_until(lambda: len(list(observer.info.peers_zid())) == 1, 10)
            for _ in range(20):
                observer.put(keys.status, b"observer")
                time.sleep(0.01)
        forged: list = []
        tel = hub.declare_subscriber(keys.telemetry(1), lambda sample: forged.append(1))
        with open_session(config_file=str(auth["planner"])) as planner:
            assert wait_until(lambda: len(list(planner.info.peers_zid())) == 1, 10)
            assert wait_until(lambda: planner.put(keys.status, b"planner") or b"planner" in heard, 10, poll=0.05)
            for _ in range(20):  # the planner's role may not publish a vehicle's telemetry
                planner.put(keys.telemetry(1), b"{}")
            time.sleep(0.3)
        sub.undeclare()
        tel.undeclare()
    assert b"observer" not in heard and forged == []


def test_the_hub_limits_each_publisher_per_key(tmp_path) -> None:
    """`planner zenoh-auth --max-rate 20` at the hub: two clients each flood the status and a plan key
    for 1.5 s; the hub lets about 20 a second per key through from each of them (each link is a
    publisher of its own), the rest is dropped before it costs the planner anything, and the
    captures sent meanwhile (events, exempt) all arrive."""
    endpoint = f"tcp/127.0.0.1:{_ZENOH + 32}"
    keys = Keys("small")
    hub_cfg = tmp_path / "hub.json5"  # the limits alone (the access control is tested below)
    hub_cfg.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                                   "listen": {"endpoints": [endpoint]},
                                   "downsampling": rate_limits(keys.root, uavs=2, users=10, hz=20.0)}))  # fmt: skip
    got: dict[str, int] = {}

    def count(sample) -> None:  # only counts (never block or publish in a zenoh callback)
        k = str(sample.key_expr)
        got[k] = got.get(k, 0) + 1

    with open_session(config_file=str(hub_cfg)) as hub:
        sub = hub.declare_subscriber(f"{keys.root}/**", count)
        with open_session(connect=[endpoint]) as a, open_session(connect=[endpoint]) as b:
            # Both linked to the hub (as peers they may also link to each other: count at the hub).
            assert wait_until(lambda: len(list(hub.info.peers_zid())) >= 2, 10)
            sent, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < 1.5:
                for peer in (a, b):
                    peer.put(keys.status, b"s")
                    peer.put(keys.plan(1), b"p")
                sent += 1
                if sent % 100 == 0:
                    a.put(keys.capture(1), b"c")
            time.sleep(0.5)
        sub.undeclare()
    per_key = {k: got.get(k, 0) for k in (keys.status, keys.plan(1))}
    print(f"sent {sent} per key and publisher; passed {per_key}; captures {got.get(keys.capture(1), 0)}")
    assert sent > 1000
    for n in per_key.values():
        assert 2 * 20 <= n <= 2 * (20 * 1.5 + 5)  # two publishers, 20 Hz each, over 1.5 s
    assert got.get(keys.capture(1), 0) == sent // 100


def test_with_authentication_strangers_and_observers_cannot_publish(tmp_path) -> None:
    """With the generated credentials and access control (sim_bridge.bus.auth), the mission
    flies as before; a peer without credentials is refused at connection, and an authenticated
    observer that publishes a forged completion and telemetry reaches nothing: the service
    receives none of it and completes on the truth."""
    endpoint = f"tcp/127.0.0.1:{_ZENOH + 5}"
    auth = write_local_auth(tmp_path / "zenoh", endpoint, "small")
    with served(tmp_path, 5, auth=auth) as run:
        svc = run.svc
        assert wait_until(lambda: svc.last_slot >= 2, 90)
        with open_session(connect=[endpoint]) as stranger:
            assert wait_until(lambda: len(list(stranger.info.peers_zid())) > 0, 1.0) is False
        forged = Status(source="simulator", slot=svc.last_slot + 1, coverage=1.0, communication=1.0,
                        completion_slot=svc.last_slot + 1, uavs=2, users=10)  # fmt: skip
        with open_session(config_file=str(auth["observer"])) as observer:
            assert wait_until(lambda: len(list(observer.info.peers_zid())) > 0, 10)
            heard: list = []
            sub = observer.declare_subscriber(svc.keys.telemetry(), lambda sample: heard.append(1))
            before = dict(svc.intake.received)
            for _ in range(50):
                observer.put(svc.keys.status, encode(forged))
                observer.put(svc.keys.telemetry(1), b"{}")
                time.sleep(0.02)
            assert wait_until(lambda: len(heard) > 0, 10)  # it does read the mission
            sub.undeclare()
        s = run.summary(120)
    assert s.success and s.disputed_completions == 0
    assert svc.intake.decoder.total == 0  # not one of the forged or invalid payloads arrived
    assert svc.intake.received["telemetry"] >= before.get("telemetry", 0)


def test_soak_loss_flood_and_a_cut_link_still_reach_both_thresholds(tmp_path) -> None:
    """Everything at once on one served mission: 5 % MAVLink loss on every vehicle, 1,000 invalid
    zenoh messages per second throughout, and vehicle 2's radio cut for 10 s mid-mission. The
    operator sees vehicle 2 'link lost' then reinstated, and the mission reaches both thresholds.
    (At 5x: the cut is 8.5 slots, most of the mission.)"""
    mission = load_mission(SMALL)
    zport = _ZENOH + 6
    sim = SimulatedWorld(mission, speedup=5, seed=2, base_port=_BASE + 300, base_client_port=_BASE + 350,
                         zenoh_listen=(f"tcp/127.0.0.1:{zport}",), drop_rate=0.05)  # fmt: skip
    flood = subprocess.Popen([sys.executable, str(Path(__file__).with_name("flood.py")), "--connect",
                              f"tcp/127.0.0.1:{zport}", "--mission", "small", "--rate", "1000",
                              "--duration", "300"], cwd=ROOT, stdout=subprocess.PIPE, text=True)  # fmt: skip
    store = Store(tmp_path / "soak.sqlite", mission)
    try:
        with sim, open_session(connect=[f"tcp/127.0.0.1:{zport}"]) as session:
            vehicles = {i + 1: f"udpout:127.0.0.1:{_BASE + 300 + i}" for i in range(mission.uav.count)}
            with in_thread(mission, session, vehicles, store, sim) as run:
                svc = run.svc
                assert wait_until(lambda: svc.last_slot >= 2, 90)
                link = sim.fleet[1]._link  # fault injection: vehicle 2 hears and says nothing
                link.drop_rate = 1.0
                try:
                    assert wait_until(lambda: svc.state.uavs[2].link_lost, 10)
                    time.sleep(10)
                finally:
                    link.drop_rate = 0.05
                # Reinstated, unless vehicle 1 finished the mission alone in the meantime.
                assert wait_until(lambda: svc.state.uavs[2].reachable or not run.thread.is_alive(), 20)
                s = run.summary(180)
    finally:
        store.close()
        flood.kill()
        flood.wait(10)
    assert s.success and s.coverage >= 0.8 and s.communication >= 0.98
    assert sum(s.refused_inputs.values()) >= 1000


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-x", "-q"]))
