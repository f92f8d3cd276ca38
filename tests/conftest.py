"""Shared fixtures: the shipped missions and a way to derive variants of them."""

from __future__ import annotations

import copy
import time
import tomllib
from pathlib import Path

import pytest

from sim_bridge.mission import Mission, mission_from_dict

ROOT = Path(__file__).resolve().parents[1]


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

    Parametrise indirectly with (base MAVLink port, zenoh port, seed) to run beside another one."""
    from planner.demo import start_simulator, stop_process

    base, zport, seed = request.param if hasattr(request, "param") else (25400, 27610, 0)
    proc = start_simulator(str(MISSIONS / "small.toml"), 50, seed, base, zport)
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
