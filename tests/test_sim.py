"""The simulated world behind real interfaces: the bridge on zenoh, `planner sim`, and the promise
that a policy trained offline flies the same mission over MAVLink."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import MISSIONS, ROOT, wait_until

from planner.mavlink_out import VehicleLink
from policies.planners.reference import make_planner
from sim_bridge.bus.bridge import TelemetryBridge
from sim_bridge.bus.contract import Decoder, GuReport, Keys, Telemetry, open_session
from sim_bridge.simulator import SimulatedWorld
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.world.geo import Grid
from sim_bridge.world.model import World

_wait = wait_until


def test_bridge_republishes_a_vehicle_and_notices_its_loss(small) -> None:
    """A ground station on zenoh sees the vehicle's position and mode, and sees it vanish when
    its heartbeat stops."""
    keys = Keys("bridge-test")
    got: list[Telemetry] = []
    alive: list[tuple[str, str]] = []
    dec = Decoder()
    uav = Px4Uav(small, 1, port=25010, client=("127.0.0.1", 25011))
    with open_session(listen=["tcp/127.0.0.1:27510"]) as a, open_session(connect=["tcp/127.0.0.1:27510"]) as b:
        sub = b.declare_subscriber(keys.telemetry(), lambda s: got.append(dec.decode(s.payload.to_bytes(), Telemetry)))
        live = b.liveliness().declare_subscriber(
            keys.alive_uav(), lambda s: alive.append((str(s.key_expr), str(s.kind))), history=True
        )
        uav.start()
        bridge = TelemetryBridge(a, keys, ["udpout:127.0.0.1:25010"], heartbeat_timeout_s=1.5).start()
        try:
            assert _wait(lambda: len(got) >= 10, 5.0)
            t = got[-1]
            assert t is not None and t.sysid == 1 and t.mode == "hold" and not t.armed and t.landed == "on_ground"
            lat, lon, _ = Grid.from_mission(small).cell_center_wgs84(0, 0)
            assert abs(t.lat - lat) < 1e-6 and abs(t.lon - lon) < 1e-6
            assert t.battery_pct == 100
            assert t.h_acc_m is None  # a simulated vehicle states no GPS accuracy (it knows where it is)
            assert _wait(lambda: any("PUT" in k for _, k in alive), 3.0)
            uav.stop()
            t_stop = time.monotonic()
            assert _wait(lambda: any("DELETE" in k for _, k in alive), 4.0), alive
            assert time.monotonic() - t_stop < 3.5
            assert bridge.alive() == []
        finally:
            bridge.stop()
            uav.stop()
            sub.undeclare()
            live.undeclare()
    assert dec.total == 0


def test_a_firmwares_gps_accuracy_widens_where_it_counts_as_home(small, tmp_path) -> None:
    """A real autopilot's position is a GPS estimate that wanders by its stated accuracy (PX4 SIH:
    h_acc 0.9 m, up to 2 m apart between two moments on the ground): the bridge passes GPS_RAW_INT
    h_acc on with the position, and a firmware vehicle landed 2.5 m from where it stood before
    take-off counts as at home (2 m plus both estimates' accuracy), one landed 5 m away does not,
    nor one without a stated accuracy at 2.5 m."""
    import os
    import types

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as m2

    from sim_bridge.vehicles.firmware import PX4, FirmwareVehicle
    from sim_bridge.world.geo import LocalFrame

    keys, got, dec = Keys("gps-acc"), [], Decoder()
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=m2.MAV_COMP_ID_AUTOPILOT1)
    frame = LocalFrame.from_mission(small)
    home = small.launch_xy_m

    def frames(x: float, h_acc_mm: int) -> list:
        lat, lon, alt = frame.to_wgs84(home[0] + x, home[1], 0.0)
        lat7, lon7 = round(float(lat) * 1e7), round(float(lon) * 1e7)
        msgs = [m2.MAVLink_heartbeat_message(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_PX4, 0, 0, 3, 3),
                m2.MAVLink_gps_raw_int_message(0, 3, lat7, lon7, 0, 80, 120, 0, 0, 14, h_acc=h_acc_mm),
                m2.MAVLink_global_position_int_message(0, lat7, lon7, round(float(alt) * 1e3), *[0] * 5)]  # fmt: skip
        for m in msgs:  # packed, as a vehicle sends them: the header carries its system and component
            m.pack(mav)
        return msgs

    with open_session(listen=["tcp/127.0.0.1:27512"]) as a, open_session(connect=["tcp/127.0.0.1:27512"]) as b:
        sub = b.declare_subscriber(keys.telemetry(), lambda s: got.append(dec.decode(s.payload.to_bytes(), Telemetry)))
        bridge = TelemetryBridge(a, keys, [])

        def sent(h_acc_mm: int, want) -> bool:  # until heard: a new session needs a moment to be routed
            for m in frames(0.0, h_acc_mm):
                bridge._handle(m)
            return any(want(t) for t in got)

        try:
            assert _wait(lambda: sent(900, lambda t: t.h_acc_m == pytest.approx(0.9)), 10.0), got
            assert _wait(lambda: sent(0, lambda t: t.h_acc_m is None), 10.0), got
        finally:
            bridge.stop()
            sub.undeclare()

    def landed(x: float, h_acc_m: float | None) -> str:
        v = FirmwareVehicle(PX4, tmp_path, small, 0, 39000, 1.0, (0.0, 0.0), tmp_path)
        start = got[-1].model_copy(update={"landed": "on_ground", "h_acc_m": h_acc_m})
        v.report(start)
        v.report(start.model_copy(update={"landed": "in_air", "rel_alt_m": 50.0}))
        lat, lon, _ = frame.to_wgs84(v.home[0] + x, v.home[1], 0.0)
        v.report(start.model_copy(update={"lat": float(lat), "lon": float(lon)}))
        return SimulatedWorld.landing_text(types.SimpleNamespace(fleet=[v]))

    assert landed(2.5, 0.9).startswith("landed at home: 1 of 1 vehicles")
    assert "1 5.0 m from home (more than 3.8 m)" in landed(5.0, 0.9)
    assert "1 2.5 m from home (more than 2.0 m)" in landed(2.5, None)


def test_planner_sim_runs_and_stops_on_ctrl_c(small) -> None:
    """`planner sim` serves MAVLink and zenoh, prints a status line a second, and Ctrl-C ends it
    cleanly (exit 130, the convention for Ctrl-C; ports free again). The deprecated
    `--zenoh-listen` still works, with a warning."""
    cmd = [sys.executable, "-m", "planner.cli", "sim", "--mission", str(MISSIONS / "small.toml"), "--speedup", "20",
           "--base-port", "25020", "--base-client-port", "25030", "--zenoh-listen", "tcp/127.0.0.1:27520"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    reports: list[bytes] = []
    try:
        with open_session(connect=["tcp/127.0.0.1:27520"]) as s:
            keys = Keys("small")
            sub = s.declare_subscriber(keys.gu_report(), lambda x: reports.append(x.payload.to_bytes()))
            links = [VehicleLink(f"udpout:127.0.0.1:{25020 + i}", i + 1).start() for i in range(2)]
            try:
                for link in links:
                    # the process may still be starting (seconds on a loaded machine): commands
                    # wait for the vehicle's first HEARTBEAT, as a ground station does
                    assert link.identified.wait(60.0), "no HEARTBEAT from the simulated vehicle"
                    assert link.arm() == 0
                    assert link.takeoff(small.mission.origin.altitude_m + 50.0) == 0
                # the slot clock starts with a planner's first plan once both are up: then
                # 10 users report each slot
                from sim_bridge.bus.contract import Plan, encode

                time.sleep(1.0)
                plan = Plan(
                    sysid=1, slot=0, action=-1, row=0, col=0, lat=47.4, lon=8.5, alt_m=538.0, w_cov=0.5, w_comm=0.5
                )
                s.put(keys.plan(1), encode(plan))
                assert _wait(lambda: len(reports) >= 20, 20.0), len(reports)
            finally:
                for link in links:
                    link.stop()
                sub.undeclare()
        dec = Decoder()
        msgs = [dec.decode(r, GuReport) for r in reports]
        assert dec.total == 0 and {m.gu for m in msgs} == set(range(10))
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    assert proc.returncode == 130, out
    assert "--zenoh-listen is deprecated" in out
    assert "simulator stopped" in out and out.count(" slot ") >= 1
    # ports are free again
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 25020))
    sock.close()


def test_same_seed_same_moves_same_mission_over_mavlink(small) -> None:
    """An episode of the training environment, replayed move by move through MAVLink guided
    targets, gives the same C(t), R(t) and D_n(t) in the simulator, slot by slot."""
    seed = 5
    ref = World(small, 1, seed=seed)
    p = make_planner("lawnmower")
    p.reset(ref)
    plan, trace = [], []
    while not ref.done[0] and len(plan) < 30:
        acts = p.act(ref)
        before = ref.state.cell[0].copy()
        ref.step(acts)
        plan.append(np.where((ref.state.cell[0] != before).any(1)[:, None], ref.state.cell[0], -1))
        trace.append((ref.state.coverage[0], ref.state.comm_ratio[0], ref.state.gu_data[0].copy()))
    grid = Grid.from_mission(small)
    sim = SimulatedWorld(small, speedup=50, seed=seed, base_port=25040, base_client_port=25050,
                         zenoh_listen=("tcp/127.0.0.1:27540",), clock=False)  # fmt: skip
    with sim:
        links = [VehicleLink(f"udpout:127.0.0.1:{25040 + i}", i + 1).start() for i in range(2)]
        try:
            for link in links:
                assert link.arm() == 0 and link.takeoff(small.mission.origin.altitude_m + 50.0) == 0
            assert _wait(lambda: sim.positions()[1].all(), 20.0)
            for k, targets in enumerate(plan):
                for i, (r, c) in enumerate(targets):
                    if r >= 0:
                        links[i].goto(*grid.cell_center_wgs84(int(r), int(c), small.uav.altitude_m))

                def arrived(targets=targets):
                    """Every moving vehicle is over its target cell's centre (and has photographed it)."""
                    for i, (r, c) in enumerate(targets):
                        s = sim.fleet[i].state()
                        x, y = grid.cell_center_local(int(r), int(c))
                        if r >= 0 and np.hypot(s.x_m - x, s.y_m - y) > 1.0:
                            return False
                    return True

                assert _wait(arrived, 5.0), f"slot {k + 1}: vehicles did not arrive"
                st = sim.close_slot()
                cov, comm, data = trace[k]
                assert st["slot"] == k + 1
                assert abs(st["coverage"] - cov) < 1e-12, f"slot {k + 1}"
                assert np.allclose(sim.gu.world.state.gu_data[0], data, rtol=0, atol=1e-3), f"slot {k + 1}"
                assert abs(sim.gu.world.state.comm_ratio[0] - comm) < 1e-9
        finally:
            for link in links:
                link.stop()
    assert len(plan) >= 10


def test_garbage_and_stale_gu_payloads_never_reach_the_state(small) -> None:
    """Random bytes, wrong versions, out-of-range values and old slots are refused and counted."""
    from planner.intake import Intake
    from planner.state import MissionState

    keys = Keys("small")
    state = MissionState(small, [1, 2])
    good = GuReport(gu=3, slot=7, x_m=120.0, y_m=40.0, lat=47.4, lon=8.5, data_bits=5e7, serving_sysid=1, gain=1e-9)
    with open_session(listen=["tcp/127.0.0.1:27560"]) as a, open_session(connect=["tcp/127.0.0.1:27560"]) as b:
        intake = Intake(a, keys).start()
        try:
            time.sleep(0.3)
            pub = b.declare_publisher(keys.gu_report(3))
            rng = np.random.default_rng(0)
            bad = [bytes(rng.integers(0, 256, n, dtype=np.uint8)) for n in (0, 1, 17, 300)]
            bad += [b"{}", b"[]", b'{"v": 2, "kind": "gu"}', b"null", b'{"v": 1, "kind": "gu", "gu": -1}']
            bad += [good.model_copy(update={"x_m": float("nan")}).model_dump_json().encode()]
            bad += [good.model_dump_json().replace('"slot":7', '"slot":7,"extra":1').encode()]
            for payload in bad:
                pub.put(payload)
            pub.put(good.model_dump_json().encode())
            pub.put(good.model_copy(update={"slot": 5, "data_bits": 1.0}).model_dump_json().encode())  # stale
            pub.put(good.model_copy(update={"x_m": 9999.0}).model_dump_json().encode())  # outside the area
            assert _wait(lambda: intake.received["gu"] >= len(bad) + 3, 5.0)
            for kind, msg in intake.drain():
                assert kind == "gu"
                state.apply_gu(msg)
            pub.undeclare()
        finally:
            intake.stop()
    assert intake.decoder.total == len(bad)
    assert state.refused["stale_gu"] == 1 and state.refused["gu_out_of_range"] == 1
    assert state.gu_data[3] == 5e7 and state.gu_slot[3] == 7 and tuple(state.gu_pos[3]) == (120.0, 40.0)
    untouched = np.delete(np.arange(10), 3)
    assert (state.gu_data[untouched] == 1e8).all() and not state.gu_reported[untouched].any()


@pytest.fixture(autouse=True)
def _no_leftover_threads():
    before = set(threading.enumerate())
    yield
    assert _wait(lambda: not [t for t in threading.enumerate() if t not in before and not t.daemon], 5.0)
