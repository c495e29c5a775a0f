"""A smooth, closed camera path through the free space of the rooms.

Positions follow a periodic cubic spline (scipy ``CubicSpline``, ``bc_type="periodic"``) through
control points, re-sampled at constant arc length so every frame moves the same distance.  One room:
a perturbed ellipse around the room centre.  Two rooms: a dumbbell — a lobe in each room joined by
two legs that pass through the door (eastwards on one side of the door centre, westwards on the
other), point-symmetric about the door so that the linearly turning yaw looks straight through the
door on both passages.  The yaw turns once (360°) at a constant rate, the height (1.3–1.5 m), pitch
(looking 11–17° down) and roll (±1.5°) vary slowly, so per-frame rotation is ~360°/frames.  The path
is closed: the last frame is one step before the first, so the sequence revisits its start.

Poses are ``world_from_cam`` in the OpenCV camera convention (x right, y down, z forward), world z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline


@dataclass(frozen=True)
class PathSpec:
    """Geometry of the path in the floor plane (metres) before sampling."""

    control_xy: np.ndarray   # K×2 control points, in travel order (closed)
    yaw0_deg: float          # heading of the camera at s = 0 (degrees, from +x towards +y)
    yaw_offset_deg: float    # constant offset of the view from the travel yaw (negative = to the right)


def look_rotation(yaw_rad: float, pitch_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """``world_from_cam`` rotation (3×3) of an OpenCV camera looking along yaw/pitch in a z-up world.

    Columns are the camera x (right), y (down), z (forward) axes in world coordinates; positive pitch
    looks up, positive roll turns the image clockwise.
    """
    f = np.array([np.cos(pitch_rad) * np.cos(yaw_rad), np.cos(pitch_rad) * np.sin(yaw_rad), np.sin(pitch_rad)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        r, d = c * r + s * d, -s * r + c * d
    return np.stack([r, d, f], axis=1)


def ellipse_path(center, semi_axes, rng: np.random.Generator, yaw_offset_deg: float = -15.0) -> PathSpec:
    """One room: a slightly irregular counter-clockwise ellipse starting at its southmost point."""
    th = np.radians(np.arange(-90, 270, 30, dtype=np.float64))
    ph1, ph2 = rng.uniform(0, 2 * np.pi, 2)
    rad = 1.0 + 0.06 * np.sin(2 * th + ph1) + 0.04 * np.sin(3 * th + ph2)
    pts = np.stack([center[0] + semi_axes[0] * rad * np.cos(th), center[1] + semi_axes[1] * rad * np.sin(th)], 1)
    return PathSpec(pts, 0.0, yaw_offset_deg)


def dumbbell_path(door_xy, half_gap: float, lobe_offset: float, lobe_radius: float,
                  yaw_offset_deg: float = 0.0) -> PathSpec:
    """Two rooms joined by a door in a wall of constant x (room A west of it, room B east).

    ``half_gap``: the two legs pass the door at ``door_y ∓ half_gap``; ``lobe_offset``: distance of each
    lobe centre from the door; ``lobe_radius``: lobe radius.  s = 0 is the eastward door passage.
    """
    xd, yd = float(door_xy[0]), float(door_xy[1])
    e, d, r = half_gap, lobe_offset, lobe_radius
    pts = [(xd, yd - e), (xd + 0.45, yd - e)]
    cb = np.array([xd + d, yd])
    for a in (-110, -50, 0, 50, 110):
        pts.append(tuple(cb + r * np.array([np.cos(np.radians(a)), np.sin(np.radians(a))])))
    pts += [(xd + 0.45, yd + e), (xd, yd + e), (xd - 0.45, yd + e)]
    ca = np.array([xd - d, yd])
    for a in (70, 130, 180, 230, 290):
        pts.append(tuple(ca + r * np.array([np.cos(np.radians(a)), np.sin(np.radians(a))])))
    pts.append((xd - 0.45, yd - e))
    return PathSpec(np.array(pts, dtype=np.float64), 0.0, yaw_offset_deg)


@dataclass(frozen=True)
class CameraPath:
    """Sampled path: ``world_from_cam`` N×4×4, arc length ``s_m`` N and total length ``length_m``."""

    world_from_cam: np.ndarray
    s_m: np.ndarray
    length_m: float

    @property
    def positions(self) -> np.ndarray:
        return self.world_from_cam[:, :3, 3]


def sample_path(spec: PathSpec, frames: int, rng: np.random.Generator, dense: int = 20000) -> CameraPath:
    """Sample ``frames`` poses at constant arc-length spacing along the closed spline of ``spec``."""
    pts = np.vstack([spec.control_xy, spec.control_xy[:1]])
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    spline = CubicSpline(chord, pts, bc_type="periodic")
    t = np.linspace(0.0, chord[-1], dense + 1)
    xy = spline(t)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    length = float(arc[-1])
    s = np.arange(frames) * (length / frames)
    t_s = np.interp(s, arc, t)
    pos_xy = spline(t_s)
    u = s / length
    ph = rng.uniform(0, 2 * np.pi, 3)
    z = 1.40 + 0.10 * np.sin(2 * np.pi * 2 * u + ph[0])
    pitch = np.radians(-14.0 + 3.0 * np.sin(2 * np.pi * 3 * u + ph[1]))
    roll = np.radians(1.5 * np.sin(2 * np.pi * 2 * u + ph[2]))
    yaw = np.radians(spec.yaw0_deg + spec.yaw_offset_deg) + 2 * np.pi * u
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        poses[i, :3, :3] = look_rotation(yaw[i], pitch[i], roll[i])
        poses[i, :3, 3] = (pos_xy[i, 0], pos_xy[i, 1], z[i])
    return CameraPath(poses, s, length)


def path_polyline(spec: PathSpec, samples: int = 2000) -> np.ndarray:
    """Dense closed polyline (samples×2) of the path in the floor plane, for clearance tests."""
    pts = np.vstack([spec.control_xy, spec.control_xy[:1]])
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    spline = CubicSpline(chord, pts, bc_type="periodic")
    return spline(np.linspace(0.0, chord[-1], samples + 1))
