"""The layering of the software vehicles: the personalities are siblings over a shared base.

``sim_bridge.vehicles.vehicle`` (the autopilot-neutral MAVLink vehicle) imports neither personality,
``sim_bridge.vehicles.px4`` and ``sim_bridge.vehicles.ardupilot`` import each other not at all, and only the fleet
builder (``sim_bridge.vehicles.fleet``) sees both. Each import runs in a fresh interpreter, so what
another test imported does not count.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.vehicles.ardupilot import ArduCopterUav
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.vehicles.vehicle import MavlinkVehicle

ROOT = Path(__file__).resolve().parents[1]
PERSONALITIES = ("sim_bridge.vehicles.px4", "sim_bridge.vehicles.ardupilot")


def _imported_by(module: str) -> set[str]:
    """The sim_bridge modules that importing ``module`` loads, in a fresh interpreter."""
    code = f"import sys, {module}; print(' '.join(m for m in sys.modules if m.startswith('sim_bridge')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return set(out.stdout.split())


@pytest.mark.parametrize(
    ("module", "absent"),
    [
        (
            "sim_bridge.vehicles.vehicle",
            {"sim_bridge.vehicles.px4", "sim_bridge.vehicles.ardupilot", "sim_bridge.vehicles.fleet"},
        ),
        ("sim_bridge.vehicles.px4", {"sim_bridge.vehicles.ardupilot", "sim_bridge.vehicles.fleet"}),
        ("sim_bridge.vehicles.ardupilot", {"sim_bridge.vehicles.px4", "sim_bridge.vehicles.fleet"}),
    ],
)
def test_a_layer_does_not_import_what_is_beside_or_above_it(module: str, absent: set[str]) -> None:
    loaded = _imported_by(module)
    assert module in loaded and "sim_bridge.vehicles.vehicle" in loaded
    assert not loaded & absent, f"{module} imports {sorted(loaded & absent)}"


def test_the_fleet_builder_sees_both_personalities() -> None:
    assert set(PERSONALITIES) <= _imported_by("sim_bridge.vehicles.fleet")


def test_the_personalities_are_siblings_over_an_abstract_base() -> None:
    assert Px4Uav.__bases__ == (MavlinkVehicle,) and ArduCopterUav.__bases__ == (MavlinkVehicle,)
    assert not issubclass(ArduCopterUav, Px4Uav) and not issubclass(Px4Uav, ArduCopterUav)
    with pytest.raises(TypeError, match="abstract"):
        MavlinkVehicle(None)  # type: ignore[abstract]
