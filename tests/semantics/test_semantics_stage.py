"""The semantics stage end to end on a rendered room (oracle detector), its outputs and its errors."""

import json

import numpy as np
import pytest

from gasmap.errors import ConfigError, InputError
from gasmap.io import Keyframe, write_json, write_keyframe
from gasmap.scenes import SceneSpec
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.stage import main, run, select_keyframes

from sem_fixtures import K, ROOM, make_room


def test_select_keyframes():
    assert select_keyframes([0, 3, 9, 10, 12, 25, 26, 40], 10) == [0, 3, 5, 7]
    assert select_keyframes([0, 1, 2], 1) == [0, 1, 2]


def test_room_with_oracle_detections(room, tmp_path):
    scene_dir, geo, seq = room
    out = tmp_path / "sem"
    conf = SemanticsConfig(detector="auto", frame_step=1)
    run(SceneSpec("room", str(scene_dir), "replica"), geo, out, conf, sequence=seq)
    m = json.loads((out / "metrics.json").read_text())
    assert m["detector"] == "gt"
    assert m["precision_iou25"] >= 0.9 and m["recall_iou25"] >= 0.9, m["eval"]
    assert m["duplicates"] == 0 and m["merges"] == 0
    objs = json.loads((out / "objects.json").read_text())
    assert sorted(o["class"] for o in objs["objects"]) == sorted(b.cls for b in ROOM)
    np.testing.assert_allclose(objs["up"], [0, 0, 1], atol=0.01)   # the floor plane
    o = objs["objects"][0]
    for key in ("id", "class", "coco_id", "score", "observations", "num_points", "voxels", "aabb", "obb",
                "footprint", "height_range", "points_file"):
        assert key in o
    import open3d as o3d
    pcd = o3d.io.read_point_cloud(str(out / o["points_file"]))
    assert len(pcd.points) == o["num_points"] > 0
    total = len(o3d.io.read_point_cloud(str(out / "instances.ply")).points)
    assert total == sum(x["num_points"] for x in objs["objects"])
    assert len(list((out / "overlays").glob("*.png"))) == conf.overlays
    # every fused chair sits where the GT chair is (within 10 cm)
    # (matched by distance: sorting centres that tie in x to 1e-6 would pair them at random)
    gt_chairs = np.array([b.center[:2] for b in ROOM if b.cls == "chair"])
    got = np.array([o["obb"]["center"][:2] for o in objs["objects"] if o["class"] == "chair"])
    assert got.shape == gt_chairs.shape
    dist = np.linalg.norm(got[:, None, :] - gt_chairs[None, :, :], axis=2)
    assert sorted(dist.argmin(axis=1).tolist()) == list(range(len(gt_chairs)))
    assert dist.min(axis=1).max() < 0.1


def test_keyframe_without_depth_is_skipped_with_a_reason(tmp_path):
    scene_dir, geo, seq = make_room(tmp_path, n_views=4)
    # keyframe 2 loses its depth (e.g. everything filtered by confidence)
    kf = Keyframe(2, 2, "000002", 2.0, seq[2].color, np.zeros_like(seq[2].depth_m),
                  np.ones_like(seq[2].depth_m), K, np.linalg.inv(seq[2].world_from_cam))
    write_keyframe(geo / "keyframes", kf)
    out = tmp_path / "sem"
    run(SceneSpec("room", str(scene_dir)), geo, out, SemanticsConfig(detector="gt", frame_step=1), sequence=seq)
    m = json.loads((out / "metrics.json").read_text())
    n_dets_kf2 = m["frames"][2]["detections"]
    assert n_dets_kf2 >= 1
    assert m["observations_skipped"]["no valid depth inside the mask"] == n_dets_kf2
    assert m["keyframes_processed"] == 4 and m["num_instances"] >= 1


def test_bad_inputs(tmp_path, room):
    scene_dir, geo, seq = room
    with pytest.raises(InputError, match="keyframe folder not found"):
        run(None, tmp_path / "nowhere", tmp_path / "o", SemanticsConfig(detector="ssd_coco"))
    (tmp_path / "empty" / "keyframes").mkdir(parents=True)
    with pytest.raises(InputError, match="no keyframes"):
        run(None, tmp_path / "empty", tmp_path / "o", SemanticsConfig(detector="ssd_coco"))
    with pytest.raises(ConfigError, match="needs --scene"):
        run(None, geo, tmp_path / "o", SemanticsConfig(detector="gt"))
    write_json(geo / "alignment.json", {"gt_from_world_se3": [[1, 0, 0]], "metric": True})
    with pytest.raises(InputError, match="gt_from_world"):
        run(SceneSpec("room", str(scene_dir)), geo, tmp_path / "o", SemanticsConfig(detector="gt"), sequence=seq)
    assert not (tmp_path / "o" / "objects.json").exists()
    with pytest.raises(ConfigError, match="unknown config key"):
        main(["--scene", "{}", "--geometry", str(geo), "-o", str(tmp_path / "o"), "--conf", '{"detectr": "gt"}'])
    with pytest.raises(ConfigError, match="scene"):
        main(["--scene", '{"path": "x"}', "--geometry", str(geo), "-o", str(tmp_path / "o")])
    from gasmap.config import parse_section
    with pytest.raises(ConfigError, match="min_score"):
        parse_section("semantics", {"min_score": 1.5})
    with pytest.raises(ConfigError, match="merge_criterion"):
        parse_section("semantics", {"merge_criterion": "dice"})


def test_cli_on_a_frame_without_objects(tmp_path, ssd_model):
    """ssd_coco through the CLI on a keyframe of plain grey: no detections, empty but valid outputs."""
    img = np.full((120, 160, 3), 128, np.uint8)
    depth = np.full((120, 160), 2.0, np.float32)
    write_keyframe(tmp_path / "geo" / "keyframes", Keyframe(0, 0, "0", 0.0, img, depth, np.ones_like(depth), K,
                                                             np.eye(4)))
    scene = json.dumps({"scene": "grey", "path": str(tmp_path / "none")})
    assert main(["--scene", scene, "--geometry", str(tmp_path / "geo"), "-o", str(tmp_path / "out"),
                 "--conf", '{"detector": "ssd_coco", "floor": false}', "--set", "ssd_tiles=[]"]) == 0
    objs = json.loads((tmp_path / "out" / "objects.json").read_text())
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert objs["objects"] == [] and m["keyframes_without_detections"] == 1 and m["detector"] == "ssd_coco"


def test_sun3d_fragment_with_ssd(sun3d_fragment, tmp_path, ssd_model):
    """SUN3D fragment 2, keyframes from GT poses + depth, ssd_coco: the foreground office chair is one
    chair instance, seen in every processed keyframe, with a chair-sized box standing on the floor."""
    import cv2

    from gasmap.core.transforms import invert
    from gasmap.io import read_matrix
    Ks = read_matrix(sun3d_fragment.parent / "camera-intrinsics.txt", (3, 3))
    for i, c in enumerate(sorted(sun3d_fragment.glob("frame-*.color.png"))[:41:10]):
        stem = c.name[: -len(".color.png")]
        rgb = cv2.imread(str(c))[:, :, ::-1].copy()
        depth = cv2.imread(str(sun3d_fragment / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        pose = read_matrix(sun3d_fragment / f"{stem}.pose.txt", (4, 4), rigid=True)
        write_keyframe(tmp_path / "geo" / "keyframes", Keyframe(i, 10 * i, stem, float(i), rgb,
                                                                depth.astype(np.float32),
                                                                np.ones_like(depth, np.float32), Ks, invert(pose)))
    out = tmp_path / "sem"
    run(SceneSpec("sun3d", str(sun3d_fragment), "sun3d"), tmp_path / "geo", out, SemanticsConfig(detector="ssd_coco"))
    objs = json.loads((out / "objects.json").read_text())["objects"]
    chairs = [o for o in objs if o["class"] == "chair"]
    assert len(chairs) >= 1
    main_chair = max(chairs, key=lambda o: o["observations"])
    assert main_chair["observations"] == 5
    ext = sorted(main_chair["obb"]["extent"][:2])
    assert 0.3 < ext[0] and ext[1] < 0.9 and 0.6 < main_chair["obb"]["extent"][2] < 1.3


def test_sensor_depth_stands_in_for_filtered_keyframe_depth():
    from gasmap.semantics.stage import sensor_depth

    class Seq:
        def __init__(self, depth):
            self.depth = depth

        def __getitem__(self, i):
            return type("F", (), {"depth_m": self.depth})()

    full = np.full((40, 50), 2.0, np.float32)
    filtered = full.copy()
    filtered[:, :20] = 0  # the geometry's confidence filter dropped these
    kf = Keyframe(0, 0, "0", 0.0, np.zeros((40, 50, 3), np.uint8), filtered, np.ones_like(full), K, np.eye(4))
    d, note = sensor_depth(Seq(full), kf)
    assert note == "" and np.all(d == 2.0)
    d, note = sensor_depth(Seq(2 * full), kf)        # map units are not metres (an up-to-scale map)
    assert d is None and "differs" in note
    d, note = sensor_depth(Seq(np.full((20, 25), 2.0, np.float32)), kf)
    assert d is None and "size" in note
    kf.depth_m = np.zeros_like(full)                 # nothing to check the scale against
    d, note = sensor_depth(Seq(full), kf)
    assert d is None and "too few" in note


def test_floor_support_extends_a_bare_table_top_but_not_what_rests_on_it():
    from gasmap.semantics.fusion import InstanceMap, Observation
    from gasmap.semantics.stage import floor_supported
    rng = np.random.default_rng(0)

    def slab(x0, x1, y0, y1, z0, z1, n=3000):
        return np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(z0, z1, n)].astype(np.float32)

    imap = InstanceMap(0.05, "overlap", 0.5)
    imap.add(Observation(slab(0, 1.2, 0, 0.8, 0.70, 0.74), "dining table", 67, 1.0))   # top only, no legs
    imap.add(Observation(slab(0.4, 0.7, 0.3, 0.6, 0.75, 1.2), "potted plant", 64, 1.0))  # on the table
    imap.add(Observation(slab(2, 2.5, 0, 0.5, 0.05, 0.9), "chair", 62, 1.0))
    imap.add(Observation(slab(3, 3.5, 0, 0.5, 1.4, 1.8), "chair", 62, 1.0))             # on a shelf
    imap.add(Observation(slab(4, 5, 0, 0.1, 0.8, 1.4), "tv", 72, 1.0))   # a support_evidence class
    conf = SemanticsConfig()
    up = np.array([0, 0, 1.0])
    assert floor_supported(imap.instances, up, 0.0, conf)[0] == [True, False, True, False, False]
    assert floor_supported(imap.instances, up, None, conf)[0] == [False] * 5
    # the TV: extended when the keyframes do not see the column under it as free space
    from gasmap.semantics.support import DepthView
    look_y = np.array([[1.0, 0, 0, -4.5], [0, 0, -1, 0.6], [0, 1, 0, 3.0]] + [[0, 0, 0, 1]])  # at (4.5, -3, .6)
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    unseen = DepthView(np.zeros((120, 160), np.float32), K, look_y)
    wall = DepthView(np.full((120, 160), 6.0, np.float32), K, look_y)
    supported, evidence = floor_supported(imap.instances, up, 0.0, conf, [unseen])
    assert supported == [True, False, True, False, True] and evidence[4]["observed"] == 0.0
    supported, evidence = floor_supported(imap.instances, up, 0.0, conf, [wall])
    assert supported == [True, False, True, False, False] and evidence[4]["free"] == 1.0
    assert evidence[:4] == [None] * 4
