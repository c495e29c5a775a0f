"""``gasmap synth OUT --seed N``: write a synthetic indoor sequence with full ground truth.

Layout (Replica as NICE-SLAM ships it, plus ``gt/``; see docs/DEVELOPING.md)::

    OUT/results/frameNNNNNN.jpg   colour, JPEG quality ``jpeg_quality`` (>= 95)
    OUT/results/depthNNNNNN.png   uint16 z-depth, 6553.5 per metre, 0 = no hit
    OUT/traj.txt                  per frame the 16 numbers of world_from_cam (row-major, OpenCV camera)
    OUT/cam_params.json           {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale": 6553.5}}
    OUT/gt/mesh.ply               whole scene, per-vertex colours (material mean albedo × tint)
    OUT/gt/objects.json           per object id/class/coco_id/center/extent/R/footprint/height_range; rooms
    OUT/gt/floorplan.json         rooms (polygons), walls (interior faces as 2D segments, door gaps open),
                                  doors, up axis, floor height
    OUT/gt/masks/instanceNNNNNN.png  uint16 instance id (0 = none)
    OUT/gt/masks/classNNNNNN.png     uint16 COCO id of the 90-id label map (0 = background)
    OUT/gt/scene.json             generator config, path length, per-frame motion, object visibility

Everything is a function of the config (seed included): the same config writes the same bytes.

Camera effects (``exposure``, ``noise_std``, ``gain_jitter``; off by default) make the colour frames
look like a handheld camera's: motion blur averaged over the poses the camera passes through while
the shutter is open, a smooth auto-exposure gain and sensor noise.  Depth, masks and ``traj.txt``
stay those of the frame's own (mid-exposure) pose.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from gasmap.cli import add_conf_argument, conf_from_args
from gasmap.config import to_dict
from gasmap.core.camera import Intrinsics
from gasmap.core.transforms import relative_motion
from gasmap.datasets.replica import write_traj
from gasmap.errors import ConfigError
from gasmap.io import staged_dir, write_json
from gasmap.progress import progress
from gasmap.synth.camera_path import CameraPath, sample_path
from gasmap.synth.config import SynthConfig
from gasmap.synth.render import Renderer
from gasmap.synth.scene import Scene, build_scene
from gasmap.synth.texture import TextureBank

log = logging.getLogger(__name__)

DEPTH_SCALE = 6553.5  # uint16 depth units per metre (Replica)
MAX_DEPTH_M = 65535 / DEPTH_SCALE


def check_config(conf: SynthConfig) -> None:
    """Reject configs the generator cannot honour, with the fix in the message."""
    if conf.rooms not in (1, 2):
        raise ConfigError(f"synth.rooms: {conf.rooms} is not supported (use 1 or 2)")
    if not 6 <= conf.num_objects <= 15:
        raise ConfigError(f"synth.num_objects: {conf.num_objects} is outside 6..15 (use --objects 6..15)")
    if conf.frames < 2:
        raise ConfigError(f"synth.frames: {conf.frames} (need at least 2)")
    if not (16 <= conf.width <= 4096 and 16 <= conf.height <= 4096):
        raise ConfigError(f"synth.width/height: {conf.width}x{conf.height} is outside 16..4096 pixels")
    if not 20.0 <= conf.fov_deg <= 120.0:
        raise ConfigError(f"synth.fov_deg: {conf.fov_deg} is outside 20..120 degrees")
    if conf.texture_size not in (128, 256, 512, 1024, 2048):
        raise ConfigError(f"synth.texture_size: {conf.texture_size} (use a power of two, 128..2048)")
    if not 95 <= conf.jpeg_quality <= 100:
        raise ConfigError(f"synth.jpeg_quality: {conf.jpeg_quality} is outside 95..100")
    if not 0.0 <= conf.exposure <= 1.0:
        raise ConfigError(f"synth.exposure: {conf.exposure} is outside 0..1 (a fraction of the frame interval)")
    if not 1 <= conf.blur_samples <= 32:
        raise ConfigError(f"synth.blur_samples: {conf.blur_samples} is outside 1..32")
    if not 0.0 <= conf.noise_std <= 50.0:
        raise ConfigError(f"synth.noise_std: {conf.noise_std} is outside 0..50 (8-bit levels)")
    if not 0.0 <= conf.gain_jitter <= 0.5:
        raise ConfigError(f"synth.gain_jitter: {conf.gain_jitter} is outside 0..0.5")


def intrinsics_for(conf: SynthConfig) -> Intrinsics:
    """Pinhole camera of the config: square pixels, principal point at the image centre."""
    fx = conf.width / 2.0 / np.tan(np.radians(conf.fov_deg) / 2.0)
    return Intrinsics(fx, fx, (conf.width - 1) / 2.0, (conf.height - 1) / 2.0, conf.width, conf.height)


@dataclasses.dataclass
class SynthWorld:
    """Everything needed to render frames of one generated scene (tests use it without writing files)."""

    conf: SynthConfig
    scene: Scene
    textures: TextureBank
    path: CameraPath
    intrinsics: Intrinsics
    renderer: Renderer


def exposure_poses(world_from_cam: np.ndarray, i: int, exposure: float, samples: int,
                   closed: bool = False) -> np.ndarray:
    """The camera's poses while the shutter of frame ``i`` is open: ``samples`` instants spread evenly over
    ``exposure`` frame intervals centred on frame ``i``, interpolated between the neighbouring frames
    (translation linearly, rotation by slerp).  ``samples``×4×4.  ``closed``: the path is a loop whose
    frame ``n`` would be frame 0 again (the generator's, :func:`~gasmap.synth.camera_path.sample_path`),
    so times before 0 or after ``n - 1`` wrap around it; otherwise they are clamped to the path's ends,
    and the first and last frames' exposures are one-sided: their blur is then not centred on their poses."""
    from scipy.spatial.transform import Rotation, Slerp

    n = len(world_from_cam)
    t = i + exposure * ((np.arange(samples) + 0.5) / samples - 0.5)
    t = np.mod(t, n) if closed and n > 1 else np.clip(t, 0.0, n - 1.0)
    out = np.tile(np.eye(4), (samples, 1, 1))
    for k, tk in enumerate(t):
        a = min(int(np.floor(tk)), n - 1 if closed else n - 2) if n > 1 else 0
        w = tk - a
        A, B = world_from_cam[a], world_from_cam[(a + 1) % n if closed else min(a + 1, n - 1)]
        rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))([w])
        out[k, :3, :3] = rot.as_matrix()[0]
        out[k, :3, 3] = (1.0 - w) * A[:3, 3] + w * B[:3, 3]
    return out


class CameraEffects:
    """Motion blur, auto-exposure gain and sensor noise of ``conf`` (:class:`SynthConfig`), applied frame by
    frame in order (the gain is a random walk); ``rng`` makes them deterministic."""

    def __init__(self, conf: SynthConfig, rng: np.random.Generator):
        self.conf, self.rng = conf, rng
        self.log_gain = rng.normal(0.0, conf.gain_jitter) if conf.gain_jitter > 0 else 0.0
        self.gains: list[float] = []

    @property
    def active(self) -> bool:
        c = self.conf
        return c.exposure > 0 or c.noise_std > 0 or c.gain_jitter > 0

    def color(self, renderer: Renderer, world_from_cam: np.ndarray, i: int, still: np.ndarray) -> np.ndarray:
        """Frame ``i``'s colour (H×W×3 uint8) from its still render ``still`` and the path ``world_from_cam``."""
        c = self.conf
        if not self.active:
            return still
        if c.exposure > 0 and c.blur_samples > 1:
            acc = np.zeros(still.shape, np.float32)
            mid = c.blur_samples // 2 if c.blur_samples % 2 else -1     # an odd count's middle is the still
            # the generator's paths are closed loops: frame 0's exposure reaches back to the loop's end
            for k, T in enumerate(exposure_poses(world_from_cam, i, c.exposure, c.blur_samples, closed=True)):
                acc += still if k == mid else renderer.render(T).color
            img = acc / np.float32(c.blur_samples)
        else:
            img = still.astype(np.float32)
        if c.gain_jitter > 0:
            if self.gains:      # AR(1) in log gain: smooth, stationary std gain_jitter
                rho = 0.98
                self.log_gain = rho * self.log_gain + np.sqrt(1 - rho ** 2) * self.rng.normal(0.0, c.gain_jitter)
            self.gains.append(float(np.exp(self.log_gain)))
            img *= np.float32(self.gains[-1])
        if c.noise_std > 0:
            img += self.rng.normal(0.0, c.noise_std, img.shape).astype(np.float32)
        return np.clip(img + np.float32(0.5), 0, 255).astype(np.uint8)


def build_world(conf: SynthConfig) -> SynthWorld:
    """Lay out the scene, textures and camera path for ``conf`` (deterministic for ``conf.seed``)."""
    check_config(conf)
    seq = np.random.SeedSequence([conf.seed, 0x5A17])
    s_scene, s_tex, s_path = (np.random.default_rng(s) for s in seq.spawn(3))
    K = intrinsics_for(conf)
    scene = build_scene(s_scene, conf.rooms, conf.num_objects, conf.fov_deg, conf.width / conf.height)
    textures = TextureBank.build(s_tex, size=conf.texture_size)
    path = sample_path(scene.path, conf.frames, s_path)
    renderer = Renderer(scene.mesh, textures, scene.lights, K, {o.id: o.coco_id for o in scene.objects})
    return SynthWorld(conf, scene, textures, path, K, renderer)


def motion_stats(world_from_cam: np.ndarray) -> dict:
    """Per-frame translation (m) and rotation (deg) between consecutive poses, closing the loop."""
    steps = [relative_motion(world_from_cam[i], world_from_cam[(i + 1) % len(world_from_cam)])
             for i in range(len(world_from_cam))]
    t = np.array([s[0] for s in steps])
    r = np.array([s[1] for s in steps])
    return {"step_mean_m": float(t.mean()), "step_max_m": float(t.max()),
            "rot_mean_deg": float(r.mean()), "rot_max_deg": float(r.max())}


def _write_mesh(path: Path, world: SynthWorld) -> None:
    import open3d as o3d
    m = world.scene.mesh
    # per-vertex colour: each face has its own vertices, so colour the face's material mean × tint
    vcol = np.zeros((len(m.vertices), 3), np.float64)
    face_col = world.textures.mean_rgb[m.material] * m.tint
    vcol[m.triangles.reshape(-1)] = np.repeat(face_col, 3, axis=0)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices.astype(np.float64)),
                                     o3d.utility.Vector3iVector(m.triangles))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(vcol, 0, 1))
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False,
                                      write_vertex_normals=False, print_progress=False):
        raise OSError(f"could not write {path}")


def _scene_json(world: SynthWorld) -> tuple[dict, dict]:
    sc = world.scene
    rooms = [{"id": r.id, "name": r.name, "polygon": [[round(x, 6), round(y, 6)] for x, y in r.polygon],
              "floor_height": 0.0, "ceiling_height": round(sc.height, 6),
              "wall_material": r.wall_material, "floor_material": r.floor_material} for r in sc.rooms]
    doors = [{"rooms": list(d.rooms), "center": [round(float(v), 6) for v in d.center], "width": round(d.y1 - d.y0, 6),
              "height": d.height, "segment": [[round((d.x0 + d.x1) / 2, 6), round(d.y0, 6)],
                                              [round((d.x0 + d.x1) / 2, 6), round(d.y1, 6)]]} for d in sc.doors]
    objects = {"frame": "world: z up, floor at z = 0, metres; R is world_from_object (yaw about z)",
               "label_map": "coco90", "objects": [o.to_json() for o in sc.objects], "rooms": rooms}
    floorplan = {"units": "m", "up": [0.0, 0.0, 1.0], "up_axis": "z", "floor_height": 0.0,
                 "ceiling_height": round(sc.height, 6), "rooms": rooms, "walls": sc.walls, "doors": doors,
                 "note": "walls are the interior wall faces (normal points into the room; room -1 = door jamb); "
                         "door openings are left open"}
    return objects, floorplan


def generate(out: Path, conf: SynthConfig) -> Path:
    """Generate the scene of ``conf`` and write it under ``out`` (staged: a failed run leaves nothing)."""
    out = Path(out)
    t0 = time.perf_counter()
    world = build_world(conf)
    t_build = time.perf_counter() - t0
    stats = motion_stats(world.path.world_from_cam)
    if stats["step_max_m"] > 0.03 or stats["rot_max_deg"] > 1.5:
        log.warning("synth: %d frames over a %.1f m path move %.3f m / %.2f deg per frame (above 3 cm / 1.5 deg; "
                    "use more --frames for trackable motion)", conf.frames, world.path.length_m,
                    stats["step_max_m"], stats["rot_max_deg"])
    K = world.intrinsics
    jpeg = [int(cv2.IMWRITE_JPEG_QUALITY), int(conf.jpeg_quality)]
    png = [int(cv2.IMWRITE_PNG_COMPRESSION), 3]
    seen_frames = {o.id: 0 for o in world.scene.objects}
    render_s = 0.0
    # its own stream: the scene, textures and path of a seed do not depend on the effects
    effects = CameraEffects(conf, np.random.default_rng(np.random.SeedSequence([conf.seed, 0x5A17, 0xEFF])))
    with staged_dir(out) as tmp:
        (tmp / "results").mkdir()
        (tmp / "gt" / "masks").mkdir(parents=True)
        for i in progress(range(conf.frames), desc="synth: rendering", total=conf.frames):
            t1 = time.perf_counter()
            r = world.renderer.render(world.path.world_from_cam[i])
            color = effects.color(world.renderer, world.path.world_from_cam, i, r.color)
            render_s += time.perf_counter() - t1
            if np.any(r.depth_m >= MAX_DEPTH_M):  # pragma: no cover - rooms are far smaller
                raise RuntimeError("depth beyond the uint16 range")
            depth_u16 = np.round(r.depth_m.astype(np.float64) * DEPTH_SCALE).astype(np.uint16)
            if not (cv2.imwrite(str(tmp / "results" / f"frame{i:06d}.jpg"),
                                cv2.cvtColor(color, cv2.COLOR_RGB2BGR), jpeg)
                    and cv2.imwrite(str(tmp / "results" / f"depth{i:06d}.png"), depth_u16, png)
                    and cv2.imwrite(str(tmp / "gt" / "masks" / f"instance{i:06d}.png"), r.instance, png)
                    and cv2.imwrite(str(tmp / "gt" / "masks" / f"class{i:06d}.png"), r.coco, png)):
                raise OSError(f"could not write frame {i} under {tmp}")
            ids, counts = np.unique(r.instance, return_counts=True)
            for inst, cnt in zip(ids, counts):
                if inst and cnt >= 50:
                    seen_frames[int(inst)] += 1
        write_traj(tmp / "traj.txt", world.path.world_from_cam)
        write_json(tmp / "cam_params.json", {"camera": {"w": K.width, "h": K.height, "fx": K.fx, "fy": K.fy,
                                                         "cx": K.cx, "cy": K.cy, "scale": DEPTH_SCALE}})
        objects, floorplan = _scene_json(world)
        write_json(tmp / "gt" / "objects.json", objects)
        write_json(tmp / "gt" / "floorplan.json", floorplan)
        _write_mesh(tmp / "gt" / "mesh.ply", world)
        info = {"generator": "gasmap.synth", "config": to_dict(conf), "frames": conf.frames,
                "path_length_m": round(world.path.length_m, 6),
                "motion": {k: round(v, 6) for k, v in stats.items()},
                "objects_seen_frames": {str(k): v for k, v in seen_frames.items()},
                "posters": world.scene.posters, "triangles": int(len(world.scene.mesh.triangles)),
                **({"gain": {"min": round(min(effects.gains), 6), "max": round(max(effects.gains), 6)}}
                   if effects.gains else {}),
                **world.scene.stats}
        write_json(tmp / "gt" / "scene.json", info)
    log.info("synth: wrote %d frames of %dx%d to %s (%.1f s setup, %.3f s/frame rendering)", conf.frames,
             K.width, K.height, out, t_build, render_s / conf.frames)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gasmap synth", description=__doc__.split("\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, help="output folder (Replica layout plus gt/)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: synth.seed)")
    parser.add_argument("--frames", type=int, default=None, help="number of frames (default: synth.frames)")
    parser.add_argument("--rooms", type=int, choices=(1, 2), default=None, help="1 room or 2 rooms with a door")
    parser.add_argument("--objects", type=int, default=None, help="furniture objects, 6..15")
    parser.add_argument("--width", type=int, default=None, help="image width in pixels")
    parser.add_argument("--height", type=int, default=None, help="image height in pixels")
    add_conf_argument(parser, "synth")
    args = parser.parse_args(argv)
    conf = conf_from_args(args, "synth")
    overrides = {k: v for k, v in {"seed": args.seed, "frames": args.frames, "rooms": args.rooms,
                                   "num_objects": args.objects, "width": args.width,
                                   "height": args.height}.items() if v is not None}
    conf = dataclasses.replace(conf, **overrides)
    generate(args.out, conf)
    return 0
