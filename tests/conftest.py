"""Shared fixtures: the shipped missions and a way to derive variants of them."""

from __future__ import annotations

import copy
import importlib.util
import time
import tomllib
from pathlib import Path

import pytest

from sim_bridge.world.mission import Mission, mission_from_dict

ROOT = Path(__file__).resolve().parents[1]


def serve_mission(mission: Mission, base: int, zport: int, tmp_path: Path, planner=None, during=None,
                  timeout: float = 120.0, land: bool = True, **options):  # fmt: skip
    """The planner service, in this process, flying the vehicles on ``base``.. (zenoh on
    ``zport``) to the end with the shipped policy, or ``planner``; ``during(svc)`` runs in this
    thread while the mission flies (the pilot, the radio cut); ``land=False`` returns once the
    mission is over, without waiting for the fleet to land. Returns the service and its summary."""
    import threading

    from planner.service import Keys, PlannerService, ServiceOptions
    from planner.store import Store
    from policies.learner import checkpoint
    from sim_bridge.bus.contract import open_session

    agent = planner if planner is not None else checkpoint.load_policy(checkpoint.shipped(mission), mission)[0]
    result: dict = {}
    with open_session(connect=[f"tcp/127.0.0.1:{zport}"]) as session:
        vehicles = {i + 1: f"udpout:127.0.0.1:{base + i}" for i in range(mission.uav.count)}
        store = Store(tmp_path / "m.sqlite", mission)
        svc = PlannerService(mission, agent, session, vehicles, store, ServiceOptions(slot_timeout_s=30, **options),
                             keys=Keys(mission.mission.name))  # fmt: skip
        svc.start()
        t = threading.Thread(target=lambda: result.update(s=svc.run()), daemon=True)
        t.start()
        try:
            if during is not None:
                during(svc)
            t.join(timeout=timeout)
            if land:
                svc.wait_landed()
        finally:
            svc.stop_event.set()
            t.join(timeout=10)
            svc.close()
            store.close()
    assert "s" in result, "the service did not finish"
    return svc, result["s"]


def wait_until(pred, timeout: float, poll: float = 0.02) -> bool:
    """Poll ``pred`` until it holds or ``timeout`` passes (tests wait on events, not on luck)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return pred()


MISSIONS = ROOT / "missions"


def mission_dict(name: str = "paper-default") -> dict:
    return tomllib.loads((MISSIONS / f"{name}.toml").read_text())


def variant(name: str = "paper-default", **sections: dict) -> Mission:
    """A shipped mission with some keys replaced, e.g. ``variant(users={"count": 1})``."""
    d = copy.deepcopy(mission_dict(name))
    for section, values in sections.items():
        d[section].update(values)
    return mission_from_dict(d, source=f"<{name} variant>")


@pytest.fixture(scope="session")
def paper() -> Mission:
    return variant("paper-default")


@pytest.fixture(scope="session")
def small() -> Mission:
    return variant("small")


@pytest.fixture
def sim_small(request):
    """`planner sim` on the small mission in its own process; stopped (SIGINT) afterwards.

    Parametrise indirectly with (base MAVLink port, zenoh port, seed) to run beside another one,
    or (base, zenoh port, seed, True) for a simulator in lockstep (``planner sim --lockstep``), or
    (base, zenoh port, seed, [more `planner sim` arguments])."""
    from planner.demo import start_simulator, stop_process

    base, zport, seed, *more = request.param if hasattr(request, "param") else (25400, 27610, 0)
    extra = (["--lockstep"] if more[0] is True else list(more[0])) if more else None
    proc = start_simulator(str(MISSIONS / "small.toml"), 50, seed, base, zport, extra)
    yield base, zport, seed
    out = stop_process(proc)
    assert proc.returncode == 130, out[-2000:]  # stopped by SIGINT, as by Ctrl-C


def wait_for_slot(db, slot: int, timeout: float = 60.0) -> bool:
    """Wait until the service's database ``db`` holds ``slot`` (it may not exist yet)."""
    import sqlite3
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with sqlite3.connect(db) as c:
                if (c.execute("SELECT MAX(slot) FROM slots").fetchone()[0] or 0) >= slot:
                    return True
        except sqlite3.OperationalError:  # not created yet
            pass
        time.sleep(0.05)
    return False


#: Modules that may run beside the others (``make test``: ``pytest -n 2``, pytest-xdist):
#: those that open no socket and start no simulator (test by test), and those whose loopback
#: ports meet no other module's (module by module). Measured, not guessed: every bind, connect
#: and sendto of the tests and of the processes they start (a ``sitecustomize`` wrapping
#: ``socket.socket``, under the ``PYTEST_CURRENT_TEST`` of the test that started the process),
#: with every port literal of the module for what zenoh and MAVSDK open natively
#: (docs/BENCHMARKS.md, "The suite on two workers"). The other modules share ports with one
#: another (a simulator's clients lie 700 above its base, its PX4 GCS ports 500 above; the
#: README's walk-through uses PX4's and zenoh's defaults), so they run together on one worker,
#: in file order. A new module joins them until it is listed here.
NO_SOCKETS = frozenset(
    [
        *("bound_validity", "compare", "decide", "env", "fast_decide", "fast_world", "geo", "gu_sim", "hdwdrl"),
        *("lookahead", "mission", "mobility", "observation", "optimum", "physics", "policy", "properties"),
        *("reference", "scenarios", "teacher", "torchrl_example", "training", "world", "cli", "airspace", "improve"),
        "camera",
        "personalities",
        "docs",
        "generator",
        "general_obs",
        "general_policy",
        "general_training",
    ]
)
#: Loopback modules on ports no other module uses (Ray's, test_sweep, are chosen natively: not
#: listed). Their own tests reuse their ports, so each module stays on one worker, in order.
OWN_PORTS = frozenset(
    [
        *("service_modes", "chaos", "chaos_cli", "mission_autopilots", "mavsdk_server_vehicle", "vehicle_failsafe"),
        *("stall_guard", "signing", "sim", "mission_lossy", "vehicle_protocol", "vehicle_fuzz", "web", "lockstep"),
        *("firmware_errors", "firmware_missions", "firmware_conformance"),
    ]
)


def worker_scope(nodeid: str) -> str:
    """What must run on one worker, in order: a loopback module on ports of its own as a whole, the
    modules that share ports all together, a test that opens no socket alone."""
    name = Path(nodeid.split("::", 1)[0]).stem.removeprefix("test_")
    if name in NO_SOCKETS:
        return nodeid
    return f"module {name}" if name in OWN_PORTS else "shared-ports"


if importlib.util.find_spec("xdist") is not None:  # a hook pytest only knows with pytest-xdist

    def pytest_xdist_make_scheduler(config, log):
        """The scopes, given to xdist's scope scheduler directly: with pytest-xdist 3.8, ``--dist
        loadgroup`` rewrites ``item._nodeid``, which pytest 9 no longer reads (its groups were
        ignored), and one hook is simpler than a marker in every module anyway."""
        from xdist.scheduler import LoadScopeScheduling

        class PortScopes(LoadScopeScheduling):
            def _split_scope(self, nodeid: str) -> str:
                return worker_scope(nodeid)

        return PortScopes(config, log)
