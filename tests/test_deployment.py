"""Across hosts through zenoh routers: two federated routers stand in for two sites.

The simulator (or the vehicles' bridges) is a client of site A's router, the planner a client of
site B's; the shipped deploy/*.json5 files are used as written, with only their loopback ports
moved to free ones. Key prefixes keep two missions apart on one zenoh network.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from conftest import MISSIONS, ROOT

from planner.demo import stop_process
from sim_bridge.bus.contract import Keys, Status, encode, open_session

SMALL = str(MISSIONS / "small.toml")
DEPLOY = ROOT / "deploy"
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def _config(tmp_path: Path, name: str, port_a: int, port_b: int) -> str:
    """A deploy/ file with the sites' ports 7501 / 7502 moved to ``port_a`` / ``port_b``."""
    text = (DEPLOY / name).read_text().replace(":7501", f":{port_a}").replace(":7502", f":{port_b}")
    out = tmp_path / name
    out.write_text(text)
    return str(out)


def _planner(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "planner.cli", *args], cwd=ROOT, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip


@contextmanager
def _routers(config_a: str, config_b: str):
    """`planner router` processes from the two router files; stopped by Ctrl-C at the end."""
    routers = [_planner("router", "--zenoh-config", c) for c in (config_a, config_b)]
    try:
        for r in routers:
            line = r.stdout.readline()
            assert line.startswith("zenoh router "), line
        yield
    finally:
        for r in routers:
            out = stop_process(r)
            assert r.returncode == 130, out  # Ctrl-C: stopped cleanly


@pytest.fixture
def two_sites(tmp_path):
    """Routers of site A and site B (B connected to A), as `planner router` processes."""
    a, b = 27951, 27952
    with _routers(*(_config(tmp_path, f"router-site-{s}.json5", a, b) for s in "ab")):
        yield _config(tmp_path, "client-site-a.json5", a, b), _config(tmp_path, "client-site-b.json5", a, b)


def _fly(site_a: str, site_b: str, base: int, prefix: str, db: Path,
         lockstep: bool = False) -> tuple[subprocess.Popen, subprocess.Popen]:  # fmt: skip
    step = ["--lockstep"] if lockstep else []
    alone = ["--fallback", "none"] if lockstep else []  # as `planner evaluate` flies it
    sim = _planner("sim", "--mission", SMALL, "--speedup", "50", "--base-port", str(base), "--base-client-port",
                   str(base + 40), "--zenoh-config", site_a, "--key-prefix", prefix, *step)  # fmt: skip
    serve = _planner("serve", "--mission", SMALL, "--json", "--db", str(db), "--zenoh-config", site_b,
                     "--key-prefix", prefix, "--slot-timeout", "30", *step, *alone,
                     "--vehicles", *[f"udpout:127.0.0.1:{base + i}" for i in range(2)])  # fmt: skip
    return sim, serve


def _summary(serve: subprocess.Popen) -> dict:
    out, _ = serve.communicate(timeout=180)
    assert serve.returncode == 0, out[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_simulator_and_planner_at_two_sites_through_routers(two_sites, tmp_path) -> None:
    """The simulator at site A and the planner at site B see each other only through the two
    federated routers, and the mission reaches both thresholds."""
    sim, serve = _fly(*two_sites, base=26500, prefix="hdw", db=tmp_path / "m.sqlite")
    try:
        s = _summary(serve)
    finally:
        stop_process(sim)
    assert s["success"] and s["coverage"] >= 0.8 and s["communication"] >= 0.98 and s["lost_vehicles"] == []


def test_two_missions_share_the_routers_without_crosstalk(two_sites, tmp_path) -> None:
    """The same mission flown twice at once on one zenoh network, under two key prefixes: each
    planner sees only its own fleet and users (same mission name, same system ids), and both
    missions complete as they would alone: in lockstep, each in the world model's T for the seed."""
    from planner.fidelity import model_episode
    from sim_bridge.world.mission import load_mission

    flights = [_fly(*two_sites, base=26600 + 100 * k, prefix=f"site{k}", db=tmp_path / f"{k}.sqlite", lockstep=True)
               for k in (1, 2)]  # fmt: skip
    try:
        results = [_summary(serve) for _, serve in flights]
    finally:
        for sim, _ in flights:
            stop_process(sim)
    model = model_episode(load_mission(SMALL), None, None, 0)  # `planner sim`'s default seed
    for s in results:
        assert s["success"] and s["lost_vehicles"] == [] and s["completion_slot"] == model.completion_slot


@pytest.mark.parametrize("tls", [False, True], ids=["passwords", "mutual-tls"])
def test_authenticated_sites_refuse_strangers_and_read_only_observers(tmp_path, tls: bool) -> None:
    """With `planner zenoh-auth --sites` (passwords, or `--tls`: a mission CA and a certificate
    per user), the two routers check every client and their access control: the mission flies
    as before; a client with no credentials gets no link to router B; an observer at site B
    reads the mission's telemetry, but the completions it forges never reach the planner (the
    planner would have disputed them: none is)."""
    proto, (pa, pb) = ("tls", (27963, 27964)) if tls else ("tcp", (27961, 27962))
    a, b = f"{proto}/127.0.0.1:{pa}", f"{proto}/127.0.0.1:{pb}"
    out = tmp_path / "auth"
    gen = subprocess.run([sys.executable, "-m", "planner.cli", "zenoh-auth", "--mission", SMALL, "--out", str(out),
                          "--sites", a, b, *(["--tls"] if tls else [])], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert gen.returncode == 0, gen.stderr
    secret = out / ("router-a.key" if tls else "passwords-site-a.txt")
    assert secret.stat().st_mode & 0o077 == 0
    keys = Keys("small")
    with _routers(str(out / "router-site-a.json5"), str(out / "router-site-b.json5")):
        sim, serve = _fly(str(out / "client-site-a.json5"), str(out / "client-site-b.json5"), base=26950 + 4 * tls,
                          prefix="hdw", db=tmp_path / "m.sqlite")  # fmt: skip
        try:
            with open_session(connect=[b]) as stranger:
                time.sleep(1.0)
                assert list(stranger.info.routers_zid()) == [] and list(stranger.info.peers_zid()) == []
            with open_session(config_file=str(out / "observer-site-b.json5")) as observer:
                heard: list = []
                sub = observer.declare_subscriber(keys.telemetry(), lambda sample: heard.append(1))
                deadline = time.monotonic() + 30
                while not heard and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert heard, "the observer reads nothing"
                for slot in range(1, 40):
                    forged = Status(source="simulator", slot=slot, coverage=1.0, communication=1.0,
                                    completion_slot=slot, uavs=2, users=10)  # fmt: skip
                    observer.put(keys.status, encode(forged))
                    time.sleep(0.02)
                sub.undeclare()
            s = _summary(serve)
        finally:
            stop_process(sim)
    assert s["success"] and s["lost_vehicles"] == [] and s["disputed_completions"] == 0, s
