"""The planner service end to end: real MAVLink, real zenoh, separate processes, faults."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import pytest
from conftest import MISSIONS, ROOT, wait_for_slot, wait_until

from planner.demo import start_simulator, stop_process
from planner.service import PlannerService, ServiceOptions
from planner.store import Store
from policies.learner import checkpoint
from policies.learner.hdwdrl import LearnedPlanner
from policies.planners.rollout import run_episodes
from sim_bridge.bus.contract import Keys, open_session
from sim_bridge.simulator import SimulatedWorld

SMALL = str(MISSIONS / "small.toml")
PAPER = str(MISSIONS / "paper-default.toml")


def serve(mission: str, base_port: int, zport: int, db, *extra: str, timeout: float = 120) -> subprocess.Popen:
    n = 2 if mission == SMALL else 6
    cmd = [sys.executable, "-m", "planner.cli", "serve", "--mission", mission, "--json", "--db", str(db),
           "--zenoh", f"tcp/127.0.0.1:{zport}", "--slot-timeout", "30",
           "--vehicles", *[f"udpout:127.0.0.1:{base_port + i}" for i in range(n)], *extra]  # fmt: skip
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip


def finish(proc: subprocess.Popen, timeout: float = 120) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode in (0, 1), err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.parametrize("sim_small", [(25400, 27610, 0, True)], indirect=True)
def test_small_mission_end_to_end(sim_small, tmp_path) -> None:
    """Simulator (in lockstep) and service as separate processes over MAVLink and zenoh: the fleet
    takes off, completes both thresholds in the slot the world model does for the seed, returns
    home and lands; the summary says so, with no late leg and no missed photo."""
    from sim_bridge.world.mission import load_mission

    base, zport, seed = sim_small
    s = finish(serve(SMALL, base, zport, tmp_path / "m.sqlite", "--lockstep", "--fallback", "none"))
    small = load_mission(SMALL)
    agent, _ = checkpoint.load_policy(checkpoint.shipped(small), small)
    model = run_episodes(small, LearnedPlanner(agent, small), 1, seed)
    assert s["success"] and s["completion_slot"] == int(model.completion_slot[0])
    assert s["coverage"] == pytest.approx(float(model.coverage[0]), abs=1e-12)
    assert s["communication"] == pytest.approx(float(model.communication[0]), abs=1e-9)
    assert s["late_legs"] == 0 and s["missed_photos"] == 0
    assert s["lost_vehicles"] == []
    assert all(e > 0 for e in s["energy_used_j"].values())
    db = sqlite3.connect(tmp_path / "m.sqlite")
    assert db.execute("SELECT COUNT(DISTINCT slot) FROM decisions").fetchone()[0] >= 9
    # C >= 0.8 is 20 of the 25 cells; the last slot's photos (one per UAV) may still be on their way
    # when the service checks the simulator's claim against what it has seen (docs/RELIABILITY.md)
    assert db.execute("SELECT COUNT(*) FROM coverage").fetchone()[0] >= 20 - 2


def test_paper_mission_demo(tmp_path) -> None:
    """`planner demo` flies the paper's mission with the shipped policy to both thresholds, keeps
    the separation floor, brings every vehicle back to the ground at its home with battery to
    spare, and leaves nothing running."""
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--base-port", "25450", "--zenoh", "tcp/127.0.0.1:27620",
           "--out", str(tmp_path)]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    assert "T = " in p.stdout and "thresholds NOT met" not in p.stdout
    assert " 0 breaches of 20 m / 5 m" in p.stdout, p.stdout
    landed = re.search(r"landed at home: (\d+) of (\d+) vehicles; least battery left (\d+) %", p.stdout)
    assert landed and landed[1] == landed[2] == "6" and int(landed[3]) >= 10, p.stdout
    assert (tmp_path / "paper-default-flight.png").stat().st_size > 10_000
    ps = subprocess.run(["pgrep", "-f", "planner.cli sim .*25450"], capture_output=True, text=True)
    assert ps.stdout.strip() == ""


#: Appended to tests/portmap.py's socket logger: the port the OS gave each socket that sent or
#: connected before it was bound. A peer's reply goes to that port (the vehicles answer whoever
#: spoke to them): the OS's choice, not a port the demo picked.
OS_CHOSEN = """
def _own(name):
    orig = getattr(socket.socket, name)
    def f(self, *a):
        try:
            fresh = self.getsockname()[1] == 0
        except OSError:
            fresh = False
        r = orig(self, *a)
        if fresh:
            with open(_LOG, "a") as out:
                out.write("- ephemeral %d\\n" % self.getsockname()[1])
        return r
    setattr(socket.socket, name, f)
for _n in ("connect", "sendto"):
    _own(_n)
"""


def test_a_demo_on_its_own_base_port_keeps_to_the_band_around_it(tmp_path) -> None:
    """`planner demo --base-port 35000`: every port its processes (the simulator with strict PX4
    vehicles, their GCS and onboard links, the telemetry bridge, the service, zenoh) bind, listen
    on, connect to or send to lies within 1,000 of the base (the clients from the base + 700 on,
    one each), so two demos on bases 2,000 apart never meet and none lands on QGroundControl's
    port or PX4's own. Python's sockets are recorded as they are used (a sitecustomize, as
    tests/portmap.py does); zenoh's, opened in Rust, are listed from the processes while the
    mission flies (psutil). The ports the OS picks for a socket that sends first (the far end of
    each link) are the OS's, not the demo's: not counted."""
    import psutil
    from portmap import LOGGER

    base = 35000
    lo, hi = base - 1000, base + 1000  # the criterion's band, every UAV's ports inside it
    (tmp_path / "sitecustomize.py").write_text(LOGGER + OS_CHOSEN)
    log = tmp_path / "ports.log"
    path = f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"
    env = {**os.environ, "PORTMAP_LOG": str(log), "PYTHONPATH": path}
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", SMALL, "--base-port", str(base), "--speedup", "20",
           "--out", str(tmp_path / "out")]  # fmt: skip
    demo = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    listening: set[int] = set()
    connected: set[tuple[int, int]] = set()
    try:
        while demo.poll() is None:
            with contextlib.suppress(psutil.Error):
                procs = [psutil.Process(demo.pid), *psutil.Process(demo.pid).children(recursive=True)]
                for proc in procs:
                    for c in proc.net_connections(kind="tcp"):
                        if c.status == psutil.CONN_LISTEN:
                            listening.add(c.laddr.port)
                        elif c.raddr:
                            connected.add((c.laddr.port, c.raddr.port))
            time.sleep(0.2)
    finally:
        out = stop_process(demo, timeout=60)
    assert demo.returncode == 0, out[-3000:]
    rows = [line.split() for line in log.read_text().splitlines()]
    os_chosen = {int(port) for _, kind, port in rows if kind == "ephemeral"}
    python = {int(port) for _, kind, port in rows if kind != "ephemeral"} - os_chosen
    assert python and listening and connected, (python, listening, connected)
    outside = sorted(p for p in python | listening if not lo <= p <= hi)
    assert not outside, f"ports outside {lo}-{hi}: {outside}"
    assert all(lo <= a <= hi or lo <= b <= hi for a, b in connected), connected  # one end is the demo's
    assert base + 900 in listening  # zenoh, without --zenoh, at the base + 900
    api, clients, gcs, onboard = {base, base + 1}, {base + 700, base + 701}, {base + 500, base + 501}, {base - 300}
    assert api | clients | gcs | onboard | {base - 30, base - 550} <= python  # with GCS and onboard far ends


def test_served_missions_agree_with_evaluate(tmp_path) -> None:
    """Same policy, same seeds, three missions flown at once (a loaded machine): in lockstep each
    flown mission's T, C(T) and R(T) are exactly `planner evaluate`'s."""
    from sim_bridge.world.mission import load_mission

    small = load_mission(SMALL)
    agent, _ = checkpoint.load_policy(checkpoint.shipped(small), small)
    seeds = (11, 12, 13)
    sims = [start_simulator(SMALL, 10, seed, 25500 + 20 * k, 27630 + k, ["--lockstep"]) for k, seed in enumerate(seeds)]
    procs: list[subprocess.Popen] = []
    try:
        procs = [serve(SMALL, 25500 + 20 * k, 27630 + k, tmp_path / f"{seed}.sqlite", "--lockstep", "--fallback",
                       "none") for k, seed in enumerate(seeds)]  # fmt: skip
        served = [finish(p) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for proc in sims:
            stop_process(proc)
    for seed, s in zip(seeds, served, strict=True):
        r = run_episodes(small, LearnedPlanner(agent, small), 1, seed)
        assert s["success"] and s["completion_slot"] == int(r.completion_slot[0]), (seed, s["completion_slot"])
        assert s["coverage"] == pytest.approx(float(r.coverage[0]), abs=1e-12)
        assert s["communication"] == pytest.approx(float(r.communication[0]), abs=1e-9)


#: In lockstep the vehicles hold while no planner answers (up to 120 s here, for a loaded machine):
#: a restart costs them no battery, as it would not cost a real fleet hovering for a few seconds,
#: where free-running at 50x a 20 s restart is 1,000 s of hover.
@pytest.mark.parametrize("sim_small", [(25400, 27610, 0, ["--lockstep", "--lockstep-timeout", "120"])],
                         indirect=True)  # fmt: skip
@pytest.mark.parametrize("when", ["slot-saved", "mid-slot"])
def test_killed_planner_resumes_without_losing_anything(sim_small, tmp_path, when: str) -> None:
    """kill -9 of the service mid-mission (just after a slot was saved, or while a slot flies:
    decided and commanded, not yet photographed): restarted on the same database, it keeps every
    cell and user report it had, counts no cell twice, finishes the mission in the slot an
    unkilled run of the seed does (the world model's T: in lockstep the world waited for it), and
    the database has every slot of the mission, each with its decision."""
    from sim_bridge.world.mission import load_mission

    base, zport, seed = sim_small
    db = tmp_path / "m.sqlite"
    proc = serve(SMALL, base, zport, db, "--lockstep", "--fallback", "none")
    try:
        assert wait_for_slot(db, 3)
        if when == "mid-slot":  # the next slot's decision written ahead, its slot not yet saved
            assert wait_until(lambda: _commanded_unsaved(db), 60, poll=0.005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    with sqlite3.connect(db) as c:
        before = set(c.execute("SELECT row, col FROM coverage").fetchall())
        slots_before = c.execute("SELECT MAX(slot) FROM slots").fetchone()[0]
        data_before = dict(c.execute("SELECT gu, data_bits FROM users").fetchall())
    assert slots_before >= 3 and len(before) >= 4
    refused = subprocess.run([sys.executable, "-m", "planner.cli", "serve", "--mission", SMALL, "--db", str(db)],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert refused.returncode == 2 and "--resume" in refused.stderr  # never resumed by accident
    s = finish(serve(SMALL, base, zport, db, "--resume", "--lockstep", "--fallback", "none"))
    with sqlite3.connect(db) as c:
        after = set(c.execute("SELECT row, col FROM coverage").fetchall())
        data_after = dict(c.execute("SELECT gu, data_bits FROM users").fetchall())
        dup = c.execute("SELECT COUNT(*) - COUNT(DISTINCT row || ',' || col) FROM coverage").fetchone()[0]
        slots = [k for (k,) in c.execute("SELECT slot FROM slots ORDER BY slot")]
        decided = [k for (k,) in c.execute("SELECT DISTINCT slot FROM decisions ORDER BY slot")]
    assert before <= after and dup == 0
    assert all(data_after[g] <= data_before[g] for g in data_before)
    assert s["success"] and s["coverage"] >= 0.8, s
    small = load_mission(SMALL)
    agent, _ = checkpoint.load_policy(checkpoint.shipped(small), small)
    model = run_episodes(small, LearnedPlanner(agent, small), 1, seed)
    assert s["completion_slot"] == int(model.completion_slot[0]), (s["completion_slot"], model.completion_slot)
    T = s["completion_slot"]
    assert slots == list(range(T + 1)) and decided == list(range(T)), (slots, decided)
    assert s["missed_slots"] == 0 and s["missed_photos"] == 0, s
    cmd = [sys.executable, "-m", "planner.cli", "serve", "--mission", SMALL, "--db", str(db), "--resume"]
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "completed at slot" in again.stderr


def _commanded_unsaved(db) -> bool:
    """A slot decided and commanded (its write-ahead decision) that is not yet saved."""
    with sqlite3.connect(db) as c:
        decided = c.execute("SELECT MAX(slot) FROM commands").fetchone()[0]
        saved = c.execute("SELECT MAX(slot) FROM slots").fetchone()[0]
    return decided is not None and saved is not None and decided > saved


#: At 10x, not 50x: the world's clock runs on while the planner restarts, and a restart beside
#: busy loops took 7 s of wall time, 62 slot lengths of battery at 50x (the fleet then had to
#: come home before the mission could end); at 10x it is 12.
@pytest.mark.parametrize("sim_small", [(25400, 27610, 0, ["--speedup", "10"])], indirect=True)
def test_a_killed_planner_does_not_stop_the_free_running_world(sim_small, tmp_path) -> None:
    """Free-running (real vehicles' time), kill -9 of the service: the simulated world does not
    wait for a planner that is gone; its slots go on closing on its own clock (one every three
    slot lengths), as the vehicles' batteries go on draining, until a planner comes back. The
    resumed service says which slots closed without it (recorded as missed, in the database
    without a decision) and finishes the mission with every slot in its database."""
    from sim_bridge.bus.contract import Decoder, Status

    base, zport, _ = sim_small
    db = tmp_path / "m.sqlite"
    proc = serve(SMALL, base, zport, db)
    dec = Decoder()
    slots: list[tuple[float, int]] = []

    def heard(sample) -> None:  # zenoh's thread: append only
        st = dec.decode(sample.payload.to_bytes(), Status)
        if st is not None and st.source != "planner":
            slots.append((time.monotonic(), st.slot))

    with open_session(connect=[f"tcp/127.0.0.1:{zport}"]) as session:
        sub = session.declare_subscriber(Keys("small").status, heard)
        try:
            assert wait_for_slot(db, 3)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
            killed = time.monotonic()
            # the token's end reaches the simulator within zenoh's lease (10 s by default); three
            # slot lengths at 10x are 1.8 s: three more slots within 10 + 5.3 s, well before the
            # 30 s a waiting simulator would give a silent planner
            assert wait_until(lambda: sum(t > killed for t, _ in slots) >= 3, 25.0), slots[-5:]
        finally:
            sub.undeclare()
            if proc.poll() is None:
                proc.kill()
    s = finish(serve(SMALL, base, zport, db, "--resume"))
    with sqlite3.connect(db) as c:
        saved = [k for (k,) in c.execute("SELECT slot FROM slots ORDER BY slot")]
        decided = {k for (k,) in c.execute("SELECT DISTINCT slot FROM decisions")}
        missed = c.execute("SELECT detail FROM events WHERE kind = 'slots_missed'").fetchall()
    assert s["success"] and s["missed_slots"] >= 2 and len(missed) == 1, (s, missed)
    assert saved == list(range(saved[-1] + 1)), saved  # every slot, decided or missed
    assert len(set(saved[:-1]) - decided) == s["missed_slots"], (saved, decided)


def test_a_lost_vehicle_is_replanned_around(paper, tmp_path) -> None:
    """One of six vehicles goes silent mid-mission: it is marked lost within seconds and the
    other five still photograph at least 80 % of the area."""
    agent, _ = checkpoint.load_policy(checkpoint.shipped(paper), paper)
    sim = SimulatedWorld(paper, speedup=25, seed=3, base_port=25600, base_client_port=25700,
                         zenoh_listen=("tcp/127.0.0.1:27650",))  # fmt: skip
    with sim, open_session(connect=["tcp/127.0.0.1:27650"]) as session:
        vehicles = {i + 1: f"udpout:127.0.0.1:{25600 + i}" for i in range(6)}
        store = Store(tmp_path / "m.sqlite", paper)
        svc = PlannerService(paper, agent, session, vehicles, store, ServiceOptions(slot_timeout_s=30),
                             keys=Keys("paper-default"))  # fmt: skip
        svc.start()
        result = {}
        t = threading.Thread(target=lambda: result.update(s=svc.run()))
        t.start()
        try:
            assert _wait(lambda: svc.last_slot >= 5, 60)
            sim.fleet[3].stop()  # UAV 4: radio silence, mid-air
            killed = time.monotonic()
            assert _wait(lambda: svc.state.uavs[4].lost, 10)
            assert time.monotonic() - killed < 6
            t.join(timeout=120)
        finally:
            svc.stop_event.set()
            t.join(timeout=10)
            svc.close()
            store.close()
    s = result["s"]
    assert 4 in s.lost_vehicles
    assert s.coverage >= 0.8
    assert svc.state.captured.mean() >= 0.8


def _wait(pred, timeout: float) -> bool:
    return wait_until(pred, timeout, poll=0.05)


def test_mission_that_does_not_match_the_policy_is_refused(tmp_path) -> None:
    p = subprocess.run([sys.executable, "-m", "planner.cli", "serve", "--mission", SMALL, "--policy",
                        str(checkpoint.SHIPPED_DIR / "paper-default-hdwdrl.pt"), "--db", str(tmp_path / "x.sqlite")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "trained on mission 'paper-default'" in p.stderr


@pytest.mark.parametrize("sim_small", [(26800, 28060, 0)], indirect=True)
def test_served_mission_writes_a_flight_log_per_vehicle(sim_small, tmp_path) -> None:
    """Next to its database the service leaves one .tlog per vehicle, as QGroundControl and
    MAVProxy write them: pymavlink reads back the vehicle's heartbeats and positions and the
    planner's own commands, in time order."""
    from pymavlink import mavutil

    base, zport, _ = sim_small
    s = finish(serve(SMALL, base, zport, tmp_path / "m.sqlite"))
    assert s["success"]
    for sysid in (1, 2):
        log = mavutil.mavlink_connection(str(tmp_path / f"small-uav{sysid}.tlog"))
        seen: dict[tuple[str, int], int] = {}
        stamps = []
        while (m := log.recv_match()) is not None:
            seen[(m.get_type(), m.get_srcSystem())] = seen.get((m.get_type(), m.get_srcSystem()), 0) + 1
            stamps.append(m._timestamp)
        assert seen.get(("HEARTBEAT", sysid), 0) >= 3 and seen.get(("GLOBAL_POSITION_INT", sysid), 0) >= 10
        planner_sent = {t for (t, src), n in seen.items() if src != sysid}
        assert {"HEARTBEAT", "COMMAND_LONG"} <= planner_sent or {"HEARTBEAT", "COMMAND_INT"} <= planner_sent
        assert stamps == sorted(stamps) and stamps[-1] - stamps[0] > 1.0
        # the flight plot's track: the whole flight, from the ground to mission height and back down
        from planner.demo import tlog_track
        from sim_bridge.world.geo import Grid
        from sim_bridge.world.mission import load_mission

        small = load_mission(SMALL)
        track = tlog_track(tmp_path / f"small-uav{sysid}.tlog", sysid, Grid.from_mission(small))
        assert track[0, 3] < 2.0 and track[:, 3].max() > small.uav.altitude_m - 2.0 and track[-1, 3] < 2.0
