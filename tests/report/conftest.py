"""Fixtures of the report tests (helpers in :mod:`report_fixtures`)."""

import pytest

from report_fixtures import make_results, make_scene


@pytest.fixture
def fixture_results(tmp_path):
    scene = make_scene(tmp_path / "scene")
    folder, spec = make_results(tmp_path / "results", scene)
    return folder, spec
