"""Back-projection of known pixels into the world, erosion at depth edges, skip reasons."""

import numpy as np

from gasmap.core.camera import backproject
from gasmap.core.transforms import make_T, transform_points
from gasmap.semantics.config import SemanticsConfig
from gasmap.semantics.lift import erode_at_depth_edges, lift_mask
from gasmap.semantics.segmenters import depth_edges

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
UP_CAM = np.array([0.0, -1.0, 0.0])   # "up" when the world is the (OpenCV) camera frame: image rows run down


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_backproject_known_pixel_to_world():
    # pixel (400, 300) at depth 2 m: camera point ((400-320)/500·2, (300-240)/500·2, 2) = (0.32, 0.24, 2)
    depth = np.zeros((480, 640), np.float32)
    depth[300, 400] = 2.0
    pts, idx = backproject(depth, K)
    assert idx.tolist() == [300 * 640 + 400]
    np.testing.assert_allclose(pts[0], [0.32, 0.24, 2.0], atol=1e-6)
    # camera at (1, 2, 3) turned 90° about z: world = R p + t = (-0.24, 0.32, 2) + (1, 2, 3)
    world_from_cam = make_T(rot_z(90), [1, 2, 3])
    np.testing.assert_allclose(transform_points(world_from_cam, pts.astype(float))[0], [0.76, 2.32, 5.0],
                               atol=1e-6)


def test_lift_patch_lands_where_expected():
    depth = np.full((480, 640), 2.0, np.float32)
    mask = np.zeros((480, 640), bool)
    mask[220:261, 300:341] = True            # 41×41 px centred on the principal point
    world_from_cam = make_T(rot_z(90), [1, 2, 3])
    conf = SemanticsConfig(keep_largest_cluster=False)
    pts, reason = lift_mask(mask, depth, K, world_from_cam, conf)
    assert reason == ""
    # the patch is a 16 cm square at z_cam = 2 around the optical axis -> world (1, 2, 5) ± 8 cm
    np.testing.assert_allclose(pts.mean(0), [1.0, 2.0, 5.0], atol=0.01)
    assert np.all(np.abs(pts[:, 2] - 5.0) < 1e-4)
    assert np.abs(pts[:, :2] - [1, 2]).max() <= 0.0805


def test_no_bleed_into_background_behind():
    # a 1 m-deep foreground square in front of a wall at 3 m; the mask is 4 px too large on every side
    depth = np.full((120, 160), 3.0, np.float32)
    depth[40:80, 60:100] = 1.0
    mask = np.zeros_like(depth, bool)
    mask[36:84, 56:104] = True
    Kc = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    for up in (None, UP_CAM):
        pts, reason = lift_mask(mask, depth, Kc, np.eye(4), SemanticsConfig(min_points=10), up=up)
        assert reason == ""
        assert pts[:, 2].max() < 1.01      # nothing from the wall behind


def test_erosion_removes_edge_pixels_only():
    depth = np.full((50, 50), 3.0, np.float32)
    depth[10:40, 10:40] = 1.0
    edges = depth_edges(depth, 0.05)
    assert edges[10, 20] and edges[9, 20] and not edges[25, 25] and not edges[2, 2]
    m = erode_at_depth_edges(np.ones_like(depth, bool), depth, 0.05, 2)
    assert not m[9:11, 20].any() and not m[12, 20] and m[13, 20] and m[25, 25]


def test_skip_reasons():
    conf = SemanticsConfig()
    depth = np.zeros((60, 80), np.float32)
    mask = np.zeros((60, 80), bool)
    pts, reason = lift_mask(mask, depth, K, np.eye(4), conf)
    assert len(pts) == 0 and reason == "empty mask"
    mask[10:20, 10:20] = True
    pts, reason = lift_mask(mask, depth, K, np.eye(4), conf)
    assert len(pts) == 0 and "no valid depth" in reason
    depth[10:20, 10:20] = 2.0  # a 3 cm patch: a handful of points after 1.25 cm down-sampling
    pts, reason = lift_mask(mask, depth, K, np.eye(4), SemanticsConfig(edge_erode_px=0))
    assert len(pts) == 0 and reason.startswith("only")
    pts, reason = lift_mask(np.ones((10, 10), bool), depth, K, np.eye(4), conf)
    assert len(pts) == 0 and "differ in size" in reason


def _tv_scene():
    """A 53×27 cm screen at 1 m, an 11 cm pole 4.5 cm behind it below, a wall at 3 m; the mask covers
    screen and pole and is 4 px too large on every side (the wall's pixels around them).  World = camera."""
    depth = np.full((120, 160), 3.0, np.float32)
    depth[20:60, 40:120] = 1.0
    depth[60:100, 72:88] = 1.045
    mask = np.zeros_like(depth, bool)
    mask[16:64, 36:124] = True
    mask[60:104, 68:92] = True
    return depth, mask, np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])


def test_small_cluster_linked_in_the_image_is_kept():
    # the pole is its own DBSCAN cluster (4.5 cm gap > 3.75 cm radius), 1/6 of the screen's size
    # (below cluster_keep_ratio); its pixels continue the screen's without a step > 8 cm: kept
    depth, mask, Kc = _tv_scene()
    pts, reason = lift_mask(mask, depth, Kc, np.eye(4), SemanticsConfig(min_points=10), up=UP_CAM)
    assert reason == ""
    pole = np.abs(pts[:, 2] - 1.045) < 0.005
    assert pole.sum() > 50 and pts[pole, 1].max() > 0.2    # the pole down to 0.25 m below the axis
    assert pts[:, 2].max() < 1.06                          # the wall behind stays out
    # without the image link the pole is dropped as a small cluster
    pts, _ = lift_mask(mask, depth, Kc, np.eye(4), SemanticsConfig(min_points=10, cluster_link_step_m=0),
                        up=UP_CAM)
    assert not (np.abs(pts[:, 2] - 1.045) < 0.005).any()


def test_small_cluster_behind_a_step_is_dropped():
    # a narrower pole 12 cm behind the screen: a step larger than cluster_link_step_m, so not linked
    depth, mask, Kc = _tv_scene()
    depth[60:100, 72:88] = 3.0
    depth[60:100, 74:86] = 1.12
    pts, reason = lift_mask(mask, depth, Kc, np.eye(4), SemanticsConfig(min_points=10), up=UP_CAM)
    assert reason == "" and pts[:, 2].max() < 1.01


def test_small_cluster_above_the_object_is_dropped():
    # a 27×6 cm strip 4 cm behind the screen, rising above its top edge (a wall just behind a couch's
    # back): a small cluster linked in the image without a step, but above the object
    depth, mask, Kc = _tv_scene()
    depth[11:20, 60:100] = 1.04
    mask[7:20, 56:104] = True
    pts, reason = lift_mask(mask, depth, Kc, np.eye(4), SemanticsConfig(min_points=10), up=UP_CAM)
    assert reason == ""
    assert (np.abs(pts[:, 2] - 1.045) < 0.005).sum() > 50       # the pole below is kept
    assert not (np.abs(pts[:, 2] - 1.04) < 0.003).any()         # the strip above is not


def test_flat_part_behind_is_kept_a_vertical_one_beside_is_not():
    # a chair seen from behind: the kept cluster is its back panel; a seat (flat, behind it) joins, a
    # vertical wall strip beside it at the same heights does not; all three linked in the image
    from gasmap.semantics.lift import _linked_clusters
    rng = np.random.default_rng(0)
    back = np.c_[rng.uniform(0, 0.4, 800), np.zeros(800), rng.uniform(0.45, 0.9, 800)]
    seat = np.c_[rng.uniform(0, 0.4, 150), rng.uniform(0.05, 0.45, 150), np.full(150, 0.45)]
    wall = np.c_[rng.uniform(0.45, 0.8, 150), np.full(150, 0.02), rng.uniform(0.3, 0.7, 150)]
    pts = np.concatenate([back, seat, wall])
    labels = np.repeat([0, 1, 2], [800, 150, 150])
    kept = _linked_clusters(labels, np.array([0]), pts, pts, np.ones(len(pts), np.int64),
                            np.array([0, 0, 1.0]), 0.075, 0.0125)
    assert kept.tolist() == [0, 1]
    # not linked in the image (another region): the seat stays out
    kept = _linked_clusters(labels, np.array([0]), pts, pts, np.where(labels == 1, 2, 1),
                            np.array([0, 0, 1.0]), 0.075, 0.0125)
    assert kept.tolist() == [0]
