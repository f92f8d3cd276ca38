"""Geodesy of the mission grid: the planner, the vehicles and the bridge must agree on where a cell is."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.world.geo import Grid, LocalFrame, haversine_m
from sim_bridge.world.mission import load_mission

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


@pytest.fixture(scope="module")
def grid() -> Grid:
    return Grid.from_mission(load_mission(MISSIONS / "paper-default.toml"))


def test_every_cell_centre_round_trips_through_wgs84_within_a_centimetre(grid: Grid) -> None:
    rows, cols = np.meshgrid(np.arange(grid.rows), np.arange(grid.cols), indexing="ij")
    lat, lon, alt = grid.cell_center_wgs84(rows, cols, 50.0)
    x, y, z = grid.frame.to_local(lat, lon, alt)
    ex, ey = grid.cell_center_local(rows, cols)
    assert np.max(np.hypot(x - ex, y - ey)) < 0.01
    assert np.max(np.abs(z - 50.0)) < 0.01
    assert np.allclose(alt, grid.frame.alt0_m + 50.0, atol=0.01)


def test_cell_centre_convention_matches_the_world_model(grid: Grid) -> None:
    """Cell (row, col) centre is ((col + 0.5) * cell, (row + 0.5) * cell); rows grow north."""
    assert grid.cell_center_local(0, 0) == (50.0, 50.0)
    assert grid.cell_center_local(2, 7) == (750.0, 250.0)
    lat_s, lon_w, _ = grid.cell_center_wgs84(0, 0)
    lat_n, lon_e, _ = grid.cell_center_wgs84(9, 9)
    assert lat_n > lat_s and lon_e > lon_w
    assert grid.cell_of_local(750.0, 250.0) == (2, 7)
    assert grid.cell_of_local(-0.1, 10.0) is None and grid.cell_of_local(10.0, 1000.0) is None
    assert grid.cell_of_wgs84(*grid.cell_center_wgs84(4, 6)[:2]) == (4, 6)


def test_origin_is_the_south_west_corner(grid: Grid) -> None:
    f = grid.frame
    lat, lon, alt = f.to_wgs84(0.0, 0.0, 0.0)
    assert (lat, lon, alt) == pytest.approx((f.lat0_deg, f.lon0_deg, f.alt0_m), abs=1e-9)


@pytest.mark.parametrize(("east", "north"), [(100.0, 0.0), (0.0, 100.0), (-300.0, 400.0)])
def test_local_distances_agree_with_haversine(grid: Grid, east: float, north: float) -> None:
    """100 m east is 100 m on the ground; the sphere of haversine differs from WGS84 by < 0.5 %."""
    f = grid.frame
    lat, lon, _ = f.to_wgs84(east, north)
    d = haversine_m(f.lat0_deg, f.lon0_deg, lat, lon)
    assert d == pytest.approx(math.hypot(east, north), rel=5e-3)


def test_a_few_kilometres_stay_centimetre_exact_and_level() -> None:
    """Far corners of a large area: exact round trip, and z stays the height above the origin."""
    f = LocalFrame(-33.9, 151.2, 20.0)
    x = np.array([0.0, 2500.0, -4000.0, 5000.0])
    y = np.array([0.0, -3000.0, 4000.0, 5000.0])
    lat, lon, alt = f.to_wgs84(x, y, 50.0)
    assert np.allclose(alt, 70.0, atol=1e-3)
    bx, by, bz = f.to_local(lat, lon, alt)
    assert np.max(np.hypot(bx - x, by - y)) < 0.01 and np.allclose(bz, 50.0, atol=1e-3)


def test_scalars_give_floats_and_bad_origins_are_rejected() -> None:
    f = LocalFrame(47.0, 8.0)
    assert all(isinstance(v, float) for v in f.to_wgs84(1.0, 2.0, 3.0))
    assert all(isinstance(v, float) for v in f.to_local(47.0, 8.0))
    with pytest.raises(ValueError):
        LocalFrame(95.0, 8.0)
