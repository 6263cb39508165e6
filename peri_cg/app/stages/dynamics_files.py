"""The files of the dynamics stage (app/stages/dynamics.py), each written atomically by rank 0.

    dynamics/<series>_<step>.vtu   the field (displacement; temperature in a diffusion scene) of level 0 and
                                   of every coarse model on its level's nodes,
                                   every dynamics.output_every steps (at most MAX_FRAMES per series)
    dynamics_<series>.pvd          the ParaView time series of each
    dynamics_history.csv/.png      the field at the history nodes, every step, every series
    dynamics_energy.csv/.png       kinetic, strain and work of the loads (stored, dissipated, work for diffusion)
    dynamics_error_vs_runtime.json/.png   with outputs.error_vs_runtime: error against set-up + run seconds

A series is (label, level, positions of its observed coordinates among level 0's free DOFs, History).

The figures and report.md name each model as the scene writes it (`scene_names`: the row's
`approximation`, `knob` and `model`, added to report.json's rows beside the library's `method`),
with one colour per model in every figure (plot.model_colours, from the table's order), its level
by line style (or marker), units on every axis (time [s]; u_x [m] and energy [J] for a solid; a
diffusion scene's temperature and energies without a unit: app/words.py).
"""
from __future__ import annotations

import math
import re

import numpy as np

from peri_cg.app.stages.base import Context

ENERGIES = {"kinetic": "kinetic energy", "strain": "strain energy", "stored": "stored energy",
            "work": "work of the loads", "dissipated": "dissipated energy", "absorbed": "absorbed energy"}
ENERGIES_SHOWN = ("kinetic", "strain", "stored", "work", "dissipated")  # a panel each; "absorbed" where not zero
FRAMES = 20           # VTU files per series by default
MAX_FRAMES = 200      # and at most


def words(text: str) -> list[str]:
    return re.sub(r"[^a-z0-9]+", " ", str(text).lower()).split()


def knob(spec: dict) -> str:
    """The scene's knob of a [[dynamics.model]] as written: its parameter ("-" without), then its options."""
    options = ", ".join(f"{key} {value}" for key, value in sorted(spec.get("options", {}).items()))
    return ", ".join(str(v) for v in (spec.get("parameter", "-"), options) if v != "")


def scene_names(models: list, rows: list) -> list[dict]:
    """For each row of the table (level 0 first), the scene's words: `approximation` as the scene writes
    it (e.g. "damped_bath", "exact"), `knob` (`knob`), `model`, report.md's name: the approximation,
    the library's own name in brackets where it says more than a rewording of it (an 'exact' model on
    a level that is not exact: "exact [markovian on a localized level]"), and `label`, the figures':
    the model, its knob (none for "-") and level. A row is matched to an unused (model, level) of the
    scene by its level, then its words and parameter both, its parameter, its words (the library's
    "craig-bampton participation" holds craig_bampton's), the scene's order breaking ties."""
    free = [(j, m) for j, spec in enumerate(models) for m in spec["levels"]]
    out = []
    for r in rows:
        if r["level"] == 0 and r["method"] == "level 0":
            out.append({"approximation": "level 0", "knob": "-", "model": "level 0", "label": "level 0"})
            continue
        def score(pair, r=r):
            spec = models[pair[0]]
            said = set(words(spec["approximation"])) <= set(words(r["method"]))
            same = str(spec.get("parameter", "-")) == str(r["parameter"])
            return said and same, same, said
        candidates = [pair for pair in free if pair[1] == r["level"]]
        if not candidates:
            out.append(named(r["method"], "", str(r["parameter"]), r["level"]))
            continue
        pair = max(candidates, key=score)  # the first of the best: the scene's order
        free.remove(pair)
        spec = models[pair[0]]
        name, value = spec["approximation"], knob(spec)
        said = "" if set(words(name)) <= set(words(r["method"])) else f" [{r['method']}]"
        out.append(named(name, said, value, r["level"]))
    return out


def named(name: str, said: str, value: str, level: int) -> dict:
    return {"approximation": name, "knob": value, "model": name + said,
            "label": name + said + (f" ({value})" if value != "-" else "") + f" level {level}"}


def slug(label: str) -> str:
    return re.sub(r"[^a-z0-9.]+", "_", label.lower()).strip("_")


def level_field(level, free: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n_nodes, dof) field of a level from its observed free coordinates (constrained DOFs 0)."""
    dofs = level0_dofs(level)
    u = np.zeros(len(dofs))
    u[np.isin(dofs, free)] = values
    return u.reshape(-1, level.dof)


def frames(context: Context, steps: int) -> list[int]:
    every = context.plan.dynamics.get("output_every") or max(1, math.ceil(steps / FRAMES))
    out = list(range(0, steps + 1, every))
    if out[-1] != steps:
        out.append(steps)
    if len(out) > MAX_FRAMES:
        raise context.scene.error("dynamics.output_every", f"{every} writes {len(out)} VTU files per series, "
                                                           f"more than {MAX_FRAMES}; use output_every >= "
                                                           f"{math.ceil(steps / (MAX_FRAMES - 1))}")
    return out


def write_csv(context: Context, name: str, times: np.ndarray, columns: dict) -> None:
    from peri_cg.files import cache as io

    header = ",".join(["time"] + [f'"{c}"' for c in columns])
    table = np.column_stack([times] + list(columns.values()))
    text = header + "\n" + "\n".join(",".join(f"{v:.12e}" for v in row) for row in table) + "\n"
    context.write(name, lambda path: io.atomic_text(path, text))


def level0_dofs(level) -> np.ndarray:
    return (level.dof * level.nodes[:, None] + np.arange(level.dof)).ravel()


def run_seconds(row: dict, info: dict) -> float:
    """Set-up + run seconds of a row (a shared eigendecomposition, charged once, not included): its own
    `run_seconds`, else its set-up plus its own `steps` (a model at its own step) times its seconds per
    step, else its seconds per simulated time over the run, else the run's steps times its seconds per step."""
    if row.get("run_seconds") is not None:
        return float(row["run_seconds"])
    if row.get("steps") and row.get("seconds_per_step") is not None:
        return row["setup_seconds"] + row["steps"] * row["seconds_per_step"]
    if np.isfinite(row.get("seconds_per_time", float("nan"))):
        return row["setup_seconds"] + row["seconds_per_time"] * info["end_time"]
    return row["setup_seconds"] + info["steps"] * row["seconds_per_step"]


def colour_key(row: dict | None) -> str | None:
    """A model's key in plot.model_colours: its name and knob (its levels share its colour)."""
    return None if row is None else row["model"] if row["model"] == "level 0" else f"{row['model']} ({row['knob']})"


def units(model) -> tuple[str, str]:
    """(the field's name, the energies' unit): displacement and J for a solid, temperature and none
    for diffusion (a scene does not say whether its temperatures are kelvin or degrees)."""
    from peri_cg.app.words import WORDS

    field = WORDS[getattr(model, "physics", "solid")]["field"]
    return field, ("J" if field == "displacement" else "")


def write_outputs(context: Context, series: list, free: np.ndarray, watched: np.ndarray) -> None:
    """Every file of the module docstring; `watched`: the history nodes (level 0 ids, kept on every level)."""
    from peri_cg.app import plot
    from peri_cg.app.stages.figures import component_name, labelled
    from peri_cg.files import cache as io

    model, hierarchy, info = context.model, context.hierarchy, context.dynamics
    points, times = model.body.points, series[0][3].times
    field, energy_unit = units(model)
    rows = info["rows"]
    for r, names in zip(rows, scene_names(context.plan.dynamics["models"], rows)):
        r.update(names)
    colours = plot.model_colours([colour_key(r) for r in rows])  # once, from the table's order: every figure's
    by_series = {f"{r['method']} ({r['parameter']}) level {r['level']}": r for r in rows[1:]}
    by_series["level 0"] = rows[0]
    shown = {label: by_series.get(label, {}).get("label", label) for label, *_ in series}
    styles = {shown[label]: plot.level_style(colours.get(colour_key(by_series.get(label)), "#7f7f7f"), m)
              for label, m, *_ in series}
    fields = {}
    for label, m, _, history in series:
        level, name = hierarchy[m], slug(label)
        entries = []
        for n in frames(context, info["steps"]):
            u = level_field(level, free, history.observed[n])
            data = {field: u, "node_id": level.nodes}
            file = f"dynamics/{name}_{n:06d}.vtu"
            context.write(file, lambda path, data=data, level=level: io.write_vtu(path, points[level.nodes], data))
            entries.append((times[n], file))
        context.write(f"dynamics_{name}.pvd", lambda path, entries=entries: io.write_pvd(path, entries))
        local = level.local(watched)
        trajectory = np.stack([level_field(level, free, row)[local] for row in history.observed])  # (t, nodes, dof)
        for i, node in enumerate(watched):
            for a in range(model.dof):
                fields[(label, int(node), a)] = trajectory[:, i, a]
    write_csv(context, "dynamics_history.csv", times,
              {f"{label} node {node} {f'u{a}' if field == 'displacement' else field}": v
               for (label, node, a), v in fields.items()})
    panels = []
    for node in watched:
        for a in range(model.dof):
            component, unit = component_name(model, a)
            where = ", ".join(f"{x:.6g}" for x in np.atleast_1d(points[node]))
            panels.append((f"{component} at node {node}, x = ({where}) m", labelled(component, unit),
                           {shown[label]: fields[(label, node, a)] for label, *_ in series}))
    context.write("dynamics_history.png", lambda path: plot.dynamics_panels(times, panels, path, styles))
    names = list(series[0][3].energy)
    energy = {f"{label} {k}": h.energy[k] for label, _, _, h in series for k in names}
    write_csv(context, "dynamics_energy.csv", times[1:], energy)
    panels = [(title, labelled("energy", energy_unit) if energy_unit else k,
               {shown[label]: h.energy[k] for label, _, _, h in series}) for k, title in ENERGIES.items()
              if k in names and (k in ENERGIES_SHOWN or any(np.any(h.energy[k]) for *_, h in series))]
    context.write("dynamics_energy.png", lambda path: plot.dynamics_panels(times[1:], panels, path, styles))
    if context.plan.dynamics["error_vs_runtime"]:
        table = [dict(r, run_seconds=run_seconds(r, info)) for r in rows]
        info["error_vs_runtime"] = table
        context.write("dynamics_error_vs_runtime.json", lambda path: io.atomic_json(path, table))
        context.write("dynamics_error_vs_runtime.png",
                      lambda path: plot.dynamics_error_vs_runtime([dict(r, colour=colour_key(r)) for r in table], path,
                                                                  colours, title=context.scene.name))
