"""The one camera rule: which grid cells a photo covers.

A photo covers a cell when the photo's ground footprint covers at least ``uav.min_cell_overlap``
of the cell's area, and the photo was taken from no higher than ``uav.max_photo_agl_m`` above the
ground (higher, the image no longer has the resolution the mission asks for). The footprint is
the nadir camera's rectangle, ``2 h tan(fov / 2)`` on each axis, centred below the vehicle,
aligned with the grid (a gimballed camera held north-up; attitude is not modelled).

Everything that counts photos uses this module: the world model (:class:`sim_bridge.world.model.World`:
a UAV at a cell centre at the mission height covers exactly its cell, the paper's "one cell per
slot", checked when the mission loads), the software vehicles' cameras (which cells a capture
reports), the planner service's tally (from CAMERA_IMAGE_CAPTURED positions), the live view and
the exported plans (which read the service's tally). There is no second rule anywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Where the mission file says nothing: a cell counts when 90 % of it is in the photo ...
DEFAULT_MIN_CELL_OVERLAP = 0.9
#: ... taken at most 10 % above the mission height (the ground resolution 10 % coarser).
DEFAULT_MAX_AGL_FACTOR = 1.1


@dataclass(frozen=True)
class CameraRule:
    """The camera rule of one mission (:meth:`from_mission`); all lengths in metres."""

    cell_m: float
    rows: int
    cols: int
    fov_deg: tuple[float, float]  # (horizontal, vertical) full angles
    min_overlap: float
    max_agl_m: float

    @classmethod
    def from_mission(cls, mission) -> CameraRule:
        u = mission.uav
        max_agl = u.max_photo_agl_m if u.max_photo_agl_m is not None else DEFAULT_MAX_AGL_FACTOR * u.altitude_m
        return cls(
            float(mission.area.cell_m),
            mission.area.rows,
            mission.area.cols,
            (float(u.camera_fov_deg[0]), float(u.camera_fov_deg[1])),
            float(u.min_cell_overlap),
            float(max_agl),
        )

    def half_footprint(self, agl_m: float) -> tuple[float, float]:
        """Half the footprint's (east, north) size at ``agl_m`` above the ground."""
        return tuple(agl_m * math.tan(math.radians(f) / 2) for f in self.fov_deg)  # type: ignore[return-value]

    def usable(self, agl_m: float) -> bool:
        """Whether a photo from this height counts at all (above the ground, not too high)."""
        return math.isfinite(agl_m) and 0.0 < agl_m <= self.max_agl_m + 1e-9

    def overlap(self, x: float, y: float, agl_m: float, row: int, col: int) -> float:
        """The share of cell (row, col) inside the footprint of a photo from (x, y, agl_m)."""
        hx, hy = self.half_footprint(agl_m)
        L = self.cell_m
        ox = max(0.0, min(x + hx, (col + 1) * L) - max(x - hx, col * L))
        oy = max(0.0, min(y + hy, (row + 1) * L) - max(y - hy, row * L))
        return ox * oy / (L * L)

    def cells(self, x: float, y: float, agl_m: float) -> tuple[tuple[int, int], ...]:
        """The cells (row, col) a photo taken at local (x, y), ``agl_m`` above the ground, covers:
        in row-major order, none when it was taken from too high, from the ground, or off the grid."""
        if not (self.usable(agl_m) and math.isfinite(x) and math.isfinite(y)):
            return ()
        hx, hy = self.half_footprint(agl_m)
        L = self.cell_m
        c0, c1 = max(0, math.floor((x - hx) / L)), min(self.cols - 1, math.floor((x + hx) / L))
        r0, r1 = max(0, math.floor((y - hy) / L)), min(self.rows - 1, math.floor((y + hy) / L))
        need = self.min_overlap - 1e-9
        return tuple(
            (r, c) for r in range(r0, r1 + 1) for c in range(c0, c1 + 1) if self.overlap(x, y, agl_m, r, c) >= need
        )

    def centred_offsets(self, agl_m: float) -> tuple[tuple[int, int], ...]:
        """(d_row, d_col) of the cells covered by a photo over a cell's centre at ``agl_m``,
        relative to that cell, on an unbounded grid: the world model's footprint per UAV."""
        if not self.usable(agl_m):
            return ()
        hx, hy = self.half_footprint(agl_m)
        kx, ky = math.ceil(hx / self.cell_m) + 1, math.ceil(hy / self.cell_m) + 1
        big = CameraRule(self.cell_m, 2 * ky + 1, 2 * kx + 1, self.fov_deg, self.min_overlap, self.max_agl_m)
        cells = big.cells((kx + 0.5) * self.cell_m, (ky + 0.5) * self.cell_m, agl_m)
        return tuple((r - ky, c - kx) for r, c in cells)

    def mask(self, x: np.ndarray, y: np.ndarray, agl_m: np.ndarray) -> np.ndarray:
        """(n, rows, cols) bool: the cells each of n photos covers (the same rule, vectorised)."""
        x, y, agl = (np.asarray(v, float).reshape(-1) for v in (x, y, agl_m))
        tx, ty = (math.tan(math.radians(f) / 2) for f in self.fov_deg)
        hx, hy = agl * tx, agl * ty
        L = self.cell_m
        edges_c, edges_r = np.arange(self.cols) * L, np.arange(self.rows) * L
        ox = np.clip(np.minimum(x[:, None] + hx[:, None], edges_c + L) - np.maximum(x[:, None] - hx[:, None], edges_c),
                     0.0, None)  # fmt: skip
        oy = np.clip(np.minimum(y[:, None] + hy[:, None], edges_r + L) - np.maximum(y[:, None] - hy[:, None], edges_r),
                     0.0, None)  # fmt: skip
        share = oy[:, :, None] * ox[:, None, :] / (L * L)
        ok = np.isfinite(agl) & (agl > 0) & (agl <= self.max_agl_m + 1e-9) & np.isfinite(x) & np.isfinite(y)
        return (share >= self.min_overlap - 1e-9) & ok[:, None, None]
