"""End to end on a small synthetic scene (gasmap.synth): ATE, completion against the visible GT mesh."""

from __future__ import annotations

import pytest

from gasmap.geometry.config import GeometryConfig
from gasmap.geometry.stage import run
from gasmap.io import read_json
from gasmap.scenes import SceneSpec


@pytest.mark.slow
def test_synthetic_scene_end_to_end(tmp_path):
    from gasmap.datasets import open_sequence
    from gasmap.subsample import write_frames_csv
    from gasmap.synth import generate as gen
    from gasmap.synth.config import SynthConfig
    scene = tmp_path / "scene"
    gen.generate(scene, SynthConfig(seed=2, rooms=1, num_objects=6, frames=40, width=320, height=240,
                                    texture_size=256))
    seq = open_sequence(scene)
    frames = write_frames_csv(tmp_path / "frames.csv", seq.infos)
    out = run(SceneSpec("synth", str(scene), "replica", "rgbd"), frames, tmp_path / "geometry", GeometryConfig())
    m = read_json(out / "metrics.json")
    assert m["recon_reference"] == "gt_mesh_visible_from_keyframes"
    assert m["segments"] == 1 and m["dropped"] == 0
    assert m["ate_rmse_m"] < 0.02, m["ate_rmse_m"]
    assert m["recon_completion_ratio_5cm"] > 0.8, m["recon_completion_ratio_5cm"]
    assert m["recon_accuracy_m"] < 0.03


@pytest.mark.slow
def test_mono_with_a_wrong_focal_length_refits_it(tmp_path):
    """Colour only, the scene sheet's focal 4 % too long: the global BA's focal estimate triggers one more
    run with it, which lands near the true focal, and the trajectory comes out accurate."""
    import numpy as np

    from gasmap.datasets import open_sequence
    from gasmap.subsample import write_frames_csv
    from gasmap.synth import generate as gen
    from gasmap.synth.config import SynthConfig
    scene = tmp_path / "scene"
    gen.generate(scene, SynthConfig(seed=1, frames=220))
    seq = open_sequence(scene)
    K = seq.intrinsics
    frames = write_frames_csv(tmp_path / "frames.csv", seq.infos[::10])
    wrong = (1.04 * K.fx, 1.04 * K.fy, K.cx, K.cy, K.width, K.height)
    out = run(SceneSpec("synth", str(scene), "replica", "mono", wrong), frames, tmp_path / "geometry",
              GeometryConfig())
    m = read_json(out / "metrics.json")
    fc = m["focal_check"]
    assert fc["focal_in_use_px"] == pytest.approx(1.04 * K.fx)
    assert fc["refit_focal_px"] == pytest.approx(K.fx, rel=0.005)
    assert m["intrinsics"]["fx"] == fc["refit_focal_px"]
    assert m["intrinsics"]["source"].endswith("; focal length refit by the global refinement")
    assert m["segments"] == 1 and np.isfinite(m["ate_sim3_rmse_m"]) and m["ate_sim3_rmse_m"] < 0.02
