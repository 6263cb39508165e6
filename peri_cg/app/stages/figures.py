"""Stages micromodulus_figure and displacement_figure: one panel per level (2D), a line per level
(1D), panels of a slice (3D); see app/level_plots.py."""
from __future__ import annotations

import numpy as np

from peri_cg.app.stages.base import Context, Stage


def first_crack(model):
    return model.cracks[0] if model.cracks else None


def slice_of(model, through=None) -> dict:
    """For a 3D scene, the slice the figures show: perpendicular to the crack plane (so that the crack
    is a line across it) through the given point, else the crack's centre or the body's; {} otherwise."""
    if model.body.dim != 3:
        return {}
    crack = first_crack(model)
    axis = 2
    centre = np.median(model.body.points, axis=0)
    if crack is not None:
        v = np.asarray(crack.vertices, dtype=float)
        normal = np.cross(v[1] - v[0], v[2] - v[0])
        normal = np.abs(normal / np.linalg.norm(normal))
        axis = max(range(3), key=lambda a: (-round(normal[a], 6), a))  # the axis least along the normal
        centre = v.mean(axis=0)
    point = centre if through is None else np.asarray(through, dtype=float)
    return {"slice_axis": axis, "slice_at": float(point[axis])}


def component_name(model, a: int) -> tuple[str, str]:
    """(name, unit) of the solved field's component a: u_x, u_y, u_z in m (the shipped scenes' SI
    length), or the temperature (diffusion) with no unit: a scene does not say whether its
    temperatures are kelvin or degrees, so none is printed (app/words.py WORDS)."""
    from peri_cg.app.words import WORDS

    words = WORDS[getattr(model, "physics", "solid")]
    if words["field"] != "displacement":
        return words["field"], words["unit"]
    return f"u_{'xyz'[a]}", words["unit"]


def labelled(name: str, unit: str) -> str:
    """A colour bar's label: the name, then the unit in brackets where there is one."""
    return f"{name} [{unit}]" if unit else name


def run_micromodulus_figure(context: Context) -> None:
    """log10 |C^m(x, .)| for m = 0..M, for the node nearest outputs.micromodulus_figure.node; a colour
    scale per level (the coarse levels' wider range would wash out level 0)."""
    from peri_cg.app.plot import level_panels
    from peri_cg.model.body import nearest_node

    model, hierarchy = context.model, context.hierarchy
    x0 = nearest_node(model.body.points, context.plan.micromodulus_node)
    values = hierarchy.log_micromodulus(x0)
    points = [model.body.points[lev.nodes] for lev in hierarchy.levels]
    titles = [f"level {m}: {len(p)} nodes" for m, p in enumerate(points)]
    marker = model.body.points[x0]
    context.write("micromodulus.png", lambda path: level_panels(
        points, values, titles, path, "log10 |C^m(x, q)|" + (" (C in N/m^7)" if getattr(model, "physics", "solid")
                                                             == "solid" else ""), marker=marker,
        crack=first_crack(model), zero_label="C = 0 (no bond to x)", spacing=model.body.h, shared=False,
        **slice_of(model, marker)))


def run_displacement_figure(context: Context) -> None:
    """u_component^m (or the temperature) for the solved levels, one colour scale for all:
    displacement.png, or temperature.png for a diffusion scene (app/words.py WORDS)."""
    from peri_cg.app.words import WORDS
    from peri_cg.app.plot import level_panels

    model, solutions = context.model, context.solutions
    a = context.plan.displacement_component  # checked against the model by the model stage
    levels = sorted(solutions)
    points = [model.body.points[context.hierarchy[m].nodes] for m in levels]
    values = [solutions[m].u[:, a] for m in levels]
    name, unit = component_name(model, a)
    titles = [f"level {m}: {len(p)} nodes, {name}" for m, p in zip(levels, points)]
    context.write(WORDS[getattr(model, "physics", "solid")]["figure"], lambda path: level_panels(
        points, values, titles, path, labelled(name, unit), crack=first_crack(model), spacing=model.body.h,
        **slice_of(model)))


MICROMODULUS_FIGURE = Stage("micromodulus_figure", run_micromodulus_figure,
                            wanted=lambda plan: plan.micromodulus_node is not None, needs=("model", "hierarchy"),
                            writes=("files",))
DISPLACEMENT_FIGURE = Stage("displacement_figure", run_displacement_figure,
                            wanted=lambda plan: plan.displacement_component is not None,
                            needs=("model", "hierarchy", "solutions"), writes=("files",))
