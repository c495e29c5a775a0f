"""Config of the floorplan stage."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class FloorplanConfig:
    """Gravity-aligned top-down semantic floorplan."""

    resolution_m: float = field(default=0.05, metadata={"help": "occupancy grid cell size"})
    smooth_sigma_m: float = field(default=0.05, metadata={"help": "Gaussian smoothing of object densities"})
