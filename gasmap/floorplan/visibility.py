"""Free space seen by the cameras, at camera height: what a room's interior is where the floor was
never in view (under and around the camera path of a level, forward-looking camera).

For each camera (at most ``carve_max_cameras``, evenly spread along the path) the map points within
``carve_band_m`` of the camera's height are binned by bearing over the horizontal field of view
(1° bins); the nearest point of each bin is the first obstacle on that line of sight, so the fan
from the camera to those points (shortened by two cells so it stops short of the wall line) is free.
The fans are filled into the grid with ``cv2.fillPoly``.  Bearings with no point at that height (a
window, an unmapped wall) are not carved.  Written by hand: a 2D visibility fan from a point map is not
in the libraries we use (Open3D's raycasting needs a mesh).
"""

from __future__ import annotations

import numpy as np

from gasmap.floorplan.gravity import camera_centres
from gasmap.floorplan.occupancy import Grid


def visible_space(points_floor: np.ndarray, cam_from_floor: np.ndarray, grid: Grid, hfov_deg: float, conf) -> np.ndarray:
    """rows×cols bool mask of the cells the cameras saw through at their own height.

    ``points_floor``: N×3 map points (floor frame); ``cam_from_floor``: K×4×4 (OpenCV cameras);
    ``hfov_deg``: horizontal field of view of the cameras.
    """
    import cv2
    mask = np.zeros(grid.shape, dtype=np.uint8)
    P = np.asarray(points_floor, dtype=np.float64).reshape(-1, 3)
    cams = np.asarray(cam_from_floor, dtype=np.float64).reshape(-1, 4, 4)
    if len(P) == 0 or len(cams) == 0:
        return mask.astype(bool)
    if len(cams) > conf.carve_max_cameras:
        cams = cams[np.linspace(0, len(cams) - 1, conf.carve_max_cameras).round().astype(int)]
    centres = camera_centres(cams)
    forward = cams[:, 2, :3]  # camera z axis in the floor frame
    half = np.radians(hfov_deg) / 2
    step = np.radians(1.0)
    nb = max(int(np.ceil(2 * half / step)), 1)
    bin_angles = -half + (np.arange(nb) + 0.5) * (2 * half / nb)
    margin = 2 * grid.res
    for c, f in zip(centres, forward):
        f2 = f[:2]
        if np.linalg.norm(f2) < 0.3:  # looking steeply up or down: no horizontal view
            continue
        yaw = np.arctan2(f2[1], f2[0])
        sel = np.abs(P[:, 2] - c[2]) <= conf.carve_band_m
        d = P[sel, :2] - c[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        ang = (np.arctan2(d[:, 1], d[:, 0]) - yaw + np.pi) % (2 * np.pi) - np.pi
        keep = (np.abs(ang) < half) & (r > margin) & (r <= conf.carve_max_range_m)
        if not keep.any():
            continue
        b = np.clip(((ang[keep] + half) / (2 * half) * nb).astype(int), 0, nb - 1)
        rmin = np.full(nb, np.inf)
        np.minimum.at(rmin, b, r[keep])
        rr = np.where(np.isfinite(rmin), np.maximum(rmin - margin, 0.0), 0.0)
        a = yaw + bin_angles
        fan = np.vstack([c[:2], c[:2] + np.c_[rr * np.cos(a), rr * np.sin(a)]])
        px = np.rint(grid.to_pixel(fan)).astype(np.int32)
        cv2.fillPoly(mask, [px.reshape(-1, 1, 2)], 1)
    return mask.astype(bool)
