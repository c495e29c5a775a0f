"""Scene specifications: one row of ``config/scenes.tsv`` (or one ``gasmap run``)."""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from gasmap.core.camera import Intrinsics
from gasmap.errors import ConfigError, InputError

Modality = Literal["rgbd", "mono"]
COLUMNS = ("scene", "path", "layout", "modality", "intrinsics")
REQUIRED = ("scene", "path")


@dataclass(frozen=True)
class SceneSpec:
    """What a stage needs to know about its input sequence.

    ``intrinsics``: optional override "fx,fy,cx,cy,width,height" parsed to :class:`Intrinsics`.
    """

    scene: str
    path: str
    layout: str = "auto"
    modality: Modality = "rgbd"
    intrinsics: tuple[float, float, float, float, int, int] | None = None

    def camera(self) -> Intrinsics | None:
        if self.intrinsics is None:
            return None
        fx, fy, cx, cy, w, h = self.intrinsics
        return Intrinsics(fx, fy, cx, cy, int(w), int(h))

    def open(self, **options):
        """Open the sequence (lazy adapter)."""
        from gasmap.datasets import open_sequence
        return open_sequence(self.path, self.layout, self.camera(), **options)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        import json
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> "SceneSpec":
        """Parse the ``--scene`` argument every stage takes: JSON text, or a file holding it."""
        import json
        try:
            path = Path(text)
            if not text.lstrip().startswith("{") and path.is_file():
                text = path.read_text()
            data = json.loads(text)
            if not {"scene", "path"} <= set(data):
                raise KeyError("scene and path are required")
            if not isinstance(data, dict):
                raise TypeError("not an object")
            return cls.from_dict(data)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"--scene: expected a JSON scene spec with scene and path ({exc})") from None

    @classmethod
    def from_dict(cls, data: dict) -> "SceneSpec":
        intr = data.get("intrinsics")
        return cls(scene=str(data["scene"]), path=str(data["path"]), layout=data.get("layout") or "auto",
                   modality=data.get("modality") or "rgbd",
                   intrinsics=tuple(intr) if intr else None)


def parse_intrinsics(text: str, where: str = "intrinsics") -> tuple | None:
    text = (text or "").strip()
    if not text:
        return None
    parts = text.replace(";", ",").replace(" ", ",").split(",")
    parts = [p for p in parts if p]
    if len(parts) != 6:
        raise ConfigError(f"{where}: expected 'fx,fy,cx,cy,width,height', got {text!r}")
    try:
        fx, fy, cx, cy = (float(p) for p in parts[:4])
        w, h = int(parts[4]), int(parts[5])
    except ValueError:
        raise ConfigError(f"{where}: expected numbers 'fx,fy,cx,cy,width,height', got {text!r}") from None
    if fx <= 0 or fy <= 0 or w <= 0 or h <= 0:
        raise ConfigError(f"{where}: focal lengths and size must be positive, got {text!r}")
    return (fx, fy, cx, cy, w, h)


def read_scenes(path: str | Path, base: str | Path | None = None) -> list[SceneSpec]:
    """Read and validate a scene sheet (TSV with header ``scene path layout modality intrinsics``).

    Relative scene paths are resolved against ``base`` (default: the current directory).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: scene sheet not found")
    rows = [r for r in path.read_text().splitlines()]
    lines = [(i, r) for i, r in enumerate(rows, 1) if r.strip() and not r.lstrip().startswith("#")]
    if not lines:
        raise ConfigError(f"{path}: scene sheet is empty (needs a header: {' '.join(COLUMNS)})")
    reader = csv.reader([r for _, r in lines], delimiter="\t")
    header = [h.strip() for h in next(reader)]
    for col in REQUIRED:
        if col not in header:
            raise ConfigError(f"{path}:{lines[0][0]}: header lacks column {col!r} "
                              f"(tab-separated columns: {' '.join(COLUMNS)})")
    unknown = [h for h in header if h not in COLUMNS]
    if unknown:
        raise ConfigError(f"{path}:{lines[0][0]}: unknown column {unknown[0]!r} (known: {' '.join(COLUMNS)})")
    from gasmap.datasets import ALIASES, LAYOUTS
    layouts = {"auto"} | set(LAYOUTS) | set(ALIASES)
    scenes, seen = [], set()
    for (lineno, _), row in zip(lines[1:], reader):
        where = f"{path}:{lineno}"
        if len(row) > len(header):
            raise ConfigError(f"{where}: {len(row)} fields but the header has {len(header)} (use tabs)")
        rec = dict(zip(header, [c.strip() for c in row]))
        if not rec.get("scene") or not rec.get("path"):
            raise ConfigError(f"{where}: scene and path must not be empty")
        sid = rec["scene"]
        if not all(c.isalnum() or c in "-_." for c in sid):
            raise ConfigError(f"{where}: scene id {sid!r} may hold only letters, digits, '-', '_' and '.'")
        if sid in seen:
            raise ConfigError(f"{where}: duplicate scene id {sid!r}")
        seen.add(sid)
        layout = rec.get("layout") or "auto"
        if layout not in layouts:
            raise ConfigError(f"{where}: unknown layout {layout!r} (use one of {', '.join(sorted(layouts))})")
        modality = rec.get("modality") or "rgbd"
        if modality not in ("rgbd", "mono"):
            raise ConfigError(f"{where}: modality must be rgbd or mono, got {modality!r}")
        p = Path(rec["path"])
        if not p.is_absolute() and base is not None:
            p = Path(base) / p
        scenes.append(SceneSpec(sid, str(p), layout, modality,
                                parse_intrinsics(rec.get("intrinsics", ""), f"{where}: intrinsics")))
    if not scenes:
        raise ConfigError(f"{path}: no scenes listed under the header")
    return scenes


def check_scene_path(spec: SceneSpec) -> None:
    if not Path(spec.path).exists():
        raise InputError("scene path not found", spec.path, fix=f"fix the path of scene {spec.scene!r}")


def may_lack_intrinsics(spec: SceneSpec) -> bool:
    """Whether the scene's intrinsics may have to come from the geometry stage's estimate: none in the
    sheet, and a layout (image folder, video) that has them only where a calibration file lies beside
    the images.  Decided without opening the sequence, so the workflow can plan the jobs quickly; the
    baseline then waits for the geometry stage even where such a file turns out to exist."""
    from gasmap.datasets import ALIASES, detect_layout
    from gasmap.errors import GasmapError

    if spec.intrinsics is not None:
        return False
    layout = spec.layout
    if layout in ("", "auto"):
        try:
            layout = detect_layout(spec.path)
        except (GasmapError, OSError):
            return False     # the stage reports it
    return ALIASES.get(layout, layout) in ("images", "video")
