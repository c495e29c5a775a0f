"""Procedural indoor scene: rooms, walls with a door, posters, furniture of COCO classes, lights.

World frame: z up, floor at z = 0, metres.  One room ``[0, W]×[0, D]``, or two rooms side by side
(room 0 west, room 1 east) sharing a wall of thickness ``WALL_T`` with a door in it.  The camera path
(:mod:`gasmap.synth.camera_path`) is laid out first; furniture is then placed by rejection sampling
(shapely polygons) outside a corridor around the path, without overlaps, inside its room, and only
where the path sees it from several positions.  Each furniture object is built from boxes and
cylinders (a chair is a seat, four legs and a back; a table a top and legs; ...).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import LineString, Polygon, box as shp_box
from shapely.ops import unary_union
from shapely.prepared import prep

from gasmap.errors import ConfigError
from gasmap.synth.camera_path import PathSpec, dumbbell_path, ellipse_path, path_polyline, sample_path
from gasmap.synth.mesh import MeshBuilder, TriMesh
from gasmap.synth.texture import MAT, POSTERS

log = logging.getLogger(__name__)

WALL_T = 0.12          # wall thickness (m)
DOOR_W = 1.2           # door width (m)
DOOR_H = 2.1           # door height (m)
DOOR_HALF_GAP = 0.15   # the two path legs pass the door at its centre ± this
PATH_CLEARANCE = 0.5   # no furniture within this distance (floor plane) of the camera path
WALL_MARGIN = 0.04     # gap between furniture and walls
OBJECT_GAP = 0.06      # gap between furniture footprints
#: rooms -> least spread (deg) of the directions an object is seen from along the path when placing it
MIN_VIEW_SPREAD_DEG = {1: 25.0, 2: 8.0}

#: COCO category ids of the 90-id label map (the ids detectors trained on COCO return)
COCO_IDS = {"bench": 15, "chair": 62, "couch": 63, "potted plant": 64, "bed": 65, "dining table": 67,
            "toilet": 70, "tv": 72, "oven": 79, "refrigerator": 82}

#: class -> (sampling weight, max per scene, placed against a wall)
CLASS_RULES = {"chair": (4.0, 6, False), "potted plant": (2.5, 4, False), "dining table": (1.5, 2, False),
               "couch": (1.5, 2, True), "tv": (1.5, 2, True), "bed": (1.0, 1, True),
               "refrigerator": (1.0, 1, True), "toilet": (0.8, 1, True), "oven": (0.8, 1, True),
               "bench": (1.0, 2, True)}


@dataclass
class Room:
    id: int
    x0: float
    y0: float
    x1: float
    y1: float
    wall_material: int
    floor_material: int

    @property
    def name(self) -> str:
        return f"room_{self.id}"

    @property
    def polygon(self) -> list[list[float]]:
        """Interior floor polygon, counter-clockwise."""
        return [[self.x0, self.y0], [self.x1, self.y0], [self.x1, self.y1], [self.x0, self.y1]]

    @property
    def shape(self) -> Polygon:
        return shp_box(self.x0, self.y0, self.x1, self.y1)

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])


@dataclass
class Door:
    x0: float      # wall slab spans x0..x1 (the door passes through it along x)
    x1: float
    y0: float      # opening spans y0..y1
    y1: float
    height: float
    rooms: tuple[int, int]

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])


@dataclass
class SceneObject:
    """One furniture instance.  ``R`` world_from_object (yaw about z); ``extent`` full box size (m) along
    the object axes; ``center`` box centre in the world; ``footprint`` 4×2 floor polygon (CCW)."""

    id: int
    cls: str
    room: int
    center: np.ndarray
    extent: np.ndarray
    R: np.ndarray
    yaw_deg: float
    footprint: np.ndarray
    height_range: tuple[float, float]

    @property
    def coco_id(self) -> int:
        return COCO_IDS[self.cls]

    def to_json(self) -> dict:
        return {"id": self.id, "class": self.cls, "coco_id": self.coco_id, "room": self.room,
                "center": [round(float(v), 6) for v in self.center],
                "extent": [round(float(v), 6) for v in self.extent],
                "R": [[round(float(v), 9) for v in row] for row in self.R],
                "yaw_deg": round(float(self.yaw_deg), 6),
                "footprint": [[round(float(x), 6), round(float(y), 6)] for x, y in self.footprint],
                "height_range": [round(float(self.height_range[0]), 6), round(float(self.height_range[1]), 6)]}


@dataclass
class Scene:
    rooms: list[Room]
    doors: list[Door]
    height: float
    objects: list[SceneObject]
    walls: list[dict]             # interior wall faces: {"segment": [[x,y],[x,y]], "room", "normal"}
    lights: np.ndarray            # L×3 point-light positions
    mesh: TriMesh
    path: PathSpec
    posters: int = 0
    stats: dict = field(default_factory=dict)

    @property
    def free_space(self) -> Polygon:
        """Union of room interiors and door openings (floor plane)."""
        parts = [r.shape for r in self.rooms] + [shp_box(d.x0, d.y0, d.x1, d.y1) for d in self.doors]
        return unary_union(parts)


# ----------------------------------------------------------------------------------------------
# furniture part lists, in the object frame: origin at the footprint centre on the floor, +y = front

Part = tuple  # ("box", center(3), size(3), material, tint) | ("cyl", base(3), radius, height, material, tint)


def _tint(rng, base, spread=0.12):
    return tuple(float(np.clip(c * rng.uniform(1 - spread, 1 + spread), 0.05, 1.0)) for c in base)


def _legs(parts, w, d, h, s, mat, tint, inset=0.02):
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(("box", (sx * (w / 2 - s / 2 - inset), sy * (d / 2 - s / 2 - inset), h / 2), (s, s, h),
                          mat, tint))


def build_parts(cls: str, rng: np.random.Generator) -> list[Part]:
    """Parts of one object of class ``cls`` with randomised dimensions and tints."""
    p: list[Part] = []
    wood = _tint(rng, (1.0, 0.95, 0.9), 0.2)
    if cls == "chair":
        w, d, sh = rng.uniform(0.42, 0.5), rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.48)
        _legs(p, w, d, sh - 0.05, 0.035, MAT["wood"], wood)
        p.append(("box", (0, 0, sh - 0.025), (w, d, 0.05), MAT["wood"], wood))
        p.append(("box", (0, 0.01, sh + 0.03), (w - 0.04, d - 0.06, 0.06),
                  MAT["fabric_a" if rng.random() < 0.5 else "fabric_b"], _tint(rng, (1, 1, 1))))
        bh = rng.uniform(0.4, 0.5)
        p.append(("box", (0, -d / 2 + 0.025, sh + bh / 2), (w, 0.05, bh), MAT["wood"], wood))
    elif cls == "dining table":
        w, d, h = rng.uniform(1.1, 1.6), rng.uniform(0.75, 0.95), rng.uniform(0.72, 0.76)
        _legs(p, w, d, h - 0.04, 0.06, MAT["wood"], wood, inset=0.05)
        p.append(("box", (0, 0, h - 0.02), (w, d, 0.04), MAT["wood"], wood))
        p.append(("box", (0, 0, h - 0.08), (w - 0.16, d - 0.16, 0.08), MAT["wood"], _tint(rng, wood, 0.1)))
    elif cls == "couch":
        w, d = rng.uniform(1.6, 2.1), rng.uniform(0.82, 0.95)
        fab = MAT["fabric_a" if rng.random() < 0.5 else "fabric_b"]
        t = _tint(rng, (1, 1, 1))
        _legs(p, w, d, 0.08, 0.05, MAT["wood"], wood)
        p.append(("box", (0, 0, 0.23), (w, d, 0.30), fab, t))
        back_d, arm_w = 0.2, 0.16
        p.append(("box", (0, -d / 2 + back_d / 2, 0.38 + 0.23), (w, back_d, 0.46), fab, t))
        for sx in (-1, 1):
            p.append(("box", (sx * (w / 2 - arm_w / 2), back_d / 2, 0.5), (arm_w, d - back_d, 0.24), fab, t))
        n = 2 if w < 1.85 else 3
        cw = (w - 2 * arm_w) / n
        for i in range(n):
            cx = -w / 2 + arm_w + cw * (i + 0.5)
            p.append(("box", (cx, back_d / 2, 0.44), (cw - 0.02, d - back_d - 0.02, 0.12), fab,
                      _tint(rng, t, 0.08)))
    elif cls == "bed":
        w, d = rng.uniform(1.3, 1.6), rng.uniform(1.95, 2.1)
        _legs(p, w, d, 0.08, 0.06, MAT["wood"], wood)
        p.append(("box", (0, 0, 0.2), (w, d, 0.24), MAT["wood"], wood))
        p.append(("box", (0, 0.02, 0.43), (w - 0.06, d - 0.1, 0.22), MAT["fabric_b"], _tint(rng, (1, 1, 1))))
        p.append(("box", (0, -d / 2 + 0.04, 0.55), (w, 0.08, 1.1), MAT["wood"], wood))
        p.append(("box", (0, d * 0.18, 0.555), (w - 0.02, d * 0.6, 0.03), MAT["fabric_a"], _tint(rng, (1, 1, 1))))
        for sx in (-1, 1):
            p.append(("box", (sx * w / 4, -d / 2 + 0.3, 0.6), (w / 2 - 0.1, 0.32, 0.12), MAT["fabric_a"],
                      _tint(rng, (1.0, 1.0, 1.0), 0.05)))
    elif cls == "tv":
        w = rng.uniform(0.9, 1.3)
        h = w * 0.58
        p.append(("box", (0, 0, 0.015), (0.45, 0.3, 0.03), MAT["metal"], (0.3, 0.3, 0.32)))
        p.append(("box", (0, 0, 0.43), (0.07, 0.05, 0.8), MAT["metal"], (0.35, 0.35, 0.37)))
        p.append(("box", (0, 0.045, 0.8 + h / 2), (w, 0.05, h), MAT["metal"], (0.25, 0.25, 0.27)))
        p.append(("box", (0, 0.075, 0.8 + h / 2), (w - 0.05, 0.012, h - 0.05), MAT["screen"], (1, 1, 1)))
    elif cls == "potted plant":
        r = rng.uniform(0.13, 0.2)
        ph = rng.uniform(0.28, 0.4)
        p.append(("cyl", (0, 0, 0), r, ph, MAT["terracotta"], _tint(rng, (1, 1, 1))))
        p.append(("cyl", (0, 0, ph), 0.025, 0.25, MAT["wood"], (0.5, 0.45, 0.3)))
        z = ph + 0.1
        for i in range(int(rng.integers(3, 6))):
            rr = rng.uniform(0.18, 0.3) * (1.0 - 0.12 * i)
            hh = rng.uniform(0.14, 0.24)
            off = rng.uniform(-0.04, 0.04, 2)
            p.append(("cyl", (off[0], off[1], z), rr, hh, MAT["leaves"], _tint(rng, (1, 1, 1), 0.15)))
            z += hh * 0.8
    elif cls == "toilet":
        p.append(("box", (0, 0.03, 0.2), (0.36, 0.44, 0.4), MAT["ceramic"], (1, 1, 1)))
        p.append(("cyl", (0, 0.06, 0.4), 0.2, 0.04, MAT["ceramic"], (0.95, 0.95, 0.97)))
        p.append(("box", (0, -0.2, 0.6), (0.44, 0.18, 0.4), MAT["ceramic"], (0.97, 0.97, 0.97)))
        p.append(("box", (0, -0.2, 0.815), (0.46, 0.2, 0.03), MAT["ceramic"], (0.9, 0.9, 0.92)))
    elif cls == "refrigerator":
        w, d, h = rng.uniform(0.6, 0.8), rng.uniform(0.65, 0.72), rng.uniform(1.7, 1.9)
        t = _tint(rng, (1, 1, 1), 0.06)
        p.append(("box", (0, -0.02, h / 2), (w, d - 0.04, h), MAT["enamel"], t))
        lo = 0.62 * h
        p.append(("box", (0, d / 2 - 0.02, lo / 2 + 0.01), (w - 0.02, 0.04, lo - 0.02), MAT["enamel"], t))
        p.append(("box", (0, d / 2 - 0.02, lo + (h - lo) / 2), (w - 0.02, 0.04, h - lo - 0.02), MAT["enamel"], t))
        for zc, hh in ((lo - 0.25, 0.3), (lo + 0.2, 0.22)):
            p.append(("box", (w / 2 - 0.08, d / 2 + 0.02, zc), (0.03, 0.04, hh), MAT["metal"], (0.6, 0.6, 0.62)))
        for _ in range(int(rng.integers(3, 7))):
            mx, mz = rng.uniform(-w / 2 + 0.08, w / 2 - 0.16), rng.uniform(0.9, h - 0.15)
            p.append(("box", (mx, d / 2 + 0.005, mz), (rng.uniform(0.06, 0.12), 0.01, rng.uniform(0.05, 0.1)),
                      int(rng.choice(POSTERS)), (1, 1, 1)))
    elif cls == "oven":
        w, d, h = 0.6, 0.6, rng.uniform(0.85, 0.9)
        p.append(("box", (0, 0, h / 2), (w, d, h), MAT["metal"], _tint(rng, (0.9, 0.9, 0.9), 0.05)))
        p.append(("box", (0, d / 2 + 0.005, h * 0.45), (w - 0.14, 0.01, h * 0.4), MAT["screen"], (0.35, 0.3, 0.3)))
        p.append(("box", (0, d / 2 + 0.03, h * 0.72), (w - 0.16, 0.03, 0.03), MAT["metal"], (0.7, 0.7, 0.7)))
        for i in range(4):
            p.append(("box", (-w / 2 + 0.1 + i * 0.13, d / 2 + 0.012, h - 0.07), (0.05, 0.025, 0.05),
                      MAT["metal"], (0.2, 0.2, 0.2)))
        for sx in (-1, 1):
            for sy in (-1, 1):
                p.append(("cyl", (sx * 0.14, sy * 0.14, h), 0.09 if sy < 0 else 0.07, 0.012, MAT["metal"],
                          (0.15, 0.15, 0.15)))
    elif cls == "bench":
        w, d, h = rng.uniform(1.1, 1.6), rng.uniform(0.35, 0.45), rng.uniform(0.43, 0.47)
        p.append(("box", (0, 0, h - 0.03), (w, d, 0.06), MAT["wood"], wood))
        for sx in (-1, 1):
            p.append(("box", (sx * (w / 2 - 0.08), 0, (h - 0.06) / 2), (0.06, d - 0.04, h - 0.06), MAT["wood"],
                      _tint(rng, wood, 0.1)))
        p.append(("box", (0, 0, 0.12), (w - 0.22, 0.04, 0.06), MAT["wood"], wood))
    else:
        raise ConfigError(f"synth: no builder for class {cls!r} (known: {', '.join(COCO_IDS)})")
    return p


def parts_bounds(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) corners of the parts' axis-aligned bounds in the object frame."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for part in parts:
        if part[0] == "box":
            c, s = np.asarray(part[1], float), np.asarray(part[2], float)
            lo, hi = np.minimum(lo, c - s / 2), np.maximum(hi, c + s / 2)
        else:
            b, r, h = np.asarray(part[1], float), part[2], part[3]
            lo = np.minimum(lo, b - [r, r, 0])
            hi = np.maximum(hi, b + [r, r, h])
    return lo, hi


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# layout


def _rooms(rng: np.random.Generator, n_rooms: int, n_objects: int) -> tuple[list[Room], list[Door]]:
    grow = 0.04 * max(0, n_objects - 8)      # more furniture -> slightly larger rooms
    floors = [MAT["parquet"], MAT["tile"]]
    rng.shuffle(floors)
    if n_rooms == 1:
        W, D = rng.uniform(4.8, 5.8) + grow * 4, rng.uniform(4.2, 5.0) + grow * 3
        return [Room(0, 0.0, 0.0, W, D, MAT["plaster_a"], int(floors[0]))], []
    WA, WB = rng.uniform(3.8, 4.4) + grow * 2, rng.uniform(3.8, 4.4) + grow * 2
    DA, DB = rng.uniform(3.8, 4.4) + grow * 2, rng.uniform(3.8, 4.4) + grow * 2
    a = Room(0, 0.0, 0.0, WA, DA, MAT["plaster_a"], int(floors[0]))
    b = Room(1, WA + WALL_T, 0.0, WA + WALL_T + WB, DB, MAT["plaster_b"], int(floors[1]))
    lo, hi = 1.45, min(DA, DB) - 1.45
    yd = rng.uniform(lo, hi)
    door = Door(WA, WA + WALL_T, yd - DOOR_W / 2, yd + DOOR_W / 2, DOOR_H, (0, 1))
    return [a, b], [door]


def _path_spec(rooms: list[Room], doors: list[Door], rng: np.random.Generator) -> PathSpec:
    if len(rooms) == 1:
        r = rooms[0]
        W, D = r.x1 - r.x0, r.y1 - r.y0
        # capped so the loop stays about 8 m long: ~2.7 cm per frame at the default 300 frames
        return ellipse_path(r.center, (min(0.26 * W, 1.4), min(0.26 * D, 1.15)), rng, yaw_offset_deg=60.0)
    door = doors[0]
    width = min(rooms[0].x1 - rooms[0].x0, rooms[1].x1 - rooms[1].x0)
    offset = min(1.15, width / 2 - 0.6)
    # looking 45 deg to the right of travel: outwards in the lobes, still through the door when passing it
    return dumbbell_path(door.center, DOOR_HALF_GAP, offset, 0.55, yaw_offset_deg=-45.0)


def _walls(rooms: list[Room], doors: list[Door]) -> list[dict]:
    """Interior wall faces as 2D segments; door openings are left out; jambs are included."""
    walls = []

    def add(p0, p1, room, normal):
        walls.append({"segment": [[round(p0[0], 6), round(p0[1], 6)], [round(p1[0], 6), round(p1[1], 6)]],
                      "room": room, "normal": [float(normal[0]), float(normal[1])]})

    for r in rooms:
        add((r.x0, r.y0), (r.x1, r.y0), r.id, (0, 1))
        add((r.x1, r.y1), (r.x0, r.y1), r.id, (0, -1))
        for x, normal in ((r.x1, (-1, 0)), (r.x0, (1, 0))):
            cuts = [d for d in doors if abs(d.x0 - x) < 1e-9 or abs(d.x1 - x) < 1e-9]
            ys = [r.y0] + [v for d in sorted(cuts, key=lambda d: d.y0) for v in (d.y0, d.y1)] + [r.y1]
            for k in range(0, len(ys), 2):
                if ys[k + 1] - ys[k] > 1e-9:
                    a, b = ((x, ys[k]), (x, ys[k + 1])) if normal[0] < 0 else ((x, ys[k + 1]), (x, ys[k]))
                    add(a, b, r.id, normal)
    for d in doors:
        add((d.x0, d.y0), (d.x1, d.y0), -1, (0, 1))
        add((d.x1, d.y1), (d.x0, d.y1), -1, (0, -1))
    return walls


def _visible_from_path(center_xyz: np.ndarray, poses: np.ndarray, free, K_half_tan: tuple[float, float],
                       margin: float = 0.85) -> tuple[int, float]:
    """(number of path poses that see ``center_xyz`` in their frustum with an unblocked line of sight,
    spread of the viewing directions in degrees).  A cheap test used while placing furniture.

    ``free``: the free floor space (a shapely geometry, ideally prepared), lines of sight must stay in it.
    """
    hx, hy = K_half_tan[0] * margin, K_half_tan[1] * margin
    seen, dirs = 0, []
    for T in poses:
        pc = T[:3, :3].T @ (center_xyz - T[:3, 3])
        if pc[2] < 0.6 or pc[2] > 7.0 or abs(pc[0] / pc[2]) > hx or abs(pc[1] / pc[2]) > hy:
            continue
        seg = LineString([tuple(T[:2, 3]), tuple(center_xyz[:2])])
        if not free.contains(seg):
            continue
        seen += 1
        v = center_xyz[:2] - T[:2, 3]
        dirs.append(np.arctan2(v[1], v[0]))
    if len(dirs) < 2:
        return seen, 0.0
    d = np.unwrap(np.sort(np.array(dirs)))
    return seen, float(np.degrees(d.max() - d.min()))


def build_scene(rng: np.random.Generator, n_rooms: int, n_objects: int, fov_x_deg: float, aspect: float) -> Scene:
    """Lay out rooms, the camera path and furniture; build the triangle mesh."""
    rooms, doors = _rooms(rng, n_rooms, n_objects)
    height = float(rng.uniform(2.5, 2.8))
    spec = _path_spec(rooms, doors, rng)
    poly = path_polyline(spec)
    walls = _walls(rooms, doors)
    free = unary_union([r.shape for r in rooms] + [shp_box(d.x0, d.y0, d.x1, d.y1) for d in doors])
    free_prepared = prep(free.buffer(1e-6))
    wall_lines = unary_union([LineString(w["segment"]) for w in walls])
    clearance = LineString(poly).distance(wall_lines)
    if clearance < 0.4:  # pragma: no cover - the layout constants guarantee this
        raise RuntimeError(f"camera path passes {clearance:.2f} m from a wall")
    corridor = LineString(poly).buffer(PATH_CLEARANCE)
    probe = sample_path(spec, 120, np.random.default_rng(0)).world_from_cam
    tan_x = np.tan(np.radians(fov_x_deg) / 2)
    tan_xy = (tan_x, tan_x / aspect)
    # the one-room loop looks inwards and sees everything from a wide arc; the two-room dumbbell looks
    # along its lobes, so objects there are seen from narrower (but still distinct) arcs
    min_spread = MIN_VIEW_SPREAD_DEG[len(rooms)]

    # classes: weighted draw honouring the per-class caps, biggest footprints placed first
    names = list(CLASS_RULES)
    weights = np.array([CLASS_RULES[c][0] for c in names])
    counts = {c: 0 for c in names}
    wanted: list[str] = []
    while len(wanted) < n_objects:
        ok = np.array([counts[c] < CLASS_RULES[c][1] for c in names])
        c = names[int(rng.choice(len(names), p=(weights * ok) / (weights * ok).sum()))]
        counts[c] += 1
        wanted.append(c)
    built = [(c, build_parts(c, rng)) for c in wanted]
    built.sort(key=lambda cp: -float(np.prod((parts_bounds(cp[1])[1] - parts_bounds(cp[1])[0])[:2])))

    objects: list[SceneObject] = []
    placed_parts: list[list[Part]] = []
    taken = [corridor]
    # an object that finds no place is replaced by a smaller one (chair, plant, bench) while the caps allow
    smaller = ("chair", "potted plant", "bench")
    queue = list(built)
    failures = 0
    while queue:
        cls, parts = queue.pop(0)
        placed = _place(cls, parts, rooms, doors, taken, free_prepared, probe, tan_xy, rng,
                        min_spread_deg=min_spread)
        if placed is None:
            failures += 1
            in_use = [o.cls for o in objects] + [q[0] for q in queue]
            options = [c for c in smaller if in_use.count(c) < CLASS_RULES[c][1]]
            if failures > 3 * n_objects or not options:
                raise ConfigError(
                    f"synth: could only place {len(objects)} of {n_objects} objects in rooms of "
                    f"{', '.join(f'{r.x1 - r.x0:.1f}x{r.y1 - r.y0:.1f} m' for r in rooms)} "
                    f"(use fewer --objects, more --rooms or another --seed)")
            alt = options[int(rng.integers(len(options)))]
            queue.append((alt, build_parts(alt, rng)))
            continue
        room_id, xy, yaw, foot = placed
        lo, hi = parts_bounds(parts)
        R = yaw_matrix(yaw)
        local_c = (lo + hi) / 2
        center = np.array([xy[0], xy[1], 0.0]) + R @ local_c
        obj = SceneObject(id=len(objects) + 1, cls=cls, room=room_id, center=center, extent=hi - lo, R=R,
                          yaw_deg=float(np.degrees(yaw)), footprint=np.asarray(foot.exterior.coords)[:4],
                          height_range=(float(lo[2]), float(hi[2])))
        objects.append(obj)
        placed_parts.append(parts)
        taken.append(foot.buffer(OBJECT_GAP))
    objects.sort(key=lambda o: o.id)

    mb = MeshBuilder()
    _structure(mb, rooms, doors, height, rng)
    n_posters = _posters(mb, rooms, doors, height, rng)
    for obj, parts in zip(objects, placed_parts):
        # world position of the object-frame origin (footprint centre of the parts' frame, on the floor)
        lo, hi = parts_bounds(parts)
        local_c = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        t = np.array([obj.center[0], obj.center[1], 0.0]) - obj.R @ local_c
        for part in parts:
            uvo = tuple(rng.uniform(0, 2.0, 2))
            if part[0] == "box":
                mb.add_box(obj.R @ np.asarray(part[1], float) + t, part[2], obj.R, material=part[3],
                           instance=obj.id, tint=part[4], uv_offset=uvo)
            else:
                mb.add_cylinder(obj.R @ np.asarray(part[1], float) + t, part[2], part[3], material=part[4],
                                instance=obj.id, tint=part[5], uv_offset=uvo)
    lights = []
    for r in rooms:
        W, D = r.x1 - r.x0, r.y1 - r.y0
        for fx, fy in ((0.3, 0.35), (0.7, 0.65)):
            lights.append((r.x0 + fx * W, r.y0 + fy * D, height - 0.3))
    return Scene(rooms=rooms, doors=doors, height=height, objects=objects, walls=walls,
                 lights=np.array(lights), mesh=mb.finish(), path=spec, posters=n_posters,
                 stats={"path_wall_clearance_m": round(float(clearance), 4)})


def _place(cls: str, parts: list[Part], rooms: list[Room], doors: list[Door], taken: list, free,
           probe: np.ndarray, tan_xy, rng: np.random.Generator, tries: int = 160, min_spread_deg: float = 25.0):
    """Rejection-sample a pose for one object; returns (room, xy of the object origin, yaw, footprint)."""
    lo, hi = parts_bounds(parts)
    against_wall = CLASS_RULES[cls][2]
    door_zone = unary_union([shp_box(d.x0 - 0.9, d.y0 - 0.25, d.x1 + 0.9, d.y1 + 0.25) for d in doors]) \
        if doors else None
    blocked = unary_union(taken + ([door_zone] if door_zone is not None else []))
    for _ in range(tries):
        room = rooms[int(rng.integers(len(rooms)))]
        inner = room.shape.buffer(-WALL_MARGIN, join_style=2)
        if against_wall:
            side = int(rng.integers(4))
            # yaw so that the object's +y (front) points into the room, its back against the wall
            yaw = {0: 0.0, 1: np.pi / 2, 2: np.pi, 3: -np.pi / 2}[side]
            depth_back = -lo[1] + WALL_MARGIN * 0.5   # stand a little off the wall: no touching faces
            half_w = (hi[0] - lo[0]) / 2 + WALL_MARGIN * 0.5
            if side == 0:    # south wall, facing +y
                x = rng.uniform(room.x0 + half_w + WALL_MARGIN, room.x1 - half_w - WALL_MARGIN)
                y = room.y0 + WALL_MARGIN + depth_back
            elif side == 1:  # east wall, facing -x
                x = room.x1 - WALL_MARGIN - depth_back
                y = rng.uniform(room.y0 + half_w + WALL_MARGIN, room.y1 - half_w - WALL_MARGIN)
            elif side == 2:  # north wall, facing -y
                x = rng.uniform(room.x0 + half_w + WALL_MARGIN, room.x1 - half_w - WALL_MARGIN)
                y = room.y1 - WALL_MARGIN - depth_back
            else:            # west wall, facing +x
                x = room.x0 + WALL_MARGIN + depth_back
                y = rng.uniform(room.y0 + half_w + WALL_MARGIN, room.y1 - half_w - WALL_MARGIN)
            yaw_obj = yaw + float(rng.uniform(-0.03, 0.03))
        else:
            x = rng.uniform(room.x0, room.x1)
            y = rng.uniform(room.y0, room.y1)
            yaw_obj = float(rng.uniform(-np.pi, np.pi))
        R = yaw_matrix(yaw_obj)
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        foot_xy = corners @ R[:2, :2].T + [x, y]
        foot = Polygon(foot_xy)
        if not inner.contains(foot) or foot.intersects(blocked):
            continue
        c_world = np.array([*(R[:2, :2] @ ((lo[:2] + hi[:2]) / 2) + [x, y]), (lo[2] + hi[2]) / 2])
        seen, spread = _visible_from_path(c_world, probe, free, tan_xy)
        if seen < 12 or spread < min_spread_deg:
            continue
        return room.id, (float(x), float(y)), yaw_obj, foot
    return None


def _structure(mb: MeshBuilder, rooms: list[Room], doors: list[Door], H: float, rng: np.random.Generator) -> None:
    """Walls, floors and ceilings as closed boxes; a ground slab under everything closes any crack."""
    t = WALL_T
    xs0, xs1 = min(r.x0 for r in rooms) - t, max(r.x1 for r in rooms) + t
    ys0, ys1 = min(r.y0 for r in rooms) - t, max(r.y1 for r in rooms) + t
    mb.add_box(((xs0 + xs1) / 2, (ys0 + ys1) / 2, -0.15), (xs1 - xs0, ys1 - ys0, 0.1), material=MAT["tile"])
    mb.add_box(((xs0 + xs1) / 2, (ys0 + ys1) / 2, H + 0.15), (xs1 - xs0, ys1 - ys0, 0.1), material=MAT["ceiling"])

    def slab(x0, y0, x1, y1, z0, z1, mat, tint=(1, 1, 1)):
        mb.add_box(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), (x1 - x0, y1 - y0, z1 - z0), material=mat,
                   tint=tint, uv_offset=tuple(rng.uniform(0, 2.5, 2)))

    shared_x = {round(d.x0, 9) for d in doors}
    for r in rooms:
        wall_tint = tuple(rng.uniform(0.9, 1.05, 3))
        slab(r.x0, r.y0, r.x1, r.y1, -0.05, 0.0, r.floor_material)
        slab(r.x0, r.y0, r.x1, r.y1, H, H + 0.05, MAT["ceiling"])
        slab(r.x0 - t, r.y0 - t, r.x1 + t, r.y0, 0.0, H, r.wall_material, wall_tint)      # south
        slab(r.x0 - t, r.y1, r.x1 + t, r.y1 + t, 0.0, H, r.wall_material, wall_tint)      # north
        if round(r.x0 - t, 9) not in shared_x:
            slab(r.x0 - t, r.y0, r.x0, r.y1, 0.0, H, r.wall_material, wall_tint)          # west
        if round(r.x1, 9) not in shared_x:
            slab(r.x1, r.y0, r.x1 + t, r.y1, 0.0, H, r.wall_material, wall_tint)          # east
    for d in doors:
        a, b = rooms[d.rooms[0]], rooms[d.rooms[1]]
        y_top = max(a.y1, b.y1)
        slab(d.x0, min(a.y0, b.y0), d.x1, d.y0, 0.0, H, MAT["plaster_a"])
        slab(d.x0, d.y1, d.x1, y_top, 0.0, H, MAT["plaster_a"])
        slab(d.x0, d.y0, d.x1, d.y1, d.height, H, MAT["plaster_a"])
        slab(d.x0, d.y0, d.x1, d.y1, -0.05, 0.0, MAT["wood"])


def _posters(mb: MeshBuilder, rooms: list[Room], doors: list[Door], H: float, rng: np.random.Generator) -> int:
    """Pictures on the walls (thin boxes, 1.5 cm proud of the wall), 8–12 per room, not over a door."""
    n = 0
    door_zone = [shp_box(d.x0 - 0.3, d.y0 - 0.3, d.x1 + 0.3, d.y1 + 0.3) for d in doors]
    for r in rooms:
        placed = []
        for _ in range(int(rng.integers(8, 13))):
            for _try in range(30):
                side = int(rng.integers(4))
                w, h = rng.uniform(0.25, 1.1), rng.uniform(0.2, 0.9)
                zc = rng.uniform(0.9 + h / 2, max(0.9 + h / 2, min(H - 0.2 - h / 2, 2.1)))
                if side in (0, 2):
                    x = rng.uniform(r.x0 + w / 2 + 0.15, r.x1 - w / 2 - 0.15)
                    y = r.y0 + 0.0075 if side == 0 else r.y1 - 0.0075
                    size, seg = (w, 0.015, h), shp_box(x - w / 2, y - 0.01, x + w / 2, y + 0.01)
                else:
                    y = rng.uniform(r.y0 + w / 2 + 0.15, r.y1 - w / 2 - 0.15)
                    x = r.x0 + 0.0075 if side == 3 else r.x1 - 0.0075
                    size, seg = (0.015, w, h), shp_box(x - 0.01, y - w / 2, x + 0.01, y + w / 2)
                if any(seg.intersects(z) for z in door_zone) or any(seg.buffer(0.1).intersects(p) for p in placed):
                    continue
                placed.append(seg)
                mb.add_box((x, y, zc), size, material=int(rng.choice(POSTERS)),
                           uv_offset=tuple(rng.uniform(0, 1.5, 2)))
                n += 1
                break
    return n
