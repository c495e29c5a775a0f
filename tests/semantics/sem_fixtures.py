"""Helpers of the semantics tests: a tiny synthetic room rendered with Open3D's RaycastingScene
(floor + a few boxes with COCO classes), written as geometry keyframes, with an in-memory sequence
that serves instance/class masks and a ``gt/objects.json``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from gasmap.core.camera import Intrinsics
from gasmap.core.transforms import invert, make_T
from gasmap.datasets.base import Frame, FrameInfo, Sequence
from gasmap.io import Keyframe, write_keyframe

W, H = 240, 180
K = np.array([[180.0, 0, 119.5], [0, 180.0, 89.5], [0, 0, 1]])


@dataclass
class Box:
    iid: int
    coco_id: int
    cls: str
    center: tuple
    extent: tuple
    yaw: float
    rgb: tuple


def look_at(eye, target, up=(0, 0, 1.0)) -> np.ndarray:
    """``world_from_cam`` (OpenCV: x right, y down, z forward) of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def yaw_R(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def render(boxes: list[Box], world_from_cam: np.ndarray, seed: int = 0):
    """Colour (H×W×3 uint8), z-depth (m, 0 = miss), instance ids and COCO ids of one view."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    gid_to_box = {}
    floor = o3d.geometry.TriangleMesh.create_box(12, 12, 0.02)
    floor.translate((-6, -6, -0.02))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(floor))
    for b in boxes:
        m = o3d.geometry.TriangleMesh.create_box(*b.extent)
        m.translate(-np.asarray(b.extent) / 2)
        m.rotate(yaw_R(b.yaw), center=(0, 0, 0))
        m.translate(b.center)
        gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        gid_to_box[gid] = b
    vs, us = np.mgrid[0:H, 0:W]
    d_cam = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], -1)
    R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
    d_w = d_cam.reshape(-1, 3) @ R.T
    rays = np.concatenate([np.broadcast_to(t, d_w.shape), d_w], 1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy().reshape(H, W)          # = z-depth: the rays have unit z in the camera
    gids = ans["geometry_ids"].numpy().reshape(H, W)
    hit = np.isfinite(t_hit)
    depth = np.where(hit, t_hit, 0).astype(np.float32)
    inst = np.zeros((H, W), np.int32)
    cls = np.zeros((H, W), np.int32)
    rng = np.random.default_rng(seed)
    pts = t + d_w.reshape(H, W, 3) * depth[..., None]
    checker = ((np.floor(pts[..., 0] / 0.25) + np.floor(pts[..., 1] / 0.25)) % 2)[..., None]
    color = np.repeat(np.where(hit[..., None], 70 + 40 * checker, 0), 3, axis=2).astype(np.float32)
    for gid, b in gid_to_box.items():
        m = gids == gid
        inst[m], cls[m] = b.iid, b.coco_id
        color[m] = b.rgb
    color = np.clip(color + rng.normal(0, 4, color.shape), 0, 255).astype(np.uint8)
    return color, depth, inst, cls


ROOM = [
    Box(1, 62, "chair", (1.0, 0.6, 0.45), (0.5, 0.5, 0.9), 0.3, (200, 60, 50)),
    Box(2, 62, "chair", (1.0, -0.3, 0.45), (0.5, 0.5, 0.9), -0.2, (60, 180, 60)),
    Box(3, 67, "dining table", (-0.6, 0.2, 0.375), (1.6, 0.8, 0.75), 0.1, (180, 150, 90)),
    Box(4, 63, "sofa", (0.0, -1.6, 0.4), (1.8, 0.8, 0.8), 0.0, (60, 70, 190)),
]


class MemorySequence(Sequence):
    """Frames held in memory (with instance/class masks)."""

    layout = "memory"

    def __init__(self, root, frames: list[Frame]):
        super().__init__(Path(root))
        self.frames = frames
        self.infos = [f.info for f in frames]

    def load(self, info):
        return self.frames[info.index]

    @property
    def has_depth(self):
        return True

    @property
    def has_masks(self):
        return True


def make_room(tmp: Path, boxes=ROOM, n_views: int = 12, seed: int = 0, radius: float = 3.2):
    """Render ``n_views`` views on a circle around the room; write keyframes and gt/objects.json.

    Returns ``(scene_dir, geometry_dir, sequence)``.
    """
    scene_dir, geo = tmp / "scene", tmp / "geometry"
    frames = []
    rng = np.random.default_rng(seed)
    for i in range(n_views):
        a = 2 * np.pi * i / n_views + rng.uniform(-0.1, 0.1)
        eye = (radius * np.cos(a), radius * np.sin(a), 1.5 + rng.uniform(-0.1, 0.1))
        Twc = look_at(eye, (0, -0.2, 0.4))
        color, depth, inst, cls = render(boxes, Twc, seed + i)
        info = FrameInfo(i, f"{i:06d}", float(i), None, None, Twc)
        frames.append(Frame(info, color, depth, Intrinsics.from_K(K, W, H), inst, cls))
        write_keyframe(geo / "keyframes", Keyframe(i, i, f"{i:06d}", float(i), color, depth,
                                                   np.ones_like(depth), K, invert(Twc)))
    (scene_dir / "gt").mkdir(parents=True, exist_ok=True)
    objs = [{"id": b.iid, "class": b.cls, "coco_id": b.coco_id, "center": list(b.center),
             "extent": list(b.extent), "R": yaw_R(b.yaw).tolist()} for b in boxes]
    (scene_dir / "gt" / "objects.json").write_text(json.dumps({"objects": objs}))
    return scene_dir, geo, MemorySequence(scene_dir, frames)
