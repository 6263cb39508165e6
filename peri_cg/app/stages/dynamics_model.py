"""The model of a scene's [dynamics]: driven regions, history nodes, loads, and the level-0 system on
the free DOFs with its stability limit. Used by the stage (app/stages/dynamics.py) and, for the
checks that need level 0's step before anything is built, by app/stages/dynamics_checks.py.
"""
from __future__ import annotations

import types

import numpy as np

LEVEL0 = types.SimpleNamespace(local=np.asarray)   # level 0's local numbering of a node set: itself


def drivers(scene, model) -> list[tuple[str, int, dict, np.ndarray]]:
    """(kind, index, entry, level-0 nodes) of every [[dynamics.load]] and [[dynamics.prescribed]]."""
    from peri_cg.app.build import resolve_region

    table, out = scene.data["dynamics"], []
    for kind in ("load", "prescribed"):
        for j, entry in enumerate(table.get(kind, [])):
            field = f"dynamics.{kind}[{j}]"
            nodes = resolve_region(scene, f"{field}.region", entry["region"], model.body, model.regions, model.tags)
            if len(entry["direction"]) != model.dof or not all(isinstance(v, (int, float)) for v in entry["direction"]):
                raise scene.error(f"{field}.direction", f"needs {model.dof} numbers, got {entry['direction']!r}")
            out.append((kind, j, entry, nodes))
    return out


def history_nodes(scene, model) -> np.ndarray:
    """Nodes nearest dynamics.history_nodes (default: the centroid of the first driven region, the body's centre)."""
    from peri_cg.model.body import nearest_node

    points = scene.data["dynamics"].get("history_nodes")
    if points is None:
        first = drivers(scene, model)[0][3]
        points = [model.body.points[first].mean(axis=0).tolist(), model.body.points.mean(axis=0).tolist()]
    out = []
    for j, x in enumerate(points):
        x = np.asarray(x, dtype=float) if isinstance(x, list) else np.full(1, np.nan)
        if x.shape != (model.body.dim,) or not np.isfinite(x).all():
            raise scene.error(f"dynamics.history_nodes[{j}]", f"needs {model.body.dim} coordinates")
        out.append(nearest_node(model.body.points, x))
    return np.unique(out)


def kept_nodes(scene, plan, model) -> list[np.ndarray]:
    """What every level keeps for the dynamics: driven regions and history nodes (stages/model.py keep_nodes)."""
    return [nodes for *_, nodes in drivers(scene, model)] + [history_nodes(scene, model)]


def time_function(entry: dict):
    from peri_cg.dynamics import loads as ld

    a = float(entry.get("amplitude", 1.0))
    return {"pulse": lambda: ld.Pulse(a, entry["centre"], entry["width"]),
            "ramp": lambda: ld.Ramp(a, entry["duration"]),
            "harmonic": lambda: ld.Harmonic(a, entry["frequency"], entry.get("phase", 0.0)),
            "tabulated": lambda: ld.Tabulated(tuple(entry["times"]), tuple(a * np.asarray(entry["values"], float)))
            }[entry["function"]]()


def level0_system(scene, model, K0, mass0: np.ndarray):
    """(system on the free DOFs, free DOFs, load on them) of K0 and the level-0 nodal masses `mass0`:
    the [[boundary]] displacement DOFs held at zero, loads spread over their region by level-0 volume
    (amplitude = total force), prescribed displacements u = direction g(t) as the load -K_fp u_p."""
    import scipy.sparse as sp

    from peri_cg.dynamics import loads as ld
    from peri_cg.dynamics.systems import free_system

    dof = model.dof
    K0 = sp.csr_matrix(K0)
    fixed = model.problem.constraints(LEVEL0)[0] if model.problem.conditions else np.zeros(0, int)
    driven = drivers(scene, model)
    prescribed = [(dof * nodes[:, None] + np.arange(dof)).ravel() for kind, _, _, nodes in driven
                  if kind == "prescribed"]
    constrained = np.unique(np.concatenate([fixed] + prescribed)).astype(int)
    system, free = free_system(K0, np.repeat(mass0, dof), constrained)
    columns, functions = [], []
    for kind, _, entry, nodes in driven:
        shape = np.zeros((model.body.n_nodes, dof))
        direction = np.asarray(entry["direction"], float)
        if kind == "load":
            volumes = model.body.volumes[nodes]
            shape[nodes] = (volumes / volumes.sum())[:, None] * direction
            columns.append(shape.ravel()[free])
        else:
            shape[nodes] = direction
            dofs = (dof * nodes[:, None] + np.arange(dof)).ravel()
            columns.append(ld.prescribed_load(K0, free, dofs, shape.ravel()[dofs], lambda t: 1.0).pattern)
        functions.append(time_function(entry))
    if len(columns) == 1:
        return system, free, ld.Load(columns[0], functions[0])
    return system, free, ld.Load(np.stack(columns, axis=1), lambda t: np.array([g(t) for g in functions]))


def limit(system, first_order: bool) -> tuple[float, str]:
    """(level 0's stability limit, its rule): forward Euler's (first order) or central differences' (second)."""
    if first_order:
        return system.first_order_limit(), "forward Euler 2/lambda_max(M^-1 K)"
    return system.critical_step(), "central differences 2/omega_max"


def level0_limit(scene, model, first_order: bool) -> tuple[float, str]:
    """`limit` of the level-0 system, assembled from the model (what `check` knows: no hierarchy yet)."""
    from peri_cg.model.assembly import node_constants, stiffness

    K0 = stiffness(model.body, model.bonds, model.materials, model.mixing)
    mass0 = node_constants(model.body, model.materials, lambda law: law.density) * model.body.volumes
    return limit(level0_system(scene, model, K0, mass0)[0], first_order)
