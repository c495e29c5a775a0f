"""Render a floorplan to PNG and SVG with matplotlib (Agg backend, no display needed).

Layers, bottom to top: occupancy grid (unknown white, free light grey, occupied grey), rooms (pale
fill, name and area), walls (black), objects (one colour per class, labelled), camera path; a legend
of the classes and a 1 m-style scale bar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gasmap.floorplan.occupancy import FREE, OCCUPIED, Occupancy
from gasmap.floorplan.plan import Floorplan

ROOM_COLOURS = ["#a6cee3", "#b2df8a", "#fdbf6f", "#cab2d6", "#fb9a99", "#ffff99", "#8dd3c7", "#bebada"]


def class_colours(names) -> dict[str, tuple[float, float, float]]:
    """Distinct colours for the classes of one plan (tab10, then tab20), in sorted class order."""
    import matplotlib
    names = sorted(set(names))
    cmap = matplotlib.colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {n: tuple(cmap(i % cmap.N)[:3]) for i, n in enumerate(names)}


def _nice_length(span: float) -> float:
    target = span / 5
    for v in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50):
        if v >= target:
            return float(v)
    return 100.0


def _figsize(plan: Floorplan, occ: Occupancy | None) -> tuple[float, float]:
    """Figure size following the plan's aspect ratio (plus room for the legend on the right)."""
    if occ is not None:
        x0, x1, y0, y1 = occ.grid.extent()
        w, h = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    else:
        w = h = 1.0
    aspect = float(np.clip(h / w, 0.3, 2.0))
    return 11.0, 1.2 + 8.0 * aspect


def render(plan: Floorplan, occ: Occupancy | None, png: Path | None, svg: Path | None, title: str = "") -> None:
    """Draw ``plan`` (over ``occ`` when given) to ``png`` and/or ``svg``."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.patches import Polygon as MplPolygon
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    fig, ax = plt.subplots(figsize=_figsize(plan, occ))
    handles = []
    if occ is not None:
        rgb = np.ones(occ.state.shape + (3,))
        rgb[occ.state == FREE] = (0.91, 0.91, 0.91)
        rgb[occ.state == OCCUPIED] = (0.62, 0.62, 0.62)
        ax.imshow(rgb, origin="lower", extent=occ.grid.extent(), interpolation="nearest", zorder=0)
        handles += [Patch(facecolor=(0.91,) * 3, edgecolor="0.6", label="free (floor seen)"),
                    Patch(facecolor=(0.62,) * 3, edgecolor="0.6", label="occupied")]
    for i, room in enumerate(plan.rooms):
        colour = ROOM_COLOURS[i % len(ROOM_COLOURS)]
        ax.add_patch(MplPolygon(np.asarray(room.exterior.coords), closed=True, facecolor=colour, alpha=0.35,
                                edgecolor=colour, linewidth=1.0, zorder=1))
        p = room.representative_point()
        ax.text(p.x, p.y, f"room {i + 1}\n{room.area:.1f} m²", ha="center", va="center", fontsize=9,
                color="0.25", zorder=5)
    for w in plan.walls:
        ax.plot([w.start[0], w.end[0]], [w.start[1], w.end[1]], color="black", linewidth=2.5,
                solid_capstyle="butt", zorder=3)
    if plan.walls:
        handles.append(Line2D([], [], color="black", linewidth=2.5, label="wall"))
    seen = {}
    colours = class_colours(o.cls for o in plan.objects)
    for o in plan.objects:
        colour = colours[o.cls]
        ax.add_patch(MplPolygon(np.asarray(o.polygon.exterior.coords), closed=True, facecolor=colour, alpha=0.6,
                                edgecolor=colour, linewidth=1.5, zorder=4))
        c = o.polygon.centroid
        ax.text(c.x, c.y, f"{o.cls} {o.id}", ha="center", va="center", fontsize=7, zorder=6,
                bbox=dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.7, linewidth=0))
        seen.setdefault(o.cls, colour)
    handles += [Patch(facecolor=c, alpha=0.6, edgecolor=c, label=name) for name, c in sorted(seen.items())]
    path = np.asarray(plan.camera_path).reshape(-1, 2)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], color="#d62728", linewidth=1.2, zorder=7)
        ax.plot(path[0, 0], path[0, 1], marker="o", color="#d62728", markersize=5, zorder=7)
        handles.append(Line2D([], [], color="#d62728", linewidth=1.2, marker="o", markersize=4,
                              label="camera path (start o)"))

    # view: everything drawn, with a margin
    xs, ys = [], []
    for geom in [*plan.rooms, *(o.polygon for o in plan.objects)]:
        b = geom.bounds
        xs += [b[0], b[2]]
        ys += [b[1], b[3]]
    for w in plan.walls:
        xs += [w.start[0], w.end[0]]
        ys += [w.start[1], w.end[1]]
    if len(path):
        xs += [path[:, 0].min(), path[:, 0].max()]
        ys += [path[:, 1].min(), path[:, 1].max()]
    if not xs and occ is not None:
        e = occ.grid.extent()
        xs, ys = [e[0], e[1]], [e[2], e[3]]
    if xs:
        span = max(max(xs) - min(xs), max(ys) - min(ys), 1.0)
        m = 0.05 * span
        ax.set_xlim(min(xs) - m, max(xs) + m)
        ax.set_ylim(min(ys) - m - 0.06 * span, max(ys) + m)
    else:
        span = 1.0
        ax.text(0.5, 0.5, "empty floorplan", transform=ax.transAxes, ha="center", va="center", fontsize=14)
    ax.set_aspect("equal")
    bar = _nice_length(span)
    # in the empty strip kept below the drawing (see the y limits), so it never hides a wall or an object
    ax.add_artist(AnchoredSizeBar(ax.transData, bar, f"{bar:g} m", loc="lower left", pad=0.4, sep=3,
                                  frameon=False, size_vertical=span / 150))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "floorplan")
    ax.grid(False)
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    for msg in plan.warnings[:3]:
        ax.text(0.01, 0.99 - 0.03 * plan.warnings.index(msg), f"warning: {msg}", transform=ax.transAxes,
                fontsize=7, color="#b00", va="top")
    fig.tight_layout()
    if png is not None:
        fig.savefig(png, dpi=150)
    if svg is not None:
        fig.savefig(svg)
    plt.close(fig)
