"""Small synthetic fixtures for the floorplan tests: point maps of box rooms (z up, floor at z = 0)
with a door, objects, and level cameras.  Points are sampled on a regular lattice with a little noise
so expectations can be worked out by hand."""

from __future__ import annotations

import numpy as np

from gasmap.core.transforms import invert, make_T

SPACING = 0.04  # metres between sampled points
CEILING = 2.5
DOOR = (1.0, 1.9)  # door in the interior wall: y range, 2.0 m high


def _rect(x0, x1, y0, y1, z, step=SPACING):
    xs = np.arange(x0, x1 + 1e-9, step)
    ys = np.arange(y0, y1 + 1e-9, step)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)


def _wall_x(x, y0, y1, z0=0.0, z1=CEILING, step=SPACING, hole=None):
    """Points of the wall plane x = const for y in [y0, y1], z in [z0, z1]; ``hole`` = (ya, yb, ztop)."""
    ys = np.arange(y0, y1 + 1e-9, step)
    zs = np.arange(z0, z1 + 1e-9, step)
    Y, Z = np.meshgrid(ys, zs)
    P = np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], 1)
    if hole is not None:
        ya, yb, zt = hole
        P = P[~((P[:, 1] > ya) & (P[:, 1] < yb) & (P[:, 2] < zt))]
    return P


def _wall_y(y, x0, x1, **kw):
    P = _wall_x(y, x0, x1, **kw)
    return P[:, [1, 0, 2]]


def box_points(x0, x1, y0, y1, z0, z1, step=0.02):
    """Surface points of an axis-aligned box (top and four sides)."""
    parts = [_rect(x0, x1, y0, y1, z1, step)]
    parts.append(_wall_x(x0, y0, y1, z0, z1, step))
    parts.append(_wall_x(x1, y0, y1, z0, z1, step))
    parts.append(_wall_y(y0, x0, x1, z0=z0, z1=z1, step=step))
    parts.append(_wall_y(y1, x0, x1, z0=z0, z1=z1, step=step))
    return np.concatenate(parts)


def two_room_points(seed: int = 0, noise: float = 0.005) -> np.ndarray:
    """Rooms A = [0, 3.95]×[0, 4] and B = [4.05, 7]×[0, 4] (wall thickness 0.1 m at x = 4), joined by a door
    at y ∈ [1.0, 1.9] (2.0 m high), ceiling at 2.5 m.  N×3, world = floor frame."""
    parts = [
        _rect(0, 3.95, 0, 4, 0.0), _rect(4.05, 7, 0, 4, 0.0), _rect(3.95, 4.05, DOOR[0], DOOR[1], 0.0),
        _rect(0, 3.95, 0, 4, CEILING), _rect(4.05, 7, 0, 4, CEILING),
        _wall_x(0.0, 0, 4), _wall_x(7.0, 0, 4),
        _wall_y(0.0, 0, 3.95), _wall_y(4.0, 0, 3.95), _wall_y(0.0, 4.05, 7), _wall_y(4.0, 4.05, 7),
        _wall_x(3.95, 0, 4, hole=(DOOR[0], DOOR[1], 2.0)), _wall_x(4.05, 0, 4, hole=(DOOR[0], DOOR[1], 2.0)),
    ]
    P = np.concatenate(parts)
    rng = np.random.default_rng(seed)
    return P + rng.normal(0, noise, P.shape)


def level_cameras(centres, yaws_deg) -> np.ndarray:
    """K×4×4 ``cam_from_world`` of level cameras (OpenCV: y down = world −z) at ``centres`` looking along ``yaw``."""
    out = []
    for c, yaw in zip(centres, yaws_deg):
        a = np.radians(yaw)
        fwd = np.array([np.cos(a), np.sin(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        right = np.cross(down, fwd)
        R_wc = np.stack([right, down, fwd], axis=1)  # columns: camera axes in world
        out.append(invert(make_T(R_wc, c)))
    return np.array(out)



#: objects of the two-room fixture: (class, coco_id, x0, x1, y0, y1, height)
OBJECTS = [("dining table", 67, 1.0, 2.0, 2.5, 3.2, 0.75), ("chair", 62, 2.3, 2.75, 0.5, 0.95, 0.9),
           ("bed", 65, 5.5, 6.8, 0.2, 2.2, 0.5)]
GT_ROOMS = [[[0, 0], [3.95, 0], [3.95, 4], [0, 4]], [[4.05, 0], [7, 0], [7, 4], [4.05, 4]]]
GT_WALLS = [[[0, 0], [0, 4]], [[7, 0], [7, 4]], [[0, 0], [7, 0]], [[0, 4], [7, 4]],
            [[4, 0], [4, 1.0]], [[4, 1.9], [4, 4]]]


def write_scene(root, transform=None, with_objects=True, with_gt=True):
    """Write geometry/, semantics/ and scene/gt/ for the two-room fixture under ``root``.

    ``transform``: optional 4×4 world_from_floor applied to every point and camera (the GT stays in the
    floor frame; alignment.json then holds gt_from_world = its inverse).  Returns (scene_dir, geometry, semantics).
    """
    import json
    from pathlib import Path

    import open3d as o3d

    from gasmap.core.transforms import transform_points

    root = Path(root)
    T = np.eye(4) if transform is None else np.asarray(transform)
    geo, sem, scene = root / "geometry", root / "semantics", root / "scene"
    for d in (geo, sem / "objects", scene / "gt"):
        d.mkdir(parents=True, exist_ok=True)
    room = two_room_points()
    objs = [box_points(x0, x1, y0, y1, 0.0, h) for _, _, x0, x1, y0, y1, h in OBJECTS]
    pts = np.concatenate([room, *objs]) if with_objects else room

    def save(path, P):
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(transform_points(T, P).astype(np.float32)))
        pc.point["colors"] = o3d.core.Tensor(np.full((len(P), 3), 0.5, np.float32))
        pc.point["confidence"] = o3d.core.Tensor(np.ones((len(P), 1), np.float32))
        o3d.t.io.write_point_cloud(str(path), pc)

    save(geo / "map.ply", pts)
    cams = level_cameras([[2, 2, 1.5], [2.5, 1.5, 1.4], [5.5, 2, 1.5], [5, 3, 1.6]], [0, 90, 180, 270])
    cams = np.array([C @ invert(T) for C in cams])
    np.savez(geo / "cam_from_world.npz", cam_from_world=cams, timestamps=np.arange(len(cams), dtype=float),
             frame_index=np.arange(len(cams)))
    if transform is not None:
        (geo / "alignment.json").write_text(json.dumps({"gt_from_world_se3": invert(T).tolist(), "metric": True}))
    records = []
    if with_objects:
        for k, ((cls, coco, *_), P) in enumerate(zip(OBJECTS, objs)):
            save(sem / "objects" / f"obj_{k:04d}.ply", P)
            records.append({"id": k, "class": cls, "coco_id": coco, "score": 0.9,
                            "points_file": f"objects/obj_{k:04d}.ply"})
    (sem / "objects.json").write_text(json.dumps({"objects": records, "up": [0, 0, 1]}))
    if with_gt:
        (scene / "gt" / "floorplan.json").write_text(json.dumps(
            {"rooms": [{"id": i, "polygon": p} for i, p in enumerate(GT_ROOMS)],
             "walls": [{"start": a, "end": b} for a, b in GT_WALLS], "up": [0, 0, 1], "floor_height": 0.0}))
        (scene / "gt" / "objects.json").write_text(json.dumps({"objects": [
            {"id": k, "class": cls, "coco_id": coco, "footprint": [[x0, y0], [x1, y0], [x1, y1], [x0, y1]],
             "height_range": [0, h]} for k, (cls, coco, x0, x1, y0, y1, h) in enumerate(OBJECTS)]}))
    return scene, geo, sem
