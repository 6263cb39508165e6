"""Distributed assembly (issue 12, item 1): each rank assembles the rows of its own nodes from its
local model (owned nodes + ghosts, local bonds, cracks cut locally), and the result is the serial
K^0 entry for entry. Runs serially, under ``mpiexec -n 2`` (make test-mpi) and on 3 ranks
(tests/test_serial_parallel.py runs this file with -n 3).
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import peri_cg as pc
from peri_cg.linalg import petsc
from peri_cg.model import partition
from peri_cg.model.bonds import components

from conftest import CASES, _scaled_crack

pytestmark = [pytest.mark.mpi, pytest.mark.petsc]

ALL = ["bar1d-bb", "bar1d-bb-vc", "bar1d-diffusion", "plate2d-bb-stress", "plate2d-bb-strain-vc",
       "plate2d-crack-lps", "plate2d-lps-nu045-vc", "plate2d-composite-lps-inverse", "plate2d-crack-composite-bb",
       "plate2d-crack-composite-diffusion", "block3d-bb-composite-crack", "block3d-lps-conical-vc",
       "block3d-crack-lps-composite", "block3d-diffusion"]


def _local(case, body, comm, reach=None):
    cracks = [_scaled_crack(c, case.h) for c in case.cracks]
    horizon = case.horizon * case.h
    reach = reach or partition.stencil_reach(case.materials, body, horizon, case.correction)
    return partition.local_model(body, horizon, comm, reach, cracks, case.correction)


@pytest.mark.parametrize("name", ALL)
def test_distributed_assembly_equals_serial(PETSc, name):
    case = CASES[name]
    body, bonds = case.build()
    K = case.stiffness(body, bonds)
    comm = PETSc.COMM_WORLD
    local = _local(case, body, comm)
    A = partition.distributed_stiffness(local, body.n_nodes, case.materials, comm, mixing=case.mixing)
    try:
        first, stop = A.getOwnershipRange()
        assert (first, stop) == tuple(case.dof * np.asarray(petsc.node_range(body.n_nodes, comm)))
        assert A.getBlockSize() == case.dof
        diff = abs(petsc.gather_matrix(A) - K)
        assert diff.max() <= 1e-13 * abs(K).max()
        # No rank holds all of K^0: its rows are only those of its nodes (on several ranks).
        assert A.getLocalSize()[0] == (stop - first)
        if comm.getSize() > 1:
            assert len(local.nodes) < body.n_nodes or body.n_nodes < 100
        # The near-nullspace: K^0 annihilates it (rigid motions or the constant).
        nsp = A.getNearNullSpace()
        vectors = nsp.getVecs() if hasattr(nsp, "getVecs") else []
        for v in vectors:
            with petsc.destroying(A.createVecLeft()) as y:
                A.mult(v, y)
                assert y.norm() <= 1e-10 * abs(K).max() * v.norm()
        assert len(vectors) + int(nsp.hasConstant()) == case.n_rigid
    finally:
        A.destroy()


def test_local_model_holds_the_owned_families(PETSc):
    """Every bond with an owned end is in the local bonds, with the same weight (partial volumes)."""
    case = CASES["plate2d-bb-strain-vc"]
    body, bonds = case.build()
    local = _local(case, body, PETSc.COMM_WORLD)
    glob = local.nodes[local.bonds.pairs]
    glob.sort(axis=1)
    first, stop = petsc.node_range(body.n_nodes, PETSc.COMM_WORLD)
    want = bonds.pairs[((bonds.pairs >= first) & (bonds.pairs < stop)).any(axis=1)]
    have = {tuple(p): w for p, w in zip(glob.tolist(), local.bonds.weights)}
    assert all(tuple(p) in have for p in want.tolist())
    lookup = {tuple(p): w for p, w in zip(bonds.pairs.tolist(), bonds.weights)}
    assert all(abs(have[tuple(p)] - lookup[tuple(p)]) == 0 for p in want.tolist())


@pytest.mark.parametrize("name", ["plate2d-crack-bb", "block3d-bb-composite-crack"])
def test_components_without_a_global_bond_list(PETSc, name):
    case = CASES[name]
    body, bonds = case.build()
    local = _local(case, body, PETSc.COMM_WORLD)
    count, labels = partition.components(local, body.n_nodes, PETSc.COMM_WORLD)
    want_count, want = components(body.n_nodes, bonds)
    assert count == want_count and np.array_equal(labels, want)


def test_components_find_a_piece_cut_loose(PETSc):
    """A crack right across the plate: two pieces, found from the local graphs on any rank count."""
    body = pc.grid((4.0, 2.0), 0.25)
    crack = pc.SegmentCrack((2.01, -1.0), (2.01, 3.0))
    local = partition.local_model(body, 0.76, PETSc.COMM_WORLD, 0.76, [crack])
    count, labels = partition.components(local, body.n_nodes, PETSc.COMM_WORLD)
    assert count == 2
    assert np.array_equal(labels, (body.points[:, 0] > 2.01).astype(int))


def test_components_of_many_pieces_and_lone_nodes(PETSc):
    """Three cracks cut a plate in four strips, one of which snakes across the rank ranges, and two
    nodes far off have no bonds: the pieces and their numbering by lowest node, on any rank count."""
    body = pc.grid((4.0, 2.0), 0.25)
    points = np.concatenate([body.points, [[10.0, 10.0], [-10.0, 5.0]]])
    body = pc.Body(points, np.full(len(points), 0.0625))
    cracks = [pc.SegmentCrack((x, -1.0), (x, 3.0)) for x in (1.01, 2.01)] + [pc.SegmentCrack((1.95, 1.01), (5.0, 1.01))]
    local = partition.local_model(body, 0.76, PETSc.COMM_WORLD, 0.76, cracks)
    count, labels = partition.components(local, body.n_nodes, PETSc.COMM_WORLD)
    want_count, want = components(body.n_nodes, pc.cut(body, pc.find_bonds(body, 0.76), cracks))
    assert count == want_count == 6
    assert np.array_equal(labels, want)


def test_morton_order_gives_compact_ranges():
    """Contiguous ranges of the Morton order of a long plate are compact pieces: on 4 parts the
    ghost layer is smaller than with the lexicographic order's slabs (x fastest: long cuts)."""
    body = pc.grid((4.0, 4.0), 1.0 / 32)
    order = partition.morton_order(body.points)
    assert np.array_equal(np.sort(order), np.arange(body.n_nodes))

    def ghosts(points, parts=4, reach=3 / 32):
        total = 0
        for p in range(parts):
            lo, hi = p * len(points) // parts, (p + 1) * len(points) // parts
            near = partition.nodes_within(points, points[lo:hi], reach)
            total += int(((near < lo) | (near >= hi)).sum())
        return total

    assert ghosts(body.points[order]) < ghosts(body.points)
    renumbered = body.subset(order)
    assert renumbered.h == body.h and np.array_equal(renumbered.points, body.points[order])
