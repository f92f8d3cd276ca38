"""Local tangent plane <-> WGS84, and grid cell <-> local <-> WGS84.

The world model thinks in metres on a grid (x east, y north, origin at the grid's south-west
corner); vehicles, ground stations and MAVLink think in WGS84 latitude / longitude / altitude
above mean sea level. Everything that crosses between the two goes through this module, so
the planner, the software UAVs and the telemetry bridge agree to the millimetre on where a
cell centre is.

The local frame is an exact East-North-Up frame on the WGS84 ellipsoid (geodetic -> ECEF ->
rotation), not a flat-earth scaling: a flat-earth approximation drifts by decimetres at the
corners of a few-kilometre area, more than the 1 m capture radius of the camera model.
Two choices make it a frame to fly in rather than a pure ENU frame:

* x, y are the ENU east / north of the point *at the origin's altitude* below (or above) the
  position, so the horizontal coordinates depend on latitude / longitude only: a vehicle
  climbing straight up keeps its x, y (in pure ENU they would drift by h * d / R, 4 mm at
  50 m over 500 m), and a waypoint means the same x, y whatever altitude it is flown at;
* z is the height above the origin's altitude (a geodetic height difference), not the ENU
  "up" component, which falls below the curved surface by d^2 / 2R (8 cm at 1 km): holding
  z = 50 m really is holding 50 m above the (flat) terrain.

All functions take floats or numpy arrays (broadcast together) and return the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sim_bridge.world.mission import Mission

# WGS84 ellipsoid
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
#: Mean earth radius (IUGG), the usual radius for haversine distances.
MEAN_EARTH_RADIUS_M = 6371008.8

ArrayLike = float | np.ndarray


def _geodetic_to_ecef(lat_rad: float, lon_rad: float, h: float) -> tuple[float, float, float]:
    slat, clat = math.sin(lat_rad), math.cos(lat_rad)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * slat * slat)
    return ((n + h) * clat * math.cos(lon_rad), (n + h) * clat * math.sin(lon_rad), (n * (1.0 - WGS84_E2) + h) * slat)


def _height(p: float, z: float, lat: float) -> tuple[float, float]:
    """Prime-vertical radius and ellipsoidal height at ``lat``, in the form that stays well-conditioned."""
    slat = math.sin(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * slat * slat)
    h = p / math.cos(lat) - n if abs(lat) < math.pi / 4 else z / slat - n * (1.0 - WGS84_E2)
    return n, h


def _ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Fixed-point iteration on latitude; converges below 1e-12 rad in a few steps near the surface."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    for _ in range(5):
        n, h = _height(p, z, lat)
        lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    return lat, lon, _height(p, z, lat)[1]


def _vectorised(fn):
    """Run a scalar (a, b, c) -> 3-tuple function elementwise when any argument is an array."""

    def wrapper(self, a, b, c):
        if np.ndim(a) == 0 and np.ndim(b) == 0 and np.ndim(c) == 0:
            return fn(self, float(a), float(b), float(c))
        a, b, c = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float), np.asarray(c, float))
        out = np.empty((3, *a.shape))
        for idx in np.ndindex(a.shape):
            out[(slice(None), *idx)] = fn(self, float(a[idx]), float(b[idx]), float(c[idx]))
        return out[0], out[1], out[2]

    wrapper.__doc__ = fn.__doc__
    return wrapper


def _out(v: np.ndarray) -> ArrayLike:
    """Scalars in, Python floats out (so callers can format / compare them without numpy surprises)."""
    return float(v) if np.ndim(v) == 0 else v


@dataclass(frozen=True)
class LocalFrame:
    """A local tangent frame anchored at a WGS84 point: x east, y north (m), z height above ``alt0_m``."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat0_deg < 90.0) or not (-180.0 <= self.lon0_deg <= 180.0):
            raise ValueError(f"origin ({self.lat0_deg}, {self.lon0_deg}) is not a usable WGS84 point")

    @classmethod
    def from_mission(cls, mission: Mission) -> LocalFrame:
        o = mission.mission.origin
        return cls(o.latitude_deg, o.longitude_deg, o.altitude_m)

    def __post_init_basis(self) -> tuple[tuple[float, ...], tuple[float, float, float]]:
        lat, lon = math.radians(self.lat0_deg), math.radians(self.lon0_deg)
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        # Rows of the ECEF -> ENU rotation: east, north, up.
        rot = (-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl)
        return rot, _geodetic_to_ecef(lat, lon, self.alt0_m)

    @property
    def _basis(self) -> tuple[tuple[float, ...], tuple[float, float, float]]:
        cached = self.__dict__.get("_basis_cache")
        if cached is None:
            cached = self.__post_init_basis()
            object.__setattr__(self, "_basis_cache", cached)  # a cache, not state: eq / hash ignore it
        return cached

    def _enu_to_geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        r, o = self._basis
        return _ecef_to_geodetic(
            o[0] + r[0] * e + r[3] * n + r[6] * u,
            o[1] + r[1] * e + r[4] * n + r[7] * u,
            o[2] + r[2] * e + r[5] * n + r[8] * u,
        )

    @_vectorised
    def _to_wgs84(self, e: float, n: float, z: float) -> tuple[float, float, float]:
        # Find the point at the origin's altitude whose ENU east / north are (e, n): its ENU "up"
        # starts at the curvature drop and is corrected until the geodetic height matches.
        u = -(e * e + n * n) / (2.0 * WGS84_A)
        for _ in range(3):
            u -= self._enu_to_geodetic(e, n, u)[2] - self.alt0_m
        lat, lon, _ = self._enu_to_geodetic(e, n, u)
        return math.degrees(lat), math.degrees(lon), self.alt0_m + z

    @_vectorised
    def _to_local(self, lat_deg: float, lon_deg: float, alt: float) -> tuple[float, float, float]:
        r, o = self._basis
        px, py, pz = _geodetic_to_ecef(math.radians(lat_deg), math.radians(lon_deg), self.alt0_m)
        dx, dy, dz = px - o[0], py - o[1], pz - o[2]
        return r[0] * dx + r[1] * dy + r[2] * dz, r[3] * dx + r[4] * dy + r[5] * dz, alt - self.alt0_m

    def to_wgs84(self, x: ArrayLike, y: ArrayLike, z: ArrayLike = 0.0) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
        """Local (x east, y north, z above origin altitude) -> (lat deg, lon deg, alt m AMSL)."""
        return self._to_wgs84(x, y, z)

    def to_local(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike | None = None
    ) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
        """(lat deg, lon deg, alt m AMSL; None = origin altitude) -> local (x, y, z above origin altitude)."""
        return self._to_local(lat_deg, lon_deg, self.alt0_m if alt_m is None else alt_m)


@dataclass(frozen=True)
class Grid:
    """The mission's cell grid on a :class:`LocalFrame`: cell (row, col) spans
    x in [col * cell_m, (col + 1) * cell_m), y in [row * cell_m, (row + 1) * cell_m); rows grow north."""

    frame: LocalFrame
    rows: int
    cols: int
    cell_m: float

    @classmethod
    def from_mission(cls, mission: Mission) -> Grid:
        a = mission.area
        return cls(LocalFrame.from_mission(mission), a.rows, a.cols, a.cell_m)

    def contains(self, row: int, col: int) -> bool:
        return 0 <= row < self.rows and 0 <= col < self.cols

    def cell_center_local(self, row: ArrayLike, col: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """(x, y) in metres of a cell centre; rows / cols outside the grid are extrapolated, not rejected."""
        return _out((np.asarray(col, float) + 0.5) * self.cell_m), _out((np.asarray(row, float) + 0.5) * self.cell_m)

    def cell_of_local(self, x: float, y: float) -> tuple[int, int] | None:
        """The cell containing a local point, or None outside the grid."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        row, col = math.floor(y / self.cell_m), math.floor(x / self.cell_m)
        return (row, col) if self.contains(row, col) else None

    def cell_center_wgs84(self, row: ArrayLike, col: ArrayLike, height_m: ArrayLike = 0.0):
        """(lat, lon, alt AMSL) of a cell centre at ``height_m`` above the origin altitude."""
        x, y = self.cell_center_local(row, col)
        return self.frame.to_wgs84(x, y, height_m)

    def cell_of_wgs84(self, lat_deg: float, lon_deg: float) -> tuple[int, int] | None:
        x, y, _ = self.frame.to_local(lat_deg, lon_deg)
        return self.cell_of_local(x, y)


def haversine_m(lat1_deg: ArrayLike, lon1_deg: ArrayLike, lat2_deg: ArrayLike, lon2_deg: ArrayLike) -> ArrayLike:
    """Great-circle distance on the mean-radius sphere: an independent check, good to ~0.5 %."""
    p1, p2 = np.radians(lat1_deg), np.radians(lat2_deg)
    dp, dl = p2 - p1, np.radians(np.asarray(lon2_deg) - np.asarray(lon1_deg))
    h = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return _out(2.0 * MEAN_EARTH_RADIUS_M * np.arcsin(np.sqrt(np.minimum(h, 1.0))))
