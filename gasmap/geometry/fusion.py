"""Dense map from the keyframe store, after global optimisation.

One pass over the working keyframe store (each keyframe read once, with its refined pose):

1. the keyframe is written to the output store (:func:`gasmap.io.write_keyframe`, deflate level
   ``geometry.keyframe_compresslevel``, in a background thread so compression overlaps with fusion) with
   its refined ``cam_from_world``; compression is the largest cost of the fusion (level 6: ~110 ms CPU per
   640×480 keyframe, level 1: ~55 ms for files ~7% larger);
2. its colour and confidence-filtered depth are integrated into an Open3D ``ScalableTSDFVolume``
   (``geometry.tsdf_voxel_m``, truncation ``geometry.tsdf_trunc_voxels`` voxels) -> ``mesh.ply``;
3. its points go into a voxel grid (``geometry.map_voxel_m``) that keeps, per voxel, the mean position,
   mean colour and mean confidence of every observation that fell in it: the **duplicate removal** — each
   surface patch seen by many keyframes becomes one point -> ``map.ply`` (x, y, z, red, green, blue and a
   float ``confidence`` property, written with Open3D's tensor point cloud) and ``map.glb`` (the
   coloured mesh by Open3D's glTF writer, or the points by trimesh when the mesh is empty).

Memory: the TSDF and the voxel grid grow with the scanned surface, not with the number of keyframes
(measured: 100 keyframes spread over a 1000-frame synthetic sequence peak within 3% of all 1000).  The
TSDF dominates; it allocates blocks of ``geometry.tsdf_block_voxels``³ voxels around the surface, and
8³ blocks (Open3D's default is 16³) waste less of each block on empty space: 40% less TSDF memory on
that sequence for the same mesh.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gasmap.core.camera import backproject
from gasmap.core.transforms import invert, transform_points
from gasmap.io import atomic_path, read_keyframe, write_keyframe

log = logging.getLogger(__name__)


class VoxelMap:
    """Running voxel grid of coloured points with confidence (mean per voxel).

    Each :meth:`add` first reduces its points to per-voxel sums (one keyframe at 2-px stride has a few
    points per map voxel); the buffered sums are merged into the map when they hold as many entries as
    the map itself (and at least ``flush_every``), so merging costs O(log) sorts per entry overall instead
    of re-sorting the whole map every few keyframes, and the buffer stays within the map's own size."""

    def __init__(self, voxel_m: float, flush_every: int = 200_000):
        self.voxel = float(voxel_m)
        self.keys = np.zeros(0, np.int64)
        self.sum_xyz = np.zeros((0, 3))
        self.sum_rgb = np.zeros((0, 3))
        self.sum_conf = np.zeros(0)
        self.count = np.zeros(0, np.int64)
        self._buf: list[tuple] = []
        self._buf_n = 0
        self.flush_every = flush_every

    def _key(self, pts: np.ndarray) -> np.ndarray:
        q = np.floor(pts / self.voxel).astype(np.int64) + (1 << 20)
        if q.min(initial=0) < 0 or q.max(initial=0) >= (1 << 21):
            raise ValueError("map extends beyond ±20 000 voxels from the origin; increase geometry.map_voxel_m")
        return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]

    @staticmethod
    def _reduce(keys, xyz, rgb, conf, cnt):
        """Sum entries with equal keys: ``(keys, xyz, rgb, conf, count)`` with unique sorted keys."""
        uk, inv = np.unique(keys, return_inverse=True)
        inv = inv.reshape(-1)
        n = len(uk)
        return (uk, np.stack([np.bincount(inv, weights=xyz[:, c], minlength=n) for c in range(3)], 1),
                np.stack([np.bincount(inv, weights=rgb[:, c], minlength=n) for c in range(3)], 1),
                np.bincount(inv, weights=conf, minlength=n),
                np.bincount(inv, weights=cnt, minlength=n).astype(np.int64))

    def add(self, pts: np.ndarray, rgb: np.ndarray, conf: np.ndarray) -> None:
        if len(pts) == 0:
            return
        entry = self._reduce(self._key(pts), pts.astype(np.float64), rgb.astype(np.float64),
                             conf.astype(np.float64), np.ones(len(pts)))
        self._buf.append(entry)
        self._buf_n += len(entry[0])
        if self._buf_n >= max(self.flush_every, len(self.keys)):
            self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        parts = [(self.keys, self.sum_xyz, self.sum_rgb, self.sum_conf, self.count)] + self._buf
        self._buf, self._buf_n = [], 0
        self.keys, self.sum_xyz, self.sum_rgb, self.sum_conf, self.count = self._reduce(
            *(np.concatenate([p[i] for p in parts]) for i in range(5)))

    def result(self, min_count: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(xyz M×3 float64, rgb M×3 uint8, confidence M float32, count M)`` of voxels seen >= min_count times."""
        self._flush()
        keep = self.count >= min_count
        c = self.count[keep][:, None].astype(np.float64)
        xyz = self.sum_xyz[keep] / c
        rgb = np.clip(np.round(self.sum_rgb[keep] / c), 0, 255).astype(np.uint8)
        conf = (self.sum_conf[keep] / c[:, 0]).astype(np.float32)
        return xyz, rgb, conf, self.count[keep]


def write_map_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray, conf: np.ndarray) -> Path:
    """Coloured point cloud with a float ``confidence`` property (Open3D tensor PointCloud)."""
    import open3d as o3d
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.asarray(xyz, dtype=np.float32))
    pcd.point.colors = o3d.core.Tensor(np.asarray(rgb, dtype=np.uint8))
    pcd.point.confidence = o3d.core.Tensor(np.asarray(conf, dtype=np.float32).reshape(-1, 1))
    with atomic_path(path) as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), pcd):
            raise OSError(f"Open3D could not write {path}")
    return Path(path)


def read_map_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xyz, rgb uint8, confidence)`` of a map.ply written by :func:`write_map_ply`."""
    import open3d as o3d

    from gasmap.errors import InputError
    path = Path(path)
    if not path.is_file():
        raise InputError("map file not found", path, fix="re-run the geometry stage")
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point or "confidence" not in pcd.point:
        raise InputError("map.ply lacks positions or the confidence property", path, fix="re-run the geometry stage")
    rgb = pcd.point.colors.numpy()
    if rgb.dtype != np.uint8:
        rgb = np.clip(np.round(rgb * 255 if rgb.max(initial=0) <= 1.0 else rgb), 0, 255).astype(np.uint8)
    return pcd.point.positions.numpy().astype(np.float64), rgb, pcd.point.confidence.numpy().reshape(-1)


def write_glb(path: str | Path, mesh=None, points=None, point_colors=None) -> Path:
    """GLB (binary glTF) of an Open3D triangle mesh with vertex colours (Open3D's own glTF writer: ~0.1 s
    for a 130k-vertex mesh, without importing trimesh), or of the points (trimesh) when the mesh is empty."""
    with atomic_path(path) as tmp:
        if mesh is not None and len(mesh.triangles):
            import open3d as o3d
            if not o3d.io.write_triangle_mesh(str(tmp), mesh):   # tmp keeps the .glb suffix
                raise OSError(f"Open3D could not write {path}")
        else:
            import trimesh
            geom = trimesh.PointCloud(points if points is not None else np.zeros((0, 3)), colors=point_colors)
            tmp.write_bytes(trimesh.Scene(geom).export(file_type="glb"))
    return Path(path)


@dataclass
class FusionResult:
    mesh_path: Path
    map_path: Path
    glb_path: Path
    keyframe_paths: list[Path]
    map_points: int
    mesh_vertices: int
    mesh_triangles: int
    map_xyz: np.ndarray
    map_rgb: np.ndarray
    keyframe_K: np.ndarray           # N×3×3, in keyframe order
    image_size: tuple[int, int]      # (width, height) of the keyframes' images


def fuse(scratch_paths: list[Path], world_from_cam: np.ndarray, out: Path, conf) -> FusionResult:
    """Rewrite keyframes with refined poses into ``out/keyframes`` and build mesh.ply / map.ply / map.glb."""
    import open3d as o3d

    from gasmap.progress import progress
    out = Path(out)
    kf_dir = out / "keyframes"
    kf_dir.mkdir(parents=True, exist_ok=True)
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=conf.tsdf_voxel_m, sdf_trunc=conf.tsdf_voxel_m * conf.tsdf_trunc_voxels,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        volume_unit_resolution=int(conf.tsdf_block_voxels))
    vmap = VoxelMap(conf.map_voxel_m)
    written: list[Path] = []
    Ks: list[np.ndarray] = []
    size = (0, 0)
    pending = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        for path, T in progress(list(zip(scratch_paths, world_from_cam)), desc="fusion"):
            kf = read_keyframe(path)
            kf.cam_from_world = invert(np.asarray(T, dtype=np.float64))
            pending.append(pool.submit(write_keyframe, kf_dir, kf, conf.keyframe_compresslevel))
            if len(pending) > 4:
                written.append(pending.pop(0).result())
            H, W = kf.depth_m.shape
            Ks.append(np.asarray(kf.K, np.float64))
            size = (W, H)
            depth = np.ascontiguousarray(kf.depth_m.astype(np.float32))
            intr = o3d.camera.PinholeCameraIntrinsic(W, H, kf.K[0, 0], kf.K[1, 1], kf.K[0, 2], kf.K[1, 2])
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(kf.color)), o3d.geometry.Image(depth),
                depth_scale=1.0, depth_trunc=float(conf.max_depth_m), convert_rgb_to_intensity=False)
            vol.integrate(rgbd, intr, kf.cam_from_world)
            pts, pix = backproject(depth, kf.K, stride=2)   # 2-px footprint < map voxel at indoor range
            vmap.add(transform_points(np.asarray(T), pts.astype(np.float64)), kf.color.reshape(-1, 3)[pix],
                     kf.conf.reshape(-1)[pix])
        for f in pending:
            written.append(f.result())
    mesh = vol.extract_triangle_mesh()
    mesh_path = out / "mesh.ply"
    with atomic_path(mesh_path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise OSError(f"Open3D could not write {mesh_path}")
    xyz, rgb, cf, _ = vmap.result()
    map_path = write_map_ply(out / "map.ply", xyz, rgb, cf)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.triangles)
    glb_path = write_glb(out / "map.glb", mesh, xyz, rgb)
    log.info("fusion: %d keyframes, mesh %d vertices / %d triangles, map %d points",
             len(written), len(v), len(f), len(xyz))
    return FusionResult(mesh_path, map_path, glb_path, written, len(xyz), len(v), len(f), xyz, rgb,
                        np.stack(Ks) if Ks else np.zeros((0, 3, 3)), size)
