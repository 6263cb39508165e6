"""Stages model, assemble and coarsen: the scene's objects, K^0 and the hierarchy of levels.

The model stage also checks the outputs against the model (before anything is computed or
written), and looks the hierarchy up in the cache file; assemble and coarsen are then skipped
when the cache holds their work.
"""
from __future__ import annotations

import logging
import os

import numpy as np

from peri_cg.app.scene import Model, build, resolve_region
from peri_cg.app.stages import distributed as distributed_route
from peri_cg.app.stages.base import Context, Remap, Stage, remapped
from peri_cg.errors import InputError, SingularBlock

log = logging.getLogger(__name__)

# An InputError of the node selection names its own field (coarsening.levels, .floating, ...).
SELECTION_ERRORS = (Remap(InputError, "coarsening"),)


def keep_nodes(scene, plan, model: Model) -> np.ndarray:
    """Nodes kept on every level: boundary sets, coarsening.keep regions, the figure's node, [dynamics] regions."""
    from peri_cg.model.body import nearest_node

    keep = [model.problem.nodes_to_keep()] if model.problem.conditions else []
    for j, name in enumerate(plan.coarsening.keep):
        if not isinstance(name, str) or name not in model.regions:
            raise scene.error(f"coarsening.keep[{j}]", f"no region named {name!r}; defined regions: "
                                                       f"{sorted(model.regions)}")
        keep.append(model.regions[name])
    if plan.micromodulus_node is not None:
        x = np.asarray(plan.micromodulus_node, dtype=float)
        if x.shape != (model.body.dim,):
            raise scene.error("outputs.micromodulus_figure.node", f"needs {model.body.dim} coordinates")
        keep.append(np.array([nearest_node(model.body.points, x)]))
    if getattr(plan, "dynamics", None) is not None:  # driven regions and history nodes
        from peri_cg.app.stages.dynamics import kept_nodes

        keep += kept_nodes(scene, plan, model)
    return np.unique(np.concatenate(keep)) if keep else np.zeros(0, dtype=np.int64)


def check_outputs(scene, plan, model: Model) -> None:
    """What the outputs ask of the model, checked before any stage computes or writes anything."""
    if plan.displacement_component is not None:
        a = plan.displacement_component
        if not 0 <= a < model.dof:
            raise scene.error("outputs.displacement_figure.component", f"must be 0..{model.dof - 1}, got {a}")
    if plan.refine is not None:
        resolve_region(scene, "outputs.refine.region", plan.refine["region"], model.body, model.regions,
                       model.tags)


def level_sizes(scene, plan, model: Model, labels: np.ndarray | None = None) -> list[int]:
    """Nodes of every level, from the node selection alone (no operator): what `check` reports.
    `labels`: the piece of every node (default: from the model's bonds)."""
    from peri_cg.coarsening.selection import level_nodes
    from peri_cg.model.bonds import components

    if labels is None:
        labels = components(model.body.n_nodes, model.bonds)[1]
    with remapped(scene, SELECTION_ERRORS):
        selected = level_nodes(model.body, plan.levels, keep_nodes(scene, plan, model), labels, model.dof,
                               plan.coarsening.floating)
    from peri_cg.app.stages.damage import check_level  # [damage] solver = "coarse": its level vs the body
    from peri_cg.app.stages.dynamics_checks import check_counts  # [dynamics] counts vs floating blocks
    from peri_cg.app.stages import nonlinear

    check_level(scene, plan, model, labels)
    nonlinear.check_level(scene, plan, model, labels)  # [nonlinear] levels vs the body

    return check_counts(scene, plan, model, [len(nodes) for nodes, _ in selected])


def nodal_masses(model: Model) -> np.ndarray:
    """Level-0 nodal masses rho V, from which the hierarchy aggregates those of every level."""
    from peri_cg.model.assembly import node_constants

    return node_constants(model.body, model.materials, lambda law: law.density) * model.body.volumes


def run_model(context: Context) -> None:
    from peri_cg.files import cache as io

    scene, plan = context.scene, context.plan
    distributed = plan.route == "distributed"
    # body, regions, materials, cracks, bonds (on the distributed route: each rank its own) and the problem
    model = context.model = build(scene, bonds=not distributed)
    context.keep = keep_nodes(scene, plan, model)
    check_outputs(scene, plan, model)
    context.method = plan.coarsening.method
    for text in plan.coarsening.deprecated:
        context.warn(text)
    if plan.route_note:
        context.notes.append(plan.route_note)
    if distributed:
        with remapped(scene, (Remap(InputError, "horizon"),)):
            distributed_route.run_model(context)
    else:
        context.n_bonds = model.bonds.n_bonds
    guard_resources(context)
    context.key = key = scene.hierarchy_key(context.keep, model.body)
    context.cache = os.path.join(plan.out_dir, io.HIERARCHY_FILE)
    cached = load_cache(context) if plan.hierarchy_file and os.path.isfile(context.cache) else None
    if cached is not None:
        cached.comm, cached.mass0 = context.comm, nodal_masses(model)
        context.hierarchy = cached
        context.built_before = {lev.index for lev in cached.levels if lev.built}
        context.reused = f"reused {context.cache} (same scene content, key {key[:12]})"
        context.files.append(io.HIERARCHY_FILE)  # part of this run's set: carried over if not rewritten
        if context.rank0:
            log.info("%s", context.reused)


def load_cache(context: Context):
    """The cached hierarchy if it proves itself (files/trust.py): its headers fit the model, its content
    key is the model's (K^0 is assembled for it, and kept for the assemble stage), its method and
    options are the scene's, its node sets and volumes the scene's selection, every built level
    passes a random probe against K^0 and its method's own verification (files/cache.py). Otherwise
    None, and the reason is a warning of the run."""
    import secrets

    from peri_cg.coarsening.selection import level_nodes
    from peri_cg.files import cache as io
    from peri_cg.files.trust import model_key
    from peri_cg.model.assembly import stiffness
    from peri_cg.model.pieces import components

    model = context.model
    context.K0 = stiffness(model.body, model.bonds, model.materials, model.mixing)
    context.model_key = model_key(model, context.K0)
    seed = secrets.randbits(63) if context.rank0 else None
    if context.comm.getSize() > 1:  # the same probe on every rank
        seed = context.comm.tompi4py().bcast(seed, root=0)
    plan, rejected = context.plan, []
    selection = level_nodes(model.body, plan.levels, context.keep, components(context.K0, model.dof)[1], model.dof,
                            plan.coarsening.floating)
    cached = io.load_hierarchy(context.cache, context.key, model.body, dof=model.dof, levels=plan.levels,
                               model_key=context.model_key, K0=context.K0, seed=seed, method=context.method,
                               selection=selection, rejected=rejected,
                               load_solution=load_solver(model.problem, context.comm) if model.problem.conditions
                               else None)
    for reason in rejected:
        context.warn(f"hierarchy cache {context.cache} not used ({reason}): rebuilt")
    return cached


def guard_resources(context: Context) -> None:
    """Each stage's memory and time from the sizes (app/resources.py), logged; a ResourceError, naming
    the stage and the remedy, before anything is assembled when they do not fit the free memory."""
    from peri_cg.app import resources

    sizes = level_sizes(context.scene, context.plan, context.model, context.pieces)
    if context.plan.dynamics is not None and context.K0 is None:  # its critical step sets the steps; kept for assemble
        from peri_cg.model.assembly import stiffness

        model = context.model
        context.K0 = stiffness(model.body, model.bonds, model.materials, model.mixing)
    rows = context.estimates = resources.estimates(context.plan, context.model, sizes, context.method, context.n_bonds,
                                                   K0=context.K0)
    if context.rank0:
        log.info("estimated memory and time per stage:\n%s", "\n".join(resources.format_estimates(rows)))
    resources.guard(rows)


def run_assemble(context: Context) -> None:
    from peri_cg.model.assembly import stiffness, stiffness_parts

    model = context.model
    if context.plan.route == "distributed":
        distributed_route.run_assemble(context)
        return
    if context.K0 is None:  # the model stage assembles it when it checks a cache file
        context.K0 = stiffness(model.body, model.bonds, model.materials, model.mixing)
    if context.method.needs_parts:
        context.parts = stiffness_parts(model.body, model.bonds, model.materials, model.mixing)


def run_coarsen(context: Context) -> None:
    from peri_cg.app.progress import progress
    from peri_cg.coarsening.hierarchy import coarsen

    model, plan = context.model, context.plan
    if plan.route == "distributed":
        distributed_route.run_coarsen(context, nodal_masses(model))
    elif context.hierarchy is None:
        context.hierarchy = coarsen(model.body, context.K0, model.dof, plan.levels, context.keep, context.method,
                                    build=[], floating=plan.coarsening.floating, comm=context.comm,
                                    mass=nodal_masses(model), parts=context.parts)
    elif context.parts is not None:  # a cached hierarchy that builds more levels
        context.hierarchy.parts = context.parts
    if model.problem.conditions:  # a tolerance of the localized method targets these loads' error
        context.hierarchy.load_solution = load_solver(model.problem, context.comm)
    for m in progress(plan.operator_levels, "coarsen", context.comm):
        context.hierarchy[m]


def load_solver(problem, comm):
    """The coarse solution of the scene's loads on a level (its DOF vector), for the method."""
    from peri_cg.solvers.problem import solve

    return lambda level: solve(level, problem, comm).u.ravel()


def cached_operators(context: Context) -> str | None:
    """The cache's reason when it holds every operator the plan uses."""
    if context.reused and all(context.hierarchy.levels[m].built for m in context.plan.operator_levels):
        return context.reused
    return None


MODEL = Stage("model", run_model, provides=("model", "keep", "key"),
              writes=("model", "estimates", "parallel", "warnings"))
ASSEMBLE = Stage("assemble", run_assemble, needs=("model",), provides=("K0",), reuse=lambda context: (
    context.reused if not context.method.needs_parts else cached_operators(context)))
COARSEN = Stage("coarsen", run_coarsen, needs=("model", "keep"), provides=("hierarchy",), writes=("counts", "coarsening"),
                reuse=cached_operators,
                errors=SELECTION_ERRORS + (Remap(SingularBlock, "horizon", "; check the horizon (about 3 spacings) "
                                                 "and the cracks, or set coarsening floating = 'keep'"),))
