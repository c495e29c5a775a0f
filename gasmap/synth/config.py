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
