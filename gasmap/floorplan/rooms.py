"""Rooms: connected free space closed by walls, polygonised.

1. The wall segments are drawn into the grid (OpenCV lines, 8-connected, so a 4-connected flood
   cannot cross them) and door gaps are closed: every wall end point is joined to the nearest point
   of each other wall within ``door_close_width_m``.
2. The interior is the observed space (floor or obstacle cells, and the space the cameras saw
   through when given), morphologically closed, with holes
   filled (``scipy.ndimage``) and the wall cells taken out.
3. Its 4-connected components are the room candidates; those smaller than ``min_room_area_m2`` or
   narrower than ``min_room_width_m`` everywhere are dropped (slivers behind walls, wall interiors).
   A candidate that narrows below ``split_neck_width_m`` (a door whose walls were never seen) is split
   there (erosion, cores, nearest-core assignment: a morphological room segmentation).
4. Each room's outline is traced (``cv2.findContours``), grown by one cell to reach the wall line
   (the contour runs through cell centres), and simplified (shapely, Douglas-Peucker).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage
from shapely.geometry import LineString, MultiPoint, Point, Polygon

from gasmap.floorplan.occupancy import Grid, Occupancy
from gasmap.floorplan.walls import WallSegment

log = logging.getLogger(__name__)


def closest_point_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    L2 = float(ab @ ab)
    if L2 < 1e-18:
        return a.copy()
    t = np.clip(float((p - a) @ ab) / L2, 0.0, 1.0)
    return a + t * ab


def door_closures(walls: list[WallSegment], max_width_m: float, max_angle_deg: float = 20.0,
                  min_wall_m: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Line pieces that close gaps between walls: from each end point, straight on along its wall, to the
    nearest point of another wall within ``max_width_m``.  "Straight on" (within ``max_angle_deg``) is
    what a door gap in a wall line or a missed corner looks like; a closure across the room is not.
    Walls shorter than ``min_wall_m`` (furniture faces, fragments) neither start nor end a closure."""
    out = []
    cos_tol = np.cos(np.radians(max_angle_deg))
    for i, w in enumerate(walls):
        if w.length < min_wall_m:
            continue
        for p, outward in ((w.start, -w.direction), (w.end, w.direction)):
            for j, v in enumerate(walls):
                if i == j or v.length < min_wall_m:
                    continue
                q = closest_point_on_segment(p, v.start, v.end)
                gap = q - p
                dist = float(np.linalg.norm(gap))
                if dist <= 1e-9 or dist > max_width_m:
                    continue
                # a corner gap can be reached only sideways when it is tiny (the wall stops short of the
                # other wall by a cell or two); otherwise the gap must continue the wall
                if dist <= 0.15 or float(gap @ outward) / dist >= cos_tol:
                    out.append((p, q))
    return out


def rasterize_walls(walls: list[WallSegment], grid: Grid, close_width_m: float = 0.0,
                    min_closure_wall_m: float = 0.0) -> np.ndarray:
    """rows×cols bool mask of the wall lines (each extended by one cell at both ends) and door closures."""
    import cv2
    img = np.zeros(grid.shape, dtype=np.uint8)
    pieces = []
    for w in walls:
        ext = w.direction * grid.res
        pieces.append((w.start - ext, w.end + ext))
    if close_width_m > 0:
        pieces.extend(door_closures(walls, close_width_m, min_wall_m=min_closure_wall_m))
    for a, b in pieces:
        (ca, ra), (cb, rb) = np.rint(grid.to_pixel(np.stack([a, b]))).astype(int)
        cv2.line(img, (int(ca), int(ra)), (int(cb), int(rb)), 1, thickness=1, lineType=cv2.LINE_8)
    return img.astype(bool)


def _disk(radius_cells: int) -> np.ndarray:
    r = max(int(radius_cells), 0)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return xx * xx + yy * yy <= r * r + 1e-9


def room_masks(occ: Occupancy, walls: list[WallSegment], conf, visible: np.ndarray | None = None) -> list[np.ndarray]:
    """Boolean masks (rows×cols) of the rooms, largest first.  ``visible``: cells the cameras saw
    through (:mod:`gasmap.floorplan.visibility`), counted as interior with the observed cells."""
    grid = occ.grid
    wall_mask = rasterize_walls(walls, grid, conf.door_close_width_m, conf.door_min_wall_m)
    observed = occ.observed if visible is None else occ.observed | visible
    closed = ndimage.binary_closing(observed | wall_mask, structure=_disk(2), iterations=1, border_value=0)
    interior = ndimage.binary_fill_holes(closed) & ~wall_mask
    labels, n = ndimage.label(interior, structure=ndimage.generate_binary_structure(2, 1))
    min_cells = conf.min_room_area_m2 / grid.res ** 2
    erode_r = int(np.floor(conf.min_room_width_m / 2 / grid.res))
    rooms = []
    for lab in range(1, n + 1):
        mask = labels == lab
        if mask.sum() < min_cells:
            continue
        if erode_r > 0 and not ndimage.binary_erosion(mask, structure=_disk(erode_r)).any():
            continue
        rooms.extend(split_at_necks(mask, grid, conf))
    rooms.sort(key=lambda m: -int(m.sum()))
    log.info("rooms: %d free-space components, %d rooms", n, len(rooms))
    return rooms


def split_at_necks(mask: np.ndarray, grid: Grid, conf) -> list[np.ndarray]:
    """Split a free-space region where it narrows below ``split_neck_width_m`` (a door whose walls were
    never seen): erode by half that width, keep the cores of at least half ``min_room_area_m2``, and give
    every cell of the region to its nearest core.  Returns ``[mask]`` when there is nothing to split."""
    r = int(round(conf.split_neck_width_m / 2 / grid.res))
    if r <= 0:
        return [mask]
    core, k = ndimage.label(ndimage.binary_erosion(mask, structure=_disk(r)),
                            structure=ndimage.generate_binary_structure(2, 1))
    if k < 2:
        return [mask]
    min_core = 0.5 * conf.min_room_area_m2 / grid.res ** 2
    sizes = np.bincount(core.ravel(), minlength=k + 1)
    big = [lab for lab in range(1, k + 1) if sizes[lab] >= min_core]
    if len(big) < 2:
        return [mask]
    seeds = np.zeros(mask.shape, dtype=np.int32)
    for i, lab in enumerate(big, 1):
        seeds[core == lab] = i
    _, (ri, ci) = ndimage.distance_transform_edt(seeds == 0, return_indices=True)
    owner = np.where(mask, seeds[ri, ci], 0)
    parts = []
    for i in range(1, len(big) + 1):
        part, m = ndimage.label(owner == i, structure=ndimage.generate_binary_structure(2, 1))
        if m == 0:
            continue
        largest = 1 + int(np.argmax(np.bincount(part.ravel())[1:]))
        parts.append(part == largest)
    log.info("rooms: a region narrows below %.2f m: split into %d", conf.split_neck_width_m, len(parts))
    return parts


def mask_to_polygon(mask: np.ndarray, grid: Grid, simplify_m: float) -> Polygon | None:
    """Outline of the largest blob of ``mask`` as a metric polygon (cell-exact, then simplified)."""
    import cv2
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    c = max(contours, key=lambda c: cv2.contourArea(c) + len(c)).reshape(-1, 2).astype(np.float64)
    xy = grid.centre_xy(c[:, 1], c[:, 0])
    if len(xy) >= 3:
        geom = Polygon(xy).buffer(0)
    elif len(xy) == 2:
        geom = LineString(xy)
    else:
        geom = Point(xy[0])
    # contour vertices are cell centres: grow by one cell, half to reach the cell edge and half to
    # reach the middle of the wall line that bounds the room
    poly = geom.buffer(grid.res, join_style="mitre", mitre_limit=2.0)
    if simplify_m > 0:
        poly = poly.simplify(simplify_m, preserve_topology=True)
    if poly.geom_type == "MultiPolygon":
        poly = max(poly.geoms, key=lambda g: g.area)
    return poly if not poly.is_empty else None


def extract_rooms(occ: Occupancy, walls: list[WallSegment], conf, visible: np.ndarray | None = None) -> list[Polygon]:
    """Room polygons (floor frame, metres), largest first."""
    polys = []
    for mask in room_masks(occ, walls, conf, visible):
        poly = mask_to_polygon(mask, occ.grid, conf.room_simplify_m)
        if poly is not None and poly.area >= conf.min_room_area_m2:
            polys.append(poly)
    return polys


def polygon_coords(poly) -> list[list[float]]:
    """Exterior ring of a shapely polygon as ``[[x, y], ...]`` (not closed), rounded to 0.1 mm."""
    if poly is None or poly.is_empty:
        return []
    if isinstance(poly, MultiPoint):
        poly = poly.convex_hull
    out: list[list[float]] = []
    for x, y in np.asarray(poly.exterior.coords)[:-1]:
        p = [round(float(x), 4), round(float(y), 4)]
        if not out or p != out[-1]:  # rounding can make neighbours equal
            out.append(p)
    while len(out) > 1 and out[-1] == out[0]:
        out.pop()
    return out


def rounded_area(poly) -> float:
    """Area of the polygon as written (from the rounded coordinates), so write -> read -> write is stable."""
    coords = polygon_coords(poly)
    return round(float(Polygon(coords).area), 4) if len(coords) >= 3 else 0.0
