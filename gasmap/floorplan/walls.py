"""Walls: vertical planes found by iterative RANSAC and reduced to 2D segments on the floor.

Points are in the floor frame (z up, floor at z = 0).  Each round fits a plane to the remaining points
between ``wall_min_z_m`` and just under the ceiling (Open3D ``segment_plane``), removes its inliers
and keeps the plane when its normal is horizontal and its inliers span ``min_wall_height_m``.

A plane becomes one or more segments: its inliers are binned along the plane's horizontal direction,
and a bin counts as wall when it holds points between ``wall_min_z_m`` and ``door_height_m`` (a door
leaves only a lintel above that height, furniture in front of a wall still leaves wall above it).
Runs of wall bins, with gaps up to ``wall_bridge_gap_m`` bridged, are the segments.  Collinear,
touching segments from different planes are merged at the end.  Written by hand: no library reduces
RANSAC planes to floorplan segments.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gasmap.floorplan.gravity import segment_planes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WallSegment:
    """A wall on the floor: ``start``/``end`` (2,) in metres (floor frame), the unit horizontal ``normal``
    (2,) of its plane, ``height_m`` (top of its inliers above the floor) and ``points`` (inlier count)."""

    start: np.ndarray
    end: np.ndarray
    normal: np.ndarray
    height_m: float
    points: int

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / max(np.linalg.norm(d), 1e-12)

    def transformed(self, T2: np.ndarray) -> "WallSegment":
        """Apply a 3×3 homogeneous 2D rigid transform."""
        R, t = T2[:2, :2], T2[:2, 2]
        return WallSegment(R @ self.start + t, R @ self.end + t, R @ self.normal, self.height_m, self.points)

    def to_dict(self) -> dict:
        return {"start": [float(v) for v in self.start], "end": [float(v) for v in self.end],
                "length_m": round(self.length, 4), "normal": [float(v) for v in self.normal],
                "height_m": round(float(self.height_m), 4), "points": int(self.points)}


def runs(occupied: np.ndarray, bridge: int) -> list[tuple[int, int]]:
    """Runs ``[first, last]`` of True in a 1D mask after bridging False gaps of at most ``bridge`` bins."""
    idx = np.flatnonzero(occupied)
    if len(idx) == 0:
        return []
    out = []
    first = prev = int(idx[0])
    for i in idx[1:]:
        i = int(i)
        if i - prev - 1 > bridge:
            out.append((first, prev))
            first = i
        prev = i
    out.append((first, prev))
    return out


def plane_to_segments(inliers: np.ndarray, normal3: np.ndarray, conf) -> list[WallSegment]:
    """Split one vertical plane's inliers (M×3, floor frame) into wall segments at gaps."""
    n2 = np.asarray(normal3[:2], dtype=np.float64)
    n2 /= np.linalg.norm(n2)
    d2 = np.array([-n2[1], n2[0]])
    xy = inliers[:, :2]
    offset = float(np.median(xy @ n2))
    s = xy @ d2
    z = inliers[:, 2]
    low = (z >= conf.wall_min_z_m) & (z <= conf.door_height_m)
    if low.sum() == 0:
        return []
    res = conf.resolution_m
    s0 = float(s.min())
    nbins = int(np.floor((s.max() - s0) / res)) + 1
    counts = np.bincount(np.floor((s[low] - s0) / res).astype(np.int64), minlength=nbins)
    bridge = int(np.floor(conf.wall_bridge_gap_m / res + 1e-9))
    height = float(np.percentile(z, 99))
    segments = []
    bin_of = np.floor((s - s0) / res).astype(np.int64)
    for first, last in runs(counts >= conf.wall_bin_min_points, bridge):
        inside = low & (bin_of >= first) & (bin_of <= last)
        lo, hi = float(s[inside].min()), float(s[inside].max())
        if hi - lo < conf.min_wall_length_m:
            continue
        segments.append(WallSegment(offset * n2 + lo * d2, offset * n2 + hi * d2, n2.copy(), height,
                                    int(inside.sum())))
    return segments


def merge_collinear(segments: list[WallSegment], angle_deg: float, offset_m: float, gap_m: float) -> list[WallSegment]:
    """Merge segments that lie on one line (angle and offset within tolerance) and overlap or touch
    (gap up to ``gap_m``).  Returns a new list; the merged segment keeps the longer one's line."""
    segs = sorted(segments, key=lambda w: -w.length)
    cos_tol = np.cos(np.radians(angle_deg))
    merged = True
    while merged:
        merged = False
        for i in range(len(segs)):
            a = segs[i]
            for j in range(i + 1, len(segs)):
                b = segs[j]
                if abs(float(a.direction @ b.direction)) < cos_tol:
                    continue
                n = np.array([-a.direction[1], a.direction[0]])
                if max(abs(float((b.start - a.start) @ n)), abs(float((b.end - a.start) @ n))) > offset_m:
                    continue
                sa = sorted([0.0, a.length])
                sb = sorted([float((b.start - a.start) @ a.direction), float((b.end - a.start) @ a.direction)])
                if sb[0] > sa[1] + gap_m or sb[1] < sa[0] - gap_m:
                    continue
                lo, hi = min(sa[0], sb[0]), max(sa[1], sb[1])
                segs[i] = WallSegment(a.start + lo * a.direction, a.start + hi * a.direction, a.normal,
                                      max(a.height_m, b.height_m), a.points + b.points)
                del segs[j]
                merged = True
                break
            if merged:
                break
    return segs


def extract_walls(points_floor: np.ndarray, conf, ceiling_height_m: float | None = None) -> list[WallSegment]:
    """Wall segments of a map (N×3 points in the floor frame, already thinned)."""
    pts = np.asarray(points_floor, dtype=np.float64)
    if ceiling_height_m is not None and ceiling_height_m > conf.wall_min_z_m + conf.min_wall_height_m:
        top = ceiling_height_m - 2 * conf.plane_dist_m
    else:
        top = np.inf
    band = pts[(pts[:, 2] >= conf.wall_min_z_m) & (pts[:, 2] <= top)] if len(pts) else pts
    if len(band) < conf.min_wall_points:
        log.warning("only %d map points between %.2f m and the ceiling: no walls", len(band), conf.wall_min_z_m)
        return []
    sin_tilt = np.sin(np.radians(conf.max_wall_tilt_deg))
    planes = segment_planes(band, conf.plane_dist_m, conf.ransac_iterations, conf.min_wall_points, conf.max_walls,
                            accept=lambda n: abs(float(n[2])) <= sin_tilt, seed=1,
                            coherent_gap_m=conf.wall_coherence_gap_m)
    # walls reach (nearly) the ceiling; tall furniture (a fridge, a bookcase side) usually does not
    min_top = conf.min_wall_top_frac * (ceiling_height_m if ceiling_height_m is not None else 2.5)
    segments = []
    for plane, inliers in planes:
        z = inliers[:, 2]
        if np.percentile(z, 99) - np.percentile(z, 1) < conf.min_wall_height_m or np.percentile(z, 99) < min_top:
            continue
        segments.extend(plane_to_segments(inliers, plane.normal, conf))
    segments = merge_collinear(segments, angle_deg=5.0, offset_m=2 * conf.plane_dist_m, gap_m=conf.wall_bridge_gap_m)
    log.info("walls: %d vertical planes -> %d segments, %.1f m in all", len(planes), len(segments),
             sum(w.length for w in segments))
    return segments


def dominant_yaw(segments: list[WallSegment]) -> float:
    """Length-weighted dominant wall direction modulo 90° (radians, in [-pi/4, pi/4]); 0 without walls."""
    if not segments:
        return 0.0
    ang = np.array([np.arctan2(w.direction[1], w.direction[0]) for w in segments])
    wgt = np.array([w.length for w in segments])
    return float(np.arctan2((wgt * np.sin(4 * ang)).sum(), (wgt * np.cos(4 * ang)).sum()) / 4)
