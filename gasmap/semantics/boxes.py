"""Per-instance geometry: the "up" direction, gravity-aligned oriented boxes, floor footprints and
3D box IoU.

Boxes are *gravity-aligned*: one axis is ``up``, the other two are the minimum-area rectangle of the
points projected on the floor plane (OpenCV ``minAreaRect``).  Indoor furniture stands upright, and
the synthetic ground truth uses the same convention, so the IoU of two such boxes is exactly the area
IoU of their footprint rectangles (shapely) times the overlap of their height ranges.

Floor-plane coordinates: ``(p · e1, p · e2)`` with the basis of :func:`plane_basis`; for ``up = +z``
the basis is ``e1 = +x, e2 = +y``, so footprints are plain world ``[x, y]``.
"""

from __future__ import annotations

import numpy as np

from gasmap.errors import InputError


def estimate_up(world_from_cams: np.ndarray) -> np.ndarray:
    """Up direction estimated from camera poses: the mean of the cameras' −y axes in the world.

    OpenCV cameras have y pointing down in the image; hand-held and robot cameras are held roughly
    level, so the mean −y axis is close to gravity's opposite (tilt averages out over a sequence).
    ``world_from_cams``: N×4×4.
    """
    T = np.asarray(world_from_cams, dtype=np.float64).reshape(-1, 4, 4)
    if len(T) == 0:
        raise InputError("no camera poses to estimate the up direction from")
    v = -T[:, :3, 1].mean(axis=0)
    n = np.linalg.norm(v)
    if n < 1e-6:
        raise InputError("camera y axes cancel out; cannot estimate the up direction")
    return v / n


def plane_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right-handed orthonormal ``(e1, e2)`` spanning the plane ⟂ ``up`` (``e1 × e2 = up``).

    ``e1`` is the world x axis projected on the plane (the y axis when ``up`` is close to ±x), so
    ``up = +z`` gives exactly ``(+x, +y)``.
    """
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    axis = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = axis - up * (axis @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return e1, e2


def gravity_box(points: np.ndarray, up: np.ndarray) -> dict:
    """Gravity-aligned oriented box, footprint and height range of N×3 ``points``.

    Returns ``{"center" (3,), "extent" (3,), "R" 3×3 (columns: box axes; the third is up),
    "footprint" K×2 convex hull in floor coordinates (counter-clockwise), "height_range" (2,),
    "aabb_min", "aabb_max"}``.
    """
    import cv2
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError("gravity_box needs N×3 points with N > 0")
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    e1, e2 = plane_basis(up)
    uv = np.stack([pts @ e1, pts @ e2], axis=1)
    h = pts @ up
    rect = cv2.minAreaRect(uv.astype(np.float32))
    (cu, cv) = rect[0]
    # read the rectangle's axes from its corners (independent of OpenCV's angle convention)
    c = cv2.boxPoints(rect).astype(np.float64)
    a1, a2 = c[1] - c[0], c[2] - c[1]
    w, l = float(np.linalg.norm(a1)), float(np.linalg.norm(a2))
    if w > 1e-9:
        a1 = a1 / w
    else:
        a1 = np.array([1.0, 0.0])
    d1 = a1[0] * e1 + a1[1] * e2
    d2 = np.cross(up, d1)
    hmin, hmax = float(h.min()), float(h.max())
    center = cu * e1 + cv * e2 + 0.5 * (hmin + hmax) * up
    R = np.stack([d1, d2, up], axis=1)
    try:
        hull = ConvexHull(uv)
        foot = uv[hull.vertices]
    except (QhullError, ValueError):  # collinear or too few points: use the rectangle
        foot = box_footprint(center, np.array([w, l, hmax - hmin]), R, up)
    return {"center": center, "extent": np.array([float(w), float(l), hmax - hmin]), "R": R,
            "footprint": foot, "height_range": np.array([hmin, hmax]),
            "aabb_min": pts.min(0), "aabb_max": pts.max(0)}


def box_corners(center: np.ndarray, extent: np.ndarray, R: np.ndarray) -> np.ndarray:
    """8×3 corners of an oriented box (``R`` columns are the box axes)."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return np.asarray(center) + (signs * (np.asarray(extent) / 2)) @ np.asarray(R).T


def box_footprint(center, extent, R, up) -> np.ndarray:
    """Convex footprint (K×2 floor coordinates) of an oriented box projected along ``up``."""
    from scipy.spatial import ConvexHull
    e1, e2 = plane_basis(up)
    c = box_corners(center, extent, R)
    uv = np.stack([c @ e1, c @ e2], axis=1)
    try:
        return uv[ConvexHull(uv).vertices]
    except Exception:  # noqa: BLE001 - degenerate (zero-area) box
        return uv


def box_height_range(center, extent, R, up) -> np.ndarray:
    h = box_corners(center, extent, R) @ (np.asarray(up) / np.linalg.norm(up))
    return np.array([h.min(), h.max()])


def upright_iou(foot_a: np.ndarray, hr_a, foot_b: np.ndarray, hr_b) -> tuple[float, float, float, float]:
    """3D IoU of two upright prisms (convex footprint × height range).

    Returns ``(iou, intersection volume, volume a, volume b)``.
    """
    from shapely.geometry import Polygon
    pa, pb = Polygon(foot_a), Polygon(foot_b)
    if not pa.is_valid:
        pa = pa.buffer(0)
    if not pb.is_valid:
        pb = pb.buffer(0)
    ha = max(0.0, float(hr_a[1] - hr_a[0]))
    hb = max(0.0, float(hr_b[1] - hr_b[0]))
    va, vb = pa.area * ha, pb.area * hb
    dh = max(0.0, min(hr_a[1], hr_b[1]) - max(hr_a[0], hr_b[0]))
    inter = pa.intersection(pb).area * dh if dh > 0 else 0.0
    union = va + vb - inter
    return (inter / union if union > 0 else 0.0), inter, va, vb


def extend_to_floor(box: dict, floor_height_m: float, up: np.ndarray) -> dict:
    """Copy of a :func:`gravity_box` result whose height range starts at the floor.

    For furniture that stands on the floor (``semantics.floor_supported_classes``): its legs, base or
    pot are thin or hidden and rarely survive segmentation and depth-edge erosion, but the object
    still reaches down to the floor.
    """
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    out = dict(box)
    h0, h1 = float(floor_height_m), float(box["height_range"][1])
    if h1 <= h0:
        return out
    hc_old = 0.5 * (box["height_range"][0] + box["height_range"][1])
    out["height_range"] = np.array([h0, h1])
    out["center"] = np.asarray(box["center"]) + (0.5 * (h0 + h1) - hc_old) * up
    out["extent"] = np.array([box["extent"][0], box["extent"][1], h1 - h0])
    return out
