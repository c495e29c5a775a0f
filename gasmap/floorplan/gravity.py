"""Gravity alignment: the up direction, the floor and ceiling planes, and the floor frame.

The initial up comes from the cameras: the mean of their −y axes (OpenCV cameras: y points down in the
image, so a roughly level camera's −y is up), or, when the camera turned enough, the direction
orthogonal to all camera x axes (immune to a camera pitched down; see :func:`up_from_cameras`).  Horizontal surfaces are then found by RANSAC
(:func:`ransac_plane`) on the points whose normal is close to that up, removing each plane's inliers and
trying again; the floor is the largest such plane below the cameras, the ceiling the largest above
them.  The floor normal is the refined up.

The plane RANSAC is written here in NumPy rather than taken from Open3D: ``PointCloud.segment_plane``
runs its iterations on OpenMP threads, so even with ``o3d.utility.random.seed`` its plane changes from
call to call (micrometres in the floor height, and so in everything placed on the floor).  Ours draws
its samples from one seeded generator in a fixed order and scores them in batches, and its result does
not depend on the thread count.

The floor frame (``floor_from_world``, 4×4): metres, z up, floor at z = 0.  It is the smallest
rotation taking the floor normal to +z, then a shift along z; an optional yaw about z (see
:func:`yaw_transform`) makes the dominant walls run along x and y.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass

import numpy as np

from gasmap.core.transforms import invert

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Plane:
    """Plane ``normal · p + offset = 0`` (unit ``normal``, world frame) with its RANSAC inlier count."""

    normal: np.ndarray
    offset: float
    inliers: int

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points) @ self.normal + self.offset

    def to_list(self) -> list[float]:
        return [*map(float, self.normal), float(self.offset)]


@dataclass(frozen=True)
class FloorFit:
    """Result of :func:`fit_floor`.  ``up``: refined unit up (world).  ``floor``/``ceiling``: planes with the
    normal pointing up (``None`` when not found).  ``floor_source``: ``"ransac"`` or ``"percentile"``
    (no floor plane: the floor is put at the 1st percentile of the point heights along the camera up)."""

    up: np.ndarray
    up_cameras: np.ndarray
    floor: Plane
    ceiling: Plane | None
    floor_source: str
    ceiling_height_m: float | None

    @property
    def refine_angle_deg(self) -> float:
        """Angle between the camera up and the refined (floor-normal) up."""
        return float(np.degrees(np.arccos(np.clip(self.up @ self.up_cameras, -1.0, 1.0))))


def up_from_cameras(cam_from_world: np.ndarray, min_yaw_spread: float = 0.3) -> np.ndarray:
    """Unit up vector in world from the camera orientations.

    ``cam_from_world``: K×4×4 (OpenCV).  Row 0 / row 1 of each rotation are the camera x / y axes in world.
    The mean of the cameras' −y axes is the estimate when the cameras are held level.  A handheld camera
    is often pitched down (the −y mean then leans by the mean pitch), but its x axis stays horizontal
    while it turns: when the x axes spread enough in yaw (second singular value of the stacked x axes at
    least ``min_yaw_spread`` of the first), up is the direction orthogonal to all of them, signed like the
    −y mean.  Raises ``ValueError`` when there are no cameras or their −y axes cancel out.
    """
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4)
    if len(cam_from_world) == 0:
        raise ValueError("no camera poses")
    up = -cam_from_world[:, 1, :3].mean(axis=0)
    norm = np.linalg.norm(up)
    if norm < 0.1:
        raise ValueError("the cameras' -y axes cancel out (cameras are not held roughly level)")
    up /= norm
    if len(cam_from_world) >= 3:
        _, sv, Vt = np.linalg.svd(cam_from_world[:, 0, :3], full_matrices=False)
        if sv[1] >= min_yaw_spread * sv[0]:
            n = Vt[2] if Vt[2] @ up >= 0 else -Vt[2]
            if n @ up > np.cos(np.radians(60)):  # a rolled rig would disagree wildly: keep -y then
                return n / np.linalg.norm(n)
    return up


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """K×3 camera centres in world."""
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4)
    R, t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    return -np.einsum("kji,kj->ki", R, t)


def _o3d_cloud(points: np.ndarray):
    import open3d as o3d
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return pcd


def thin(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Voxel-downsample N×3 points (Open3D), for plane fitting."""
    if len(points) == 0:
        return np.zeros((0, 3))
    return np.asarray(_o3d_cloud(points).voxel_down_sample(voxel_m).points)


def fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane of M×3 points: ``(unit normal, offset)`` with ``normal · p + offset = 0``."""
    c = points.mean(axis=0)
    _, _, Vt = np.linalg.svd(points - c, full_matrices=False)
    n = Vt[-1]
    return n, float(-n @ c)


def largest_run(points: np.ndarray, normal: np.ndarray, gap_m: float) -> np.ndarray:
    """Bool mask of the points of a vertical plane that form its largest piece: points sorted along the
    plane's horizontal direction, split wherever consecutive points are more than ``gap_m`` apart."""
    h = np.array([-normal[1], normal[0]])
    if np.linalg.norm(h) < 1e-9:
        return np.ones(len(points), dtype=bool)
    s = points[:, :2] @ (h / np.linalg.norm(h))
    order = np.argsort(s)
    cuts = np.flatnonzero(np.diff(s[order]) > gap_m) + 1
    bounds = np.r_[0, cuts, len(s)]
    k = int(np.argmax(np.diff(bounds)))
    mask = np.zeros(len(points), dtype=bool)
    mask[order[bounds[k]:bounds[k + 1]]] = True
    return mask


@functools.lru_cache(maxsize=None)
def _blas_controller():
    """threadpoolctl's view of the loaded BLAS libraries (found once: a scan costs ~1.5 ms), or None."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:   # threadpoolctl is pinned in requirements.txt
        return None
    return ThreadpoolController()


def _single_thread_blas():
    """Context in which NumPy's BLAS runs on one thread: products and reductions over many points (the
    SVD of a refit) then add up in one fixed order whatever ``OMP_NUM_THREADS`` says."""
    controller = _blas_controller()
    return contextlib.nullcontext() if controller is None else controller.limit(limits=1, user_api="blas")


def ransac_plane(points: np.ndarray, dist_m: float, iterations: int, probability: float = 0.9999,
                 seed: int | np.random.Generator = 0,
                 batch: int = 256) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Plane of M×3 ``points`` by RANSAC on minimal 3-point samples (Open3D's ``segment_plane``, made
    deterministic).

    Samples are drawn from ``np.random.default_rng(seed)`` (a Generator is used as it is, continuing its
    stream) ``batch`` at a time; samples with a repeated point or collinear points are skipped but count
    as iterations.  Each batch's planes are scored at once against all ``points``: the inliers are the
    points within ``dist_m`` (computed in float32 on centred coordinates, 1e-7 m precision at 5 m).  The
    best hypothesis has the most inliers; ties go to the first drawn.  Stops after ``iterations``
    hypotheses, or earlier (at the end of a batch) once ``probability`` says an all-inlier sample has been
    drawn: ``log(1 - probability) / log(1 - w³)`` hypotheses for the best inlier ratio ``w`` so far.  As in
    Open3D, the result is the least-squares plane of the best hypothesis's inliers.

    Returns ``(unit normal, offset, inlier mask M)`` of ``normal · p + offset = 0`` (inliers of the
    returned plane, float64), or ``None`` when there are fewer than 3 points or every sample was
    degenerate.  Deterministic for a seed and the same input, whatever the thread count.
    """
    pts = np.asarray(points, dtype=np.float64)
    m = len(pts)
    if m < 3 or iterations < 1:
        return None
    rng = np.random.default_rng(seed)
    centre = pts.mean(axis=0)
    local = pts - centre
    local_t32 = np.ascontiguousarray(local.T, dtype=np.float32)        # 3×M
    best_count, best_n, best_off = 0, None, 0.0
    limit, drawn = int(iterations), 0
    with _single_thread_blas():
        while drawn < limit:
            k = min(int(batch), limit - drawn)
            idx = rng.integers(0, m, size=(k, 3))
            drawn += k
            a, b, c = local[idx[:, 0]], local[idx[:, 1]], local[idx[:, 2]]
            n = np.cross(b - a, c - a)
            norm = np.linalg.norm(n, axis=1)
            ok = ((idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
                  & (norm > 1e-12))
            if not ok.any():
                continue
            n = n[ok] / norm[ok, None]
            off = -np.einsum("ij,ij->i", n, a[ok])                       # planes n·(p - centre) + off = 0
            proj = n.astype(np.float32) @ local_t32                      # K×M
            lo = (-dist_m - off).astype(np.float32)[:, None]
            hi = (dist_m - off).astype(np.float32)[:, None]
            count = np.count_nonzero((proj >= lo) & (proj <= hi), axis=1)
            j = int(np.argmax(count))                                    # the first of equal counts
            if count[j] > best_count:
                best_count, best_n, best_off = int(count[j]), n[j], float(off[j])
                w = best_count / m
                if w >= 1.0:
                    limit = drawn
                elif probability < 1.0:
                    needed = np.log(1.0 - probability) / np.log(1.0 - w ** 3)
                    limit = int(min(iterations, max(drawn, np.ceil(needed))))
        if best_n is None:
            return None
        inl = np.abs(local @ best_n + best_off) <= dist_m
    if inl.sum() < 3:
        return best_n, best_off - float(best_n @ centre), inl
    n, d = fit_plane_lsq(pts[inl])
    return n, d, np.abs(pts @ n + d) <= dist_m


def segment_planes(points: np.ndarray, dist_m: float, iterations: int, min_points: int, max_planes: int,
                   accept=None, seed: int = 0, max_sample: int = 20000,
                   coherent_gap_m: float | None = None) -> list[tuple[Plane, np.ndarray]]:
    """Iterative RANSAC (:func:`ransac_plane`): fit a plane, remove its inliers, repeat.

    The RANSAC hypothesis is found on at most ``max_sample`` random points (speed); inliers are then
    taken from all remaining points and the plane refitted to them by least squares.
    ``accept(normal) -> bool`` decides whether a plane is returned; rejected planes are removed too, so
    the next round sees the rest.  Stops after ``max_planes`` rounds or when fewer than ``min_points``
    points (or inliers) remain.  Returns ``[(plane, inlier points M×3), ...]`` in the order found.
    All random draws (subsamples and RANSAC samples) come from one ``np.random.default_rng(seed)`` in a
    fixed order: the same input gives the same planes.

    ``coherent_gap_m`` (vertical planes): the first refit uses only the largest piece of the inliers
    (:func:`largest_run`), so two parallel faces a few centimetres apart that RANSAC joined into one
    slightly turned plane (a wall on one side of a door, the other face of the wall on the other) are
    told apart; the final inliers are all points near the refitted plane.
    """
    with _single_thread_blas():
        return _segment_planes(np.asarray(points, dtype=np.float64), dist_m, iterations, min_points,
                               max_planes, accept, np.random.default_rng(seed), max_sample, coherent_gap_m)


def _segment_planes(rest, dist_m, iterations, min_points, max_planes, accept, rng, max_sample, coherent_gap_m):
    found = []
    for _ in range(max_planes):
        if len(rest) < max(min_points, 3):
            break
        sample = rest if len(rest) <= max_sample else rest[rng.choice(len(rest), max_sample, replace=False)]
        model = ransac_plane(sample, dist_m, iterations, probability=0.9999, seed=rng)
        if model is None:
            break
        n, d, _ = model
        inl = np.abs(rest @ n + d) <= dist_m
        if inl.sum() < max(min_points, 3):
            break
        # RANSAC may return any plane inside the ±dist slab of a short wall (a tilt of a degree or
        # two); least squares on the inliers, twice, settles on the surface itself
        for it in range(2):
            fit_mask = inl
            if coherent_gap_m is not None and it == 0:
                idx = np.flatnonzero(inl)
                fit_mask = np.zeros_like(inl)
                fit_mask[idx[largest_run(rest[idx], n, coherent_gap_m)]] = True
            if fit_mask.sum() < 3:
                break
            n2, d2 = fit_plane_lsq(rest[fit_mask])
            if n2 @ n < 0:
                n2, d2 = -n2, -d2
            inl2 = np.abs(rest @ n2 + d2) <= dist_m
            if inl2.sum() < max(min_points, 3):
                break
            n, d, inl = n2, d2, inl2
        plane = Plane(n, d, int(inl.sum()))
        if accept is None or accept(plane.normal):
            found.append((plane, rest[inl]))
        rest = rest[~inl]
    return found


def _horizontal_candidates(points: np.ndarray, up: np.ndarray, conf) -> list[tuple[Plane, np.ndarray]]:
    """Horizontal planes of ``points`` (already thinned).  Only points whose local normal is within
    ``max_up_tilt_deg`` of ``up`` take part, so walls cannot win the RANSAC vote."""
    import open3d as o3d
    pcd = _o3d_cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * conf.ransac_voxel_m, max_nn=30))
    normals = np.asarray(pcd.normals)
    cos_tilt = np.cos(np.radians(conf.max_up_tilt_deg))
    flat = np.abs(normals @ up) >= cos_tilt
    return segment_planes(points[flat], conf.plane_dist_m, conf.ransac_iterations, conf.min_floor_points,
                          conf.max_horizontal_planes,
                          accept=lambda n: abs(float(n @ up)) >= cos_tilt)


def fit_floor(points: np.ndarray, up_cameras: np.ndarray, cam_centres: np.ndarray, conf) -> FloorFit:
    """Find floor and ceiling in ``points`` (N×3, world) given the camera up and the camera centres.

    Raises ``ValueError`` when no floor plane is found and ``conf.require_floor`` is set, or when the
    map is empty.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("the map has no points")
    up_cameras = np.asarray(up_cameras, dtype=np.float64) / np.linalg.norm(up_cameras)
    cam_h = float(np.median(cam_centres @ up_cameras)) if len(cam_centres) else float(
        np.median(points @ up_cameras))
    thinned = thin(points, conf.ransac_voxel_m)
    floor = ceiling = None
    for plane, _ in _horizontal_candidates(thinned, up_cameras, conf):
        if plane.normal @ up_cameras < 0:  # orient every normal up
            plane = Plane(-plane.normal, -plane.offset, plane.inliers)
        height = -plane.offset  # height of the plane along its normal
        below = height < cam_h
        if below and (floor is None or plane.inliers > floor.inliers):
            floor = plane
        elif not below and (ceiling is None or plane.inliers > ceiling.inliers):
            ceiling = plane
    source = "ransac"
    if floor is None:
        if conf.require_floor:
            raise ValueError(f"no floor plane found among {len(thinned)} thinned map points "
                             f"(fewer than floorplan.min_floor_points={conf.min_floor_points} inliers within "
                             f"{conf.max_up_tilt_deg} deg of the camera up)")
        h = float(np.percentile(points @ up_cameras, 1.0))
        log.warning("no floor plane found: placing the floor at the 1st percentile of point heights (%.3f)", h)
        floor = Plane(up_cameras.copy(), -h, 0)
        source = "percentile"
    up = floor.normal
    ceiling_h = None
    if ceiling is not None:
        if np.degrees(np.arccos(np.clip(ceiling.normal @ up, -1, 1))) > conf.max_up_tilt_deg:
            ceiling = None
        else:
            # height of the ceiling above the floor, measured along the floor normal at the map centre
            centre = np.median(points, axis=0)
            foot = centre - floor.signed_distance(centre[None])[0] * up
            ceiling_h = float(-(ceiling.normal @ foot + ceiling.offset) / (ceiling.normal @ up))
    return FloorFit(up=up, up_cameras=up_cameras, floor=floor, ceiling=ceiling, floor_source=source,
                    ceiling_height_m=ceiling_h)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b`` (3×3)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: rotate by pi about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def floor_from_world_transform(floor: Plane) -> np.ndarray:
    """4×4 rigid ``floor_from_world``: the floor normal goes to +z and the floor plane to z = 0."""
    T = np.eye(4)
    T[:3, :3] = rotation_between(floor.normal, [0.0, 0.0, 1.0])
    # a point p on the plane has n·p = -offset; after rotation its z is n·p, so shift by +offset
    T[2, 3] = floor.offset
    return T


def yaw_transform(yaw_rad: float) -> np.ndarray:
    """4×4 rotation about z by ``yaw_rad``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def world_from_floor(floor_from_world: np.ndarray) -> np.ndarray:
    return invert(floor_from_world)
