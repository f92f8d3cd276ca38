"""The one camera rule (sim_bridge.world.camera): what a photo covers, the same for the world model, the
software vehicles and the service. No sockets."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import MISSIONS, ROOT, mission_dict, variant
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.state import MissionState
from sim_bridge.bus.contract import Capture
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.world.camera import CameraRule
from sim_bridge.world.mission import MissionError, load_mission, mission_from_dict

PAPER = load_mission(MISSIONS / "paper-default.toml")
RULE = PAPER.camera  # 90 x 90 degrees at 50 m: a 100 m square footprint over 100 m cells


def test_a_photo_over_a_centre_at_the_mission_height_covers_exactly_that_cell() -> None:
    """2 h tan(45 deg) = 100 m: the footprint is the cell itself, none of its neighbours."""
    assert RULE.half_footprint(50.0) == pytest.approx((50.0, 50.0))
    assert RULE.cells(350.0, 250.0, 50.0) == ((2, 3),)
    assert RULE.overlap(350.0, 250.0, 50.0, 2, 3) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("dx", "dy", "agl", "covers"),
    [
        (5.0, 0.0, 50.0, True),  # 95 m of the 100 m overlap: 0.95 >= 0.9
        (10.0, 0.0, 50.0, True),  # exactly 0.90
        (11.0, 0.0, 50.0, False),  # 0.89
        (4.0, 4.0, 50.0, True),  # 0.96 x 0.96 = 0.9216
        (6.0, 6.0, 50.0, False),  # 0.94 x 0.94 = 0.8836
        (0.0, 0.0, 47.5, True),  # a 95 m footprint: 0.9025 of the cell
        (0.0, 0.0, 47.0, False),  # 94 m: 0.8836
        (0.0, 0.0, 55.0, True),  # the highest a photo may be taken from (1.1 x 50 m)
        (0.0, 0.0, 56.0, False),  # too coarse: a launch layer's photo is not the mission's
        (0.0, 0.0, 0.0, False),  # on the ground
    ],
)
def test_overlap_and_height_decide_by_hand_computed_shares(dx: float, dy: float, agl: float, covers: bool) -> None:
    cells = RULE.cells(150.0 + dx, 150.0 + dy, agl)
    assert (cells == ((1, 1),)) is covers
    assert not covers or len(cells) == 1


@settings(max_examples=300, deadline=None)
@given(
    x=st.floats(-50, 1050),
    y=st.floats(-50, 1050),
    agl=st.floats(0.0, 70.0),
    fov=st.floats(60.0, 120.0),
    overlap=st.floats(0.05, 1.0),
)
def test_cells_are_those_whose_share_reaches_the_overlap(x, y, agl, fov, overlap) -> None:
    """Against a brute force over every cell (and the vectorised mask): a cell is covered exactly
    when the photo is usable and the share of it in the footprint reaches the overlap."""
    rule = CameraRule(100.0, 10, 10, (fov, fov), overlap, 55.0)
    expected = tuple(
        (r, c)
        for r in range(10)
        for c in range(10)
        if rule.usable(agl) and rule.overlap(x, y, agl, r, c) >= overlap - 1e-9
    )
    assert rule.cells(x, y, agl) == expected
    mask = rule.mask(np.array([x]), np.array([y]), np.array([agl]))[0]
    assert tuple(map(tuple, np.argwhere(mask))) == expected


@pytest.mark.parametrize("name", ["paper-default", "small", "large", "clustered", "paper-fleet-band"])
def test_every_shipped_mission_photographs_one_cell_per_slot(name: str) -> None:
    """The world model's capture (the cell a UAV moves to) is the rule's centred case."""
    m = load_mission(MISSIONS / f"{name}.toml")
    assert m.camera.centred_offsets(m.uav.altitude_m) == ((0, 0),)


@pytest.mark.parametrize(
    ("uav", "text"),
    [
        ({"camera_fov_deg": [0.0, 90.0]}, "uav.camera_fov_deg.0: Input should be greater than 0"),
        ({"camera_fov_deg": [90.0, 180.0]}, "uav.camera_fov_deg.1: Input should be less than 180"),
        ({"min_cell_overlap": 0.0}, "uav.min_cell_overlap: Input should be greater than 0"),
        ({"min_cell_overlap": 1.5}, "uav.min_cell_overlap: Input should be less than or equal to 1"),
        ({"max_photo_agl_m": 40.0}, "uav.max_photo_agl_m=40 is below uav.altitude_m=50"),
        ({"camera_fov_deg": [150.0, 150.0], "min_cell_overlap": 0.5}, "covers 9 cells"),
    ],
)
def test_a_broken_camera_in_a_mission_file_is_one_line_naming_the_key(uav: dict, text: str) -> None:
    d = mission_dict("paper-default")
    d["uav"].update(uav)
    with pytest.raises(MissionError) as err:
        mission_from_dict(d, source="bad.toml")
    msg = str(err.value)
    assert msg.startswith("bad.toml: ") and text in msg and "\n" not in msg


def test_the_cli_refuses_a_bad_field_of_view_with_exit_2(tmp_path) -> None:
    text = (MISSIONS / "small.toml").read_text().replace("camera_fov_deg = [", "camera_fov_deg = [190.0, ", 1)
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    p = subprocess.run([sys.executable, "-m", "planner.cli", "bound", "--mission", str(bad)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "uav.camera_fov_deg" in lines[0], p.stderr


def _vehicle(z: float, x: float, y: float) -> Px4Uav:
    uav = Px4Uav(PAPER, 1, strict=True)  # photos only when commanded, as real autopilots
    uav.on_ground, uav.x, uav.y, uav.z = False, x, y, z
    return uav


@pytest.mark.parametrize(("z", "dx", "cells"), [(50.0, 0.0, ((0, 1),)), (50.0, 8.0, ((0, 1),)), (60.0, 0.0, ()),
                                                 (50.0, 20.0, ())])  # fmt: skip
def test_a_software_vehicles_photo_reports_the_cells_of_the_rule(z: float, dx: float, cells) -> None:
    """What a commanded photo (IMAGE_START_CAPTURE) of a software vehicle covers: the rule's cells
    from where and how high it was; a photo from a launch layer 10 m up covers nothing."""
    uav = _vehicle(z, 150.0 + dx, 50.0)
    uav._capture_here()
    (cap,) = uav.captures
    assert cap.cells == cells and cap.covers is bool(cells)
    assert uav.captured_cells == set(cells)


def test_the_services_tally_uses_the_rule_from_the_photos_height() -> None:
    """The service counts a CAMERA_IMAGE_CAPTURED by the rule: its height above the vehicle's home
    (relative_alt, else the AMSL altitude less the home's); too high or off centre: refused."""
    m = variant("small")
    st_ = MissionState(m, [1, 2])
    st_.home_amsl[1] = m.mission.origin.altitude_m + 10.0  # a home 10 m above the origin
    frame = st_.grid.frame
    alt = m.mission.origin.altitude_m + 10.0 + 50.0

    def cap(index: int, rel: float | None, amsl: float = alt, x: float = 150.0) -> Capture:
        la, lo, _ = frame.to_wgs84(x, 50.0, 0.0)
        return Capture(sysid=1, image_index=index, lat=la, lon=lo, alt_m=amsl, time_s=1.0, rel_alt_m=rel)

    assert not st_.apply_capture(cap(0, 62.0))  # a launch layer
    assert not st_.apply_capture(cap(1, 50.0, x=170.0))  # 20 m off centre
    assert st_.refused["capture_off_footprint"] == 2 and not st_.captured[0, 1]
    assert st_.apply_capture(cap(2, None))  # no relative_alt: 60 m AMSL over a home at 10 m
    assert st_.captured[0, 1]
    assert not st_.apply_capture(cap(2, None))  # the same image again counts once
    assert math.isclose(st_.coverage, 2 / 25)  # the launch cell and this one


def _service(mission):
    from planner.service import PlannerService
    from planner.store import Store
    from policies.registry import make_planner
    from sim_bridge.bus.contract import Keys

    planner, _ = make_planner(mission, "lawnmower", None)
    vehicles = {s: f"udpout:127.0.0.1:{25950 + s}" for s in range(1, mission.uav.count + 1)}  # never started
    return PlannerService(mission, planner, None, vehicles, Store(":memory:", mission), keys=Keys(mission.mission.name))


def test_the_stricter_count_ends_the_mission_and_every_disagreement_is_counted() -> None:
    """Both counts must agree: the service's own tally meeting both thresholds does not end the
    mission while the simulator reports it unmet (counted, once per slot), and a simulator's
    claim the service does not share ends nothing either (counted as disputed)."""
    from sim_bridge.bus.contract import Status

    m = variant("small")
    svc = _service(m)
    st_ = svc.state
    truth = Status(source="simulator", slot=9, coverage=0.76, communication=1.0, completion_slot=-1, uavs=2, users=10)
    st_.captured[:] = True  # the service's tally: everything
    st_.gu_data[:] = 0.0
    svc.sim_status = truth
    assert not svc._check_completion(9) and not svc._check_completion(9)
    assert st_.refused["completion_unconfirmed"] == 1 and svc.completion_slot == -1
    claim = Status(source="simulator", slot=10, coverage=0.8, communication=1.0, completion_slot=10, uavs=2, users=10)
    svc.sim_status = claim
    assert svc._check_completion(10) and svc.completion_slot == 10  # both counts now agree
    svc2 = _service(m)
    svc2.sim_status = claim  # a claim, and the service has seen only the launch cell
    assert not svc2._check_completion(10)
    assert svc2.state.refused["completion_disputed"] == 1


def test_a_service_fed_only_off_footprint_photos_never_counts_coverage() -> None:
    """Photos from a launch layer, however many, and however close to the centres: nothing."""
    m = variant("small")
    st_ = MissionState(m, [1, 2])
    for k, (r, c) in enumerate((r, c) for r in range(5) for c in range(5)):
        la, lo, _ = st_.grid.frame.to_wgs84((c + 0.5) * 100.0, (r + 0.5) * 100.0, 0.0)
        st_.apply_capture(Capture(sysid=1, image_index=k, lat=la, lon=lo, alt_m=0.0, time_s=1.0, rel_alt_m=70.0))
    assert st_.coverage == pytest.approx(1 / 25) and st_.refused["capture_off_footprint"] == 25


def test_a_cell_whose_photo_was_missed_stays_uncaptured_for_the_planner() -> None:
    """The policy's view counts a cell only when a photo covered it: a vehicle sent to a cell and
    over it (a separation detour a layer up, a refused photo) leaves it to be planned for again."""
    m = variant("small")
    svc = _service(m)
    st_ = svc.state
    la, lo, _ = st_.grid.frame.to_wgs84(150.0, 50.0, 0.0)
    st_.commanded[1] = (0, 1)
    st_.uavs[1].x, st_.uavs[1].y, st_.uavs[1].alive = 150.0, 50.0, True
    fs, _, _ = st_.fleet_state()
    assert not fs.captured[0, 0, 1]
    st_.apply_capture(Capture(sysid=1, image_index=0, lat=la, lon=lo, alt_m=0.0, time_s=1.0, rel_alt_m=50.0))
    assert st_.fleet_state()[0].captured[0, 0, 1]
