import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import make_T
from gasmap.errors import ConfigError, InputError
from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.plan import read_floorplan, write_floorplan
from gasmap.floorplan.stage import build_floorplan, main, run
from gasmap.scenes import SceneSpec

from fp_fixtures import level_cameras, two_room_points, write_scene


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    """The two-room scene in a tilted, rotated, shifted world, run through the stage once."""
    root = tmp_path_factory.mktemp("fp")
    T = make_T(Rotation.from_euler("xyz", [7, -4, 30], degrees=True).as_matrix(), [1, 2, 0.5])
    scene, geo, sem = write_scene(root, transform=T)
    out = run(SceneSpec("toy", str(scene)), geo, sem, root / "out", FloorplanConfig())
    return root, out, T


def test_stage_outputs_and_metrics(staged):
    root, out, _ = staged
    for name in ("floorplan.json", "floorplan.png", "floorplan.svg", "metrics.json", "occupancy.npz"):
        assert (out / name).is_file(), name
    assert not list(root.glob(".out.*.tmp"))  # staged folder cleaned up
    m = json.loads((out / "metrics.json").read_text())
    assert m["floor_source"] == "ransac"
    assert m["num_rooms"] == 2
    assert m["room_iou"] > 0.95
    assert all(r["iou"] > 0.95 for r in m["rooms"])
    assert m["wall_precision"] > 0.95 and m["wall_recall"] > 0.95
    assert m["object_footprint_iou_mean"] > 0.9 and m["object_footprint_recall"] == 1.0
    assert m["up_error_deg"] < 0.2 and m["floor_height_error_m"] < 0.01
    assert m["ceiling_height_m"] == pytest.approx(2.5, abs=0.02)


def test_floorplan_json_round_trip(staged, tmp_path):
    _, out, T = staged
    plan = read_floorplan(out / "floorplan.json")
    assert len(plan.rooms) == 2 and len(plan.walls) == 8
    assert sorted(o.cls for o in plan.objects) == ["bed", "chair", "dining table"]
    # floor_from_world undoes the world transform up to a yaw and a shift in x, y: z maps back exactly
    F = plan.floor_from_world @ T
    np.testing.assert_allclose(F[2, :3], [0, 0, 1], atol=1e-3)
    assert abs(F[2, 3]) < 0.01
    write_floorplan(tmp_path / "again.json", plan)
    assert json.loads((tmp_path / "again.json").read_text()) == json.loads((out / "floorplan.json").read_text())
    (tmp_path / "bad.json").write_text(json.dumps({"version": 1, "floor_from_world": [[1]], "rooms": [],
                                                   "walls": [], "objects": []}))
    with pytest.raises(InputError, match="4×4"):
        read_floorplan(tmp_path / "bad.json")


def test_cli_and_errors(staged, tmp_path):
    root, _, _ = staged
    scene = json.dumps({"scene": "toy", "path": str(root / "scene")})
    out = tmp_path / "cli"
    assert main(["--scene", scene, "--geometry", str(root / "geometry"), "-o", str(out),
                 "--set", "align_to_walls=false"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["yaw_to_walls_deg"] == 0.0 and m["config"]["align_to_walls"] is False
    assert m["num_objects"] == 0  # no --semantics: a plan without objects
    assert m["object_footprint_iou_mean"] == 0.0  # GT has objects, none predicted
    with pytest.raises(ConfigError, match="unknown config key floorplan.bogus"):
        main(["--geometry", str(root / "geometry"), "-o", str(out), "--conf", '{"bogus": 1}'])
    with pytest.raises(InputError, match="map.ply"):
        run(None, tmp_path / "nowhere", None, tmp_path / "o2")
    assert not (tmp_path / "o2").exists()
    r = subprocess.run([sys.executable, "-m", "gasmap.floorplan", "--geometry", str(tmp_path / "nowhere"),
                        "-o", str(tmp_path / "o3")], capture_output=True, text=True)
    assert r.returncode == 1 and "map.ply" in r.stderr and "Traceback" not in r.stderr


def test_degenerate_inputs_give_a_plan_with_warnings():
    conf = FloorplanConfig()
    cams = level_cameras([[2, 2, 1.5]], [0])
    with pytest.raises(InputError, match="no points"):
        build_floorplan(np.zeros((0, 3)), cams, conf)
    # walls only (no floor, no ceiling): floor at the low percentile, walls and rooms still found
    pts = two_room_points()
    walls_only = pts[(pts[:, 2] > 0.05) & (pts[:, 2] < 2.45)]
    plan, occ, info = build_floorplan(walls_only, cams, conf, objects=[])
    assert info["floor_source"] == "percentile" and plan.warnings
    assert plan.objects == []
    # a handful of scattered points: an empty plan, not a crash
    rng = np.random.default_rng(0)
    plan, occ, info = build_floorplan(rng.uniform(0, 1, (50, 3)), cams, conf)
    assert plan.rooms == [] and plan.walls == []
    assert "no walls found" in plan.warnings


def test_read_cameras_fallback_and_malformed(tmp_path):
    from gasmap.core.transforms import invert
    from gasmap.floorplan.stage import read_cameras
    from gasmap.io import write_tum
    cams = level_cameras([[1, 2, 1.5], [2, 2, 1.4]], [0, 90])
    write_tum(tmp_path / "trajectory.tum", [0.0, 1.0], [invert(C) for C in cams])
    np.testing.assert_allclose(read_cameras(tmp_path), cams, atol=1e-6)
    np.savez(tmp_path / "cam_from_world.npz", cam_from_world=np.zeros((2, 3, 4)))
    with pytest.raises(InputError, match="K×4×4"):
        read_cameras(tmp_path)
    with pytest.raises(InputError, match="no camera poses"):
        read_cameras(tmp_path / "empty")
