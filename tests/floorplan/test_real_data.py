"""The floorplan stage on real RGB-D data: SUN3D fragment 2 (50 frames of an office, GT poses)."""

import numpy as np
import pytest

from gasmap.core.camera import backproject
from gasmap.core.transforms import invert, transform_points
from gasmap.floorplan import gravity
from gasmap.floorplan.config import FloorplanConfig
from gasmap.floorplan.stage import build_floorplan


@pytest.fixture(scope="module")
def sun3d_map(sun3d_fragment):
    from gasmap.datasets import open_sequence
    seq = open_sequence(sun3d_fragment)
    pts, cams = [], []
    for k in range(0, len(seq), 5):
        f = seq[k]
        p, _ = backproject(f.depth_m, seq.intrinsics.K, stride=4)
        pts.append(transform_points(f.world_from_cam, p))
        cams.append(invert(f.world_from_cam))
    return gravity.thin(np.concatenate(pts), 0.02), np.array(cams)


def test_floor_of_a_real_office_with_a_pitched_camera(sun3d_map):
    """The camera looks down at the desks (its -y is ~26° off vertical); the floor plane is still found
    and puts the hand-held camera at a plausible 1.2-1.7 m above it.  SUN3D's world is gravity-aligned
    with +y up, which the refined up reproduces."""
    pts, cams = sun3d_map
    plan, occ, info = build_floorplan(pts, cams, FloorplanConfig())
    assert info["floor_source"] == "ransac" and info["floor_inliers"] > 1000
    assert info["up_refine_angle_deg"] > 15
    heights = gravity.camera_centres(cams) @ plan.up_world + plan.floor_plane_world[3]
    assert np.all((heights > 1.2) & (heights < 1.7))
    assert np.degrees(np.arccos(abs(plan.up_world[1]))) < 3.0
    # the floor frame puts the floor at z = 0
    floor_z = transform_points(plan.floor_from_world, pts)[:, 2]
    assert abs(np.percentile(floor_z, 5)) < 0.05
