"""Matplotlib figures of the report, returned as PNG bytes (the HTML embeds them as base64).

Top-down views project onto the floor plane: ``up`` is the gravity direction of the GT frame and
``(e1, e2)`` the plane basis of :func:`gasmap.semantics.boxes.plane_basis` (the same floor coordinates as
the object footprints).
"""

from __future__ import annotations

import io

import numpy as np

from gasmap.semantics.boxes import plane_basis

__all__ = ["plane_basis", "top_down", "trajectory_figure", "completion_figure", "runtime_figure",
           "summary_figure"]

#: one colour per method, used in every figure
COLORS = {"gt": "#222222", "gasmap": "#1f77b4", "orb_baseline": "#ff7f0e", "colmap": "#2ca02c"}
LABELS = {"gasmap": "gasmap", "orb_baseline": "ORB baseline", "colmap": "COLMAP (pycolmap SfM)"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def top_down(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """N×3 -> N×2 floor-plane coordinates (metres)."""
    e1, e2 = plane_basis(up)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.stack([p @ e1, p @ e2], 1)


def _png(fig, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def trajectory_figure(gt_xyz: np.ndarray | None, tracks: dict[str, np.ndarray], up: np.ndarray,
                      notes: dict[str, str], dpi: int = 110) -> bytes:
    """Top-down camera paths: GT (black) and each method's path aligned to GT (``tracks[name]`` N×3)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 5.4))
    if gt_xyz is not None and len(gt_xyz):
        g = top_down(gt_xyz, up)
        ax.plot(g[:, 0], g[:, 1], "-", color=COLORS["gt"], lw=2.5, label="ground truth", zorder=1)
        ax.plot(g[0, 0], g[0, 1], "o", color=COLORS["gt"], ms=7, zorder=4)
        ax.annotate("start", g[0], textcoords="offset points", xytext=(6, 6), fontsize=8)
    for name, xyz in tracks.items():
        p = top_down(xyz, up)
        ax.plot(p[:, 0], p[:, 1], "-", marker=".", ms=4, color=COLORS.get(name, None), lw=1.4,
                label=LABELS.get(name, name) + (f" ({notes[name]})" if notes.get(name) else ""), zorder=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("floor-plane x (m)")
    ax.set_ylabel("floor-plane y (m)")
    ax.set_title("Camera path, top-down, aligned to ground truth")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _png(fig, dpi)


def coverage_grid(ref_xy: np.ndarray, covered: np.ndarray, cell_m: float,
                  lo: np.ndarray | None = None, hi: np.ndarray | None = None) -> tuple[np.ndarray, tuple]:
    """Top-down grid of the fraction of reference points covered per ``cell_m`` cell (NaN: no reference).

    Returns ``(grid rows×cols, extent (x0, x1, y0, y1))`` for ``imshow(origin="lower")``.
    """
    lo = ref_xy.min(0) if lo is None else lo
    hi = ref_xy.max(0) if hi is None else hi
    shape = np.maximum(np.ceil((hi - lo) / cell_m).astype(int), 1)
    ij = np.clip(np.floor((ref_xy - lo) / cell_m).astype(int), 0, shape - 1)
    flat = ij[:, 1] * shape[0] + ij[:, 0]
    total = np.bincount(flat, minlength=shape[0] * shape[1]).astype(float)
    hit = np.bincount(flat, weights=covered.astype(float), minlength=shape[0] * shape[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(total > 0, hit / total, np.nan)
    return frac.reshape(shape[1], shape[0]), (lo[0], lo[0] + shape[0] * cell_m, lo[1], lo[1] + shape[1] * cell_m)


def completion_figure(ratios: dict[str, float | None], reasons: dict[str, str],
                      coverage: dict[str, tuple[np.ndarray, np.ndarray]], threshold_m: float,
                      reference_label: str, dpi: int = 110) -> bytes:
    """Bar chart of the completion ratio per method, then one top-down coverage map per method.

    ``coverage[name] = (ref_xy N×2, covered N bool)`` over all reference points; each map cell
    (``threshold_m`` wide) is coloured by the share of its reference points that the method covers
    (green: all, red: none).  Methods without a map get a panel that says why.
    """
    plt = _plt()
    names = list(ratios)
    lo = hi = None
    aspect = 1.0
    if coverage:
        xy = next(iter(coverage.values()))[0]
        lo, hi = xy.min(0), xy.max(0)
        aspect = float((hi - lo)[1] / max((hi - lo)[0], 1e-6))
    wide = aspect < 0.7
    if wide:   # a wide scene: maps stacked in one column beside the bars, each as wide as possible
        map_h = max(1.3, 5.6 * aspect)
        fig = plt.figure(figsize=(11.5, max(4.6, len(names) * (map_h + 0.7))))
        outer = fig.add_gridspec(1, 3, width_ratios=[1, 2.3, 0.05], wspace=0.22)
        ax = fig.add_subplot(outer[0, 0])
        inner = outer[0, 1].subgridspec(len(names), 1, hspace=0.45)
        map_axes = [fig.add_subplot(inner[k, 0]) for k in range(len(names))]
        cax_spec = outer[0, 2]
    else:
        fig = plt.figure(figsize=(4.0 + 3.7 * len(names), 4.6))
        gs = fig.add_gridspec(1, 2 + len(names), width_ratios=[1.2] + [1] * len(names) + [0.06], wspace=0.28)
        ax = fig.add_subplot(gs[0, 0])
        map_axes = [fig.add_subplot(gs[0, 1 + k]) for k in range(len(names))]
        cax_spec = gs[0, -1]
    vals = [100 * ratios[n] if ratios[n] is not None else 0.0 for n in names]
    bars = ax.bar(range(len(names)), vals, color=[COLORS.get(n, "grey") for n in names])
    for b, n in zip(bars, names):
        text = f"{100 * ratios[n]:.1f}%" if ratios[n] is not None else "n/a"
        ax.text(b.get_x() + b.get_width() / 2, b.get_height() + 1.5, text, ha="center", va="bottom",
                fontsize=11, fontweight="bold")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels([LABELS.get(n, n).replace(" (", "\n(") for n in names], fontsize=8)
    ax.set_ylim(0, 112)
    ax.set_ylabel(f"reference points within {threshold_m * 100:.0f} cm of the map (%)")
    ax.set_title(f"Completion ratio at {threshold_m * 100:.0f} cm (higher is better)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    im = None
    for k, n in enumerate(names):
        a = map_axes[k]
        a.set_title(f"{LABELS.get(n, n)}: coverage", fontsize=10, color=COLORS.get(n, "black"))
        if n in coverage:
            xy, cov = coverage[n]
            grid, extent = coverage_grid(xy, cov, threshold_m, lo, hi)
            im = a.imshow(grid, origin="lower", extent=extent, cmap="RdYlGn", vmin=0, vmax=1,
                          interpolation="nearest")
            a.text(0.02, 0.98, f"{100 * cov.mean():.1f}% covered", transform=a.transAxes, va="top",
                   fontsize=9, bbox=dict(fc="white", alpha=0.85, lw=0))
            a.set_xlabel("floor x (m)", fontsize=8)
            a.set_ylabel("floor y (m)", fontsize=8)
            a.tick_params(labelsize=7)
        else:
            a.text(0.5, 0.5, "n/a\n" + _wrap(reasons.get(n, "not available")), ha="center", va="center",
                   fontsize=8, transform=a.transAxes)
            a.set_xticks([])
            a.set_yticks([])
    if im is not None:
        cax = fig.add_subplot(cax_spec)
        cb = fig.colorbar(im, cax=cax)
        cb.set_label(f"share of reference points covered (≤ {threshold_m * 100:.0f} cm)", fontsize=8)
        cb.ax.tick_params(labelsize=7)
    fig.suptitle(f"Reference: {reference_label}", fontsize=9, y=1.0)
    return _png(fig, dpi)


def _part_label(key: str) -> str:
    k = key[5:] if key.startswith("time_") else key
    k = k[:-2] if k.endswith("_s") else k
    return k.replace("_", " ")


def runtime_figure(times: dict[str, dict[str, float]], dpi: int = 110) -> bytes:
    """Horizontal stacked bars: seconds per stage part, one bar per stage/method.

    Parts whose name says "eval" (scoring against GT, not the method's own work) are drawn hatched grey.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.5, 1.0 + 0.6 * len(times)))
    cmap = plt.get_cmap("tab20")
    labels = sorted({_part_label(p) for t in times.values() for p in t if "eval" not in p})
    colour = {lab: cmap(j % 20) for j, lab in enumerate(labels)}
    seen: set[str] = set()
    right = 0.0
    for i, (name, t) in enumerate(times.items()):
        left = 0.0
        for p, v in sorted(t.items(), key=lambda kv: ("eval" in kv[0], kv[0])):
            if not v or v <= 0:
                continue
            is_eval = "eval" in p
            lab = "evaluation vs GT (not method time)" if is_eval else _part_label(p)
            ax.barh(i, v, left=left, color="#dddddd" if is_eval else colour[lab], hatch="//" if is_eval else None,
                    edgecolor="white" if not is_eval else "#999999", label=None if lab in seen else lab)
            seen.add(lab)
            left += v
        ax.text(left, i, f" {left:.1f} s", va="center", fontsize=8)
        right = max(right, left)
    ax.set_xlim(0, right * 1.15 if right > 0 else 1)
    ax.set_yticks(range(len(times)))
    ax.set_yticklabels([LABELS.get(n, n) for n in times])
    ax.set_xlabel("seconds")
    ax.set_title("Runtime per stage part (as each stage reports it)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    return _png(fig, dpi)


def summary_figure(scenes: list[str], ratios: dict[str, list[float | None]], dpi: int = 110) -> bytes:
    """Grouped bars of the completion ratio per scene and method (dataset summary)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(scenes) + 2), 3.8))
    names = list(ratios)
    w = 0.8 / max(1, len(names))
    for k, n in enumerate(names):
        xs = np.arange(len(scenes)) + (k - (len(names) - 1) / 2) * w
        vals = [100 * v if v is not None else 0.0 for v in ratios[n]]
        ax.bar(xs, vals, w, color=COLORS.get(n, "grey"), label=LABELS.get(n, n))
        for x, v in zip(xs, ratios[n]):
            ax.text(x, (100 * v if v is not None else 0) + 1, f"{100 * v:.0f}" if v is not None else "n/a",
                    ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(scenes)))
    ax.set_xticklabels(scenes, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("completion ratio at 5 cm (%)")
    ax.set_title("Completion ratio per scene")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig, dpi)


def _wrap(text: str, width: int = 34) -> str:
    import textwrap
    return "\n".join(textwrap.wrap(text, width)[:6])
