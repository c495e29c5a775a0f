"""CPU renderer: Open3D ``RaycastingScene`` plus vectorised numpy texturing and Lambertian shading.

One ray per pixel through the pixel centre, ``d = R · K⁻¹ [u, v, 1]ᵀ`` (not normalised): Open3D
measures the hit distance in units of the direction length, and the direction has camera-z 1, so
``t_hit`` *is* the z-depth.  Colour is albedo (texture × per-triangle tint) times a view-independent
Lambertian term of fixed point lights plus ambient (no shadows, no specular), so one surface point
has the same colour in every view.  Depth, instance and class masks come from the same hit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from gasmap.core.camera import Intrinsics
from gasmap.synth.mesh import TriMesh
from gasmap.synth.texture import TextureBank


@dataclass
class RenderOutput:
    """``color`` H×W×3 uint8 RGB; ``depth_m`` H×W float32 z-depth (0 = no hit); ``instance`` H×W uint16
    (0 = structure/none); ``coco`` H×W uint16 COCO id (0 = background); ``triangle`` H×W int64 (-1 = no hit)."""

    color: np.ndarray
    depth_m: np.ndarray
    instance: np.ndarray
    coco: np.ndarray
    triangle: np.ndarray


class Renderer:
    """Renders a :class:`TriMesh` for a fixed camera; ``render(world_from_cam)`` per frame."""

    def __init__(self, mesh: TriMesh, textures: TextureBank, lights: np.ndarray, intrinsics: Intrinsics,
                 instance_coco: dict[int, int], ambient: float = 0.32, light_power: float = 0.55,
                 nthreads: int = 0):
        self.mesh = mesh
        self.tex = textures
        self.K = intrinsics
        self.nthreads = nthreads
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self.lights = np.asarray(lights, dtype=np.float32)
        self.ambient = np.float32(ambient)
        self.light_power = np.float32(light_power)
        lut = np.zeros(int(mesh.instance.max()) + 1, np.uint16)
        for inst, coco in instance_coco.items():
            lut[inst] = coco
        self.tri_coco = lut[mesh.instance]
        self.tri_instance = mesh.instance.astype(np.uint16)
        self.tri_material = mesh.material.astype(np.int32)
        # one gather per pixel: [uv map (8) | normal (3) | tint (3)]
        self.tri_attr = np.concatenate([mesh.uv_map, mesh.normals, mesh.tint], axis=1).astype(np.float32)
        # camera-frame ray directions through pixel centres (z = 1)
        W, H = intrinsics.width, intrinsics.height
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        dirs = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                         np.ones_like(u)], axis=-1).reshape(-1, 3)
        self.dirs_cam = dirs.astype(np.float32)
        # length of each direction (the ray length per metre of z-depth) over fx: pixel footprint per metre
        self.footprint_per_m = (np.linalg.norm(dirs, axis=1) / intrinsics.fx).astype(np.float32)
        self._rays = np.empty((len(dirs), 6), np.float32)

    def cast(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(depth_m N float32 with inf for misses, triangle ids N int64 with -1 for misses, world dirs N×3).

        The directions are a view of the renderer's ray buffer: valid until the next ``cast``/``render``.
        """
        R = np.asarray(world_from_cam[:3, :3], np.float32)
        rays = self._rays
        rays[:, :3] = np.asarray(world_from_cam[:3, 3], np.float32)
        dx, dy = self.dirs_cam[:, 0], self.dirs_cam[:, 1]   # camera z of every direction is 1
        for i in range(3):   # R @ d per ray, written straight into the ray buffer (faster than a matmul)
            rays[:, 3 + i] = dx * R[i, 0] + dy * R[i, 1] + R[i, 2]
        dirs = rays[:, 3:]
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t_hit)] = -1
        return t_hit, prim, dirs

    def render(self, world_from_cam: np.ndarray) -> RenderOutput:
        H, W = self.K.height, self.K.width
        t_hit, prim, dirs = self.cast(world_from_cam)
        hit = prim >= 0
        full = bool(hit.all())          # closed rooms: the usual case, no compaction needed
        idx = None if full else np.flatnonzero(hit)
        tri = prim if full else prim[idx]
        depth = t_hit if full else t_hit[idx]
        d = dirs if full else dirs[idx]
        fp_per_m = self.footprint_per_m if full else self.footprint_per_m[idx]
        p = d * depth[:, None]
        p += np.asarray(world_from_cam[:3, 3], np.float32)
        a = np.take(self.tri_attr, tri, axis=0)
        u = np.einsum("ij,ij->i", a[:, 0:3], p) + a[:, 3]
        v = np.einsum("ij,ij->i", a[:, 4:7], p) + a[:, 7]
        n = a[:, 8:11]
        # pixel footprint on the surface: (z-depth · |ray| / fx) / |cos(incidence)|, cos = |n·d| / |ray|
        ray_len_fx = depth * fp_per_m
        cos_view = np.abs(np.einsum("ij,ij->i", n, d)) / (fp_per_m * np.float32(self.K.fx))
        footprint = ray_len_fx / np.maximum(cos_view, np.float32(0.3))
        albedo = self.tex.sample(np.take(self.tri_material, tri), u, v, footprint)
        albedo *= a[:, 11:14]
        shade = np.full(len(tri), self.ambient, np.float32)
        for L in self.lights:
            dl = L - p
            dist2 = np.einsum("ij,ij->i", dl, dl)
            ndl = np.einsum("ij,ij->i", n, dl) / np.sqrt(dist2)
            np.maximum(ndl, 0.0, out=ndl)
            shade += (self.light_power * np.float32(4.0)) * ndl / (np.float32(2.0) + dist2)
        albedo *= shade[:, None] * np.float32(255.0)
        albedo += np.float32(0.5)
        np.clip(albedo, 0, 255, out=albedo)
        rgb = albedo.astype(np.uint8)
        inst = np.take(self.tri_instance, tri)
        coco = np.take(self.tri_coco, tri)
        if not full:
            rgb_full = np.zeros((H * W, 3), np.uint8)
            rgb_full[idx] = rgb
            depth_full = np.zeros(H * W, np.float32)
            depth_full[idx] = depth
            inst_full = np.zeros(H * W, np.uint16)
            inst_full[idx] = inst
            coco_full = np.zeros(H * W, np.uint16)
            coco_full[idx] = coco
            rgb, depth, inst, coco = rgb_full, depth_full, inst_full, coco_full
        return RenderOutput(rgb.reshape(H, W, 3), depth.reshape(H, W).astype(np.float32, copy=False),
                            inst.reshape(H, W), coco.reshape(H, W), prim.reshape(H, W))
