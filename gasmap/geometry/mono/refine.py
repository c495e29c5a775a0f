"""Photometric refinement of the global BA's track keypoints.

A track joins one SIFT keypoint per keyframe, each detected on its own.  Each detection lands near the
same scene point, but not exactly on it.  Under motion blur the error runs along the blur, 0.9-2.4 px on
handheld synthetic frames.  The bundle adjustment then fits poses to those errors: started from the
ground-truth poses it ends at the same trajectory error as from the chain.

Here every observation of a track is moved onto the scene point of one observation, the track's
*anchor*.  The anchor is the observation with the most gradient energy in its patch, so the sharpest
view.  Each other observation's image patch is aligned with the anchor's patch by Lucas-Kanade
(inverse compositional, translation only, zero-mean unit-variance patches, so a gain or an offset
between the frames does not matter).  The anchor's patch is first warped into the observation's view
by the homography that the surface through the track's point induces, under the chain's poses and
points.  The surface is the plane fitted to the points of the anchor's nearest observations in its
view (:func:`track_normals`), or the plane that faces the anchor's camera where those are too few or
not flat.  Without the warp the views' rotation and scale differences pull the alignment off: on
clean synthetic seed 2, measured on the global BA's inputs, the Sim(3) ATE after the adjustment went
from 0.26 cm (SIFT's own positions) to 0.72 cm unwarped, and to 0.14 cm with the plane facing the
camera.  With that plane everywhere, the 1000-frame clean scene went from 0.081 to 0.120 cm (its
tracks span large changes of viewpoint, whose foreshortening that plane ignores); with the fitted
planes it is 0.082.

A centred blur does not move the alignment's optimum: the sum of squared differences between two
symmetrically blurred copies of one patch is stationary at zero shift.  A keypoint's own
localisation has no such property.  (A long blur across the patch leaves the alignment poorly
conditioned along it, so it can stop short: tests/geometry/test_mono_refine.py.)

An observation keeps its detected position when the alignment moves it more than ``max_shift_px``,
or ends below ``min_zncc`` (the weighted ZNCC against the anchor's patch).

This is the keypoint adjustment of Lindenberger et al., *Pixel-Perfect Structure-from-Motion with
Featuremetric Refinement* (ICCV 2021), done on grey values towards one anchor per track, instead of
on learned dense features towards the whole track.  The alignment and the warp are written here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

#: observations refined at once (memory: about 40 float32 values per patch pixel each)
CHUNK = 20000


@dataclass
class RefinedKeypoints:
    xy: np.ndarray          # O×2 float64: the new positions (the detected ones where not moved)
    anchor: np.ndarray      # O bool: the track's anchor (it stays where it was detected)
    moved: np.ndarray       # O bool: aligned with its anchor's patch
    failed: np.ndarray      # O bool: tried, but did not align (left where it was detected)
    stats: dict             # tried, moved, median_shift_px, seconds


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` (H×W float32) at the pixel positions ``x``, ``y`` (any shape, same shapes), bilinear,
    positions clamped into the image."""
    h, w = img.shape
    x = np.clip(x, 0.0, w - 1.001)
    y = np.clip(y, 0.0, h - 1.001)
    x0, y0 = x.astype(np.intp), y.astype(np.intp)              # >= 0: truncation is the floor
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    i = y0 * w + x0
    a, b, c, d = np.take(img, i), np.take(img, i + 1), np.take(img, i + w), np.take(img, i + w + 1)
    top = a + (b - a) * fx
    return top + (c + (d - c) * fx - top) * fy


def plane_affine(K: np.ndarray, cam_from_world: np.ndarray, point: np.ndarray, view_a: np.ndarray,
                 view_b: np.ndarray, xy_a: np.ndarray, normal: np.ndarray | None = None) -> np.ndarray:
    """O×2×2 Jacobians d x_a / d x_b of the homography from view b to view a induced by the plane through
    ``point`` (O×3, world) with ``normal`` (O×3 in camera a's frame; None: (0, 0, 1), the plane that faces
    camera a), at ``xy_a`` (the observation in a): how a small patch around the point in view b maps
    into view a."""
    Ra, ta = cam_from_world[view_a, :3, :3], cam_from_world[view_a, :3, 3]
    Rb, tb = cam_from_world[view_b, :3, :3], cam_from_world[view_b, :3, 3]
    R = Rb @ np.transpose(Ra, (0, 2, 1))                        # b from a
    t = tb - np.einsum("nij,nj->ni", R, ta)
    Xa = np.einsum("nij,nj->ni", Ra, point) + ta
    n = np.tile([0.0, 0.0, 1.0], (len(point), 1)) if normal is None else normal
    # the plane n . X_a = d in camera a: X_b = (R + t n^T / d) X_a
    with np.errstate(all="ignore"):
        M = R + t[:, :, None] * n[:, None, :] / np.einsum("ij,ij->i", n, Xa)[:, None, None]
    H = K @ M @ np.linalg.inv(K)                                # pixels of a -> pixels of b
    q = np.einsum("nij,nj->ni", H, np.c_[xy_a, np.ones(len(xy_a))])
    J = (H[:, :2, :2] * q[:, 2, None, None] - q[:, :2, None] * H[:, 2, None, :2]) / q[:, 2, None, None] ** 2
    with np.errstate(all="ignore"):
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        inv = np.stack([np.stack([J[:, 1, 1], -J[:, 0, 1]], -1), np.stack([-J[:, 1, 0], J[:, 0, 0]], -1)], 1)
        return inv / det[:, None, None]


def track_normals(cam_from_world: np.ndarray, points: np.ndarray, track: np.ndarray, view: np.ndarray,
                  xy: np.ndarray, anchor_of: np.ndarray, *, neighbours: int = 15, radius_px: float = 50.0,
                  max_flatness: float = 0.5) -> np.ndarray:
    """Each track's surface normal (tracks×3, in its anchor's camera frame): the plane fitted to the points
    of the ``neighbours`` observations nearest its anchor in the anchor's view (within ``radius_px``, the
    anchor's own among them; at least 5), where they are flat enough (the smallest spread across the plane
    at most ``max_flatness`` of the next); (0, 0, 1), facing the camera, elsewhere and for tracks
    without an anchor (``anchor_of`` -1)."""
    from scipy.spatial import cKDTree

    normal = np.tile([0.0, 0.0, 1.0], (len(anchor_of), 1))
    for v in np.unique(view[anchor_of[anchor_of >= 0]]):
        rows = np.nonzero(view == v)[0]
        anchors = rows[anchor_of[track[rows]] == rows]
        pc = points[track[rows]] @ cam_from_world[v, :3, :3].T + cam_from_world[v, :3, 3]
        k = min(neighbours, len(rows))
        dist, nb = cKDTree(xy[rows]).query(xy[anchors], k=k, distance_upper_bound=radius_px)
        dist, nb = dist.reshape(len(anchors), k), nb.reshape(len(anchors), k)
        found = np.isfinite(dist)
        P = np.where(found[..., None], pc[np.minimum(nb, len(rows) - 1)], 0.0)
        found &= np.isfinite(P).all(-1)
        P = np.where(found[..., None], P, 0.0)
        count = found.sum(1)
        centre = P.sum(1) / np.maximum(count, 1)[:, None]
        D = np.where(found[..., None], P - centre[:, None], 0.0)
        evals, evecs = np.linalg.eigh(np.einsum("nki,nkj->nij", D, D))       # ascending eigenvalues
        n = evecs[:, :, 0]
        ok = (count >= 5) & (evals[:, 0] <= max_flatness ** 2 * evals[:, 1]) & (evals[:, 1] > 0)
        n = np.where((np.einsum("ij,ij->i", n, pc[np.searchsorted(rows, anchors)]) < 0)[:, None], -n, n)
        normal[track[anchors[ok]]] = n[ok]
    return normal


def _grids(radius: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-radius, radius + 1, dtype=np.float32)
    offsets = np.stack(np.meshgrid(r, r), -1).reshape(-1, 2)
    weight = np.exp(-(offsets ** 2).sum(1) / (2 * (radius / 1.5) ** 2)).astype(np.float32)
    return offsets, weight / weight.sum()


def _sample(planes: list, view: np.ndarray, xy: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Patches (O×P) of ``planes[view]`` at ``xy`` (O×2) + ``offsets`` (P×2, or O×P×2 per observation)."""
    out = np.empty((len(view), offsets.shape[-2]), np.float32)
    order = np.argsort(view, kind="stable")
    bounds = np.r_[0, np.nonzero(np.diff(view[order]))[0] + 1, len(order)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        m = order[lo:hi]
        off = offsets[m] if offsets.ndim == 3 else offsets
        at = xy[m].astype(np.float32)          # float32 pixels: 6e-5 px steps at 640, well below what counts
        out[m] = bilinear(planes[view[m[0]]], at[:, 0, None] + off[..., 0], at[:, 1, None] + off[..., 1])
    return out


def _normalised(patch: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = patch @ weight
    sd = np.sqrt(((patch - mean[:, None]) ** 2) @ weight) + 1e-6
    return (patch - mean[:, None]) / sd[:, None], sd


def refine_track_keypoints(images: list, K: np.ndarray, cam_from_world: np.ndarray, points: np.ndarray,
                           track: np.ndarray, view: np.ndarray, xy: np.ndarray, *, radius: int = 5,
                           iterations: int = 12, max_shift_px: float = 5.0, min_zncc: float = 0.6,
                           smooth_sigma: float = 1.0) -> RefinedKeypoints:
    """Move each observation (``track``, ``view``, ``xy``: O ids, view numbers and pixels) onto the scene
    point of its track's anchor, by aligning its (2·radius+1)² patch of ``images[view]`` (grey, uint8 or
    float, at the pixels of ``K``) with the anchor's, warped by :func:`plane_affine` under
    ``cam_from_world`` (views×4×4) and the tracks' ``points`` (tracks×3, world).  Views whose image is
    None, and points that are not finite, are left alone.  ``smooth_sigma``: the images' Gaussian blur
    first (px; 0 = none).  A track whose anchor is a wrong match keeps its other observations where they
    were detected: their patches do not reach ``min_zncc`` against it."""
    t0 = time.perf_counter()
    xy = np.asarray(xy, np.float64)
    out = xy.copy()
    is_anchor, moved, failed = np.zeros(len(xy), bool), np.zeros(len(xy), bool), np.zeros(len(xy), bool)
    stats = {"tried": 0, "moved": 0, "median_shift_px": 0.0}
    planes = [None if img is None else img.astype(np.float32) for img in images]
    if smooth_sigma > 0:
        planes = [None if g is None else cv2.GaussianBlur(g, (0, 0), smooth_sigma) for g in planes]
    # central differences
    gx = [None if g is None else cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1, scale=0.5) for g in planes]
    gy = [None if g is None else cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1, scale=0.5) for g in planes]
    have = np.array([p is not None for p in planes])
    offsets, weight = _grids(radius)
    # patches that reach over the image border take its edge pixels (bilinear's clamp); leaving the
    # observations near the border alone instead was worse (clean synthetic seed 2, a margin of the
    # patch's radius + 1: Sim(3) ATE after the BA 0.137 -> 0.158 cm)
    shapes = np.array([p.shape if p is not None else (0, 0) for p in planes])
    inside = (have[view] & (xy >= 0).all(1) & (xy[:, 0] <= shapes[view, 1] - 1) & (xy[:, 1] <= shapes[view, 0] - 1)
              & np.isfinite(points[track]).all(1))
    rows = np.nonzero(inside)[0]
    if not len(rows):
        return RefinedKeypoints(out, is_anchor, moved, failed, {**stats, "seconds": time.perf_counter() - t0})
    # the anchor: the observation with the most gradient energy (the sharpest view of the point)
    energy = np.full(len(xy), -1.0)
    for s in range(0, len(rows), CHUNK):
        r = rows[s:s + CHUNK]
        energy[r] = (_sample(gx, view[r], xy[r], offsets) ** 2 + _sample(gy, view[r], xy[r], offsets) ** 2) @ weight
    order = rows[np.lexsort((-energy[rows], track[rows]))]
    first = np.r_[True, track[order][1:] != track[order][:-1]]
    anchor_of = np.full(int(track.max()) + 1, -1)
    anchor_of[track[order[first]]] = order[first]
    anchor = anchor_of[track]
    is_anchor[anchor_of[anchor_of >= 0]] = True
    rows = rows[anchor[rows] != rows]
    normal = track_normals(cam_from_world, points, track, view, xy, anchor_of)
    shifts = []
    for s in range(0, len(rows), CHUNK):
        r = rows[s:s + CHUNK]
        a = anchor[r]
        A = plane_affine(K, cam_from_world, points[track[r]], view[a], view[r], xy[a], normal[track[r]])
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        A[~(np.isfinite(det) & (det > 0.25) & (det < 4.0))] = np.eye(2)      # degenerate warp: none
        warped = (offsets @ A.transpose(0, 2, 1)).astype(np.float32)          # the patch's offsets in a
        template, sd = _normalised(_sample(planes, view[a], xy[a], warped), weight)
        ax, ay = _sample(gx, view[a], xy[a], warped), _sample(gy, view[a], xy[a], warped)
        # the template's gradient with respect to the observation's pixels (chain rule through A)
        tx = (A[:, 0, 0, None] * ax + A[:, 1, 0, None] * ay) / sd[:, None]
        ty = (A[:, 0, 1, None] * ax + A[:, 1, 1, None] * ay) / sd[:, None]
        hxx, hxy, hyy = (tx * tx) @ weight, (tx * ty) @ weight, (ty * ty) @ weight
        hdet = hxx * hyy - hxy ** 2
        live = np.nonzero(hdet > 1e-8)[0]
        p = xy[r].copy()
        for _ in range(iterations):
            if not len(live):
                break
            patch, _ = _normalised(_sample(planes, view[r[live]], p[live], offsets), weight)
            e = patch - template[live]
            bx, by = (tx[live] * e) @ weight, (ty[live] * e) @ weight
            dx = (hyy[live] * bx - hxy[live] * by) / hdet[live]
            dy = (hxx[live] * by - hxy[live] * bx) / hdet[live]
            p[live, 0] -= dx
            p[live, 1] -= dy
            live = live[(np.abs(dx) > 1e-3) | (np.abs(dy) > 1e-3)]
        patch, _ = _normalised(_sample(planes, view[r], p, offsets), weight)
        zncc = (patch * template) @ weight
        shift = np.linalg.norm(p - xy[r], axis=1)
        ok = (hdet > 1e-8) & (shift < max_shift_px) & (zncc > min_zncc) & np.isfinite(p).all(1)
        out[r[ok]] = p[ok]
        moved[r[ok]] = True
        failed[r[~ok]] = True
        shifts.append(shift[ok])
        stats["tried"] += len(r)
        stats["moved"] += int(ok.sum())
    shift = np.concatenate(shifts) if shifts else np.zeros(0)
    stats["median_shift_px"] = float(np.median(shift)) if len(shift) else 0.0
    return RefinedKeypoints(out, is_anchor, moved, failed, {**stats, "seconds": time.perf_counter() - t0})
