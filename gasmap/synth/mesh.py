"""Triangle soup with per-triangle attributes, built from boxes and cylinders.

Every triangle carries what the renderer needs without any per-pixel search: a material id, an
instance id (0 = room structure), an RGB tint and an affine texture map ``uv_m = A @ p + b`` (metres on
the surface) so the texture is a function of the 3D hit point.  Normals point out of each solid; the
camera is always outside every solid, so every visible face is a front face.

Written by hand (rather than with trimesh/Open3D primitives) because those do not keep per-face texture
frames and part labels through concatenation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MeshBuilder:
    """Accumulates triangles.  ``finish()`` returns the arrays (float32/int32), in insertion order."""

    vertices: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)
    material: list[np.ndarray] = field(default_factory=list)
    instance: list[np.ndarray] = field(default_factory=list)
    tint: list[np.ndarray] = field(default_factory=list)
    uv_map: list[np.ndarray] = field(default_factory=list)
    _nv: int = 0

    def add_quad(self, corners: np.ndarray, material: int, instance: int, tint, uv_origin: np.ndarray,
                 u_axis: np.ndarray, v_axis: np.ndarray) -> None:
        """Add a planar quad (4×3 corners, counter-clockwise seen from the outside = normal side).

        The texture coordinate of a point p on it is ``((p - uv_origin)·u_axis, (p - uv_origin)·v_axis)``
        in metres (``u_axis``/``v_axis`` unit vectors in the face plane).
        """
        corners = np.asarray(corners, dtype=np.float64)
        u_axis = np.asarray(u_axis, dtype=np.float64)
        v_axis = np.asarray(v_axis, dtype=np.float64)
        tri = np.array([[0, 1, 2], [0, 2, 3]]) + self._nv
        self.vertices.append(corners)
        self.triangles.append(tri)
        self._nv += 4
        A = np.stack([u_axis, v_axis])                      # 2×3
        b = -A @ np.asarray(uv_origin, dtype=np.float64)   # 2
        m = np.concatenate([A, b[:, None]], axis=1).reshape(1, 8)
        self.uv_map.append(np.repeat(m, 2, axis=0))
        self.material.append(np.full(2, material))
        self.instance.append(np.full(2, instance))
        self.tint.append(np.repeat(np.asarray(tint, dtype=np.float64).reshape(1, 3), 2, axis=0))

    def add_box(self, center, size, R=None, *, material: int, instance: int = 0, tint=(1.0, 1.0, 1.0),
                uv_offset=(0.0, 0.0)) -> None:
        """Add an oriented box: ``center`` (3,), full ``size`` (3,) along the box axes, ``R`` world_from_box."""
        c = np.asarray(center, dtype=np.float64)
        h = np.asarray(size, dtype=np.float64) / 2.0
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        off = np.array([uv_offset[0], uv_offset[1]], dtype=np.float64)
        for axis in range(3):
            for sign in (-1.0, 1.0):
                n = np.zeros(3)
                n[axis] = sign
                a1, a2 = (axis + 1) % 3, (axis + 2) % 3
                e1, e2 = np.zeros(3), np.zeros(3)
                e1[a1], e2[a2] = 1.0, 1.0
                # orient (e1, e2) so e1 × e2 = n (counter-clockwise seen from outside)
                if np.dot(np.cross(e1, e2), n) < 0:
                    e1, e2 = e2, e1
                fc = n * h
                d1, d2 = e1 * h, e2 * h
                local = np.array([fc - d1 - d2, fc + d1 - d2, fc + d1 + d2, fc - d1 + d2])
                world = local @ R.T + c
                # texture frame in the face plane; on vertical faces v points up so patterns stand upright
                N = R @ n
                if abs(N[2]) > 0.9:
                    tu, tv = R @ e1, R @ e2
                else:
                    up = np.array([0.0, 0.0, 1.0]) - N[2] * N
                    up /= np.linalg.norm(up)
                    tu = np.cross(up, N)      # to the right of a viewer facing the face
                    tv = -up                  # texture rows run downwards, so pictures stand upright
                origin = world[0] - off[0] * tu - off[1] * tv
                self.add_quad(world, material, instance, tint, origin, tu, tv)

    def add_cylinder(self, base_center, radius: float, height: float, *, material: int, instance: int = 0,
                     tint=(1.0, 1.0, 1.0), segments: int = 24, uv_offset=(0.0, 0.0)) -> None:
        """Add a closed vertical cylinder standing on ``base_center`` (z up)."""
        c = np.asarray(base_center, dtype=np.float64)
        ang = np.linspace(0.0, 2 * np.pi, segments + 1)
        ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1) * radius
        up = np.array([0.0, 0.0, 1.0])
        arc = 2 * np.pi * radius / segments
        for i in range(segments):
            p0, p1 = c + ring[i], c + ring[i + 1]
            quad = np.array([p0, p1, p1 + up * height, p0 + up * height])
            tu = (p1 - p0) / np.linalg.norm(p1 - p0)
            origin = p0 - (i * arc + uv_offset[0]) * tu + uv_offset[1] * up
            self.add_quad(quad, material, instance, tint, origin, tu, -up)
        # caps as triangle fans
        for top in (False, True):
            z = height if top else 0.0
            centre = c + up * z
            for i in range(segments):
                a, b = c + ring[i] + up * z, c + ring[i + 1] + up * z
                tri = np.array([centre, a, b]) if top else np.array([centre, b, a])
                self.add_triangle(tri, material, instance, tint, centre - np.array([*uv_offset, 0.0]),
                                  np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))

    def add_triangle(self, corners: np.ndarray, material: int, instance: int, tint, uv_origin, u_axis,
                     v_axis) -> None:
        corners = np.asarray(corners, dtype=np.float64)
        self.vertices.append(corners)
        self.triangles.append(np.array([[0, 1, 2]]) + self._nv)
        self._nv += 3
        A = np.stack([np.asarray(u_axis, float), np.asarray(v_axis, float)])
        b = -A @ np.asarray(uv_origin, dtype=np.float64)
        self.uv_map.append(np.concatenate([A, b[:, None]], axis=1).reshape(1, 8))
        self.material.append(np.full(1, material))
        self.instance.append(np.full(1, instance))
        self.tint.append(np.asarray(tint, dtype=np.float64).reshape(1, 3))

    def finish(self) -> "TriMesh":
        V = np.concatenate(self.vertices).astype(np.float32)
        T = np.concatenate(self.triangles).astype(np.int32)
        tri_v = V[T].astype(np.float64)
        n = np.cross(tri_v[:, 1] - tri_v[:, 0], tri_v[:, 2] - tri_v[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return TriMesh(vertices=V, triangles=T, normals=n.astype(np.float32),
                       material=np.concatenate(self.material).astype(np.int32),
                       instance=np.concatenate(self.instance).astype(np.int32),
                       tint=np.concatenate(self.tint).astype(np.float32),
                       uv_map=np.concatenate(self.uv_map).astype(np.float32))


@dataclass
class TriMesh:
    """The whole scene: V×3 vertices (metres, world z-up), T×3 triangles and per-triangle attributes.

    ``uv_map``: T×8, rows ``[Au (3), bu, Av (3), bv]`` so ``u = Au·p + bu``, ``v = Av·p + bv`` (metres).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    material: np.ndarray
    instance: np.ndarray
    tint: np.ndarray
    uv_map: np.ndarray
