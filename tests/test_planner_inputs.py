"""What the service does with inputs it should not trust: unknown vehicles, users that leave,
commands nobody acknowledges."""

from __future__ import annotations

import logging
import threading
import time

import pytest
from conftest import wait_until
from hypothesis import given
from hypothesis.strategies import integers as st_ints

from planner.intake import Intake
from planner.mavlink_out import VehicleLink
from planner.state import MissionState
from sim_bridge.bus.contract import GuReport, Keys, Status, Telemetry, encode, open_session
from sim_bridge.world.geo import Grid


def _telemetry(small, sysid: int, row: int = 0, col: int = 1, **kw) -> Telemetry:
    lat, lon, alt = Grid.from_mission(small).cell_center_wgs84(row, col, 50.0)
    base = dict(sysid=sysid, time_s=time.time(), lat=lat, lon=lon, alt_m=alt, rel_alt_m=50.0, vx=0, vy=0, vz=0,
                heading_deg=0, battery_pct=90, mode="hold", armed=True, landed="in_air")  # fmt: skip
    return Telemetry(**{**base, **kw})


def test_telemetry_from_an_unknown_vehicle_or_far_away_is_refused(small) -> None:
    st = MissionState(small, [1, 2])
    assert st.apply_telemetry(_telemetry(small, 1))
    assert st.uavs[1].cell == (0, 1) and st.uavs[1].departed
    assert not st.apply_telemetry(_telemetry(small, 7))
    far = _telemetry(small, 2, lat=small.mission.origin.latitude_deg + 0.1)
    assert not st.apply_telemetry(far)
    assert st.refused == {"unknown_sysid": 1, "out_of_area": 1}
    assert not st.uavs[2].alive


def test_users_whose_liveliness_ends_are_dropped(small) -> None:
    """A ground user's token disappears: the service stops counting its data in R."""
    keys = Keys("small")
    st = MissionState(small, [1, 2])
    with open_session(listen=["tcp/127.0.0.1:27670"]) as a, open_session(connect=["tcp/127.0.0.1:27670"]) as b:
        intake = Intake(a, keys).start()
        try:
            time.sleep(0.3)
            tokens = [b.liveliness().declare_token(keys.alive_gu(n)) for n in range(3)]
            b.put(keys.telemetry(9), encode(_telemetry(small, 2)))
            b.put(keys.gu_report(1), b"\x00garbage")
            time.sleep(0.5)
            tokens[1].undeclare()
            end = time.monotonic() + 5
            events = []
            while time.monotonic() < end and ("gu_down", 1) not in events:
                events += intake.drain()
                time.sleep(0.05)
            for t in (tokens[0], tokens[2]):
                t.undeclare()
        finally:
            intake.stop()
    assert ("gu_up", 0) in events and ("gu_up", 1) in events and ("gu_down", 1) in events
    assert intake.decoder.errors["not_json"] == 1
    st.gu_data[:] = 0.0
    st.gu_data[1] = 100e6  # the user that left had all its data
    assert st.comm_ratio == pytest.approx(0.9)
    st.gu_gone(1)
    assert st.comm_ratio == 1.0
    fs, _, _ = st.fleet_state()
    assert fs.gu_data[0, 1] == 0 and fs.assoc[0, 1] == -1


def test_the_intake_reads_an_inputs_kind_off_the_key_formats() -> None:
    """The one subscriber on the mission's root sorts by key: the four inputs are recognised
    from the formats that build them, and anything else under the root (a plan, a liveliness
    key, a deeper or another mission's key) is none of them."""
    k = Keys("small")
    assert [k.input_kind(x) for x in (k.status, k.telemetry(3), k.capture(12), k.gu_report(0))] == [
        "status", "telemetry", "capture", "gu"]  # fmt: skip
    others = (k.plan(1), k.alive_uav(1), k.telemetry(1) + "/x", f"{k.root}/uav/1/2/telemetry",
              Keys("other").status, k.root)  # fmt: skip
    assert [k.input_kind(x) for x in others] == [None] * len(others)


@given(st_ints(min_value=0, max_value=10**9))
def test_an_id_has_one_spelling(n: int) -> None:
    """Each id has exactly one key: ``str(n)``. Every other spelling that Python's ``int`` reads
    as the same number (leading zeros, underscores, spaces, a sign, other scripts' digits) names
    no identity, so a peer cannot multiply what the intake keeps by respelling one vehicle."""
    k = Keys("small")
    assert k.identity(k.telemetry(n)) == ("telemetry", n) and k.identity(k.gu_report(n)) == ("gu", n)
    text = str(n)
    arabic = text.translate(str.maketrans("0123456789", "".join(map(chr, range(0x660, 0x66A)))))
    underscored = text[0] + "_" + text[1:] if len(text) > 1 else "0_" + text
    for other in ("0" + text, underscored, f" {text}", f"+{text}", arabic):
        assert int(other) == n  # what the old intake read
        assert k.identity(k.telemetry(other)) is None and k.identity(k.capture(other)) is None
    assert k.identity(k.status) == ("status", None)


def _intake(small, **kw) -> Intake:
    """An intake that is never started: fed by ``offer`` as its zenoh callback would feed it."""
    return Intake(None, Keys("small"), sysids=[1, 2], users=small.users.count, **kw)  # type: ignore[arg-type]


def test_a_flood_of_fresh_key_spellings_costs_the_intake_nothing(small) -> None:
    """100,000 messages, each on a key never seen before that names vehicle 1 or user 0 in
    another spelling (``uav/0_1``, ``uav/001``, ...): all refused under one counter, no queue or
    rate bucket made for any of them, memory flat (under 1 MB) and an empty drain as fast as
    before; vehicle 1's honest telemetry, sent after, is drained."""
    import tracemalloc

    intake, k = _intake(small), Keys("small")
    honest = encode(_telemetry(small, 1))
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for i in range(100_000):
        spelt = "0" * (1 + i % 200) + "_" + "0" * (i // 200) + "1"
        intake.offer(k.telemetry(spelt) if i % 2 else k.gu_report(spelt[:-1] + "0"), honest)
    grown = sum(d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename"))
    tracemalloc.stop()
    assert intake.dropped["unknown_key"] == 100_000 and intake.depth == 0
    assert not intake._queues and not intake._buckets
    assert grown < 1_000_000, grown
    t0 = time.perf_counter()
    assert intake.drain() == []
    assert time.perf_counter() - t0 < 0.01
    intake.offer(k.telemetry(1), honest)
    assert [kind for kind, _ in intake.drain()] == ["telemetry"]


def test_queued_bytes_are_capped_whatever_the_payload_sizes(small) -> None:
    """Large payloads on every identity of the mission: what waits never exceeds the byte cap
    (drops counted as bytes_cap), a payload over the message limit is refused at the door, and
    after a drain the intake takes honest messages again."""
    cap = 1_000_000
    intake, k = _intake(small, max_bytes=cap), Keys("small")
    blob = b"x" * 16_000
    for _ in range(20):
        for n in range(small.users.count):
            intake.offer(k.gu_report(n), blob)
        intake.offer(k.telemetry(2), blob)
    intake.offer(k.telemetry(1), b"y" * 20_000)
    assert intake.queued_bytes <= cap and intake.dropped["bytes_cap"] > 0
    assert intake.decoder.errors["too_large"] == 1
    intake.drain()  # all refused by the decoder (not JSON), and the queues emptied
    assert intake.queued_bytes == 0
    intake.offer(k.telemetry(1), encode(_telemetry(small, 1)))
    assert [kind for kind, _ in intake.drain()] == ["telemetry"]


def test_a_payload_must_name_the_id_of_its_key(small) -> None:
    """Telemetry of vehicle 2 published on vehicle 1's key, or a user's report on another user's
    key, is refused and counted as key_mismatch: a key and its payload must agree."""
    intake, k = _intake(small), Keys("small")
    intake.offer(k.telemetry(1), encode(_telemetry(small, 2)))
    report = GuReport(gu=3, slot=0, x_m=10.0, y_m=10.0, lat=0.0, lon=0.0, data_bits=1e6, serving_sysid=0, gain=0.0)
    intake.offer(k.gu_report(4), encode(report))
    intake.offer(k.gu_report(3), encode(report))
    assert [m for _, m in intake.drain()] == [report]
    assert intake.decoder.errors["key_mismatch"] == 2


def test_a_slots_user_reports_are_queued_before_its_status(small) -> None:
    """The simulator publishes each slot's ten user reports, then the slot's status; the service
    decides as soon as a status is drained. Over 150 slots every status comes out of the intake
    with all of its slot's reports already out, so no decision is taken on last slot's data
    (with a subscriber per kind, zenoh-python's one callback thread per subscriber let 8 of the
    150 statuses out early)."""
    keys = Keys("small")
    endpoint = "tcp/127.0.0.1:27675"
    slots, users = 150, 10
    with open_session(listen=[endpoint]) as a, open_session(connect=[endpoint]) as b:
        intake = Intake(a, keys, users=users).start()
        try:
            reports = [b.declare_publisher(keys.gu_report(n)) for n in range(users)]
            status = b.declare_publisher(keys.status)
            assert wait_until(lambda: (status.put(b"warm-up"), intake.received["status"] > 0)[1], 10)
            intake.drain()
            seen, early, statuses = [0] * (slots + 1), [], 0

            def drain() -> bool:  # what the service's loop sees, one drain after another
                nonlocal statuses
                for kind, msg in intake.drain():
                    if kind == "gu":
                        seen[msg.slot] += 1
                    elif kind == "status":
                        statuses += 1
                        if seen[msg.slot] < users:
                            early.append((msg.slot, seen[msg.slot]))
                return statuses == slots

            loop = threading.Thread(target=lambda: wait_until(drain, 30, poll=0.0005))  # drains as they come
            loop.start()
            for slot in range(1, slots + 1):
                for n, pub in enumerate(reports):
                    pub.put(encode(GuReport(gu=n, slot=slot, x_m=10.0, y_m=10.0, lat=47.4, lon=8.5, data_bits=1e6,
                                            serving_sysid=0, gain=0.0)))  # fmt: skip
                status.put(encode(Status(source="simulator", slot=slot, coverage=0.0, communication=0.0,
                                         completion_slot=-1, uavs=2, users=users)))  # fmt: skip
                time.sleep(0.005)
            loop.join(40)
            assert statuses == slots
            for p in (*reports, status):
                p.undeclare()
        finally:
            intake.stop()
    assert early == [], f"statuses drained before their slot's reports (slot, reports in): {early[:10]}"


def test_a_command_nobody_acknowledges_is_counted_and_logged_once(caplog) -> None:
    """Nothing listens on the port: each command gives up after its retries, is counted, and
    the warning is logged once per kind of command."""
    link = VehicleLink("udpout:127.0.0.1:25990", 1, ack_timeout_s=0.05, retries=2).start()
    try:
        with caplog.at_level(logging.WARNING, logger="planner.mavlink_out"):
            t0 = time.monotonic()
            assert link.arm() is None
            assert link.arm() is None
            assert time.monotonic() - t0 < 2.0
    finally:
        link.stop()
    assert link.stats["arm_no_ack"] == 2 and link.stats["retries"] == 4
    assert sum("arm never acknowledged" in r.message for r in caplog.records) == 1


def test_a_uav_is_sent_home_when_its_energy_would_not_cover_the_way_back(paper) -> None:
    """Far from the launch point with little battery left: the service sends it home (RTL) and
    stops giving it targets, while the others fly on."""
    import numpy as np

    from planner.service import PlannerService
    from planner.store import Store
    from policies.learner import checkpoint

    agent, _ = checkpoint.load_policy(checkpoint.shipped(paper), paper)
    vehicles = {s: f"udpout:127.0.0.1:{25950 + s}" for s in range(1, 7)}
    svc = PlannerService(paper, agent, None, vehicles, Store(":memory:", paper), keys=Keys("paper-default"))
    svc._plan_pubs = {s: type("P", (), {"put": lambda self, b: None})() for s in vehicles}  # no zenoh here
    for s in vehicles:
        cell = (9, 9) if s == 3 else (s, 0)
        svc.state.apply_telemetry(_telemetry(paper, s, *cell, battery_pct=100.0))
    # UAV 3 is 1270 m from home: 64 s at 20 m/s + 50 s of descent ~ 57 kJ, plus two slots ~ 6 kJ
    svc.state.uavs[3].battery_pct = 100 * 50e3 / paper.uav.energy_budget_j  # 50 kJ left: not enough
    svc.state.uavs[5].battery_pct = 100 * 80e3 / paper.uav.energy_budget_j  # 80 kJ, 560 m away: enough
    assert svc._needs_home(3) and not svc._needs_home(5)
    d = svc.step(slot=1)
    assert svc.rtl == {3}
    assert d.actions[2] == -1 and (d.actions[[0, 1, 3, 4, 5]] >= 0).all()
    assert np.array_equal(d.cells[2], (9, 9))
    assert svc.links[3]._queue.qsize() == 1  # the RTL command, waiting for the link thread


class _FakeSession:
    """Enough of a zenoh session for the bridge's message handling (no network)."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, bytes]] = []

    def declare_publisher(self, key: str):
        sent = self.sent

        class Pub:
            def put(self, payload: bytes) -> None:
                sent.append((key, payload))

            def undeclare(self) -> None:
                pass

        return Pub()

    def liveliness(self):
        class Live:
            def declare_token(self, key: str):
                return type("T", (), {"undeclare": lambda self: None})()

        return Live()


def _frame(enc_sys: int, enc_comp: int, build):
    from pymavlink.dialects.v20 import common as mav

    enc = mav.MAVLink(None, srcSystem=enc_sys, srcComponent=enc_comp)
    buf = build(enc).pack(enc)
    return mav.MAVLink(None).parse_char(buf)


def test_bridge_takes_camera_captures_from_a_camera_component_and_skips_bad_ones() -> None:
    """PX4 reports photos from its camera component (100); failed photos and 'unknown'
    positions are skipped without stopping the bridge."""
    from pymavlink.dialects.v20 import common as mav

    from sim_bridge.bus.bridge import TelemetryBridge

    sess = _FakeSession()
    bridge = TelemetryBridge(sess, Keys("m"), [])
    hb = _frame(1, 1, lambda e: e.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0))
    bridge._handle(hb)

    def cap(lat, result, index):
        return _frame(1, 100, lambda e: e.camera_image_captured_encode(0, 0, 1, lat, 85000000, 500000, 0,
                                                                       [1, 0, 0, 0], index, result, b""))  # fmt: skip

    bridge._handle(cap(474000000, 1, 7))
    bridge._handle(cap(474000000, 0, 8))  # failed photo
    bridge._handle(cap(2**31 - 1, 1, 9))  # position unknown
    bridge._handle(cap(474000000, 1, -1))  # camera without image numbers
    caps = [p for k, p in sess.sent if k.endswith("/capture")]
    assert len(caps) == 2 and bridge.bad_frames == 1
    import json

    assert [json.loads(c)["image_index"] for c in caps] == [7, 2**30 + 3]


def test_a_zenoh_photo_counts_only_where_the_vehicles_track_passed(small) -> None:
    """A photo heard only on zenoh is checked against the vehicle's own telemetry: taken on the
    leg it flew between two positions (even between two samples, as at a high time warp), at
    its height, it is corroborated; 30 m off that leg, or 20 m above it, it is not."""
    from sim_bridge.bus.contract import Capture

    st = MissionState(small, [1, 2])
    grid = Grid.from_mission(small)
    assert st.apply_telemetry(_telemetry(small, 1, 0, 1)) and st.apply_telemetry(_telemetry(small, 1, 0, 3))

    def photo(north_m: float, east_of_col1_m: float, height: float = 50.0) -> Capture:
        x, y = grid.cell_center_local(0, 1)
        lat, lon, alt = grid.frame.to_wgs84(float(x) + east_of_col1_m, float(y) + north_m, height)
        return Capture(sysid=1, image_index=1, lat=float(lat), lon=float(lon), alt_m=float(alt), time_s=0.0,
                       rel_alt_m=height)  # fmt: skip

    cell = small.area.cell_m
    assert st.corroborated(photo(0.0, cell))  # the centre of (0, 2): between the two samples
    assert st.corroborated(photo(3.0, 0.5 * cell))
    assert not st.corroborated(photo(30.0, cell))
    assert not st.corroborated(photo(0.0, cell, height=70.0))
    assert not st.corroborated(photo(0.0, cell).model_copy(update={"sysid": 2}))  # vehicle 2 never flew there


def test_a_user_cannot_report_more_delivered_than_the_channel_carries(small) -> None:
    """By the mission's channel one sub-channel carries about 22 Mbit a slot at the best (28 with
    the fading margin): a report of 100 Mbit delivered in one slot is refused and counted, 15
    Mbit is taken, and 100 Mbit over five slots is too."""
    st = MissionState(small, [1, 2])
    assert st.apply_telemetry(_telemetry(small, 1, 0, 1))
    d0 = small.users.initial_data_mbit * 1e6

    def report(n: int, slot: int, left_mbit: float) -> GuReport:
        return GuReport(gu=n, slot=slot, x_m=150.0, y_m=50.0, lat=0.0, lon=0.0, data_bits=left_mbit * 1e6,
                        serving_sysid=1, gain=1.0)  # fmt: skip

    assert st.apply_gu(report(0, 0, 100.0)) and st.apply_gu(report(1, 0, 100.0))
    assert not st.apply_gu(report(0, 1, 0.0)) and st.refused["gu_delivery_implausible"] == 1
    assert st.gu_data[0] == d0
    assert st.apply_gu(report(0, 1, 85.0)) and st.gu_data[0] == 85e6
    assert st.apply_gu(report(1, 5, 0.0)) and st.gu_data[1] == 0.0


def test_the_services_landing_line_names_each_vehicle_not_home(small) -> None:
    """`serve`'s last line says where the fleet ended, from the vehicles' own telemetry: on the
    ground within 2 m of home (plus twice the GPS's stated accuracy) is home; one down 40 m
    away, one still in the air and a silent one are each named, with the least battery left."""
    import types

    from planner.service import PlannerService

    st = MissionState(small, [1, 2, 3, 4, 5])
    home = {s: (50.0 + 30 * s, 50.0) for s in st.uavs}
    where = {1: (1.5, 0.0, 0.0, "on_ground"), 2: (3.0, 0.0, 0.9, "on_ground"), 3: (40.0, 0.0, 0.0, "on_ground"),
             4: (0.0, 0.0, 0.0, "in_air")}  # fmt: skip
    for s, u in st.uavs.items():
        if s in where:
            dx, dy, u.h_acc, u.landed = where[s]
            u.x, u.y, u.alive, u.battery_pct = home[s][0] + dx, home[s][1] + dy, True, 80.0 - s
        else:
            u.alive, u.link_lost = True, True  # heard once, silent now
    text = PlannerService.landing_text(types.SimpleNamespace(state=st, home_xy=home))
    assert text == ("landed at home: 2 of 5 vehicles (not: 3 40.0 m from home, 4 in the air, 5 silent); "
                    "least battery left 76 %"), text  # fmt: skip
