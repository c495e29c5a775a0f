"""Report and dataset summary built from fixture results folders (fake but well-formed stage outputs)."""

from __future__ import annotations

import csv
import json
import shutil
from html.parser import HTMLParser

import numpy as np
import pytest

from gasmap.report.config import ReportConfig
from gasmap.report.stage import COMPARED_KEYS, run
from gasmap.scenes import SceneSpec


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.hrefs, self.text, self.stack_ok = [], [], [], True
        self.open_tags = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "src" in a:
            self.srcs.append(a["src"])
        if "href" in a:
            self.hrefs.append(a["href"])
        if tag not in ("img", "meta", "br", "link"):
            self.open_tags.append(tag)

    def handle_endtag(self, tag):
        if not self.open_tags or self.open_tags[-1] != tag:
            self.stack_ok = False
        else:
            self.open_tags.pop()

    def handle_data(self, data):
        self.text.append(data)


def _parse(path):
    p = _Collect()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    return p, " ".join(p.text)


def test_report_from_fixture_results(fixture_results):
    folder, spec = fixture_results
    geo_path = folder / "geometry" / "metrics.json"
    geo = json.loads(geo_path.read_text())
    del geo["keyframes_per_s"]                                 # a stage that does not report a metric
    geo_path.write_text(json.dumps(geo))
    out = run(SceneSpec.from_dict(spec), folder, folder / "report", ReportConfig())
    parser, text = _parse(out / "report.html")
    assert parser.stack_ok and not parser.open_tags          # well-nested, everything closed
    # self-contained: every image is a data URI, nothing links outside
    assert len(parser.srcs) >= 5
    assert all(s.startswith("data:image/") for s in parser.srcs)
    assert parser.hrefs == []
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["gasmap"]) == set(m["orb_baseline"]) == set(COMPARED_KEYS)
    for key in ("colmap", "semantics", "floorplan", "reference"):
        assert key in m
    # trajectory metrics are the stages' own values
    assert m["gasmap"]["ate_rmse_m"] == pytest.approx(geo["ate_rmse_m"])
    assert f"{geo['ate_rmse_m'] * 1000:.1f} mm" in text
    # reconstruction: dense gasmap covers the fused reference, the 12-pixel-stride baseline does not
    assert m["reference"]["kind"] == "gt_depth_fused_with_gt_poses"
    assert m["gasmap"]["recon_completion_ratio_5cm"] > 0.95
    assert 0.05 < m["orb_baseline"]["recon_completion_ratio_5cm"] < 0.6
    assert m["gasmap"]["points"] == geo["points"]
    # the report's alignment undoes the fixture's world offset (a 17° rotation and 0.55 m): accuracy is
    # bounded by the reference's spacing (stride-2 pixels of an f = 80 px camera at 2-3 m: ~6 cm apart)
    assert m["gasmap"]["recon_accuracy_m"] < 0.035
    # map density: points over the floor area of the reference, same area for both
    area = m["reference"]["floor_area_m2"]
    assert area > 0
    assert m["gasmap"]["map_density_pts_per_m2"] == pytest.approx(m["gasmap"]["points"] / area)
    assert m["orb_baseline"]["map_density_pts_per_m2"] == pytest.approx(m["orb_baseline"]["points"] / area)
    # the fixture's floor is z = 0: the up direction found by the floor fit is +z
    np.testing.assert_allclose(m["up"], [0, 0, 1], atol=0.02)
    # COLMAP has metrics but no model: its recon is n/a with the reason, its other numbers are shown
    assert m["colmap"]["colmap_registered_ratio"] == 0.5
    assert m["colmap"]["recon_completion_ratio_5cm"] is None
    assert "no model" in m["na_reasons"]["colmap"]["recon_completion_ratio_5cm"]
    # a metric the stage did not report is n/a with the reason
    assert m["gasmap"]["keyframes_per_s"] is None
    assert "has no 'keyframes_per_s'" in m["na_reasons"]["gasmap"]["keyframes_per_s"]
    assert m["gasmap"]["tracking_failures"] == 0 and m["orb_baseline"]["tracking_failures"] == 1
    # semantics and floorplan sections, oracle-detection note, object table
    assert m["semantics"]["num_objects"] == 2 and m["semantics"]["detector"] == "gt"
    assert "oracle (gt) detections" in text
    assert "dining table" in text and "floorplan" in text.lower()
    # summary.csv: one row per method with the compared metrics
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["method"] for r in rows] == ["gasmap", "orb_baseline", "colmap"]
    assert float(rows[1]["tracking_failures"]) == 1


def test_report_with_missing_parts_says_na(fixture_results, tmp_path):
    folder, spec = fixture_results
    for part in ("baseline", "colmap", "semantics", "floorplan"):
        shutil.rmtree(folder / part)
    out = run(SceneSpec.from_dict(spec), folder, tmp_path / "report", ReportConfig())
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["orb_baseline"]) == set(COMPARED_KEYS)
    assert all(v is None for v in m["orb_baseline"].values())
    assert "baseline/metrics.json not found" in m["na_reasons"]["orb_baseline"]["ate_rmse_m"]
    assert m["semantics"] == {"available": False, "reason": m["semantics"]["reason"]}
    _, text = _parse(out / "report.html")
    assert "n/a" in text and "not found" in text
    assert m["gasmap"]["recon_completion_ratio_5cm"] > 0.95


def test_report_without_dataset_keeps_stage_values(fixture_results, tmp_path):
    folder, spec = fixture_results
    spec = dict(spec, path=str(tmp_path / "gone"))          # dataset moved away: no GT, no reference
    out = run(SceneSpec.from_dict(spec), folder, tmp_path / "report", ReportConfig())
    m = json.loads((out / "metrics.json").read_text())
    geo = json.loads((folder / "geometry" / "metrics.json").read_text())
    assert m["gasmap"]["recon_completion_ratio_5cm"] == pytest.approx(geo["recon_completion_ratio_5cm"])
    assert m["reference"]["kind"] == "none"
    assert any("stage's own value" in n for n in m["notes"])
    assert m["gasmap"]["map_density_pts_per_m2"] is None
    parser, text = _parse(out / "report.html")
    assert "cannot open the sequence" in text


def test_summary_across_two_scenes(tmp_path):
    from report_fixtures import make_results, make_scene

    from gasmap.report.summary import main, run as summary

    paths = []
    for name, mesh in (("scene_a", False), ("scene_b", True)):
        root = make_scene(tmp_path / name, with_mesh=mesh)
        folder, spec = make_results(tmp_path / "results", root, name)
        run(SceneSpec.from_dict(spec), folder, folder / "report", ReportConfig())
        paths.append(folder / "report" / "metrics.json")
    b = json.loads(paths[1].read_text())
    assert b["reference"]["kind"] == "gt_mesh_visible_from_keyframes"
    out = summary(paths, tmp_path / "summary")
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [(r["scene"], r["method"]) for r in rows[:3]] == [("scene_a", "gasmap"), ("scene_a", "orb_baseline"),
                                                            ("scene_a", "colmap")]
    assert len(rows) == 9                       # 2 scenes × 3 methods + 3 mean rows
    means = {r["method"]: r for r in rows if r["scene"] == "mean"}
    vals = [float(r["ate_rmse_m"]) for r in rows if r["method"] == "gasmap" and r["scene"] != "mean"]
    assert float(means["gasmap"]["ate_rmse_m"]) == pytest.approx(np.mean(vals))
    colmap_a = next(r for r in rows if r["method"] == "colmap")
    assert float(colmap_a["ate_sim3_rmse_m"]) == pytest.approx(0.02)     # colmap_ate_sim3_rmse_m of the fixture
    assert colmap_a["ate_rmse_m"] == ""                                 # COLMAP has no SE(3) ATE (arbitrary scale)
    html = (out / "summary.html").read_text()
    assert "scene_b" in html and html.count("data:image/png;base64,") == 1
    # malformed input: a file that is not a report metrics.json
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"scene": "x"}))
    from gasmap.errors import InputError
    with pytest.raises(InputError, match="not a report metrics.json"):
        summary([bad], tmp_path / "s2")
    with pytest.raises(InputError, match="twice"):
        summary([paths[0], paths[0]], tmp_path / "s3")
    assert main([str(p) for p in paths] + ["-o", str(tmp_path / "s4")]) == 0


def test_report_refuses_a_missing_results_folder(tmp_path):
    from gasmap.errors import InputError
    spec = SceneSpec("x", str(tmp_path), "replica", "rgbd")
    with pytest.raises(InputError, match="results folder not found"):
        run(spec, tmp_path / "nope", tmp_path / "report", ReportConfig())
    assert not (tmp_path / "report").exists()


def test_floor_area_coverage_and_grid_by_hand():
    from gasmap.report.figures import coverage_grid, top_down
    from gasmap.report.stage import coverage, floor_area_m2

    xs, ys = np.meshgrid(np.arange(0.025, 1.0, 0.05), np.arange(0.025, 1.0, 0.05))
    floor = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1)          # 1 m × 1 m, z up
    assert floor_area_m2(floor, np.array([0, 0, 1.0]), 0.1) == pytest.approx(1.0)
    wall = floor[:, [0, 2, 1]]                                               # the same square, standing up
    assert floor_area_m2(wall, np.array([0, 0, 1.0]), 0.1) == pytest.approx(0.1)   # one row of cells
    ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0.03, 0]])      # 3, 97 and 4.2 cm from the map point
    np.testing.assert_array_equal(coverage(ref, np.array([[0.03, 0, 0]]), 0.05), [True, False, True])
    xy = top_down(ref, np.array([0, 0, 1.0]))
    np.testing.assert_allclose(xy, ref[:, :2])                               # up = +z: floor (x, y) = world
    grid, extent = coverage_grid(np.array([[0.01, 0.01], [0.02, 0.02], [0.12, 0.01]]),
                                 np.array([True, False, True]), 0.1)
    assert grid.shape == (1, 2) and extent[:2] == pytest.approx((0.01, 0.21))
    np.testing.assert_allclose(grid, [[0.5, 1.0]])


@pytest.mark.slow
def test_report_on_sun3d_with_the_real_baseline(sun3d_fragment, tmp_path):
    """Real data end to end for this area: subsample -> ORB baseline -> report (geometry not run)."""
    from gasmap.baselines.stage import run as baseline
    from gasmap.report.config import BaselineConfig
    from gasmap.subsample import run as subsample
    from gasmap.subsample_config import SubsampleConfig

    spec = SceneSpec("sun3d_f2", str(sun3d_fragment), "sun3d", "rgbd")
    res = tmp_path / "results" / "sun3d_f2"
    subsample(spec.open(), res / "frames.csv", SubsampleConfig(stride=10))
    baseline(spec, res / "frames.csv", res / "baseline", BaselineConfig())
    out = run(spec, res, res / "report", ReportConfig())
    m = json.loads((out / "metrics.json").read_text())
    b = json.loads((res / "baseline" / "metrics.json").read_text())
    # the report recomputes the baseline's recon with the same reference and alignment: same numbers
    assert m["orb_baseline"]["recon_completion_ratio_5cm"] == pytest.approx(
        b["recon_completion_ratio_5cm"], abs=1e-6)
    assert m["reference"]["kind"] == b["recon_reference"] == "gt_depth_fused_with_gt_poses"
    assert m["gasmap"]["ate_rmse_m"] is None and "not found" in m["na_reasons"]["gasmap"]["ate_rmse_m"]
    assert (out / "trajectory.png").is_file() and (out / "completion.png").is_file()


def test_colmap_model_is_aligned_by_sim3_and_scored(fixture_results):
    """A COLMAP model in its own frame (scale 0.5, rotated, shifted) with 4 of 6 images registered."""
    import cv2

    from gasmap.core.camera import backproject
    from gasmap.core.transforms import invert, make_T, transform_points
    from gasmap.geometry.colmap import write_text_model

    folder, spec = fixture_results
    seq = SceneSpec.from_dict(spec).open()
    sfm_from_gt = make_T(cv2.Rodrigues(np.array([0.1, -0.4, 0.2]))[0], [1.0, 2.0, -0.5])
    sfm_from_gt[:3, :3] *= 0.5
    reg = [0, 1, 3, 5]
    poses, pts = [], []
    for i in reg:
        f = seq[i]
        world_from_cam = sfm_from_gt @ f.world_from_cam        # a similarity: take the scale off the rotation
        world_from_cam[:3, :3] /= 0.5
        poses.append(invert(world_from_cam))
        p, _ = backproject(f.depth_m, seq.intrinsics.K, stride=6)
        pts.append(transform_points(sfm_from_gt @ f.world_from_cam, p.astype(np.float64)))
    sfm = folder / "colmap" / "sfm"
    names = [f"img{i}.jpg" for i in reg]
    write_text_model(sfm, seq.intrinsics.K, np.stack(poses), names, seq.intrinsics.width,
                     seq.intrinsics.height, np.concatenate(pts))
    (sfm / "image_names.csv").write_text("sfm_name,frame_index,frame_id,registered\n" + "".join(
        f"{n},{i},{seq.infos[i].frame_id},1\n" for n, i in zip(names, reg)))
    out = run(SceneSpec.from_dict(spec), folder, folder / "report", ReportConfig())
    m = json.loads((out / "metrics.json").read_text())
    assert m["alignment"]["colmap"].startswith("sim3")
    assert m["colmap"]["points"] == sum(len(p) for p in pts)
    assert m["colmap"]["recon_accuracy_m"] < 0.035                 # the Sim(3) undid scale 0.5 + rotation
    assert 0.05 < m["colmap"]["recon_completion_ratio_5cm"] < 1.0
    assert "colmap" not in m["na_reasons"] or "recon_completion_ratio_5cm" not in m["na_reasons"]["colmap"]


def test_completion_headline_and_map_distances():
    from gasmap.report.figures import _factor_headline
    from gasmap.report.stage import _map_distances

    assert "4.0×" in _factor_headline({"gasmap": 0.96, "orb_baseline": 0.24, "colmap": None})
    assert "96% vs 24%" in _factor_headline({"gasmap": 0.96, "orb_baseline": 0.24})
    assert _factor_headline({"gasmap": 0.9, "orb_baseline": None}) == ""
    assert "none of it" in _factor_headline({"gasmap": 0.5, "orb_baseline": 0.0})
    ref = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    pred = np.array([[0.0, 0, 0.3], [1, 0.04, 0], [np.nan, 0, 0]])       # z up: top-down drops z
    xy, d = _map_distances(pred, ref, np.array([0.0, 0, 1]), 1000)
    np.testing.assert_allclose(np.sort(d), [0.04, 0.3])                 # the non-finite point is dropped
    assert xy.shape == (2, 2)
    _, d_sub = _map_distances(np.repeat(pred[:2], 1500, 0), ref, np.array([0.0, 0, 1]), 1000)
    assert len(d_sub) == 1000
