"""Figures with one panel per level (matplotlib, Agg backend), written atomically."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from peri_cg.files.cache import atomic_write


def level_panels(points: Sequence[np.ndarray], values: Sequence[np.ndarray], titles: Sequence[str],
                 path: str, label: str, marker=None, crack=None, **options) -> str:
    """values[m] at points[m], one panel (2D, a 3D slice) or line (1D) per level: see
    app/level_plots.py `level_figure` for the layout, the colour scales and the `options`."""
    from peri_cg.app.level_plots import level_figure

    return level_figure(points, values, titles, path, label, marker=marker, crack=crack, **options)


def error_vs_runtime(rows, path: str, title: str = "") -> str:
    """log10 error (end force) against seconds (build + solve), one curve per method and level;
    the level-0 solve time marked. `rows`: studies.error_runtime.SweepRow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=110)
    curves: dict = {}
    for r in rows:
        if r.skipped or r.method == "level 0":
            continue
        key = (r.method, "tolerance" if "tolerance" in r.parameter else "radius", r.level)
        curves.setdefault(key, []).append((r.build_seconds + r.solve_seconds, max(r.rel_end_force_diff, 1e-17)))
    for (method, knob, level), points in sorted(curves.items()):
        points.sort()
        seconds, errors = zip(*points)
        label = f"{method} ({knob}) level {level}" if method != "exact" else f"exact level {level}"
        ax.loglog(seconds, errors, "o-" if method != "exact" else "s", label=label, markersize=4)
    level0 = next((r.solve_seconds for r in rows if r.method == "level 0"), None)
    if level0:
        ax.axvline(level0, color="k", linestyle="--", linewidth=1, label=f"level-0 solve ({level0:.2f} s)")
    ax.set_xlabel("build + solve time of the level [s]")
    ax.set_ylabel("relative end-force error against level 0")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)
    return path


LEVEL0 = "level 0"
LEVEL_LINES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1)), (0, (3, 1, 1, 1, 1, 1)))  # by level: 0 solid, 1 dashed, ...
LEVEL_MARKERS = "osD^v<>ph"


def model_colours(models: Sequence[str]) -> dict:
    """One colour per model name, fixed once from the table's order (first appearance): level 0
    black, the others tab10's then tab20's other colours, cycled beyond. Every dynamics figure
    takes its colours from this one mapping, so a model has the same colour in each."""
    import matplotlib
    from matplotlib.colors import to_hex

    palette = [to_hex(c) for c in matplotlib.colormaps["tab10"].colors]
    palette += [c for c in (to_hex(c) for c in matplotlib.colormaps["tab20"].colors) if c not in palette]
    colours: dict = {}
    for name in models:
        if name not in colours:
            colours[name] = "#000000" if name == LEVEL0 else palette[sum(k != LEVEL0 for k in colours) % len(palette)]
    return colours


def level_style(colour: str, level: int) -> dict:
    """A curve's style: the model's colour, the level's line (level 0 solid and thicker)."""
    return {"color": colour, "linestyle": LEVEL_LINES[min(level, len(LEVEL_LINES) - 1)],
            "linewidth": 1.6 if level == 0 else 1.1}


def _figure(rows: int, height: float = 2.4, width: float = 9.8, sharex: bool = True):
    """A matplotlib (Agg) figure of `rows` stacked panels sharing x (wide: the legend goes on the right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, figsize=(width, 0.8 + height * rows), dpi=110, sharex=sharex, squeeze=False)
    return plt, fig, axes[:, 0]


def outside_legend(ax, **options):
    """The legend to the right of `ax`, outside every panel (tight_layout leaves it the room), so it
    covers no curve; None without labelled artists."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return None
    return ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                     fontsize=7, **options)


def _save(plt, fig, path: str) -> str:
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)
    return path


def dynamics_panels(times: np.ndarray, panels, path: str, styles: dict, xlabel: str = "time [s]") -> str:
    """One panel per (title, y label with its unit, {label: values over times}), a curve per label in
    `styles[label]` (model_colours, level_style); one legend, right of the top panel."""
    plt, fig, axes = _figure(len(panels))
    for ax, (title, ylabel, curves) in zip(axes, panels):
        for label, values in curves.items():
            ax.plot(times, values, label=label, **styles.get(label, {}))
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    outside_legend(axes[0])
    axes[-1].set_xlabel(xlabel)
    return _save(plt, fig, path)


def decade_ticks(ax) -> None:
    """A log x axis labelled in plain numbers (matplotlib's default labels minor ticks in scientific
    notation, which overlap): its powers of ten, and its 2s and 5s where it spans under three decades
    (every minor tick where it spans less than one)."""
    from matplotlib.ticker import FuncFormatter

    lo, hi = ax.get_xlim()
    decades = np.log10(hi / lo) if lo > 0 else 3.0
    shown = (2, 5) if decades < 3 else ()

    def minor(v, _):
        mantissa = round(v / 10 ** np.floor(np.log10(v)), 6) if v > 0 else 0
        return f"{v:g}" if decades < 1 or mantissa in shown else ""
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(FuncFormatter(minor))
    ax.tick_params(axis="x", which="minor", labelsize=7)


COSTS = (("run_seconds", "set-up + run time of the model [s]"),
         ("seconds_per_time", "run time per simulated time [s/s]"))  # the second where the table has it


def dynamics_error_vs_runtime(rows, path: str, colours: dict, title: str = "") -> str:
    """Trajectory error (long and short window) of every coarse model against its set-up + run seconds
    and, where every row has it, its seconds per simulated time (a panel each); its colour
    `colours[row["colour"]]`, its marker by level; level 0's marked. `rows`: dicts of
    peri_cg.dynamics.study.Row with run_seconds, colour (the key in `colours`) and label (the
    legend's: the model as the scene names it, app/stages/dynamics_files.py scene_names)."""
    costs = [(key, text) for key, text in COSTS if all(np.isfinite(r.get(key, np.nan)) for r in rows)]
    plt, fig, axes = _figure(len(costs), 3.8, sharex=False)
    for ax, (key, text) in zip(axes, costs):
        for r in rows:
            if r["level"] == 0:
                ax.axvline(r[key], color=colours.get(LEVEL0, "k"), linestyle="--", linewidth=1,
                           label=f"level 0 ({r[key]:.3g} {text.rsplit('[', 1)[1][:-1]})")
                continue
            errors = [e if e is not None and np.isfinite(e) else np.nan for e in (r["error_short"], r["error_long"])]
            ax.loglog([r[key]] * 2, [max(e, 1e-17) for e in errors], "-", color=colours.get(r.get("colour")),
                      marker=LEVEL_MARKERS[(r["level"] - 1) % len(LEVEL_MARKERS)], markersize=4, label=r["label"])
        decade_ticks(ax)
        ax.set_xlabel(text)
        ax.set_ylabel("relative trajectory error at the\nretained DOFs, short and long window [-]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title(title)
    outside_legend(axes[0])
    return _save(plt, fig, path)
