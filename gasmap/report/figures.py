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


def _factor_headline(ratios: dict[str, float | None]) -> str:
    """"gasmap covers 4.0× as much of the reference as the ORB baseline" (or "" when not computable)."""
    g, o = ratios.get("gasmap"), ratios.get("orb_baseline")
    if g is None or o is None:
        return ""
    if o <= 0:
        return f"gasmap covers {100 * g:.0f}% of the reference, the ORB baseline none of it"
    return f"gasmap covers {g / o:.1f}× as much of the reference as the ORB baseline ({100 * g:.0f}% vs {100 * o:.0f}%)"


def _value_bars(ax, names, values, fmt, ylabel, title, top=None):
    vals = [v if v is not None else 0.0 for v in values]
    bars = ax.bar(range(len(names)), vals, color=[COLORS.get(n, "grey") for n in names], width=0.7)
    top = top if top is not None else max([v for v in vals if v] + [1e-9]) * 1.25
    for b, v in zip(bars, values):
        ax.text(b.get_x() + b.get_width() / 2, (v or 0) + 0.02 * top, fmt(v) if v is not None else "n/a",
                ha="center", va="bottom", fontsize=11, fontweight="bold")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels([LABELS.get(n, n).replace(" (", "\n(") for n in names], fontsize=8)
    ax.set_ylim(0, top)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)


def completion_figure(ratios: dict[str, float | None], reasons: dict[str, str],
                      coverage: dict[str, tuple[np.ndarray, np.ndarray]], threshold_m: float,
                      reference_label: str, dpi: int = 110, accuracy: dict[str, float | None] | None = None,
                      distances: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                      max_distance_m: float = 0.10) -> bytes:
    """gasmap vs the baselines at a glance: bars on top, top-down maps below, all on the same axes.

    * Top: the completion ratio at ``threshold_m`` per method (higher is better) and, when ``accuracy`` is
      given, the mean distance map → reference (lower is better); the title gives gasmap's factor over the
      ORB baseline.
    * Below, one row per method: left, the reference seen from above (``coverage[name] = (ref_xy N×2,
      covered N bool)``), each ``threshold_m`` cell coloured by the share of its points the method covers
      (green: all, red: none); right (when ``distances`` is given), the method's own map points
      (``distances[name] = (map_xy M×2, distance to the reference M)``) over the reference in light grey,
      coloured by their distance to the reference, clipped at ``max_distance_m``.  Every map panel uses
      the reference's extent, so the methods are compared on the same axes.  Methods without a map get a
      panel that says why.
    """
    plt = _plt()
    from matplotlib.colors import Normalize

    names = list(ratios)
    distances = distances or {}
    lo = hi = None
    ref_xy = None
    aspect = 1.0
    if coverage:
        ref_xy = next(iter(coverage.values()))[0]
        lo, hi = ref_xy.min(0), ref_xy.max(0)
        pad = 0.03 * (hi - lo).max()
        lo, hi = lo - pad, hi + pad
        aspect = float((hi - lo)[1] / max((hi - lo)[0], 1e-6))
    n_cols = 2 if distances else 1
    map_w = 4.6 if n_cols == 2 else 6.0
    map_h = float(np.clip(map_w * aspect, 1.6, 5.0))
    bar_h, row_h, cbar_h, title_h = 3.0, map_h + 0.45, 0.6, 0.95
    fig_h = title_h + bar_h + 0.6 + len(names) * row_h + cbar_h
    fig = plt.figure(figsize=(2 * map_w + 1.0 if n_cols == 2 else map_w + 5.0, fig_h))
    outer = fig.add_gridspec(3, 1, height_ratios=[bar_h, len(names) * row_h, cbar_h], hspace=0.6 / fig_h * 4,
                             top=1 - title_h / fig_h, bottom=0.25 / fig_h, left=0.07, right=0.98)
    top = outer[0].subgridspec(1, 2 if accuracy is not None else 1, wspace=0.3)
    ax = fig.add_subplot(top[0, 0])
    _value_bars(ax, names, [100 * ratios[n] if ratios[n] is not None else None for n in names],
                lambda v: f"{v:.1f}%", f"reference points within {threshold_m * 100:.0f} cm (%)",
                f"Completion at {threshold_m * 100:.0f} cm — higher is better", top=112)
    if accuracy is not None:
        ax2 = fig.add_subplot(top[0, 1])
        acc = [100 * accuracy[n] if accuracy.get(n) is not None else None for n in names]
        _value_bars(ax2, names, acc, lambda v: f"{v:.1f} cm", "mean distance map → reference (cm)",
                    "Accuracy — lower is better")
    grid = outer[1].subgridspec(len(names), n_cols, hspace=0.35, wspace=0.12)
    cbars = outer[2].subgridspec(2, n_cols, height_ratios=[1.2, 1], wspace=0.25)
    norm_d = Normalize(0, max_distance_m * 100)
    im_cov = im_dist = None
    for r, n in enumerate(names):
        colour = COLORS.get(n, "black")
        a = fig.add_subplot(grid[r, 0])
        a.set_title(f"{LABELS.get(n, n)}: reference covered (green) / missed (red)", fontsize=9, color=colour)
        if n in coverage:
            xy, cov = coverage[n]
            g, extent = coverage_grid(xy, cov, threshold_m, lo, hi)
            im_cov = a.imshow(g, origin="lower", extent=extent, cmap="RdYlGn", vmin=0, vmax=1,
                              interpolation="nearest")
            a.text(0.02, 0.97, f"{100 * cov.mean():.1f}% covered", transform=a.transAxes, va="top",
                   fontsize=9, fontweight="bold", bbox=dict(fc="white", alpha=0.85, lw=0))
        else:
            _na_panel(a, reasons.get(n, "not available"))
        _map_axes(a, lo, hi, r == len(names) - 1)
        if n_cols == 2:
            a = fig.add_subplot(grid[r, 1])
            a.set_title(f"{LABELS.get(n, n)}: its map points, coloured by error", fontsize=9, color=colour)
            if n in distances:
                if ref_xy is not None:
                    a.scatter(ref_xy[:, 0], ref_xy[:, 1], s=0.2, c="#d9d9d9", lw=0, rasterized=True)
                xy, d = distances[n]
                order = np.argsort(-d)              # the accurate points drawn last, on top
                size = float(np.clip(4000.0 / max(len(xy), 1), 0.5, 3.0))
                im_dist = a.scatter(xy[order, 0], xy[order, 1], s=size, c=np.minimum(d[order], max_distance_m) * 100,
                                    cmap="RdYlGn_r", norm=norm_d, lw=0, rasterized=True)
                a.text(0.02, 0.97, f"{len(xy):,} points", transform=a.transAxes, va="top", fontsize=9,
                       bbox=dict(fc="white", alpha=0.85, lw=0))
            else:
                _na_panel(a, reasons.get(n, "not available"))
            _map_axes(a, lo, hi, r == len(names) - 1, ylabel=False)
    for col, im, label, extend in ((0, im_cov, f"share of the cell's reference points covered (≤ {threshold_m * 100:.0f} cm)",
                                     "neither"),
                                    (1, im_dist, "distance of the map point to the reference (cm)", "max")):
        if im is not None and col < n_cols:
            cb = fig.colorbar(im, cax=fig.add_subplot(cbars[1, col]), orientation="horizontal", extend=extend)
            cb.set_label(label, fontsize=8)
            cb.ax.tick_params(labelsize=7)
    head = _factor_headline(ratios)
    if head:
        fig.text(0.5, 1 - 0.12 / fig_h, head, ha="center", va="top", fontsize=12, fontweight="bold")
    fig.text(0.5, 1 - 0.42 / fig_h, f"Reference: {reference_label}", ha="center", va="top", fontsize=9)
    return _png(fig, dpi)


def _na_panel(a, reason: str) -> None:
    a.text(0.5, 0.5, "n/a\n" + _wrap(reason), ha="center", va="center", fontsize=8, transform=a.transAxes)


def _map_axes(a, lo, hi, bottom: bool, ylabel: bool = True) -> None:
    if lo is not None:
        a.set_xlim(lo[0], hi[0])
        a.set_ylim(lo[1], hi[1])
        a.set_aspect("equal")
    if bottom:
        a.set_xlabel("floor x (m)", fontsize=8)
    if ylabel:
        a.set_ylabel("floor y (m)", fontsize=8)
    a.tick_params(labelsize=7)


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


def summary_figure(scenes: list[str], ratios: dict[str, list[float | None]], dpi: int = 110,
                   accuracy: dict[str, list[float | None]] | None = None) -> bytes:
    """Dataset summary: grouped bars per scene and method of the completion ratio (gasmap's factor over
    the ORB baseline written above each scene) and, when given, of the accuracy (mean map → reference)."""
    plt = _plt()
    panels = [("ratio", ratios)] + ([("accuracy", accuracy)] if accuracy is not None else [])
    width = max(5.0, 1.3 * len(scenes) + 2)
    fig, axes = plt.subplots(1, len(panels), figsize=(width * len(panels), 4.0), squeeze=False)
    for ax, (kind, data) in zip(axes[0], panels):
        names = list(data)
        w = 0.8 / max(1, len(names))
        scale = 100.0
        for k, n in enumerate(names):
            xs = np.arange(len(scenes)) + (k - (len(names) - 1) / 2) * w
            vals = [scale * v if v is not None else 0.0 for v in data[n]]
            ax.bar(xs, vals, w, color=COLORS.get(n, "grey"), label=LABELS.get(n, n))
            for x, v in zip(xs, data[n]):
                text = "n/a" if v is None else (f"{scale * v:.0f}" if kind == "ratio" else f"{scale * v:.1f}")
                ax.text(x, (scale * v if v is not None else 0) + (1 if kind == "ratio" else 0.05), text,
                        ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(scenes)))
        ax.set_xticklabels(scenes, rotation=20, ha="right", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
        if kind == "ratio":
            ax.set_ylim(0, 122)
            ax.set_ylabel("completion ratio at 5 cm (%)")
            ax.set_title("Completion per scene — higher is better")
            g, o = data.get("gasmap"), data.get("orb_baseline")
            for i in range(len(scenes)) if g is not None and o is not None else []:
                if g[i] is not None and o[i]:
                    ax.text(i, 110, f"gasmap = {g[i] / o[i]:.1f}× ORB", ha="center", va="center", fontsize=9,
                            fontweight="bold")
        else:
            top = max([scale * v for vals in data.values() for v in vals if v is not None] + [1.0])
            ax.set_ylim(0, top * 1.2)
            ax.set_ylabel("mean distance map → reference (cm)")
            ax.set_title("Accuracy per scene — lower is better")
    fig.tight_layout()
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9, bbox_to_anchor=(0.5, 1.0),
               frameon=False)
    return _png(fig, dpi)


def _wrap(text: str, width: int = 34) -> str:
    import textwrap
    return "\n".join(textwrap.wrap(text, width)[:6])
