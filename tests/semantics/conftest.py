"""Fixtures of the semantics tests (helpers in :mod:`sem_fixtures`)."""

import pytest

from sem_fixtures import make_room


@pytest.fixture
def room(tmp_path):
    """A rendered room (4 objects, 12 views): ``(scene_dir, geometry_dir, sequence)``."""
    return make_room(tmp_path, n_views=12)
