# Shared set-up: validation of config and scene sheet, and the helpers every rule uses.

import json
import os
import shlex
from pathlib import Path

import pandas as pd
from snakemake.utils import validate

from gasmap import config as gasmap_config
from gasmap.errors import GasmapError
from gasmap.runner import interpreter_first
from gasmap.scenes import SceneSpec, may_lack_intrinsics, read_scenes

# Rules run `python -m gasmap.<stage>`: the interpreter that runs Snakemake (.venv/bin/snakemake -> the
# venv's) comes first on the jobs' PATH (--use-conda jobs put their environment in front of it).
interpreter_first()

validate(config, "../schemas/config.schema.yaml")
try:
    # the package's strict parser: unknown keys, wrong types and bad values, named
    SECTION_CONF = gasmap_config.validate(config)
except GasmapError as exc:
    raise ValueError(f"config: {exc}") from None

RESULTS = config.get("results", "results")
SCENE_SHEET = config.get("scenes", "config/scenes.tsv")
_sheet = pd.read_csv(SCENE_SHEET, sep="\t", dtype=str, comment="#").fillna("")
validate(_sheet, "../schemas/scenes.schema.yaml")
try:
    SCENE_SPECS = {s.scene: s for s in read_scenes(SCENE_SHEET)}
except GasmapError as exc:
    raise ValueError(f"scene sheet: {exc}") from None
SCENES = list(SCENE_SPECS)

# Synthetic scenes are made by the `synth` rule: a scene path "resources/synth/seed<N>" is its output.
SYNTH_PREFIX = "resources/synth/seed"


wildcard_constraints:
    scene="|".join(SCENES) if SCENES else "[^/]+",
    seed=r"\d+",


def scene_json(wildcards):
    return json.dumps(SCENE_SPECS[wildcards.scene].to_dict())


def section_json(name):
    """Only this stage's config section, as JSON (a change re-runs only this stage and what follows)."""
    return json.dumps(gasmap_config.to_dict(SECTION_CONF[name]), sort_keys=True)


def scene_input(wildcards):
    """The dataset a scene reads: the synth rule's output for synthetic scenes, else nothing to build."""
    path = SCENE_SPECS[wildcards.scene].path
    if path.startswith(SYNTH_PREFIX):
        return [f"{path}/traj.txt"]
    return []


def geometry_gpu():
    """GPU rules: the geometry stage with the VGGT predictor."""
    return 1 if SECTION_CONF["geometry"].predictor == "vggt" else 0


def baseline_intrinsics_input(wildcards):
    """The geometry stage's metrics (its camera) for a scene that may have no intrinsics of its own."""
    if may_lack_intrinsics(SCENE_SPECS[wildcards.scene]):
        return {"geometry": f"{RESULTS}/{wildcards.scene}/geometry/metrics.json"}
    return {}


def report_inputs(wildcards):
    base = f"{RESULTS}/{wildcards.scene}"
    inputs = {
        "geometry": f"{base}/geometry/metrics.json",
        "semantics": f"{base}/semantics/metrics.json",
        "floorplan": f"{base}/floorplan/metrics.json",
    }
    if SECTION_CONF["report"].baseline:
        inputs["baseline"] = f"{base}/baseline/metrics.json"
    if SECTION_CONF["geometry"].colmap_check:
        inputs["colmap"] = f"{base}/colmap/metrics.json"
    return inputs
