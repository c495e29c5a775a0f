"""Procedural materials: periodic high-frequency textures sampled at the 3D hit point.

Each material is a seamless (periodic) RGB texture of ``size`` texels at ``texel_m`` metres per texel,
generated from the seed by pattern functions (fractal noise, wood grain, tiles, woven fabric, brushed
metal, leaves, posters with shapes and lettering).  A surface point maps to texture coordinates through
its triangle's affine texture frame (:mod:`gasmap.synth.mesh`), so the colour is a function of the 3D
point alone: the same point has the same albedo in every view (no view-dependent effects).  A mip
pyramid, chosen per pixel from the pixel's footprint on the surface, keeps far surfaces from aliasing.

The patterns are written here because no installed library makes periodic procedural textures; noise
is white noise shaped in the Fourier domain (periodic by construction), drawing uses OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: material names, in id order
MATERIALS = ("plaster_a", "plaster_b", "parquet", "tile", "ceiling", "wood", "fabric_a", "fabric_b",
             "metal", "ceramic", "leaves", "terracotta", "screen", "enamel",
             "poster_0", "poster_1", "poster_2", "poster_3", "poster_4", "poster_5")
MAT = {name: i for i, name in enumerate(MATERIALS)}
POSTERS = tuple(MAT[n] for n in MATERIALS if n.startswith("poster_"))


def _noise(rng: np.random.Generator, size: int, beta: float = 1.0, fmin: float = 1.0, fmax: float | None = None,
           aniso: float = 1.0) -> np.ndarray:
    """Periodic fractal noise (size×size, zero mean, unit std) with power spectrum ~ 1/f^(2·beta).

    ``fmin``/``fmax``: band in cycles per texture; ``aniso`` > 1 stretches features along x.
    """
    white = rng.standard_normal((size, size))
    F = np.fft.rfft2(white)
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size * aniso
    f = np.sqrt(fx ** 2 + fy ** 2)
    fmax = fmax if fmax is not None else size / 2
    with np.errstate(divide="ignore"):
        gain = np.where((f >= fmin) & (f <= fmax), f ** (-beta), 0.0)
    out = np.fft.irfft2(F * gain, s=(size, size))
    out -= out.mean()
    return (out / (out.std() + 1e-12)).astype(np.float32)


def _splats(rng: np.random.Generator, img: np.ndarray, count: int, rmin: int, rmax: int, strength: float) -> None:
    """Draw ``count`` random filled circles that darken/brighten ``img`` in place (wrapping at the edges)."""
    size = img.shape[0]
    layer = np.zeros((size, size), np.float32)
    for _ in range(count):
        x, y = int(rng.integers(0, size)), int(rng.integers(0, size))
        r = int(rng.integers(rmin, rmax + 1))
        val = float(rng.uniform(-1.0, 1.0))
        xs = (0, -size) if x > size - r - 1 else (0, size) if x < r + 1 else (0,)
        ys = (0, -size) if y > size - r - 1 else (0, size) if y < r + 1 else (0,)
        for dx in xs:
            for dy in ys:
                cv2.circle(layer, (x + dx, y + dy), r, val, -1, lineType=cv2.LINE_8)
    img *= (1.0 + strength * layer)[..., None]


def _text(rng: np.random.Generator, img: np.ndarray, count: int, scale=(0.6, 2.2)) -> None:
    letters = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789"
    size = img.shape[0]
    for _ in range(count):
        s = "".join(rng.choice(list(letters), size=int(rng.integers(3, 9))))
        col = tuple(float(c) for c in rng.uniform(0.0, 1.0, 3))
        org = (int(rng.integers(0, size - 60)), int(rng.integers(30, size)))
        cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(*scale)), col,
                    int(rng.integers(2, 6)), cv2.LINE_AA)


def _shapes(rng: np.random.Generator, img: np.ndarray, count: int) -> None:
    size = img.shape[0]
    for _ in range(count):
        col = tuple(float(c) for c in rng.uniform(0.0, 1.0, 3))
        kind = int(rng.integers(0, 4))
        x, y = int(rng.integers(0, size)), int(rng.integers(0, size))
        r = int(rng.integers(8, size // 6))
        if kind == 0:
            cv2.circle(img, (x, y), r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(8, size // 6))), col, -1)
        elif kind == 2:
            pts = rng.integers(0, size, (3, 2)).astype(np.int32)
            cv2.fillConvexPoly(img, pts, col, cv2.LINE_AA)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, size)), int(rng.integers(0, size))), col,
                     int(rng.integers(2, 10)), cv2.LINE_AA)


def _pattern(name: str, rng: np.random.Generator, size: int, texel_m: float) -> np.ndarray:
    """One material's texture, size×size×3 float32 albedo in [0, 1]."""
    per_m = 1.0 / (size * texel_m)          # cycles per texture for 1 cycle per metre
    cyc = lambda period_m: max(1.0, 1.0 / (period_m * per_m))  # noqa: E731
    img = np.ones((size, size, 3), np.float32)
    if name.startswith("plaster") or name == "ceiling":
        base = {"plaster_a": (0.80, 0.74, 0.62), "plaster_b": (0.62, 0.72, 0.78),
                "ceiling": (0.85, 0.85, 0.82)}[name]
        n = _noise(rng, size, 0.8, cyc(1.5), cyc(0.006))
        img = img * np.array(base, np.float32) * (1.0 + 0.16 * n)[..., None]
        _splats(rng, img, int(900 * (size * texel_m) ** 2), 1, 4, 0.35)
        fine = _noise(rng, size, 0.3, cyc(0.05), cyc(0.005))
        img *= (1.0 + 0.08 * fine)[..., None]
    elif name in ("parquet", "wood"):
        plank_w = 0.12 if name == "parquet" else 0.18
        plank_l = 0.9 if name == "parquet" else 2.56
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32) * texel_m
        row = np.floor(ys / plank_w).astype(int)
        rows = int(np.ceil(size * texel_m / plank_w)) + 1
        shift = rng.uniform(0, plank_l, rows)
        col = np.floor((xs + shift[row]) / plank_l).astype(int)
        pid = (row * 97 + col * 31) % 257
        jitter = rng.uniform(0.75, 1.2, 257).astype(np.float32)
        phase = rng.uniform(0, 40, 257).astype(np.float32)
        warp = _noise(rng, size, 1.0, cyc(2.0), cyc(0.02), aniso=6.0)
        grain = np.sin(2 * np.pi * (ys / 0.011 + phase[pid] + 1.2 * warp))
        fine = _noise(rng, size, 0.4, cyc(0.2), cyc(0.006), aniso=8.0)
        lum = jitter[pid] * (0.82 + 0.12 * grain + 0.08 * fine)
        base = np.array((0.62, 0.42, 0.24) if name == "parquet" else (0.55, 0.36, 0.20), np.float32)
        img = lum[..., None] * base
        gap = ((ys % plank_w) < 1.5 * texel_m) | (((xs + shift[row]) % plank_l) < 1.5 * texel_m)
        img[gap] *= 0.35
        _splats(rng, img, int(60 * (size * texel_m) ** 2), 1, 3, 0.5)
    elif name == "tile":
        tile = 0.30
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32) * texel_m
        tid = (np.floor(ys / tile).astype(int) * 13 + np.floor(xs / tile).astype(int)) % 101
        jitter = rng.uniform(0.8, 1.15, (101, 3)).astype(np.float32)
        n = _noise(rng, size, 1.1, cyc(0.5), cyc(0.01))
        veins = np.abs(np.sin(6.0 * n))
        base = np.array((0.78, 0.76, 0.72), np.float32)
        img = base * jitter[tid] * (0.7 + 0.3 * np.clip(veins, 0, 1))[..., None]
        grout = ((xs % tile) < 2.5 * texel_m) | ((ys % tile) < 2.5 * texel_m)
        img[grout] = (0.25, 0.24, 0.22)
        _splats(rng, img, int(200 * (size * texel_m) ** 2), 1, 3, 0.4)
    elif name.startswith("fabric"):
        base = np.array((0.55, 0.22, 0.20) if name == "fabric_a" else (0.25, 0.35, 0.55), np.float32)
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
        weave = 0.5 + 0.5 * np.sin(2 * np.pi * xs / 4) * np.sin(2 * np.pi * ys / 4)
        img = np.ones((size, size, 3), np.float32) * base
        # plaid: random-width bands (not periodic within the texture, so matches stay unique)
        for axis in (0, 1):
            pos = 0
            while pos < size:
                w = int(rng.integers(3, 25))
                if rng.random() < 0.45:
                    sl = (slice(pos, pos + w), slice(None)) if axis == 0 else (slice(None), slice(pos, pos + w))
                    img[sl] = img[sl] * 0.55 + 0.45 * rng.uniform(0.1, 0.95, 3).astype(np.float32)
                pos += w + int(rng.integers(4, 30))
        n = _noise(rng, size, 0.7, cyc(0.8), cyc(0.008))
        img *= ((0.85 + 0.15 * weave) * (1.0 + 0.12 * n))[..., None]
    elif name in ("metal", "enamel", "ceramic"):
        base = {"metal": (0.60, 0.62, 0.64), "enamel": (0.88, 0.87, 0.84), "ceramic": (0.92, 0.92, 0.90)}[name]
        aniso = 12.0 if name == "metal" else 1.0
        n = _noise(rng, size, 0.9, cyc(1.0), cyc(0.006), aniso=aniso)
        img = img * np.array(base, np.float32) * (1.0 + 0.14 * n)[..., None]
        _splats(rng, img, int(500 * (size * texel_m) ** 2), 1, 4, 0.45)
        for _ in range(int(40 * (size * texel_m) ** 2)):
            p0 = tuple(int(v) for v in rng.integers(0, size, 2))
            p1 = tuple(int(v) for v in np.array(p0) + rng.integers(-80, 80, 2))
            cv2.line(img, p0, p1, tuple(float(v) for v in np.array(base) * rng.uniform(0.5, 0.8)), 1,
                     cv2.LINE_AA)
    elif name == "leaves":
        img = img * np.array((0.10, 0.25, 0.08), np.float32)
        for _ in range(int(2500 * (size * texel_m) ** 2)):
            c = (int(rng.integers(0, size)), int(rng.integers(0, size)))
            ax = (int(rng.integers(6, 22)), int(rng.integers(3, 9)))
            g = rng.uniform(0.3, 1.0)
            col = (float(0.12 * g + 0.05), float(0.45 * g + 0.1), float(0.10 * g))
            cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
            cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, (0.05, 0.15, 0.04), 1, cv2.LINE_AA)
    elif name == "terracotta":
        ys = np.mgrid[0:size, 0:size][0].astype(np.float32) * texel_m
        n = _noise(rng, size, 0.9, cyc(1.0), cyc(0.006))
        bands = 0.9 + 0.1 * np.sign(np.sin(2 * np.pi * ys / 0.05))
        img = img * np.array((0.70, 0.38, 0.22), np.float32) * (bands * (1.0 + 0.15 * n))[..., None]
        _splats(rng, img, int(600 * (size * texel_m) ** 2), 1, 3, 0.4)
    elif name == "screen" or name.startswith("poster"):
        bg = rng.uniform(0.1, 0.35, 3) if name == "screen" else rng.uniform(0.55, 0.95, 3)
        img = img * bg.astype(np.float32)
        _shapes(rng, img, 160)
        _text(rng, img, 70)
        n = _noise(rng, size, 0.5, cyc(0.3), cyc(0.006))
        img *= (1.0 + 0.06 * n)[..., None]
    else:  # pragma: no cover - MATERIALS and this function are kept in step
        raise ValueError(f"no pattern for material {name!r}")
    return np.clip(img, 0.0, 1.0).astype(np.float32)


@dataclass
class TextureBank:
    """All materials' mip pyramids in one flat uint8 atlas (fast gathers).

    ``atlas``: (texels, 3) uint8 RGB.  ``offsets``: (materials, levels) first texel of each level.
    Level ``l`` of every material is ``size >> l`` texels square at ``texel_m · 2^l`` metres per texel.
    """

    atlas: np.ndarray
    offsets: np.ndarray
    size: int
    levels: int
    texel_m: float
    mean_rgb: np.ndarray   # (materials, 3) float32 mean albedo, for the GT mesh vertex colours

    def __post_init__(self):
        if len(self.atlas) >= 2 ** 31:
            raise ValueError("texture atlas too large for 32-bit texel indices")
        self.offsets32 = self.offsets.astype(np.int32)
        # RGB packed in one uint32 per texel: one 4-byte gather per lookup instead of three bytes
        rgba = np.zeros((len(self.atlas), 4), np.uint8)
        rgba[:, :3] = self.atlas
        self.packed = rgba.view(np.uint32).reshape(-1)   # byte order matches the .view(uint8) in sample()

    @classmethod
    def build(cls, rng: np.random.Generator, size: int = 1024, texel_m: float = 0.0025,
              levels: int = 5) -> "TextureBank":
        if size & (size - 1) or size >> (levels - 1) < 4:
            raise ValueError("texture size must be a power of two with room for every mip level")
        chunks, offsets, means = [], np.zeros((len(MATERIALS), levels), np.int64), []
        pos = 0
        streams = rng.spawn(len(MATERIALS))
        for m, name in enumerate(MATERIALS):
            img = _pattern(name, streams[m], size, texel_m)
            means.append(img.reshape(-1, 3).mean(0))
            for lev in range(levels):
                if lev > 0:
                    img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
                q = np.round(img * 255.0).astype(np.uint8).reshape(-1, 3)
                offsets[m, lev] = pos
                pos += len(q)
                chunks.append(q)
        return cls(np.concatenate(chunks), offsets, size, levels, texel_m, np.array(means, np.float32))

    def sample(self, material: np.ndarray, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Bilinear lookup at texture coordinates (metres) in the mip level matching the pixel footprint.

        Returns N×3 float32 albedo in [0, 1].
        """
        ratio = np.maximum(footprint_m * np.float32(1.0 / self.texel_m), np.float32(1.0))
        level = np.clip(np.floor(np.log2(ratio) + np.float32(0.5)), 0, self.levels - 1).astype(np.int32)
        side = np.right_shift(np.int32(self.size), level)
        scale = np.float32(1.0 / self.texel_m) / np.left_shift(np.int32(1), level).astype(np.float32)
        # float32 is enough: 20 m / 2.5 mm = 8000 texels, resolved to 1e-3 texel
        x = np.asarray(u_m, np.float32) * scale - np.float32(0.5)
        y = np.asarray(v_m, np.float32) * scale - np.float32(0.5)
        x0f, y0f = np.floor(x), np.floor(y)
        fx = (x - x0f)[:, None]
        fy = (y - y0f)[:, None]
        mask = side - 1
        x0 = x0f.astype(np.int32) & mask
        y0 = y0f.astype(np.int32) & mask
        x1 = (x0 + 1) & mask
        y1 = (y0 + 1) & mask
        base = self.offsets32[material, level]
        r0 = base + y0 * side
        r1 = base + y1 * side

        def texel(i):
            return np.take(self.packed, i).view(np.uint8).reshape(-1, 4)[:, :3].astype(np.float32)

        c00, c01, c10, c11 = texel(r0 + x0), texel(r0 + x1), texel(r1 + x0), texel(r1 + x1)
        c00 += (c01 - c00) * fx
        c10 += (c11 - c10) * fx
        c00 += (c10 - c00) * fy
        c00 *= np.float32(1.0 / 255.0)
        return c00
