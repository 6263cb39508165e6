"""The distributed route of the model, assemble and coarsen stages (plan.route "distributed").

Every rank builds only its part of the model: its owned nodes and their ghosts, with the bonds
among them cut by the cracks (model/partition.py), then the rows of K^0 it owns, and its share of
every level (coarsening/layout.py, distributed_hierarchy.py). No rank holds all of the bonds, of K^0, of P
or of K^m; each rank decides the node selection of its owned nodes (coarsening/distributed_selection.py).
The body's coordinates and volumes and the levels' node sets are replicated (O(N) numbers). The
later stages read the hierarchy as any other: ``hierarchy[m]`` is a Level on the distributed K^m.
"""
from __future__ import annotations

import numpy as np

from peri_cg.app.stages.base import Context
from peri_cg.errors import InputError


def run_model(context: Context) -> None:
    """This rank's local model at the stencil's reach (kept for the assemble stage), the number of
    bonds of the body and the pieces, from the local bond graphs."""
    from peri_cg.linalg import petsc
    from peri_cg.model import partition

    model, comm = context.model, context.comm
    if comm.getSize() > model.body.n_nodes and context.scene.section("parallel").get("route", "auto") == "auto":
        fall_back(context)
        return
    if comm.getSize() > model.body.n_nodes:
        raise InputError(f"{comm.getSize()} ranks for a body of {model.body.n_nodes} nodes: on the distributed route "
                         f"every rank owns nodes; run on at most {model.body.n_nodes} ranks, or set [parallel] "
                         f"route = 'replicated'", field="parallel.route")
    context.disc = disc = model.discretization()
    local = context.local = disc.local(comm, disc.stencil())
    first, stop = petsc.node_range(model.body.n_nodes, comm)
    lower = local.nodes[local.bonds.pairs].min(axis=1)  # each bond counted by the rank owning its lower node
    context.n_bonds = int(comm.tompi4py().allreduce(int(np.count_nonzero((lower >= first) & (lower < stop)))))
    _, context.pieces = partition.components(local, model.body.n_nodes, comm)


def fall_back(context: Context) -> None:
    """route = "auto" on more ranks than nodes: the replicated route (every rank builds the whole
    model, the solves spread over the ranks), with a note saying why; the model is rebuilt with its
    bonds, which the distributed route leaves to the ranks."""
    from peri_cg.app.scene import build

    n_nodes, ranks = context.model.body.n_nodes, context.comm.getSize()
    context.plan.route = "replicated"
    context.plan.route_note = note = (
        f"replicated route on {ranks} ranks (every rank assembles all of K^0): the body has {n_nodes} node(s), "
        f"fewer than the ranks, and on the distributed route every rank owns nodes; route = 'auto' fell back "
        f"(run on at most {n_nodes} ranks for the distributed route, or set [parallel] route = 'replicated')")
    context.notes.append(note)
    context.model = build(context.scene)
    context.n_bonds = context.model.bonds.n_bonds


def run_assemble(context: Context) -> None:
    """The owned rows of K^0 (a PETSc Mat across the ranks); the local model is dropped after."""
    from peri_cg.linalg.petsc import release_freed_memory
    from peri_cg.model import partition

    model = context.model
    context.K0 = partition.distributed_stiffness(context.local, model.body.n_nodes, model.materials, context.comm,
                                                 model.mixing)
    context.local = None
    release_freed_memory()


def run_coarsen(context: Context, masses: np.ndarray) -> None:
    """The hierarchy over K^0: node sets of every level; operators built by the coarsen stage."""
    from peri_cg.coarsening.distributed_hierarchy import hierarchy_on

    method = context.method  # the scene's, its options checked; plan.route: its entry is distributed
    context.hierarchy = hierarchy_on(context.disc, context.K0, context.pieces, context.comm, context.plan.levels,
                                     context.keep, method, context.plan.coarsening.floating, build=[], mass=masses)
