"""Top-down occupancy grid of a map in the floor frame.

Cell (row, col) covers ``x ∈ [x0 + col·res, x0 + (col+1)·res)`` and ``y ∈ [y0 + row·res, y0 + (row+1)·res)``
(row grows with y; the renderer puts y up).  Cell states: 0 unknown, 1 free (floor seen, nothing above
it), 2 occupied (points between ``floor_band_m`` and ``obstacle_max_z_m``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


@dataclass(frozen=True)
class Grid:
    """A regular 2D grid on the floor: ``origin`` (x0, y0) of cell (0, 0)'s corner, ``res`` metres, ``shape`` (rows, cols)."""

    origin: tuple[float, float]
    res: float
    shape: tuple[int, int]

    @classmethod
    def around(cls, xy: np.ndarray, res: float, margin_cells: int = 4, max_cells: int = 4000) -> "Grid":
        """Grid covering N×2 points with a margin; raises ``ValueError`` when it would exceed ``max_cells`` per side."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0:
            return cls((0.0, 0.0), res, (1, 1))
        lo = np.floor(xy.min(0) / res) * res - margin_cells * res
        hi = xy.max(0) + margin_cells * res
        cols, rows = (np.ceil((hi - lo) / res).astype(int) + 1)
        if max(rows, cols) > max_cells:
            raise ValueError(f"the map spans {hi[0] - lo[0]:.1f} × {hi[1] - lo[1]:.1f} m: {rows}×{cols} cells at "
                             f"{res} m exceed {max_cells} per side")
        return cls((float(lo[0]), float(lo[1])), float(res), (int(rows), int(cols)))

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) integer indices of N×2 points (may fall outside the grid)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.res).astype(np.int64)
        return row, col

    def centre_xy(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """N×2 metric centres of cells."""
        return np.stack([self.origin[0] + (np.asarray(cols) + 0.5) * self.res,
                         self.origin[1] + (np.asarray(rows) + 0.5) * self.res], axis=1)

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """N×2 continuous (col, row) pixel coordinates of metric points (cell centres at integers)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.stack([(xy[:, 0] - self.origin[0]) / self.res - 0.5,
                         (xy[:, 1] - self.origin[1]) / self.res - 0.5], axis=1)

    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) for matplotlib ``imshow(origin="lower")``."""
        return (self.origin[0], self.origin[0] + self.shape[1] * self.res,
                self.origin[1], self.origin[1] + self.shape[0] * self.res)

    def count(self, xy: np.ndarray) -> np.ndarray:
        """rows×cols int histogram of N×2 points (points outside the grid are ignored)."""
        rows, cols = self.cell_of(xy)
        ok = (rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1])
        flat = rows[ok] * self.shape[1] + cols[ok]
        return np.bincount(flat, minlength=self.shape[0] * self.shape[1]).reshape(self.shape)

    def to_dict(self) -> dict:
        return {"origin": list(self.origin), "resolution_m": self.res, "shape": list(self.shape)}


@dataclass
class Occupancy:
    """``state``: rows×cols uint8 (UNKNOWN/FREE/OCCUPIED); ``floor_count`` / ``obstacle_count``: point counts."""

    grid: Grid
    state: np.ndarray
    floor_count: np.ndarray
    obstacle_count: np.ndarray

    @property
    def observed(self) -> np.ndarray:
        return self.state != UNKNOWN


def local_ground(points_floor: np.ndarray, grid: Grid, search_m: float, window_m: float) -> np.ndarray:
    """rows×cols ground height: the lowest point of each cell within ``search_m`` of z = 0, gaps filled from
    the nearest cell that has one, median-filtered over ``window_m`` (furniture bottoms and holes do not
    count, a floor bent by drift in the map does)."""
    from scipy import ndimage
    pts = np.asarray(points_floor, dtype=np.float64).reshape(-1, 3)
    low = pts[np.abs(pts[:, 2]) <= search_m]
    ground = np.full(grid.shape, np.inf)
    rows, cols = grid.cell_of(low[:, :2])
    ok = (rows >= 0) & (rows < grid.shape[0]) & (cols >= 0) & (cols < grid.shape[1])
    np.minimum.at(ground, (rows[ok], cols[ok]), low[ok, 2])
    known = np.isfinite(ground)
    if not known.any():
        return np.zeros(grid.shape)
    _, (ri, ci) = ndimage.distance_transform_edt(~known, return_indices=True)
    ground = ground[ri, ci]
    size = max(int(round(window_m / grid.res)) | 1, 1)
    return ndimage.median_filter(ground, size=size, mode="nearest")


def occupancy_grid(points_floor: np.ndarray, grid: Grid, conf, ceiling_height_m: float | None = None) -> Occupancy:
    """Occupancy of N×3 floor-frame points on ``grid``.  With ``conf.local_floor_window_m`` > 0 heights are
    taken above the local ground (:func:`local_ground`) instead of above z = 0."""
    pts = np.asarray(points_floor, dtype=np.float64).reshape(-1, 3)
    z = pts[:, 2]
    if conf.local_floor_window_m > 0 and len(pts):
        ground = local_ground(pts, grid, conf.local_floor_search_m, conf.local_floor_window_m)
        rows, cols = grid.cell_of(pts[:, :2])
        rows = np.clip(rows, 0, grid.shape[0] - 1)
        cols = np.clip(cols, 0, grid.shape[1] - 1)
        z = z - ground[rows, cols]
    top = conf.obstacle_max_z_m
    if ceiling_height_m is not None:
        top = min(top, ceiling_height_m - 2 * conf.plane_dist_m)
    floor = np.abs(z) <= conf.floor_band_m
    obstacle = (z > conf.floor_band_m) & (z <= top)
    floor_count = grid.count(pts[floor, :2])
    obstacle_count = grid.count(pts[obstacle, :2])
    state = np.full(grid.shape, UNKNOWN, dtype=np.uint8)
    state[floor_count > 0] = FREE
    state[obstacle_count > 0] = OCCUPIED
    return Occupancy(grid, state, floor_count, obstacle_count)
