"""Object footprints: each object's points projected to the floor as a 2D density, Gaussian-smoothed
(``scipy.ndimage.gaussian_filter``), thresholded, and turned into a convex hull (shapely).

The density serves as an outlier filter: cells whose smoothed density is below ``footprint_threshold``
of the object's 95th-percentile cell are dropped, and so are connected blobs with less than a fifth of
the largest blob's mass (stray points from a mask that leaked onto the wall or floor).  The hull is
taken over the *points* in the kept cells, not over the cells, so smoothing does not grow the
footprint.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from shapely.geometry import MultiPoint, Polygon

from gasmap.floorplan.occupancy import Grid

log = logging.getLogger(__name__)


@dataclass
class ObjectFootprint:
    """One object on the floorplan (floor frame, metres)."""

    id: int | str
    cls: str
    polygon: Polygon
    height_range: tuple[float, float]
    coco_id: int | None = None
    score: float | None = None
    points: int = 0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        from gasmap.floorplan.rooms import polygon_coords, rounded_area
        out = {"id": self.id, "class": self.cls, "coco_id": self.coco_id, "score": self.score,
               "polygon": polygon_coords(self.polygon), "area_m2": rounded_area(self.polygon),
               "height_range": [round(float(v), 4) for v in self.height_range], "points": int(self.points)}
        out.update(self.extra)
        return out


def footprint_polygon(points_floor: np.ndarray, res: float, sigma_m: float, threshold: float) -> Polygon | None:
    """Convex footprint of N×3 (or N×2) floor-frame points; None when fewer than 3 distinct points survive."""
    pts = np.asarray(points_floor, dtype=np.float64)
    if len(pts) < 3:
        return None
    xy = pts[:, :2]
    margin = int(np.ceil(3 * sigma_m / res)) + 1
    grid = Grid.around(xy, res, margin_cells=margin, max_cells=100000)
    density = grid.count(xy).astype(np.float64)
    if sigma_m > 0:
        density = ndimage.gaussian_filter(density, sigma=sigma_m / res, mode="constant")
    rows, cols = grid.cell_of(xy)
    at_points = density[rows, cols]
    ref = float(np.percentile(at_points, 95))
    keep_cells = density >= threshold * ref
    labels, n = ndimage.label(keep_cells, structure=ndimage.generate_binary_structure(2, 2))
    if n == 0:
        return None
    point_label = labels[rows, cols]
    mass = np.bincount(point_label, minlength=n + 1)[1:]
    good = np.flatnonzero(mass >= 0.2 * mass.max()) + 1
    sel = np.isin(point_label, good)
    kept = xy[sel]
    if len(np.unique(np.round(kept / 1e-4), axis=0)) < 3:
        return None
    hull = MultiPoint(kept).convex_hull
    if hull.geom_type != "Polygon" or hull.area <= 0:
        return None
    return hull.simplify(1e-3)  # drop the near-collinear hull vertices of lattice-like points


def object_footprint(obj: dict, points_floor: np.ndarray, conf) -> ObjectFootprint | None:
    """Footprint of one object record (semantics/objects.json) from its points in the floor frame."""
    if len(points_floor) < conf.min_object_points:
        log.warning("object %s (%s): %d points < floorplan.min_object_points=%d: no footprint",
                    obj.get("id"), obj.get("class"), len(points_floor), conf.min_object_points)
        return None
    poly = footprint_polygon(points_floor, conf.resolution_m, conf.smooth_sigma_m, conf.footprint_threshold)
    if poly is None:
        log.warning("object %s (%s): degenerate footprint (points on a line)", obj.get("id"), obj.get("class"))
        return None
    z = points_floor[:, 2]
    zr = (float(np.percentile(z, 1)), float(np.percentile(z, 99)))
    coco = obj.get("coco_id")
    score = obj.get("score")
    return ObjectFootprint(id=obj.get("id"), cls=str(obj.get("class", "object")), polygon=poly, height_range=zr,
                           coco_id=int(coco) if coco is not None else None,
                           score=float(score) if score is not None else None, points=int(len(points_floor)))
