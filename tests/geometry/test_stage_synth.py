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
