"""Stages vtu (level_<m>.vtu, refined_level_0.vtu, levels.pvd) and hierarchy_file (the cache)."""
from __future__ import annotations

import numpy as np

from peri_cg.app.stages.base import Context, Stage


def field(model, u: np.ndarray) -> tuple[str, np.ndarray]:
    """The VTU point data of a solution: "displacement" (n, dim) for a solid, padded to 3 components
    by write_vtu; "temperature" (n,), a scalar, for a diffusion scene (app/words.py WORDS)."""
    from peri_cg.app.words import WORDS

    name = WORDS[getattr(model, "physics", "solid")]["field"]
    return name, (u if name == "displacement" else np.asarray(u).reshape(len(u), -1)[:, 0])


def run_vtu(context: Context) -> None:
    from peri_cg.files import cache as io

    body, hierarchy = context.model.body, context.hierarchy
    entries = []
    for m, s in sorted(context.solutions.items()):
        lev = hierarchy[m]
        data = dict([field(context.model, s.u)], volume=lev.volumes, material=body.material[lev.nodes],
                    node_id=lev.nodes)
        name = f"level_{m}.vtu"
        context.write(name, lambda path, data=data, lev=lev: io.write_vtu(path, body.points[lev.nodes], data))
        entries.append((m, name))
    if context.refined is not None:
        nodes = np.flatnonzero(np.isfinite(context.refined[:, 0]))
        data = dict([field(context.model, context.refined[nodes])], node_id=nodes, volume=body.volumes[nodes],
                    material=body.material[nodes])
        context.write("refined_level_0.vtu", lambda path: io.write_vtu(path, body.points[nodes], data))
    context.write("levels.pvd", lambda path: io.write_pvd(path, entries))


def run_hierarchy_file(context: Context) -> None:
    from peri_cg.files import cache as io

    from peri_cg.files.trust import model_key

    if context.model_key is None:
        context.model_key = model_key(context.model, context.K0 if context.K0 is not None
                                      else context.hierarchy.levels[0].operator.array)
    context.write(io.HIERARCHY_FILE, lambda path: io.save_hierarchy(path, context.hierarchy, context.key,
                                                                    context.model_key))


def cache_current(context: Context) -> str | None:
    """The cache's reason when the run used it and built no operator it lacked."""
    built = {lev.index for lev in context.hierarchy.levels if lev.built}
    return context.reused if context.reused and built == context.built_before else None


VTU = Stage("vtu", run_vtu, wanted=lambda plan: plan.vtu, needs=("model", "hierarchy", "solutions"),
            writes=("files",))
HIERARCHY_FILE = Stage("hierarchy_file", run_hierarchy_file, wanted=lambda plan: plan.hierarchy_file,
                       needs=("hierarchy", "key"), writes=("files",), reuse=cache_current)
