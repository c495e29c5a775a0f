"""End to end on a short SUN3D slice: ATE and every output exists and parses; CLI errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from gasmap.errors import InputError
from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.stage import resolve_predictor, run
from gasmap.io import list_keyframes, read_json, read_keyframe, read_tum
from gasmap.scenes import SceneSpec


def _frames_csv(path, seq, infos):
    from gasmap.subsample import write_frames_csv
    return write_frames_csv(path, infos)


@pytest.fixture(scope="module")
def result(sun3d_fragment, tmp_path_factory):
    from gasmap.datasets import open_sequence
    seq = open_sequence(sun3d_fragment)
    tmp = tmp_path_factory.mktemp("geometry")
    frames = _frames_csv(tmp / "frames.csv", seq, seq.infos[:10])
    spec = SceneSpec("sun3d_f2", str(sun3d_fragment), "sun3d", "rgbd")
    out = run(spec, frames, tmp / "geometry", GeometryConfig())
    return out, seq


def test_outputs_exist_and_parse(result):
    out, seq = result
    m = read_json(out / "metrics.json")
    assert m["keyframes"] == 10 and m["predictor"] == "rgbd" and m["segments"] == 1
    assert m["ate_rmse_m"] < 0.03, m["ate_rmse_m"]
    for key in ("ate_sim3_rmse_m", "sim3_scale", "rpe_trans_m", "rpe_rot_deg", "ate_rmse_before_loop_m",
                "recon_accuracy_m", "recon_completion_m", "recon_completion_ratio_5cm", "keyframes_per_s"):
        assert np.isfinite(m[key]), key
    assert m["recon_reference"] == "gt_depth_fused_with_gt_poses"
    intr = m["intrinsics"]
    assert intr.pop("source").endswith("camera-intrinsics.txt")       # where the dataset's camera came from
    assert intr == {"fx": seq.intrinsics.fx, "fy": seq.intrinsics.fy, "cx": seq.intrinsics.cx,
                    "cy": seq.intrinsics.cy, "width": 640, "height": 480}
    assert m["recon_accuracy_m"] < 0.05 and m["recon_completion_ratio_5cm"] > 0.7
    ts, world_from_cam = read_tum(out / "trajectory.tum")
    with np.load(out / "cam_from_world.npz") as z:
        assert np.allclose(np.linalg.inv(z["cam_from_world"]), world_from_cam, atol=1e-6)
        assert z["frame_index"].tolist() == list(range(10))
        assert np.allclose(z["timestamps"], ts)
    kfs = list_keyframes(out / "keyframes")
    assert len(kfs) == 10
    kf = read_keyframe(kfs[3])
    assert kf.frame_index == 3 and np.allclose(kf.cam_from_world, np.linalg.inv(world_from_cam[3]), atol=1e-6)
    assert kf.depth_m.shape == (480, 640) and (kf.depth_m == 0).mean() > (seq[3].depth_m == 0).mean()  # conf filter
    from gasmap.geometry.fusion import read_map_ply
    xyz, rgb, conf = read_map_ply(out / "map.ply")
    assert len(xyz) == m["map_points"] > 1000 and (conf > 0).all()
    import open3d as o3d
    import trimesh
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(mesh.triangles) == m["mesh_triangles"] > 1000
    assert len(trimesh.load(out / "map.glb").geometry) == 1
    from gasmap.geometry.colmap import read_text_model
    model = read_text_model(out / "colmap")
    assert model.image_names[0] == "frame-003160.color.png" and len(model.image_names) == 10
    assert np.allclose(model.cam_from_world, np.linalg.inv(world_from_cam), atol=1e-5)
    al = read_json(out / "alignment.json")
    T = np.array(al["gt_from_world_se3"])
    gt0 = seq.infos[0].world_from_cam
    assert np.linalg.norm((T @ world_from_cam[0])[:3, 3] - gt0[:3, 3]) < 0.03
    with open(out / "windows.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 8 and rows[0]["status"] == "init" and all(r["status"] == "ok" for r in rows[1:])
    assert json.loads((out / "config.json").read_text())["window"] == 3
    assert not (out / "_work").exists()


def test_resolve_predictor():
    conf = GeometryConfig()
    assert resolve_predictor(conf, "rgbd", True) == "rgbd"
    assert resolve_predictor(conf, "mono", False) == "mono_mvs"
    with pytest.raises(InputError, match="needs depth"):
        resolve_predictor(GeometryConfig(predictor="rgbd"), "mono", False)


def test_bad_frames_csv_is_an_input_error(sun3d_fragment, tmp_path):
    bad = tmp_path / "frames.csv"
    bad.write_text("index,frame_id,timestamp,source_path\n0,003160,0,x\n999,nope,1,y\n")
    spec = SceneSpec("s", str(sun3d_fragment), "sun3d", "rgbd")
    with pytest.raises(InputError, match="outside the sequence"):
        run(spec, bad, tmp_path / "out", GeometryConfig())
    assert not (tmp_path / "out").exists()
    other = tmp_path / "other.csv"
    other.write_text("index,frame_id,timestamp,source_path\n0,000935,0,x\n1,000936,1,y\n")
    with pytest.raises(InputError, match="another sequence"):
        run(spec, other, tmp_path / "out", GeometryConfig())
    # the CLI turns it into one line and exit code 1
    proc = subprocess.run([sys.executable, "-m", "gasmap.geometry", "--scene", json.dumps(spec.to_dict()),
                           "--frames", str(bad), "-o", str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 1 and "outside the sequence" in proc.stderr and "Traceback" not in proc.stderr
