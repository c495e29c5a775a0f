import numpy as np

from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.occupancy import Grid
from gasmap.floorplan.visibility import visible_space

from fp_fixtures import level_cameras


def _box_room_walls(step=0.02):
    """Wall points of the room [0, 4]² between 0 and 2.5 m."""
    s = np.arange(0, 4 + 1e-9, step)
    z = np.arange(0, 2.5 + 1e-9, 0.1)
    S, Z = np.meshgrid(s, z)
    S, Z = S.ravel(), Z.ravel()
    zero, four = np.zeros_like(S), np.full_like(S, 4.0)
    return np.concatenate([np.c_[S, zero, Z], np.c_[S, four, Z], np.c_[zero, S, Z], np.c_[four, S, Z]])


def test_visible_fan_stays_inside_the_room():
    """One level camera at (1, 2, 1.5) looking along +x with a 90° field of view."""
    conf = FloorplanConfig()
    grid = Grid((-1.0, -1.0), 0.05, (120, 120))
    cams = level_cameras([[1.0, 2.0, 1.5]], [0.0])
    mask = visible_space(_box_room_walls(), cams, grid, 90.0, conf)

    def at(x, y):
        r, c = grid.cell_of(np.array([[x, y]]))
        return bool(mask[r[0], c[0]])

    assert at(3.5, 2.0) and at(2.0, 2.5) and at(3.5, 0.5)  # in the fan
    assert not at(0.5, 2.0)  # behind the camera
    assert not at(1.5, 3.5)  # 72° off the view axis
    ys, xs = np.nonzero(mask)
    xy = grid.centre_xy(ys, xs)
    assert xy[:, 0].max() < 4.0 and xy[:, 1].min() > 0.0 and xy[:, 1].max() < 4.0  # never through a wall
    # the ±45° fan from (1, 2) meets the side walls at x = 3: triangle (1,2)-(3,0)-(3,4) of 4 m² plus the
    # strip 3 <= x <= 4 of 4 m², less the 0.1 m kept clear of the walls along ~11 m of boundary (≈ 1.1 m²)
    area = mask.sum() * grid.res ** 2
    assert 6.5 < area < 7.6


def test_no_points_or_cameras_carve_nothing():
    conf = FloorplanConfig()
    grid = Grid((0.0, 0.0), 0.05, (10, 10))
    cams = level_cameras([[0.2, 0.2, 1.5]], [0.0])
    assert not visible_space(np.zeros((0, 3)), cams, grid, 60.0, conf).any()
    assert not visible_space(_box_room_walls(), np.zeros((0, 4, 4)), grid, 60.0, conf).any()
