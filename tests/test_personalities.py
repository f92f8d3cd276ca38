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


@pytest.mark.parametrize("base", [20000, 35000, 50000])
@pytest.mark.parametrize("n", [1, 2, 24, 100, 200])
def test_a_moved_fleet_keeps_its_port_groups_apart_inside_the_band(base: int, n: int) -> None:
    """Away from PX4's 14580, a fleet of up to 200 vehicles on base B has its API links, their
    clients, its GCS and onboard links, their far ends and a demo's zenoh (B + 900) on ports that
    never coincide, all within [B - 1000, B + 1000]: two simulators 2,000 apart never meet."""
    from sim_bridge.vehicles.px4 import port_layout

    lay = port_layout(base)
    groups = [
        {base + i for i in range(n)},
        {lay["base_client_port"] + i for i in range(n)},
        {lay["base_gcs_port"] + i for i in range(n)},
        {lay["base_onboard_port"] + i for i in range(n)},
        {lay["base_onboard_client_port"] + i for i in range(n)},
        {lay["gcs_client_port"]},
        {base + 900},
    ]
    every = set().union(*groups)
    assert len(every) == sum(map(len, groups))  # no port in two groups
    assert base - 1000 <= min(every) and max(every) <= base + 1000


def test_at_px4s_base_the_fleet_has_px4_sitls_own_ports() -> None:
    """At 14580 a software fleet is where PX4 SITL's would be: clients 14540 + i, GCS links
    18570 + i streaming to 14550, onboard links 14280 + i sending to 14030 + i."""
    from sim_bridge.vehicles.px4 import port_layout

    assert port_layout(14580) == {"base_client_port": 14540, "base_gcs_port": 18570, "gcs_client_port": 14550,
                                  "base_onboard_port": 14280, "base_onboard_client_port": 14030}  # fmt: skip
