import numpy as np
import pytest
from shapely.geometry import box

from gasmap.floorplan import gravity
from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.evaluate import iou
from gasmap.floorplan.occupancy import FREE, OCCUPIED, UNKNOWN, Grid, Occupancy, occupancy_grid
from gasmap.floorplan.rooms import door_closures, extract_rooms
from gasmap.floorplan.walls import WallSegment, extract_walls

from fp_fixtures import CEILING, two_room_points


def test_room_iou_of_two_known_polygons():
    a, b = box(0, 0, 2, 2), box(1, 0, 3, 2)  # overlap 2, union 6
    assert iou(a, b) == pytest.approx(1 / 3)
    assert iou(a, a) == pytest.approx(1.0)
    assert iou(a, box(5, 5, 6, 6)) == 0.0


def test_grid_and_occupancy_cells():
    g = Grid((0.0, 0.0), 0.5, (4, 6))
    rows, cols = g.cell_of(np.array([[0.1, 0.1], [2.9, 1.9], [1.0, 0.5]]))
    assert rows.tolist() == [0, 3, 1] and cols.tolist() == [0, 5, 2]
    np.testing.assert_allclose(g.centre_xy(np.array([0]), np.array([1])), [[0.75, 0.25]])
    pts = np.array([[0.1, 0.1, 0.0], [0.1, 0.1, 0.01], [1.2, 0.2, 0.5], [2.2, 0.2, 2.4]])
    occ = occupancy_grid(pts, g, FloorplanConfig(), ceiling_height_m=2.5)
    assert occ.state[0, 0] == FREE and occ.state[0, 2] == OCCUPIED
    assert occ.state[0, 4] == UNKNOWN  # 2.4 m: above the obstacle band
    assert occ.floor_count[0, 0] == 2


def test_door_closure_between_collinear_walls():
    n = np.array([1.0, 0.0])
    a = WallSegment(np.array([4.0, 0.0]), np.array([4.0, 1.0]), n, 2.5, 1)
    b = WallSegment(np.array([4.0, 1.9]), np.array([4.0, 4.0]), n, 2.5, 1)
    pieces = door_closures([a, b], 1.2)
    assert any(np.allclose(p, [4, 1]) and np.allclose(q, [4, 1.9]) for p, q in pieces)
    assert door_closures([a, b], 0.5) == []


@pytest.fixture(scope="module")
def two_room_layers():
    conf = FloorplanConfig()
    pts = two_room_points()
    walls = extract_walls(gravity.thin(pts, conf.ransac_voxel_m), conf, CEILING)
    occ = occupancy_grid(pts, Grid.around(pts[:, :2], conf.resolution_m), conf, CEILING)
    return occ, walls


def test_two_rooms_joined_by_a_door_come_out_as_two(two_room_layers):
    occ, walls = two_room_layers
    rooms = extract_rooms(occ, walls, FloorplanConfig())
    assert len(rooms) == 2
    truth = [box(0, 0, 3.95, 4), box(4.05, 0, 7, 4)]
    for r, t in zip(sorted(rooms, key=lambda p: p.centroid.x), truth):
        assert iou(r, t) > 0.95


def test_without_door_closing_the_rooms_merge(two_room_layers):
    occ, walls = two_room_layers
    rooms = extract_rooms(occ, walls, FloorplanConfig(door_close_width_m=0.5, split_neck_width_m=0.0))
    assert len(extract_rooms(occ, walls, FloorplanConfig(door_close_width_m=0.5))) == 2  # the neck split
    assert len(rooms) == 1
    assert rooms[0].area == pytest.approx(3.95 * 4 + 2.95 * 4 + 0.1 * 0.9, rel=0.03)


def test_no_observed_space_gives_no_rooms():
    g = Grid((0.0, 0.0), 0.05, (20, 20))
    occ = occupancy_grid(np.zeros((0, 3)), g, FloorplanConfig())
    assert extract_rooms(occ, [], FloorplanConfig()) == []


def test_rooms_split_at_a_narrow_door_without_walls():
    """Two observed 3 × 3 m areas joined by a 0.8 m wide, 0.5 m long passage, no walls at all:
    the neck split gives two rooms of about 9 m² (each takes half of the passage)."""
    conf = FloorplanConfig()
    g = Grid((0.0, 0.0), 0.05, (80, 140))
    floor = np.zeros(g.shape, dtype=bool)
    rows, cols = np.mgrid[0:80, 0:140]
    xy = g.centre_xy(rows.ravel(), cols.ravel()).reshape(80, 140, 2)
    x, y = xy[..., 0], xy[..., 1]
    floor |= (x > 0.5) & (x < 3.5) & (y > 0.5) & (y < 3.5)
    floor |= (x > 4.0) & (x < 7.0) & (y > 0.5) & (y < 3.5)
    floor |= (x >= 3.5) & (x <= 4.0) & (y > 1.6) & (y < 2.4)
    state = np.where(floor, 1, 0).astype(np.uint8)
    occ = Occupancy(g, state, floor.astype(int), np.zeros(g.shape, int))
    rooms = extract_rooms(occ, [], conf)
    assert len(rooms) == 2
    for r in rooms:
        assert r.area == pytest.approx(9.0 + 0.2, abs=0.4)
    assert len(extract_rooms(occ, [], FloorplanConfig(split_neck_width_m=0.0))) == 1


def test_local_ground_follows_a_bent_floor():
    """A floor rising 0.15 m over 6 m (a map bent by drift) with a 0.5 m high box on it: above the plane
    z = 0 the far end of the floor would be 'occupied'; above the local ground it is free, the box is not."""
    step = 0.04
    X, Y = np.meshgrid(np.arange(0, 6, step), np.arange(0, 2, step))
    floor = np.c_[X.ravel(), Y.ravel(), 0.025 * X.ravel()]
    bx, by = np.meshgrid(np.arange(3.0, 3.5, step), np.arange(0.8, 1.2, step))
    top = np.c_[bx.ravel(), by.ravel(), 0.025 * 3.25 + 0.5 + 0 * bx.ravel()]
    pts = np.vstack([floor, top])
    g = Grid.around(pts[:, :2], 0.05)
    bent = occupancy_grid(pts, g, FloorplanConfig())
    plane = occupancy_grid(pts, g, FloorplanConfig(local_floor_window_m=0.0))

    def state(occ, x, y):
        r, c = g.cell_of(np.array([[x, y]]))
        return occ.state[r[0], c[0]]

    assert state(bent, 5.5, 1.0) == FREE and state(plane, 5.5, 1.0) == OCCUPIED
    assert state(bent, 3.25, 1.0) == OCCUPIED and state(bent, 1.0, 1.0) == FREE


def test_short_fragments_do_not_close_doors():
    """A 0.3 m fragment (a furniture face) in line with a wall does not start or end a closure."""
    n = np.array([1.0, 0.0])
    wall = WallSegment(np.array([4.0, 0.0]), np.array([4.0, 1.0]), n, 2.5, 1)
    frag = WallSegment(np.array([4.0, 1.6]), np.array([4.0, 1.9]), n, 2.5, 1)
    assert door_closures([wall, frag], 1.5, min_wall_m=0.5) == []
    assert len(door_closures([wall, frag], 1.5)) >= 2
