"""The optional torch backends: the ``frcnn`` detector (torchvision) and the ``sam`` segmenter
(segment_anything), with randomly initialised checkpoints written the way the real ones are (plain
state dicts).

torchvision does not install next to the project's torch, so in ``.venv`` only the error paths run;
``docs/TORCH_EXTRAS.md`` builds the side environment where the rest runs.
"""

import importlib
import json
import subprocess
import sys

import numpy as np
import pytest

from gasmap.errors import ConfigError, DependencyError
from gasmap.scenes import SceneSpec
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.detectors import Detection, get_detector
from gasmap.semantics.labels import COCO_LABELS, canonical, class_name
from gasmap.semantics.segmenters import get_segmenter

from sem_fixtures import make_room


def _importable(name: str) -> bool:
    # find_spec is not enough: a PyPI torchvision next to the local torch is found but fails to import
    try:
        importlib.import_module(name)
    except Exception:
        return False
    return True


HAS_TORCH = _importable("torch")
HAS_TORCHVISION = _importable("torchvision")
HAS_SAM = HAS_TORCHVISION and _importable("segment_anything")
needs_torch = pytest.mark.skipif(not HAS_TORCH, reason="torch not installed")
needs_torchvision = pytest.mark.skipif(not HAS_TORCHVISION, reason="torchvision not importable next to this torch")
needs_sam = pytest.mark.skipif(not HAS_SAM, reason="segment_anything not importable")


def room_scene(tmp_path, n_views: int):
    """The rendered room (:func:`sem_fixtures.make_room`) also written as a Replica-layout scene folder,
    so the stage CLI can open it like a real scene: ``(scene_json, geometry_dir)``."""
    import cv2
    from gasmap.datasets.replica import write_traj
    from sem_fixtures import K
    scene_dir, geo, seq = make_room(tmp_path, n_views=n_views)
    (scene_dir / "results").mkdir()
    for i in range(len(seq)):
        frame = seq[i]
        cv2.imwrite(str(scene_dir / "results" / f"frame{i:06d}.png"), frame.color[:, :, ::-1])
        cv2.imwrite(str(scene_dir / "results" / f"depth{i:06d}.png"),
                    np.round(frame.depth_m * 6553.5).astype(np.uint16))
    write_traj(scene_dir / "traj.txt", [seq[i].world_from_cam for i in range(len(seq))])
    h, w = seq[0].color.shape[:2]
    cam = {"w": w, "h": h, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "scale": 6553.5}
    (scene_dir / "cam_params.json").write_text(json.dumps({"camera": cam}))
    return SceneSpec("room", str(scene_dir), "replica").to_json(), geo


def random_image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def frcnn_weights(tmp_path_factory):
    """A randomly initialised fasterrcnn_resnet50_fpn (91 classes) saved as a plain state dict."""
    import torch
    from torchvision.models.detection import fasterrcnn_resnet50_fpn
    torch.manual_seed(0)
    model = fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    path = tmp_path_factory.mktemp("frcnn") / "fasterrcnn_random.pth"
    torch.save(model.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def sam_vit_b(tmp_path_factory):
    """A randomly initialised SAM ViT-B saved as a plain state dict (as sam_vit_b_01ec64.pth is)."""
    import torch
    from segment_anything import sam_model_registry
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("sam") / "sam_vit_b_random.pth"
    torch.save(sam_model_registry["vit_b"]().state_dict(), path)
    return path


# ---------------------------------------------------------------------------------------------- errors

@pytest.mark.skipif(HAS_TORCHVISION, reason="torchvision is installed")
def test_frcnn_without_torchvision_is_a_dependency_error():
    with pytest.raises(DependencyError, match="torchvision.*TORCH_EXTRAS.md"):
        get_detector("frcnn", SemanticsConfig(frcnn_weights="/nonexistent.pth"))


@pytest.mark.skipif(HAS_SAM, reason="segment_anything is installed")
def test_sam_without_package_is_a_dependency_error():
    with pytest.raises(DependencyError, match="segment_anything.*depth_grabcut"):
        get_segmenter("sam", SemanticsConfig(sam_checkpoint="/nonexistent.pth"))


@pytest.mark.parametrize("conf, key", [
    ({"detector": "frcnn", "frcnn_weights": "/nonexistent/frcnn.pth"}, "frcnn"),
    ({"detector": "ssd_coco", "segmenter": "sam", "sam_checkpoint": "/nonexistent/sam.pth"}, "sam"),
])
def test_cli_missing_weights_or_package_is_one_line(tmp_path, conf, key):
    scene, geo = room_scene(tmp_path, n_views=1)
    proc = subprocess.run([sys.executable, "-m", "gasmap.semantics", "--scene", scene, "--geometry", str(geo),
                           "-o", str(tmp_path / "sem"), "--conf", json.dumps(conf)],
                          capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert key in lines[0] and "TORCH_EXTRAS.md" in lines[0]
    if key == "frcnn" and HAS_TORCHVISION or key == "sam" and HAS_SAM:
        assert f"semantics.{'frcnn_weights' if key == 'frcnn' else 'sam_checkpoint'}" in lines[0]
        assert "not found" in lines[0]
    assert not (tmp_path / "sem").exists()


@needs_torch
def test_state_dict_loader_unwraps_and_rejects(tmp_path):
    import torch
    from gasmap.semantics.detectors import load_state_dict_file, load_weights, torch_device
    lin = torch.nn.Linear(2, 3)
    torch.save({"model": lin.state_dict(), "epoch": 3}, tmp_path / "wrapped.pth")
    state = load_state_dict_file(torch, tmp_path / "wrapped.pth", "semantics.x")
    assert sorted(state) == ["bias", "weight"] and state["weight"].shape == (3, 2)
    torch.save(lin, tmp_path / "module.pth")  # a pickled module, not tensors: refused by weights_only
    with pytest.raises(DependencyError, match="weights_only=True.*semantics.x") as exc:
        load_state_dict_file(torch, tmp_path / "module.pth", "semantics.x")
    assert "\n" not in str(exc.value)
    (tmp_path / "truncated.pth").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(DependencyError, match="semantics.x"):
        load_state_dict_file(torch, tmp_path / "truncated.pth", "semantics.x")
    with pytest.raises(DependencyError, match="1 missing, e.g. bias; 1 unexpected, e.g. b"):
        load_weights(torch.nn.Linear(2, 3), {"weight": state["weight"], "b": state["bias"]},
                     tmp_path / "w.pth", "semantics.x", "Linear")
    with pytest.raises(DependencyError, match="2 tensor.*wrong shape"):
        load_weights(torch.nn.Linear(4, 5), state, tmp_path / "w.pth", "semantics.x", "Linear")
    assert torch_device(torch, "cpu").type == "cpu"
    with pytest.raises(ConfigError, match="semantics.device"):
        torch_device(torch, "gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(DependencyError, match="semantics.device=cpu"):
            torch_device(torch, "cuda")


# ---------------------------------------------------------------------------------------------- frcnn

@needs_torchvision
def test_frcnn_label_ids_are_the_coco_90_id_map():
    from torchvision.models.detection import FasterRCNN_ResNet50_FPN_Weights
    cats = FasterRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"]
    assert len(cats) == 91 and cats[0] == "__background__"
    assert {i for i, c in enumerate(cats) if c == "N/A"} == set(range(1, 91)) - set(COCO_LABELS)
    for i, c in enumerate(cats):
        if c not in ("__background__", "N/A"):
            assert class_name(i) == canonical(c), (i, c)


@pytest.mark.slow
@needs_torchvision
def test_frcnn_keeps_the_model_output_in_image_pixels(frcnn_weights):
    import torch
    from torchvision.models.detection import fasterrcnn_resnet50_fpn
    conf = SemanticsConfig(detector="frcnn", frcnn_weights=str(frcnn_weights), min_score=0.0, classes=(),
                           min_box_px=0)
    det = get_detector("frcnn", conf)
    img = random_image(120, 200)   # not square: catches x/y or w/h swaps
    # the reference: the same weights through torchvision directly
    ref = fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91, box_score_thresh=0.0)
    ref.load_state_dict(torch.load(frcnn_weights, weights_only=True))
    with torch.inference_mode():
        out = ref.eval()([torch.from_numpy(img).permute(2, 0, 1).float() / 255])[0]
    keep = np.isin(out["labels"].numpy(), list(COCO_LABELS))   # the unused ("N/A") ids are dropped
    dets = det.detect(img)
    assert len(dets) == keep.sum() > 0
    np.testing.assert_allclose(np.stack([d.box_xyxy for d in dets]), out["boxes"].numpy()[keep], atol=1e-3)
    assert [d.coco_id for d in dets] == out["labels"].numpy()[keep].tolist()
    assert all(d.class_name == class_name(d.coco_id) for d in dets)
    np.testing.assert_allclose([d.score for d in dets], out["scores"].numpy()[keep], atol=1e-5)
    boxes = np.stack([d.box_xyxy for d in dets])   # xyxy inside the 200×120 image
    assert (boxes[:, 2] <= 200).all() and (boxes[:, 3] <= 120).all() and (boxes[:, :2] >= 0).all()
    assert (boxes[:, 2] >= boxes[:, 0]).all() and (boxes[:, 3] >= boxes[:, 1]).all()
    # min_score is applied inside torchvision too (its default 0.05 would hide lower scores)
    thresh = (max(d.score for d in dets) + 1.0) / 2
    strict = get_detector("frcnn", SemanticsConfig(frcnn_weights=str(frcnn_weights), min_score=thresh, classes=()))
    assert strict.model.roi_heads.score_thresh == pytest.approx(thresh)
    assert strict._detect(img, 0) == []


@needs_torchvision
def test_frcnn_weight_file_errors(tmp_path, frcnn_weights):
    import torch
    with pytest.raises(DependencyError, match="needs semantics.frcnn_weights"):
        get_detector("frcnn", SemanticsConfig())
    with pytest.raises(DependencyError, match="not found.*semantics.frcnn_weights"):
        get_detector("frcnn", SemanticsConfig(frcnn_weights=str(tmp_path / "none.pth")))
    state = torch.load(frcnn_weights, weights_only=True)
    # an 81-class (COCO-80 + background) head is another model: refused, not silently half-loaded
    state["roi_heads.box_predictor.cls_score.weight"] = torch.zeros(81, 1024)
    torch.save(state, tmp_path / "coco80.pth")
    with pytest.raises(DependencyError, match="wrong shape.*semantics.frcnn_weights"):
        get_detector("frcnn", SemanticsConfig(frcnn_weights=str(tmp_path / "coco80.pth")))
    torch.save({"backbone.body.conv1.weight": state["backbone.body.conv1.weight"]}, tmp_path / "partial.pth")
    with pytest.raises(DependencyError, match="missing.*semantics.frcnn_weights"):
        get_detector("frcnn", SemanticsConfig(frcnn_weights=str(tmp_path / "partial.pth")))


# ---------------------------------------------------------------------------------------------- sam

@needs_sam
def test_sam_config_errors_before_building_a_model(tmp_path):
    import torch
    with pytest.raises(DependencyError, match="needs semantics.sam_checkpoint"):
        get_segmenter("sam", SemanticsConfig())
    with pytest.raises(DependencyError, match="not found.*semantics.sam_checkpoint.*sam_vit_h_4b8939.pth"):
        get_segmenter("sam", SemanticsConfig(sam_checkpoint=str(tmp_path / "none.pth")))
    with pytest.raises(ConfigError, match="sam_model_type"):
        get_segmenter("sam", SemanticsConfig(sam_checkpoint=str(tmp_path / "none.pth"), sam_model_type="vit_x"))
    # a ViT-B checkpoint with the default model type (vit_h): named, with the fix
    torch.save({"image_encoder.patch_embed.proj.weight": torch.zeros(768, 3, 16, 16)}, tmp_path / "b.pth")
    with pytest.raises(ConfigError, match="SAM vit_b checkpoint.*semantics.sam_model_type=vit_b"):
        get_segmenter("sam", SemanticsConfig(sam_checkpoint=str(tmp_path / "b.pth")))


@pytest.mark.slow
@needs_sam
def test_sam_one_embedding_per_frame_and_batched_boxes_match_single_predict(sam_vit_b):
    seg = get_segmenter("sam", SemanticsConfig(sam_checkpoint=str(sam_vit_b), sam_model_type="vit_b"))
    seg.batch_boxes = 2   # three boxes: two decoder batches
    calls = []
    set_image = seg.predictor.set_image
    seg.predictor.set_image = lambda *a, **k: (calls.append(1), set_image(*a, **k))[1]
    img = random_image(150, 220, seed=1)
    dets = [Detection(np.array(b, float), "chair", 62, 0.9)
            for b in ([10, 20, 90, 140], [100.5, 5, 215, 80], [60, 60, 180, 148])]
    masks = seg.segment(img, None, dets)
    assert len(calls) == 1 and len(masks) == 3
    assert all(m.shape == (150, 220) and m.dtype == bool for m in masks)
    # the documented one-box call on the same (kept) embedding gives the same masks
    for det, m in zip(dets, masks):
        one, _, _ = seg.predictor.predict(box=det.box_xyxy.astype(np.float32), multimask_output=False)
        assert one.shape == (1, 150, 220)
        assert (one[0] != m).mean() < 1e-3
    assert len(calls) == 1
    assert seg.segment(img, None, []) == []


@pytest.mark.slow
@needs_sam
def test_stage_end_to_end_with_frcnn_and_sam(tmp_path, frcnn_weights, sam_vit_b):
    from gasmap.semantics.stage import main
    scene, geo = room_scene(tmp_path, n_views=2)
    conf = {"detector": "frcnn", "segmenter": "sam", "frcnn_weights": str(frcnn_weights),
            "sam_checkpoint": str(sam_vit_b), "sam_model_type": "vit_b", "min_score": 0.0, "classes": [],
            "frame_step": 1, "overlays": 1}
    out = tmp_path / "sem"
    assert main(["--scene", scene, "--geometry", str(geo),
                 "-o", str(out), "--conf", json.dumps(conf)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["detector"] == "frcnn" and m["segmenter"] == "sam"
    assert m["keyframes_processed"] == 2 and m["detections"] > 0
    assert m["observations_fused"] + sum(m["observations_skipped"].values()) == m["detections"]
    objs = json.loads((out / "objects.json").read_text())
    assert len(objs["objects"]) == m["num_instances"] and objs["segmenter"] == "sam"
    assert all(o["class"] == class_name(o["coco_id"]) for o in objs["objects"])
