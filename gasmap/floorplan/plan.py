"""The floorplan as data, and ``floorplan.json`` (writer and strict reader, a symmetric pair).

All coordinates are metres in the floor frame: z up, floor at z = 0.  ``floor_from_world`` (4×4, a
similarity when the map was scaled to metres through ``geometry/alignment.json``) takes map points
into that frame.

``floorplan.json``::

    {"version": 1, "units": "m", "frame": "...",
     "floor_from_world": 4×4, "up_world": [3], "floor_plane_world": [a, b, c, d],
     "floor_source": "ransac" | "percentile", "ceiling_height_m": float | null, "resolution_m": float,
     "rooms":   [{"id", "polygon": [[x, y], ...], "area_m2"}],
     "walls":   [{"id", "start": [x, y], "end": [x, y], "length_m", "normal", "height_m", "points"}],
     "objects": [{"id", "class", "coco_id", "score", "polygon", "area_m2", "height_range": [zmin, zmax]}],
     "camera_path": [[x, y], ...], "warnings": [...]}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapely.geometry import Polygon

from gasmap.errors import InputError
from gasmap.floorplan.footprints import ObjectFootprint
from gasmap.floorplan.rooms import polygon_coords, rounded_area
from gasmap.floorplan.walls import WallSegment
from gasmap.io import read_json, write_json

FRAME = "floor frame: metres, z up, floor at z = 0"
VERSION = 1


@dataclass
class Floorplan:
    floor_from_world: np.ndarray
    rooms: list[Polygon] = field(default_factory=list)
    walls: list[WallSegment] = field(default_factory=list)
    objects: list[ObjectFootprint] = field(default_factory=list)
    camera_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    up_world: np.ndarray | None = None
    floor_plane_world: list[float] | None = None
    floor_source: str = "ransac"
    ceiling_height_m: float | None = None
    resolution_m: float = 0.05
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "version": VERSION, "units": "m", "frame": FRAME,
            "floor_from_world": np.asarray(self.floor_from_world).tolist(),
            "up_world": None if self.up_world is None else [float(v) for v in self.up_world],
            "floor_plane_world": self.floor_plane_world,
            "floor_source": self.floor_source,
            "ceiling_height_m": self.ceiling_height_m,
            "resolution_m": self.resolution_m,
            "rooms": [{"id": i, "polygon": polygon_coords(p), "area_m2": rounded_area(p)}
                      for i, p in enumerate(self.rooms)],
            "walls": [{"id": i, **w.to_dict()} for i, w in enumerate(self.walls)],
            "objects": [o.to_dict() for o in self.objects],
            "camera_path": [[round(float(x), 4), round(float(y), 4)] for x, y in np.asarray(self.camera_path)],
            "warnings": list(self.warnings),
        }


def write_floorplan(path: str | Path, plan: Floorplan) -> Path:
    return write_json(path, plan.to_dict())


def _xy_list(value, where: str, path: Path, min_len: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a list of [x, y] pairs", path) from None
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < min_len or not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: expected at least {min_len} finite [x, y] pairs", path)
    return arr


def read_floorplan(path: str | Path) -> Floorplan:
    """Read ``floorplan.json`` written by :func:`write_floorplan`; malformed content raises InputError."""
    path = Path(path)
    data = read_json(path)
    fix = "re-run the floorplan stage"
    if not isinstance(data, dict) or data.get("version") != VERSION:
        raise InputError(f"not a version-{VERSION} floorplan.json", path, fix=fix)
    for key in ("floor_from_world", "rooms", "walls", "objects"):
        if key not in data:
            raise InputError(f"missing key {key!r}", path, fix=fix)
    T = np.asarray(data["floor_from_world"], dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError("floor_from_world is not a finite 4×4 matrix", path, fix=fix)
    rooms = [Polygon(_xy_list(r.get("polygon"), f"rooms[{i}].polygon", path, 3))
             for i, r in enumerate(data["rooms"])]
    walls = []
    for i, w in enumerate(data["walls"]):
        se = _xy_list([w.get("start"), w.get("end")], f"walls[{i}]", path, 2)
        walls.append(WallSegment(se[0], se[1], np.asarray(w.get("normal", [0.0, 0.0]), dtype=np.float64),
                                 float(w.get("height_m", 0.0)), int(w.get("points", 0))))
    objects = []
    known = {"id", "class", "coco_id", "score", "polygon", "area_m2", "height_range", "points"}
    for i, o in enumerate(data["objects"]):
        poly = Polygon(_xy_list(o.get("polygon"), f"objects[{i}].polygon", path, 3))
        hr = o.get("height_range") or [0.0, 0.0]
        objects.append(ObjectFootprint(id=o.get("id"), cls=str(o.get("class")), polygon=poly,
                                       height_range=(float(hr[0]), float(hr[1])), coco_id=o.get("coco_id"),
                                       score=o.get("score"), points=int(o.get("points", 0)),
                                       extra={k: v for k, v in o.items() if k not in known}))
    cam = data.get("camera_path") or []
    return Floorplan(floor_from_world=T, rooms=rooms, walls=walls, objects=objects,
                     camera_path=np.asarray(cam, dtype=np.float64).reshape(-1, 2),
                     up_world=None if data.get("up_world") is None else np.asarray(data["up_world"]),
                     floor_plane_world=data.get("floor_plane_world"), floor_source=data.get("floor_source", "ransac"),
                     ceiling_height_m=data.get("ceiling_height_m"), resolution_m=float(data.get("resolution_m", 0.05)),
                     warnings=list(data.get("warnings", [])))
