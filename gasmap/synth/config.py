"""Config of the synthetic scene generator."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class SynthConfig:
    """Procedural indoor scene (rendered on CPU with Open3D RaycastingScene)."""

    seed: int = field(default=0, metadata={"help": "random seed; the scene is deterministic for a seed"})
    rooms: int = field(default=2, metadata={"help": "1 room, or 2 rooms joined by a door"})
    num_objects: int = field(default=10, metadata={"help": "furniture objects (6-15)"})
    frames: int = field(default=300, metadata={"help": "rendered frames along the camera path"})
    width: int = 640
    height: int = 480
    fov_deg: float = field(default=70.0, metadata={"help": "horizontal field of view"})
    texture_size: int = field(default=1024, metadata={
        "help": "texels per side of each material texture (power of two, 2.5 mm per texel; smaller is faster "
                "to build but repeats sooner)"})
    jpeg_quality: int = field(default=95, metadata={"help": "JPEG quality of the colour frames (95-100)"})
    # camera effects (all off by default: each frame is then one still render)
    exposure: float = field(default=0.0, metadata={
        "help": "motion blur: the fraction of the frame interval the shutter is open, centred on the frame's "
                "pose (0 = a still render; 0.5 = 1/60 s at 30 fps, a handheld Kinect-style camera)"})
    blur_samples: int = field(default=5, metadata={
        "help": "renders averaged over the exposure (poses interpolated between frames: translation linear, "
                "rotation slerp); with exposure 0 one render"})
    noise_std: float = field(default=0.0, metadata={
        "help": "sensor noise: std of Gaussian noise in 8-bit levels, per pixel and channel (0 = none)"})
    gain_jitter: float = field(default=0.0, metadata={
        "help": "auto exposure: each frame's brightness times a gain whose log follows a smooth random walk "
                "(AR(1), 0.98 per frame) with this std (0.1 = about +-10 %; 0 = none)"})
