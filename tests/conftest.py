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
