"""Synthetic scene generator: geometry/mask ground truth, layout, determinism, trackability.

Scenes here are small (160×120 or less, a few frames, 256-texel textures) so the suite stays fast.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from gasmap.core.camera import backproject
from gasmap.core.transforms import invert, is_rigid, transform_points
from gasmap.errors import ConfigError
from gasmap.synth import generate as gen
from gasmap.synth.camera_path import look_rotation, sample_path
from gasmap.synth.config import SynthConfig
from gasmap.synth.mesh import MeshBuilder
from gasmap.synth.scene import COCO_IDS, build_scene
from gasmap.synth.texture import TextureBank

SMALL = SynthConfig(seed=3, rooms=2, num_objects=8, frames=6, width=160, height=120, texture_size=256)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "scene"
    gen.generate(out, SMALL)
    return out


def _read_traj(root: Path) -> np.ndarray:
    rows = [np.array([float(v) for v in line.split()]) for line in (root / "traj.txt").read_text().splitlines()]
    assert all(len(r) == 16 for r in rows)
    return np.stack([r.reshape(4, 4) for r in rows])


def _K(root: Path) -> np.ndarray:
    cam = json.loads((root / "cam_params.json").read_text())["camera"]
    return np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])


# ----------------------------------------------------------------------------------------------
# unit pieces with hand-computed values


def test_look_rotation_hand_computed():
    # looking along +x, level: camera x (right) = -y world, camera y (down) = -z, camera z (forward) = +x
    R = look_rotation(0.0, 0.0)
    np.testing.assert_allclose(R, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    # looking along +y and 90 deg down: forward = -z
    R = look_rotation(np.pi / 2, -np.pi / 2)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)
    assert np.isclose(np.linalg.det(look_rotation(0.3, -0.2, 0.05)), 1.0)


def test_box_has_outward_normals_and_metric_texture_frame():
    mb = MeshBuilder()
    mb.add_box((1.0, 2.0, 0.5), (2.0, 1.0, 1.0), material=3, instance=7)
    m = mb.finish()
    assert m.triangles.shape == (12, 3) and set(m.instance) == {7} and set(m.material) == {3}
    centroids = m.vertices[m.triangles].mean(1)
    # every face normal points away from the box centre
    assert np.all(np.einsum("ij,ij->i", m.normals, centroids - [1.0, 2.0, 0.5]) > 0)
    # texture coordinates are metres on the face: the two ends of a 2 m edge differ by 2 in u or v
    tri = int(np.flatnonzero(np.isclose(m.normals[:, 1], -1))[0])    # a face of the y = 1.5 side
    uv = lambda p: (m.uv_map[tri, :3] @ p + m.uv_map[tri, 3], m.uv_map[tri, 4:7] @ p + m.uv_map[tri, 7])  # noqa
    du = np.subtract(uv(np.array([2.0, 1.5, 0.0])), uv(np.array([0.0, 1.5, 0.0])))
    dv = np.subtract(uv(np.array([0.0, 1.5, 1.0])), uv(np.array([0.0, 1.5, 0.0])))
    # a viewer facing the y = 1.5 face looks along +y, so their right is +x: u grows with x (no mirroring)
    np.testing.assert_allclose(du, [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(dv, [0.0, -1.0], atol=1e-6)  # texture rows run down on vertical faces


def test_texture_sample_is_exact_at_texel_centres():
    bank = TextureBank.build(np.random.default_rng(0), size=128, levels=3)
    m, (y, x) = 5, (17, 40)
    texel = bank.atlas[bank.offsets[m, 0] + y * 128 + x].astype(np.float32) / 255
    u, v = (x + 0.5) * bank.texel_m, (y + 0.5) * bank.texel_m
    got = bank.sample(np.array([m]), np.array([u]), np.array([v]), np.array([bank.texel_m]))
    np.testing.assert_allclose(got[0], texel, atol=1e-6)
    # wraps: one period further is the same colour
    got2 = bank.sample(np.array([m]), np.array([u + 128 * bank.texel_m]), np.array([v]), np.array([bank.texel_m]))
    np.testing.assert_allclose(got2, got, atol=1e-6)


@pytest.mark.parametrize("bad", [{"rooms": 3}, {"num_objects": 20}, {"num_objects": 2}, {"frames": 1},
                                 {"width": 8}, {"fov_deg": 150.0}, {"jpeg_quality": 80}, {"texture_size": 300},
                                 {"exposure": 1.5}, {"blur_samples": 0}, {"noise_std": -1.0},
                                 {"gain_jitter": 0.8}])
def test_bad_config_is_a_config_error(bad, tmp_path):
    with pytest.raises(ConfigError):
        gen.generate(tmp_path / "x", dataclasses.replace(SMALL, **bad))
    assert not (tmp_path / "x").exists()


def test_cli_rejects_unknown_conf_key(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key"):
        gen.main([str(tmp_path / "x"), "--conf", '{"colour": 1}'])


def test_failed_run_leaves_nothing(tmp_path, monkeypatch):
    from gasmap.synth.render import Renderer
    calls = {"n": 0}
    real = Renderer.render

    def flaky(self, T):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk full")
        return real(self, T)

    monkeypatch.setattr(Renderer, "render", flaky)
    with pytest.raises(RuntimeError, match="disk full"):
        gen.generate(tmp_path / "out", dataclasses.replace(SMALL, frames=4, width=32, height=24))
    assert not (tmp_path / "out").exists()
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# the written scene


def test_replica_layout_read_back_with_cv2(small_scene):
    root = small_scene
    cam = json.loads((root / "cam_params.json").read_text())["camera"]
    assert (cam["w"], cam["h"], cam["scale"]) == (160, 120, 6553.5)
    assert cam["cx"] == 79.5 and cam["cy"] == 59.5
    poses = _read_traj(root)
    assert len(poses) == SMALL.frames and all(is_rigid(T, 1e-6) for T in poses)
    for i in range(SMALL.frames):
        color = cv2.imread(str(root / "results" / f"frame{i:06d}.jpg"), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(root / "results" / f"depth{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        inst = cv2.imread(str(root / "gt" / "masks" / f"instance{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        cls = cv2.imread(str(root / "gt" / "masks" / f"class{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert color.shape == (120, 160, 3) and color.dtype == np.uint8
        assert depth.dtype == np.uint16 and inst.dtype == np.uint16 and cls.dtype == np.uint16
        assert depth.shape == inst.shape == cls.shape == (120, 160)
        assert depth.min() > 0                       # closed rooms: every ray hits
        assert 0.2 < depth.min() / 6553.5 and depth.max() / 6553.5 < 12.0
        assert color.std() > 20                      # not blank
    objects = json.loads((root / "gt" / "objects.json").read_text())
    assert len(objects["objects"]) == SMALL.num_objects
    for o in objects["objects"]:
        assert o["coco_id"] == COCO_IDS[o["class"]]
        assert np.allclose(np.asarray(o["R"]) @ np.asarray(o["R"]).T, np.eye(3), atol=1e-6)
        assert len(o["footprint"]) == 4 and o["height_range"][0] >= -1e-9 and o["height_range"][1] > 0.3
    fp = json.loads((root / "gt" / "floorplan.json").read_text())
    assert fp["up"] == [0.0, 0.0, 1.0] and fp["floor_height"] == 0.0 and len(fp["rooms"]) == 2
    mesh = o3d.io.read_triangle_mesh(str(root / "gt" / "mesh.ply"))
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_colors()


def test_depth_backprojects_onto_gt_mesh_within_1mm(small_scene):
    root = small_scene
    K, poses = _K(root), _read_traj(root)
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(root / "gt" / "mesh.ply")))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    worst = 0.0
    for i in range(SMALL.frames):
        depth = cv2.imread(str(root / "results" / f"depth{i:06d}.png"), cv2.IMREAD_UNCHANGED) / 6553.5
        pts, _ = backproject(depth.astype(np.float32), K)
        world = transform_points(poses[i], pts.astype(np.float64)).astype(np.float32)
        dist = scene.compute_distance(o3d.core.Tensor(world)).numpy()
        worst = max(worst, float(dist.max()))
    assert worst < 1e-3, f"back-projected depth is {worst * 1000:.2f} mm off the mesh"


def test_masks_agree_with_ray_hits_and_objects_json(small_scene):
    root = small_scene
    world = gen.build_world(SMALL)
    objects = {o["id"]: o for o in json.loads((root / "gt" / "objects.json").read_text())["objects"]}
    poses = _read_traj(root)
    for i in (0, 3, 5):
        _, prim, _ = world.renderer.cast(poses[i])
        expect = world.scene.mesh.instance[prim.reshape(120, 160)]
        inst = cv2.imread(str(root / "gt" / "masks" / f"instance{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        cls = cv2.imread(str(root / "gt" / "masks" / f"class{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(inst, expect)
        lut = np.zeros(max(objects) + 1, np.uint16)
        for k, o in objects.items():
            lut[k] = o["coco_id"]
        np.testing.assert_array_equal(cls, lut[inst])
        assert set(np.unique(inst)) - {0} <= set(objects)


def test_adapter_reads_the_scene(small_scene):
    from gasmap.datasets import open_sequence
    seq = open_sequence(small_scene)
    assert seq.layout == "replica" and len(seq) == SMALL.frames and seq.has_depth
    K = seq.intrinsics
    assert (K.width, K.height) == (160, 120)
    frame = seq[2]
    depth = cv2.imread(str(small_scene / "results" / "depth000002.png"), cv2.IMREAD_UNCHANGED) / 6553.5
    np.testing.assert_allclose(frame.depth_m, depth, atol=1e-6)
    np.testing.assert_allclose(frame.world_from_cam, _read_traj(small_scene)[2], atol=1e-9)
    if frame.instance_mask is not None:
        inst = cv2.imread(str(small_scene / "gt" / "masks" / "instance000002.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(frame.instance_mask, inst)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_scene(small_scene, tmp_path):
    again = gen.generate(tmp_path / "again", SMALL)
    assert _digest(again) == _digest(small_scene)
    other = gen.generate(tmp_path / "other", dataclasses.replace(SMALL, seed=SMALL.seed + 1))
    a = json.loads((small_scene / "gt" / "objects.json").read_text())
    b = json.loads((other / "gt" / "objects.json").read_text())
    assert a["objects"] != b["objects"] and a["rooms"] != b["rooms"]


def test_exposure_poses_interpolate_between_frames():
    T0 = np.eye(4)
    T1 = np.eye(4)
    T1[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.2, 0.0]))[0]
    T1[:3, 3] = [0.1, 0.0, 0.0]
    path = np.stack([T0, T1, T1])
    P = gen.exposure_poses(path, 1, 1.0, 2)           # instants 0.75 and 1.25 of the frame interval
    assert np.allclose(P[0][:3, 3], [0.075, 0, 0]) and np.allclose(P[1], T1)
    assert np.isclose(cv2.Rodrigues(P[0][:3, :3])[0].ravel()[1], 0.15)
    assert np.allclose(gen.exposure_poses(path, 0, 0.5, 3)[0], T0)     # clamped at the path's start
    assert np.allclose(gen.exposure_poses(path, 1, 0.5, 3)[1], T1)     # an odd count's middle: the frame


def test_exposure_poses_wrap_around_a_closed_path():
    """The generator's paths are loops: frame 0's shutter opens while the camera still travels from the
    last frame towards it, so its blur is centred on its own pose (clamped, it was one-sided)."""
    poses = []
    for i in range(4):                  # a square loop, 1 m sides, turning 90 deg about z per frame
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2 * i]))[0]
        T[:3, 3] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]][i]
        poses.append(T)
    path = np.stack(poses)
    P = gen.exposure_poses(path, 0, 0.5, 2, closed=True)   # instants -0.125 and +0.125 of frame 0
    assert np.allclose(P[0][:3, 3], [0, 0.125, 0]) and np.allclose(P[1][:3, 3], [0.125, 0, 0])
    assert np.isclose(cv2.Rodrigues(P[0][:3, :3])[0].ravel()[2], -np.pi / 2 * 0.125)
    Q = gen.exposure_poses(path, 3, 0.5, 2, closed=True)   # the last frame's reaches on to frame 0
    assert np.allclose(Q[1][:3, 3], [0, 0.875, 0])
    clamped = gen.exposure_poses(path, 0, 0.5, 2)
    assert np.allclose(clamped[0], path[0])


def test_camera_effects_blur_and_noise_the_colour_only(small_scene, tmp_path):
    """Motion blur, gain and noise change the colour frames (blur lowers their sharpness); depth, masks and
    poses stay the still frames'; the same config writes the same bytes."""
    conf = dataclasses.replace(SMALL, exposure=1.0, blur_samples=5, noise_std=2.0, gain_jitter=0.05)
    out = gen.generate(tmp_path / "fx", conf)
    for name in ("results/depth000002.png", "gt/masks/instance000002.png", "traj.txt"):
        assert (out / name).read_bytes() == (small_scene / name).read_bytes()
    still = cv2.imread(str(small_scene / "results/frame000002.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    fx = cv2.imread(str(out / "results/frame000002.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    assert 1.0 < np.abs(fx - still).mean() < 40.0
    blur = gen.generate(tmp_path / "blur", dataclasses.replace(SMALL, exposure=1.0, blur_samples=5))
    b = cv2.imread(str(blur / "results/frame000002.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    assert cv2.Laplacian(b, cv2.CV_32F).var() < 0.9 * cv2.Laplacian(still, cv2.CV_32F).var()
    gain = json.loads((out / "gt" / "scene.json").read_text())["gain"]
    assert 0.8 < gain["min"] <= gain["max"] < 1.25
    assert _digest(gen.generate(tmp_path / "again", conf)) == _digest(out)


# ----------------------------------------------------------------------------------------------
# layout properties over several seeds (no rendering)


@pytest.mark.parametrize("seed,rooms,k", [(0, 1, 6), (1, 1, 15), (2, 2, 10), (5, 2, 15)])
def test_layout_no_overlaps_inside_rooms_camera_in_free_space(seed, rooms, k):
    sc = build_scene(np.random.default_rng(seed), rooms, k, 70.0, 4 / 3)
    assert len(sc.objects) == k
    feet = [Polygon(o.footprint) for o in sc.objects]
    for i in range(len(feet)):
        room = Polygon(sc.rooms[sc.objects[i].room].polygon)
        assert room.contains(feet[i]), f"object {i + 1} leaves its room"
        for j in range(i + 1, len(feet)):
            assert not feet[i].intersects(feet[j]), f"objects {i + 1} and {j + 1} overlap"
    path = sample_path(sc.path, 300, np.random.default_rng(0))
    free = sc.free_space
    walls = unary_union([LineString(w["segment"]) for w in sc.walls])
    furniture = unary_union(feet)
    for T in path.world_from_cam:
        c = Point(T[0, 3], T[1, 3])
        assert free.contains(c)
        assert c.distance(walls) > 0.4 and c.distance(furniture) > 0.45
        assert 1.25 < T[2, 3] < 1.55
    # the camera centre is far from every triangle of the mesh (never inside geometry)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(sc.mesh.vertices), o3d.core.Tensor(sc.mesh.triangles.astype(np.uint32)))
    d = rs.compute_distance(o3d.core.Tensor(path.positions.astype(np.float32))).numpy()
    assert d.min() > 0.4
    # z-up world, floor at 0: furniture stands on the floor
    assert all(abs(o.height_range[0]) < 1e-9 for o in sc.objects)


@pytest.mark.parametrize("seed,rooms", [(0, 1), (4, 1), (0, 2), (7, 2)])
def test_default_path_is_trackable_and_closes_the_loop(seed, rooms):
    sc = build_scene(np.random.default_rng(seed), rooms, 10, 70.0, 4 / 3)
    path = sample_path(sc.path, 300, np.random.default_rng(1))
    st = gen.motion_stats(path.world_from_cam)
    assert 0.01 <= st["step_mean_m"] and st["step_max_m"] <= 0.03
    assert st["rot_max_deg"] <= 1.5
    # stride-10 keyframes move 10-30 cm
    kf = path.positions[::10]
    d = np.linalg.norm(np.diff(kf, axis=0), axis=1)
    assert d.min() > 0.1 and d.max() < 0.3
    # closed: the last frame is one step before the first
    assert np.linalg.norm(path.positions[-1] - path.positions[0]) < 0.035


def test_floorplan_walls_hand_checked_for_one_room():
    sc = build_scene(np.random.default_rng(0), 1, 6, 70.0, 4 / 3)
    r = sc.rooms[0]
    segs = sorted(tuple(map(tuple, w["segment"])) for w in sc.walls)
    expect = sorted([((r.x0, r.y0), (r.x1, r.y0)), ((r.x1, r.y1), (r.x0, r.y1)),
                     ((r.x1, r.y0), (r.x1, r.y1)), ((r.x0, r.y1), (r.x0, r.y0))])
    np.testing.assert_allclose(np.array(segs), np.array(expect), atol=1e-6)


def test_two_room_walls_leave_the_door_open():
    sc = build_scene(np.random.default_rng(2), 2, 8, 70.0, 4 / 3)
    door = sc.doors[0]
    opening = LineString([(door.x0 - 0.01, door.center[1]), (door.x1 + 0.01, door.center[1])])
    walls = [LineString(w["segment"]) for w in sc.walls]
    assert not any(w.intersects(opening) for w in walls)
    # the walls on the shared wall stop exactly at the door edges
    ys = sorted({round(p[1], 6) for w in sc.walls for p in w["segment"] if abs(p[0] - door.x0) < 1e-6})
    assert round(door.y0, 6) in ys and round(door.y1, 6) in ys


# ----------------------------------------------------------------------------------------------
# what the downstream stages rely on: every object seen from several views, textures trackable


@pytest.mark.parametrize("rooms,min_arc_deg", [(1, 20.0), (2, 6.0)])
def test_every_object_seen_from_several_views(rooms, min_arc_deg):
    conf = SynthConfig(seed=2, rooms=rooms, num_objects=10, frames=300, width=80, height=60, texture_size=128)
    world = gen.build_world(conf)
    poses = world.path.world_from_cam[::6]
    seen = {o.id: [] for o in world.scene.objects}
    for T in poses:
        inst = world.renderer.render(T).instance
        ids, counts = np.unique(inst, return_counts=True)
        for k, c in zip(ids, counts):
            if k and c >= 15:
                seen[int(k)].append(T[:3, 3])
    for o in world.scene.objects:
        views = np.array(seen[o.id])
        assert len(views) >= 3, f"object {o.id} ({o.cls}) seen in {len(views)} of {len(poses)} views"
        dirs = views[:, :2] - o.center[:2]
        ang = np.degrees(np.ptp(np.unwrap(np.sort(np.arctan2(dirs[:, 1], dirs[:, 0])))))
        assert ang > min_arc_deg, f"object {o.id} ({o.cls}) seen from a {ang:.0f} deg arc only"


def _orb_inliers(world, i: int, j: int) -> int:
    """ORB matches between frames i and j that agree with the ground-truth geometry (< 2 px)."""
    a = world.renderer.render(world.path.world_from_cam[i])
    b = world.renderer.render(world.path.world_from_cam[j])
    orb = cv2.ORB_create(2000)
    ka, da = orb.detectAndCompute(cv2.cvtColor(a.color, cv2.COLOR_RGB2GRAY), None)
    kb, db = orb.detectAndCompute(cv2.cvtColor(b.color, cv2.COLOR_RGB2GRAY), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    K = world.intrinsics.K
    b_from_a = invert(world.path.world_from_cam[j]) @ world.path.world_from_cam[i]
    good = 0
    for m in matches:
        u, v = ka[m.queryIdx].pt
        z = a.depth_m[int(round(v)), int(round(u))]
        p = np.linalg.inv(K) @ [u, v, 1.0] * z
        q = K @ transform_points(b_from_a, p[None])[0]
        if np.hypot(*(q[:2] / q[2] - kb[m.trainIdx].pt)) < 2.0:
            good += 1
    return good


def test_textures_give_many_geometrically_correct_orb_matches():
    conf = SynthConfig(seed=1, rooms=2, num_objects=8, frames=300, width=640, height=480, texture_size=512)
    world = gen.build_world(conf)
    # consecutive frames and a stride-10 keyframe pair, at a door passage and inside a room
    # measured (seed 1): ~1200 of 2000 features for consecutive frames, ~400 at stride 10
    consecutive = [_orb_inliers(world, i, i + 1) for i in (0, 80)]
    stride10 = _orb_inliers(world, 80, 90)
    assert min(consecutive) >= 800 and stride10 >= 250, (consecutive, stride10)


def test_gasmap_synth_command_reports_bad_flags_in_one_line(tmp_path, capsys):
    from gasmap.cli import main as gasmap_main
    with pytest.raises(SystemExit) as exc:
        gasmap_main(["synth", str(tmp_path / "x"), "--objects", "40", "--frames", "3"])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "num_objects" in err[0] and "6..15" in err[0]
    assert not (tmp_path / "x").exists()


def test_cli_flags_override_conf(tmp_path):
    out = tmp_path / "cli"
    gen.main([str(out), "--seed", "4", "--frames", "2", "--rooms", "1", "--objects", "6", "--width", "40",
              "--height", "30", "--set", "texture_size=128"])
    info = json.loads((out / "gt" / "scene.json").read_text())
    assert info["config"] == {**dataclasses.asdict(SynthConfig()), "seed": 4, "frames": 2, "rooms": 1,
                              "num_objects": 6, "width": 40, "height": 30, "texture_size": 128}
    assert len(json.loads((out / "gt" / "floorplan.json").read_text())["walls"]) == 4
    assert cv2.imread(str(out / "results" / "frame000001.jpg")).shape == (30, 40, 3)
