"""Node selection, volumes and masses across the ranks (coarsening/distributed_selection.py)
against the serial selection of the same body (coarsening/selection.py) in the same process:
the node sets of every level identical, the volumes and masses to round-off. Runs serially, on 2
ranks (make test-mpi) and on 3 (tests/test_serial_parallel.py).
"""
from __future__ import annotations

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.coarsening.distributed_selection import DistributedSelection
from peri_cg.coarsening.selection import Selection, level_nodes
from peri_cg.model.bonds import components

pytestmark = [pytest.mark.mpi, pytest.mark.petsc]


def _plate_with_hole():
    body = pc.grid((4.0, 2.0), 0.1)
    return body.subset(np.flatnonzero(np.linalg.norm(body.points - [1.5, 1.0], axis=1) > 0.45))


def _scattered():  # not on a lattice: the cell rule, cells cut by the rank boundaries
    rng = np.random.default_rng(7)
    points = rng.uniform(0, 1, size=(3000, 2)) * [2.0, 1.0]
    return pc.Body(points[np.argsort(points[:, 0])], np.full(3000, 2.0 / 3000))


def _missing_coarse_nodes():
    # A lattice plate without the even-even nodes of a 7 x 7 block: the nearest level-1 node of a
    # node inside it is more than a cell diagonal away, so the aggregation must widen its reach.
    body = pc.grid((3.2, 1.6), 0.1)
    ij = np.rint((body.points - body.points.min(axis=0)) / 0.1).astype(int)
    hole = (ij[:, 0] >= 10) & (ij[:, 0] < 17) & (ij[:, 1] >= 4) & (ij[:, 1] < 11) & np.all(ij % 2 == 0, axis=1)
    return body.subset(np.flatnonzero(~hole))


BODIES = {
    "plate-hole": (_plate_with_hole, 3),
    "scattered": (_scattered, 2),
    "missing-coarse": (_missing_coarse_nodes, 2),
    "block-3d": (lambda: pc.grid((2.0, 1.0, 1.0), 0.125), 2),
}


@pytest.mark.parametrize("name", list(BODIES))
def test_levels_equal_the_serial_selection(PETSc, name):
    make, levels = BODIES[name]
    body = make()
    keep = np.flatnonzero(body.points[:, 0] < 0.2)
    serial = level_nodes(body, levels, keep)
    distributed = level_nodes(body, levels, keep, selection=DistributedSelection(body, PETSc.COMM_WORLD))
    for m, ((nodes, volumes), (nodes_d, volumes_d)) in enumerate(zip(serial, distributed)):
        assert np.array_equal(nodes, nodes_d), f"level {m}"
        assert np.abs(volumes - volumes_d).max() <= 1e-14 * volumes.max(), f"level {m}"
        assert volumes_d.sum() == pytest.approx(body.volumes.sum(), rel=1e-13)  # volume conserved
    assert np.all(np.isin(keep, distributed[-1][0]))


def test_a_widened_reach_is_taken_when_the_nearest_node_is_far(PETSc):
    body = _missing_coarse_nodes()
    nodes = level_nodes(body, 1)[1][0]
    selection = DistributedSelection(body, PETSc.COMM_WORLD)
    from peri_cg.coarsening.selection import nearest_retained

    far = nearest_retained(body.points - selection.origin, body.points[nodes] - selection.origin, nodes,
                           selection.tie(1))[1]
    assert far > selection.diagonal(1)  # the case the widening is for
    out = selection.aggregate(np.arange(body.n_nodes), body.volumes, nodes, 1)
    assert np.abs(out - Selection(body).aggregate(np.arange(body.n_nodes), body.volumes, nodes, 1)).max() <= 1e-15


def test_floating_pieces_are_kept_as_serially(PETSc):
    # A crack cuts a small piece loose: the floating rule keeps its anchors on every level, on any
    # rank count the same.
    body = pc.grid((3.2, 1.6), 0.1)
    crack = pc.SegmentCrack((2.8, -1.0), (2.8, 2.0))
    bonds = pc.cut(body, pc.find_bonds(body, 0.3015), [crack])
    labels = components(body.n_nodes, bonds)[1]
    assert labels.max() == 1
    serial = level_nodes(body, 3, (), labels, 2, "keep")
    distributed = level_nodes(body, 3, (), labels, 2, "keep", selection=DistributedSelection(body, PETSc.COMM_WORLD))
    for (nodes, volumes), (nodes_d, volumes_d) in zip(serial, distributed):
        assert np.array_equal(nodes, nodes_d)
        assert np.allclose(volumes, volumes_d, rtol=1e-14, atol=0)
        assert len(np.unique(labels[nodes_d])) == 2  # the loose piece is on every level


def test_masses_of_a_distributed_hierarchy_equal_the_serial_ones(PETSc):
    from peri_cg.model.discretization import Discretization
    from peri_cg.coarsening.distributed_hierarchy import coarsen_distributed
    from peri_cg.coarsening.hierarchy import coarsen

    body = _plate_with_hole()
    law = pc.BondBased(youngs_modulus=1.0)
    mass = body.volumes * (1.0 + body.points[:, 0])  # a density varying along x
    disc = Discretization(body, 0.3015, law)
    K0 = pc.stiffness(body, pc.find_bonds(body, 0.3015), law)
    serial = coarsen(body, K0, 2, 2, method="exact", build=[], mass=mass)
    with coarsen_distributed(disc, PETSc.COMM_WORLD, 2, build=[], mass=mass) as distributed:
        for m in range(3):
            assert np.array_equal(serial.levels[m].nodes, distributed.levels[m].nodes)
            assert np.allclose(distributed.nodal_mass(m), serial.nodal_mass(m), rtol=1e-14, atol=0)
            assert distributed.nodal_mass(m).sum() == pytest.approx(mass.sum(), rel=1e-13)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_rigid_motion_test_across_ranks_equals_the_serial_one(PETSc, dim):
    # TSQR of each rank's rows of the rigid-mode matrix: the same answer as the SVD of all of it,
    # for nodes that pin a piece and for degenerate ones that do not (one node; a line in 3D).
    from peri_cg.model.pieces import pins_rigid_motion

    body = pc.grid((2.0, 1.0) if dim == 2 else (2.0, 1.0, 1.0), 0.25)
    selection = DistributedSelection(body, PETSc.COMM_WORLD)
    on_line = np.flatnonzero(np.all(np.abs(body.points[:, 1:] - body.points[0, 1:]) < 1e-9, axis=1))
    rng = np.random.default_rng(dim)
    for held in [np.arange(body.n_nodes), rng.choice(body.n_nodes, 3, replace=False), on_line, np.array([5])]:
        held = np.sort(held)
        mine = held[selection.owned(held)]
        for dof in (1, dim):
            assert selection.pins(body.points[mine], dof) == pins_rigid_motion(body.points[held], dof), (held, dof)
    assert not pins_rigid_motion(body.points[[5]], dim)  # degenerate cases are in the list: one node, and
    assert pins_rigid_motion(body.points[on_line], dim) == (dim == 2)  # a line, which holds a 2D piece only
