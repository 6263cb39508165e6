"""Figures of a field on every level: 1D line plots, 2D panels, 3D slices (matplotlib, Agg).

`level_figure(points, values, titles, path, label, ...)` draws values[m] at points[m] (the level's
nodes) for each level m:

* 1D: one line per level along the bar (x), a dashed line at each crack point and a dotted one at
  the marked node;
* 2D: one panel per level, laid out to the body's aspect ratio (columns chosen so the figure is
  near 4:3), each node's colour filling the pixels nearest to it inside the body (a raster at half
  the level-0 spacing: no gaps around the kept boundary nodes, no interpolation across cracks), a
  colour bar per level (`shared=False`: a level's own range, so level 0 is not washed out by the
  coarse levels' wider one) or one for all, NaN values in grey with a legend entry (`zero_label`);
* 3D: the same panels on a slice (`slice_axis`, `slice_at`): the nodes within half a level spacing
  of the plane, projected onto it; the crack's trace on the plane in red.

Axes carry the coordinate names and `length_unit`. Legends sit outside the plotted area (below a
2D panel, right of the 1D plot), so they never cover the body or a curve.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from peri_cg.files.cache import atomic_write

AXES = "xyz"


def level_figure(points: Sequence[np.ndarray], values: Sequence[np.ndarray], titles: Sequence[str], path: str,
                 label: str, marker=None, crack=None, zero_label: str | None = None, spacing: float | None = None,
                 shared: bool = True, length_unit: str = "m", slice_axis: int | None = None,
                 slice_at: float | None = None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = [np.asarray(p, dtype=float).reshape(len(p), -1) for p in points]
    dim = points[0].shape[1]
    spacing = spacing or _spacing(points[0])
    if dim == 1:
        fig = _lines(plt, points, values, titles, label, marker, crack, zero_label, length_unit)
    else:
        plane, trace = (0, 1), None
        body = points[0]
        if dim == 3:
            axis = 2 if slice_axis is None else slice_axis
            at = float(np.median(body[:, axis]) if slice_at is None else slice_at)
            plane = tuple(a for a in range(3) if a != axis)
            kept = [np.abs(p[:, axis] - at) <= 0.5 * spacing * 2**m + 1e-12 * spacing for m, p in enumerate(points)]
            values = [np.asarray(v)[k] for v, k in zip(values, kept)]
            points = [p[k] for p, k in zip(points, kept)]
            body = body[np.abs(body[:, axis] - at) <= 0.5 * spacing + 1e-12 * spacing]
            trace = _polygon_trace(crack, axis, at, plane)
            titles = [f"{t} (slice {AXES[axis]} = {at:.4g})" for t in titles]
            marker = None if marker is None else np.asarray(marker)[list(plane)]
        elif crack is not None:
            trace = np.array([crack.a, crack.b], dtype=float)
        fig = _panels(plt, [p[:, list(plane)] for p in points], values, titles, label, body[:, list(plane)], spacing,
                      marker, trace, zero_label, shared, [AXES[a] for a in plane], length_unit)
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)
    return path


def _spacing(points: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 1.0
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


def _layout(n: int, aspect: float) -> tuple[int, int]:
    """(rows, columns) of n panels of height/width `aspect` whose figure is nearest 3:4."""
    best = min(range(1, n + 1), key=lambda c: abs(math.log(math.ceil(n / c) * aspect / c / 0.75)))
    return math.ceil(n / best), best


def _panels(plt, points, values, titles, label, body, spacing, marker, trace, zero_label, shared, names, unit):
    from matplotlib.patches import Patch
    from scipy.spatial import cKDTree

    lo, hi = body.min(axis=0) - 0.5 * spacing, body.max(axis=0) + 0.5 * spacing
    width, height = np.maximum(hi - lo, 1e-300)
    rows, cols = _layout(len(points), height / width)
    panel_w = min(10.0 / cols, 6.0)
    panel_h = panel_w * min(height / width, 3.0) + 1.1
    fig, axes = plt.subplots(rows, cols, figsize=(panel_w * cols + 1.0, panel_h * rows), squeeze=False,
                             constrained_layout=True)
    pixel = spacing / 2.0
    nx, ny = (int(min(1500, max(2, math.ceil(s / pixel)))) for s in (width, height))
    xs, ys = lo[0] + (np.arange(nx) + 0.5) * width / nx, lo[1] + (np.arange(ny) + 0.5) * height / ny
    centres = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).reshape(-1, 2)
    inside = cKDTree(body).query(centres)[0] <= 0.75 * spacing
    finite = [np.asarray(v)[np.isfinite(v)] for v in values]
    every = np.concatenate(finite) if any(len(f) for f in finite) else np.zeros(1)
    for k, ax in enumerate(axes.ravel()):
        if k >= len(points):
            ax.axis("off")
            continue
        p, v = points[k], np.asarray(values[k], dtype=float)
        own = finite[k] if shared is False and len(finite[k]) else every
        vmin, vmax = float(own.min()), float(own.max())
        vmax = vmax if vmax > vmin else vmin + 1.0
        image = v[cKDTree(p).query(centres)[1]] if len(p) else np.full(len(centres), np.nan)
        zero = (inside & ~np.isfinite(image)).reshape(ny, nx)
        shown = np.ma.masked_where(~(inside & np.isfinite(image)).reshape(ny, nx), image.reshape(ny, nx))
        extent = (lo[0], hi[0], lo[1], hi[1])
        if zero.any():
            ax.imshow(np.ma.masked_where(~zero, zero.astype(float)), extent=extent, origin="lower",
                      cmap="Greys", vmin=0.0, vmax=4.0, interpolation="nearest")
        im = ax.imshow(shown, extent=extent, origin="lower", cmap="viridis", vmin=vmin, vmax=vmax,
                       interpolation="nearest")
        if trace is not None:
            ax.plot(trace[:, 0], trace[:, 1], "r-", lw=1.5)
        if marker is not None:
            ax.plot([marker[0]], [marker[1]], "o", mfc="white", mec="k", ms=6)
        ax.set_title(titles[k], fontsize=9)
        ax.set_xlabel(f"{names[0]} [{unit}]", fontsize=8)
        ax.set_ylabel(f"{names[1]} [{unit}]", fontsize=8)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        if zero_label and zero.any():
            ax.legend(handles=[Patch(color="0.75", label=zero_label)], loc="upper center", fontsize=7,
                      bbox_to_anchor=(0.5, -0.12 - 0.02 * min(height / width, 3.0)), frameon=False)  # below: never over the body
        if shared is False or k == len(points) - 1:
            fig.colorbar(im, ax=ax if shared is False else axes.ravel().tolist(), label=label, shrink=0.9)
    return fig


def _lines(plt, points, values, titles, label, marker, crack, zero_label, unit):
    fig, ax = plt.subplots(figsize=(8.0, 4.5), constrained_layout=True)
    for p, v, title in zip(points, values, titles):
        order = np.argsort(p[:, 0])
        ax.plot(p[order, 0], np.asarray(v, dtype=float)[order], ".-", ms=4, lw=1, label=title)
    if crack is not None and hasattr(crack, "position"):
        ax.axvline(crack.position, color="r", ls="--", lw=1, label="crack")
    if marker is not None:
        ax.axvline(float(np.ravel(marker)[0]), color="k", ls=":", lw=1, label="node x")
    ax.set_xlabel(f"x [{unit}]")
    ax.set_ylabel(label)
    ax.grid(True, alpha=0.3)
    if zero_label:
        ax.plot([], [], " ", label=f"gaps: {zero_label}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the plot, never over a line
    return fig


def _polygon_trace(crack, axis: int, at: float, plane: tuple[int, int]) -> np.ndarray | None:
    """The segment where a polygonal crack meets the plane x_axis = at, in the plane's coordinates."""
    if crack is None or not hasattr(crack, "vertices"):
        return None
    v = np.asarray(crack.vertices, dtype=float)
    hits = []
    for j in range(len(v)):
        a, b = v[j], v[(j + 1) % len(v)]
        da, db = a[axis] - at, b[axis] - at
        if da == 0:
            hits.append(a)
        if da * db < 0:
            hits.append(a + da / (da - db) * (b - a))
    if len(hits) < 2:
        return None
    hits = np.array(hits)[:, list(plane)]
    spread = hits.max(axis=0) - hits.min(axis=0)
    order = np.argsort(hits[:, int(np.argmax(spread))])
    return hits[[order[0], order[-1]]]
