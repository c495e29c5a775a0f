"""The conda environment of `snakemake --use-conda` installs what the venv does (requirements*.txt)."""

import os
import re
import subprocess
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
TEST_ONLY = {"pytest", "pytest-timeout"}     # in requirements.txt for `make test`, not needed by the jobs


def _requirements(path: Path) -> list[str]:
    lines = (line.split("#")[0].strip() for line in path.read_text().splitlines())
    return [line for line in lines if line]


def _name(requirement: str) -> str:
    return re.split(r"[=<>!~\[ ]", requirement, maxsplit=1)[0].lower()


def test_the_conda_environment_pins_what_requirements_txt_pins():
    env = yaml.safe_load((REPO / "envs/gasmap.yaml").read_text())
    pip = next(d["pip"] for d in env["dependencies"] if isinstance(d, dict))
    packages = sorted(p for p in pip if not p.startswith("-"))
    wanted = sorted(r for r in _requirements(REPO / "requirements.txt") if _name(r) not in TEST_ONLY)
    assert packages == wanted
    assert "-e ../" in pip    # gasmap itself, relative to envs/


def test_the_post_deploy_script_installs_the_no_deps_packages(tmp_path):
    """Snakemake runs ``<env>.post-deploy.sh`` (next to the env file) in the new environment; a stand-in
    ``python`` on PATH records what the script asks pip for."""
    script = REPO / "envs/gasmap.post-deploy.sh"
    assert script.exists() and os.access(script, os.X_OK)
    fake = tmp_path / "bin"
    fake.mkdir()
    log = tmp_path / "args"
    (fake / "python").write_text(f"#!/bin/sh\nprintf '%s\\n' \"$@\" > {log}\n")
    (fake / "python").chmod(0o755)
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}
    subprocess.run(["bash", str(script)], check=True, env=env, cwd=tmp_path, timeout=60)
    args = log.read_text().split()
    assert args[:4] == ["-m", "pip", "install", "--no-deps"]
    assert sorted(args[4:]) == sorted(_requirements(REPO / "requirements-nodeps.txt"))


def test_every_rule_environment_has_its_post_deploy_script():
    envs = set()
    for smk in (REPO / "workflow/rules").glob("*.smk"):
        envs |= set(re.findall(r'conda:\s*\n\s*"([^"]+)"', smk.read_text()))
    assert envs
    for rel in envs:
        env_file = (REPO / "workflow/rules" / rel).resolve()
        assert env_file.exists(), rel
        assert env_file.with_suffix(".post-deploy.sh").exists(), rel
