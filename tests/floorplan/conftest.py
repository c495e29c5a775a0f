"""Fixtures of the floorplan tests (helpers in :mod:`fp_fixtures`)."""

import pytest

from fp_fixtures import level_cameras, two_room_points


@pytest.fixture(scope="session")
def two_rooms():
    pts = two_room_points()
    cams = level_cameras([[2, 2, 1.5], [2.5, 1.5, 1.4], [5.5, 2, 1.5], [5, 3, 1.6]], [0, 90, 180, 270])
    return pts, cams
