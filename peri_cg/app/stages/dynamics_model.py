"""The model of a scene's [dynamics]: driven regions, initial fields, history nodes, loads, and the
level-0 system on the free DOFs with its initial state and stability limit. Used by the stage
(app/stages/dynamics.py) and, for the checks that need level 0's step before anything is built, by
app/stages/dynamics_checks.py.
"""
from __future__ import annotations

import types

import numpy as np

LEVEL0 = types.SimpleNamespace(local=np.asarray)   # level 0's local numbering of a node set: itself


def drivers(scene, model) -> list[tuple[str, int, dict, np.ndarray]]:
    """(kind, index, entry, level-0 nodes) of every [[dynamics.load]] and [[dynamics.prescribed]]."""
    table, out = scene.data["dynamics"], []
    for kind in ("load", "prescribed"):
        for j, entry in enumerate(table.get(kind, [])):
            field = f"dynamics.{kind}[{j}]"
            out.append((kind, j, entry, region_of(scene, model, field, entry)))
    return out


def region_of(scene, model, field: str, entry: dict) -> np.ndarray:
    """The level-0 nodes of an entry's region (app/build.py resolve_region), its direction checked:
    one number per DOF."""
    from peri_cg.app.build import resolve_region

    nodes = resolve_region(scene, f"{field}.region", entry["region"], model.body, model.regions, model.tags)
    direction = entry["direction"]
    if len(direction) != model.dof or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              for v in direction):
        raise scene.error(f"{field}.direction", f"needs {model.dof} numbers (one per DOF), got {direction!r}")
    return nodes


def initial_fields(scene, model) -> list[tuple[int, dict, np.ndarray]]:
    """(index, entry, level-0 nodes) of every [[dynamics.initial]]."""
    return [(j, entry, region_of(scene, model, f"dynamics.initial[{j}]", entry))
            for j, entry in enumerate(scene.data["dynamics"].get("initial", []))]


def constrained_dofs(scene, model) -> np.ndarray:
    """Level-0 DOFs not in the free system: the [[boundary]] displacement DOFs and the [[dynamics.prescribed]] ones."""
    dof = model.dof
    fixed = model.problem.constraints(LEVEL0)[0] if model.problem.conditions else np.zeros(0, int)
    prescribed = [(dof * nodes[:, None] + np.arange(dof)).ravel() for kind, _, _, nodes in drivers(scene, model)
                  if kind == "prescribed"]
    return np.unique(np.concatenate([fixed] + prescribed)).astype(int)


def initial_state(scene, model, free: np.ndarray):
    """The fine `Initial(u0, v0)` on the `free` DOFs of the [[dynamics.initial]] fields (u0 the
    displacement or temperature, v0 the velocity; None for a field not given, entries of one field
    add): each entry amplitude * direction on its region's nodes, times exp(-|x - centre|^2 / (2
    width^2)) for a gaussian profile. Constrained DOFs keep their prescribed values (not in `free`):
    an entry whose region has none free is an error naming it; of a partly held region the free
    DOFs take the field."""
    from peri_cg.dynamics.loads import Initial

    dof, points = model.dof, model.body.points
    fields: dict = {}
    for j, entry, nodes in initial_fields(scene, model):
        dofs = (dof * nodes[:, None] + np.arange(dof)).ravel()
        if not np.isin(dofs, free).any():
            raise scene.error(f"dynamics.initial[{j}].region", f"every DOF of its {len(nodes)} nodes is held (a "
                                                                f"[[boundary]] displacement or a [[dynamics.prescribed]]), "
                                                                f"so the initial {entry['field']} sets nothing; "
                                                                f"choose a region with free nodes")
        values = np.full(len(nodes), float(entry.get("amplitude", 1.0)))
        if entry.get("profile", "uniform") == "gaussian":
            distance2 = np.sum((points[nodes] - np.asarray(entry["centre"], float)) ** 2, axis=1)
            values *= np.exp(-0.5 * distance2 / entry["width"] ** 2)
        shape = np.zeros((model.body.n_nodes, dof))
        shape[nodes] = values[:, None] * np.asarray(entry["direction"], float)
        key = "v0" if entry["field"] == "velocity" else "u0"
        fields[key] = fields.get(key, 0.0) + shape.ravel()[free]
    return Initial(fields.get("u0"), fields.get("v0"))


def history_nodes(scene, model) -> np.ndarray:
    """Nodes nearest dynamics.history_nodes (default: the centroid of the first driven region, or of the
    first initial field's without one, and the body's centre)."""
    from peri_cg.model.body import nearest_node

    points = scene.data["dynamics"].get("history_nodes")
    if points is None:
        driven = drivers(scene, model)
        first = driven[0][3] if driven else initial_fields(scene, model)[0][2]
        points = [model.body.points[first].mean(axis=0).tolist(), model.body.points.mean(axis=0).tolist()]
    out = []
    for j, x in enumerate(points):
        x = np.asarray(x, dtype=float) if isinstance(x, list) else np.full(1, np.nan)
        if x.shape != (model.body.dim,) or not np.isfinite(x).all():
            raise scene.error(f"dynamics.history_nodes[{j}]", f"needs {model.body.dim} coordinates")
        out.append(nearest_node(model.body.points, x))
    return np.unique(out)


def kept_nodes(scene, plan, model) -> list[np.ndarray]:
    """What every level keeps for the dynamics: driven regions and history nodes (stages/model.py keep_nodes).
    The initial fields are checked here (by `check` and the run alike) but not kept: a coarse model
    starts from its own coordinates of them (dynamics/study.py initial_error)."""
    free = np.setdiff1d(np.arange(model.dof * model.body.n_nodes), constrained_dofs(scene, model))
    initial_state(scene, model, free)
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
    driven = drivers(scene, model)
    system, free = free_system(K0, np.repeat(mass0, dof), constrained_dofs(scene, model))
    if not driven:   # initial fields only: a free vibration
        return system, free, ld.no_load(system.n)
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
