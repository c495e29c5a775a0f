import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gasmap.core.transforms import invert, make_T, transform_points
from gasmap.floorplan import gravity
from gasmap.floorplan.config import FloorplanConfig

from fp_fixtures import CEILING, level_cameras, two_room_points


def test_up_from_level_and_pitched_cameras():
    cams = level_cameras([[0, 0, 1.5], [1, 0, 1.5]], [0, 123])
    np.testing.assert_allclose(gravity.up_from_cameras(cams), [0, 0, 1], atol=1e-12)
    # pitched +-10 deg about the camera x axis: the mean of -y stays vertical
    pitch = [make_T(Rotation.from_euler("x", a, degrees=True).as_matrix(), [0, 0, 0]) for a in (10, -10)]
    cams2 = np.array([pitch[0] @ cams[0], pitch[1] @ cams[0]])
    np.testing.assert_allclose(gravity.up_from_cameras(cams2), [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError):
        gravity.up_from_cameras(np.zeros((0, 4, 4)))


def test_up_from_turning_pitched_cameras():
    """Cameras pitched down 25° while turning through 0, 90, 180, 270°: the -y mean leans, but the x axes
    are horizontal, so up comes out exactly."""
    level = level_cameras([[0, 0, 1.5]] * 4, [0, 90, 180, 270])
    pitch = make_T(Rotation.from_euler("x", -25, degrees=True).as_matrix(), [0, 0, 0])
    cams = np.array([pitch @ C for C in level])
    np.testing.assert_allclose(gravity.up_from_cameras(cams), [0, 0, 1], atol=1e-9)
    # two cameras only: the -y mean of cameras looking in opposite directions is vertical as well
    np.testing.assert_allclose(gravity.up_from_cameras(cams[[0, 2]]), [0, 0, 1], atol=1e-9)


def test_camera_centres():
    cams = level_cameras([[1, 2, 3], [-1, 0.5, 1.2]], [10, 200])
    np.testing.assert_allclose(gravity.camera_centres(cams), [[1, 2, 3], [-1, 0.5, 1.2]], atol=1e-12)


def test_rotation_between_and_floor_transform():
    a, b = np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    np.testing.assert_allclose(gravity.rotation_between(a, b) @ a, b, atol=1e-12)
    np.testing.assert_allclose(gravity.rotation_between(a, -a) @ a, -a, atol=1e-12)
    R = gravity.rotation_between([0, 0.6, 0.8], [0, 0, 1])
    np.testing.assert_allclose(R @ [0, 0.6, 0.8], [0, 0, 1], atol=1e-12)
    # plane z = 1.2 (normal +z, offset -1.2) goes to z = 0, x and y untouched
    T = gravity.floor_from_world_transform(gravity.Plane(np.array([0, 0, 1.0]), -1.2, 10))
    np.testing.assert_allclose(transform_points(T, np.array([[3.0, -2.0, 1.2], [0, 0, 2.2]])),
                               [[3, -2, 0], [0, 0, 1.0]], atol=1e-12)


@pytest.mark.parametrize("camera_pitch_deg", [0.0, 8.0])
def test_ransac_floor_recovers_applied_tilt(camera_pitch_deg):
    """Tilt the room by 9 deg about (1, 1, 0) and shift it; the floor normal must come back as R·z.
    With all cameras pitched down by 8 deg the camera up is off by 8 deg; the floor plane fixes it."""
    conf = FloorplanConfig()
    R = Rotation.from_rotvec(np.radians(9.0) * np.array([1, 1, 0]) / np.sqrt(2)).as_matrix()
    world_from_floor = make_T(R, [0.4, -1.0, 0.7])
    pts = transform_points(world_from_floor, two_room_points(seed=3))
    cams = level_cameras([[2, 2, 1.5], [5.5, 2, 1.5]], [0, 20])  # similar headings: pitches add up
    pitch = make_T(Rotation.from_euler("x", -camera_pitch_deg, degrees=True).as_matrix(), [0, 0, 0])
    cams = np.array([pitch @ C @ invert(world_from_floor) for C in cams])
    up_cams = gravity.up_from_cameras(cams)
    err_cams = np.degrees(np.arccos(np.clip(up_cams @ R[:, 2], -1, 1)))
    assert err_cams == pytest.approx(camera_pitch_deg, abs=0.5)
    fit = gravity.fit_floor(pts, up_cams, gravity.camera_centres(cams), conf)
    assert fit.floor_source == "ransac"
    angle = np.degrees(np.arccos(np.clip(fit.up @ R[:, 2], -1, 1)))
    assert angle < 0.2
    assert fit.refine_angle_deg == pytest.approx(camera_pitch_deg, abs=0.5)
    assert fit.ceiling_height_m == pytest.approx(CEILING, abs=0.02)
    T = gravity.floor_from_world_transform(fit.floor)
    floor_pts = transform_points(world_from_floor, np.array([[1.0, 1.0, 0.0], [6.0, 3.0, 0.0]]))
    np.testing.assert_allclose(transform_points(T, floor_pts)[:, 2], 0.0, atol=0.01)


def test_no_floor_plane_falls_back_or_raises():
    """A map of walls only: no horizontal plane.  Default: floor at the low percentile; require_floor: error."""
    pts = two_room_points()
    walls_only = pts[(pts[:, 2] > 0.05) & (pts[:, 2] < CEILING - 0.05)]
    cams = level_cameras([[2, 2, 1.5]], [0])
    fit = gravity.fit_floor(walls_only, gravity.up_from_cameras(cams), gravity.camera_centres(cams),
                            FloorplanConfig())
    assert fit.floor_source == "percentile"
    assert fit.floor.inliers == 0
    assert -fit.floor.offset == pytest.approx(np.percentile(walls_only[:, 2], 1), abs=1e-9)
    with pytest.raises(ValueError, match="no floor plane"):
        gravity.fit_floor(walls_only, np.array([0, 0, 1.0]), gravity.camera_centres(cams),
                          FloorplanConfig(require_floor=True))
    with pytest.raises(ValueError, match="no points"):
        gravity.fit_floor(np.zeros((0, 3)), np.array([0, 0, 1.0]), np.zeros((0, 3)), FloorplanConfig())
