"""Voxel map, map.ply round trip, TSDF fusion of a hand-made plane."""

from __future__ import annotations

import numpy as np
import pytest

from gasmap.core.transforms import invert, make_T
from gasmap.errors import InputError
from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.engine import write_scratch_keyframe
from gasmap.geometry.fusion import VoxelMap, fuse, read_map_ply, write_map_ply
from gasmap.io import Keyframe, read_keyframe


def test_voxel_map_means_per_voxel():
    vm = VoxelMap(0.1, flush_every=2)
    vm.add(np.array([[0.01, 0.01, 0.01], [0.05, 0.05, 0.05]]), np.array([[0, 0, 0], [100, 50, 20]]), np.array([1.0, 0.5]))
    vm.add(np.array([[0.25, 0.0, 0.0], [-0.05, 0.0, 0.0]]), np.array([[10, 10, 10], [1, 2, 3]]), np.array([0.2, 0.4]))
    xyz, rgb, conf, count = vm.result()
    order = np.argsort(xyz[:, 0])
    xyz, rgb, conf, count = xyz[order], rgb[order], conf[order], count[order]
    assert np.allclose(xyz, [[-0.05, 0, 0], [0.03, 0.03, 0.03], [0.25, 0, 0]])
    assert rgb.tolist() == [[1, 2, 3], [50, 25, 10], [10, 10, 10]]
    assert np.allclose(conf, [0.4, 0.75, 0.2]) and count.tolist() == [1, 2, 1]


def test_map_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3))
    rgb = rng.integers(0, 255, (50, 3), dtype=np.uint8)
    conf = rng.uniform(size=50).astype(np.float32)
    path = write_map_ply(tmp_path / "map.ply", xyz, rgb, conf)
    x2, r2, c2 = read_map_ply(path)
    assert np.allclose(x2, xyz, atol=1e-6) and np.array_equal(r2, rgb) and np.allclose(c2, conf)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                      "property float y\nproperty float z\nend_header\n0 0 0\n")
    with pytest.raises(InputError, match="confidence"):
        read_map_ply(tmp_path / "bad.ply")


def test_fuse_plane_keyframes(tmp_path):
    W, H = 80, 60
    K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
    paths, poses = [], []
    for i in range(3):
        world_from_cam = make_T(np.eye(3), [0.1 * i, 0, 0])   # sideways, looking at the plane z = 2
        kf = Keyframe(kf=i, frame_index=i, frame_id=f"f{i}", timestamp=float(i),
                      color=np.full((H, W, 3), 120, np.uint8), depth_m=np.full((H, W), 2.0, np.float32),
                      conf=np.full((H, W), 0.5, np.float32), K=K, cam_from_world=np.eye(4))   # pose refined below
        paths.append(write_scratch_keyframe(tmp_path / "work", kf))
        poses.append(world_from_cam)
    conf = GeometryConfig(tsdf_voxel_m=0.02, map_voxel_m=0.05)
    res = fuse(paths, np.stack(poses), tmp_path / "out", conf)
    assert res.mesh_triangles > 0 and res.map_points > 0
    xyz, rgb, c = read_map_ply(res.map_path)
    assert np.allclose(xyz[:, 2], 2.0, atol=1e-5) and (rgb == 120).all() and np.allclose(c, 0.5)
    # voxel dedup: overlapping views add no duplicates (about one point per 5 cm cell of the seen area)
    seen_w = 2.0 * W / 60.0 + 0.2
    assert res.map_points <= (seen_w / 0.05 + 2) * (2.0 * H / 60.0 / 0.05 + 2)
    # the output store holds the refined poses
    kf1 = read_keyframe(res.keyframe_paths[1])
    assert np.allclose(kf1.cam_from_world, invert(poses[1]))
    import trimesh
    scene = trimesh.load(res.glb_path)
    assert sum(len(g.vertices) for g in scene.geometry.values()) == res.mesh_vertices
    g = next(iter(scene.geometry.values()))            # the mesh's vertex colours survive the GLB
    assert g.visual.kind == "vertex" and (np.abs(g.visual.vertex_colors[:, :3].astype(int) - 120) <= 1).all()


def test_voxel_map_incremental_merge_equals_one_batch():
    """Many small adds (per-add reduction, merges when the buffer reaches the map's size) give exactly the
    per-voxel means of one big add."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (3000, 3))
    rgb = rng.integers(0, 255, (3000, 3))
    conf = rng.uniform(size=3000)
    one = VoxelMap(0.2, flush_every=10**9)
    one.add(pts, rgb, conf)
    many = VoxelMap(0.2, flush_every=50)
    for s in range(0, 3000, 100):
        many.add(pts[s:s + 100], rgb[s:s + 100], conf[s:s + 100])
    a, b = one.result(), many.result()
    oa, ob = np.lexsort(a[0].T), np.lexsort(b[0].T)
    assert len(a[0]) == len(b[0]) > 900           # 10^3 voxels of 0.2 m in the 2 m cube
    assert np.allclose(a[0][oa], b[0][ob]) and np.array_equal(a[1][oa], b[1][ob])
    assert np.allclose(a[2][oa], b[2][ob]) and np.array_equal(a[3][oa], b[3][ob]) and a[3].sum() == 3000


def test_keyframe_store_compression_levels_round_trip(tmp_path):
    from gasmap.io import write_keyframe
    rng = np.random.default_rng(2)
    kf = Keyframe(kf=7, frame_index=70, frame_id="f70", timestamp=7.5,
                  color=rng.integers(0, 255, (12, 16, 3), dtype=np.uint8),
                  depth_m=rng.uniform(0.5, 4, (12, 16)).astype(np.float32),
                  conf=rng.uniform(size=(12, 16)).astype(np.float32), K=np.eye(3),
                  cam_from_world=make_T(np.eye(3), [1, 2, 3]))
    for level in (1, 6):
        back = read_keyframe(write_keyframe(tmp_path / str(level), kf, level))
        assert (back.kf, back.frame_index, back.frame_id, back.timestamp) == (7, 70, "f70", 7.5)
        for name in ("color", "depth_m", "conf", "K", "cam_from_world"):
            assert np.array_equal(getattr(back, name), getattr(kf, name)), name
