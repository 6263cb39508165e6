"""The thin PETSc layer: distributed stiffness matrices, vectors and gathers.

petsc4py is imported inside the functions, never when peri_cg is imported: applications call
``petsc4py.init(sys.argv)`` first so that the command line reaches the options database.

Distribution: nodes are split into contiguous ranges, one per rank (PETSc's default split of
N nodes); a node's DOFs live on its rank. Every rank holds the whole `Body` and `Bonds`
(replicated geometry) and assembles only the rows of its own nodes.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

import contextlib


def _petsc():
    from petsc4py import PETSc

    return PETSc


@contextlib.contextmanager
def destroying(*objects):
    """``with destroying(A, b) as (A, b):`` destroys every PETSc object on the way out, in the order
    given, on every rank alike (destruction is collective: never leave it to the garbage collector,
    whose order differs between ranks). One object is yielded as itself."""
    try:
        yield objects[0] if len(objects) == 1 else objects
    finally:
        for obj in objects:
            if obj is not None:
                obj.destroy()


def on_every_rank(comm, action):
    """`action()` on every rank of `comm` for work that is local to each rank (a rank's part of
    the model, its patch solves): if it fails on any rank, the error of the lowest such rank is
    raised on every rank, so that none is left waiting in the next collective call. Collective."""
    try:
        outcome = ("ok", action())
    except Exception as error:  # noqa: BLE001 - re-raised on every rank below
        outcome = ("error", error)
    mine = None if outcome[0] == "ok" else outcome[1]
    errors = [mine] if comm.getSize() == 1 else comm.tompi4py().allgather(mine and _portable(mine))
    failed = [rank for rank, error in enumerate(errors) if error is not None]
    if failed:
        raise mine if failed[0] == comm.getRank() else errors[failed[0]]
    return outcome[1]


def _portable(error: Exception) -> Exception:
    """The error itself if it survives pickling (to travel between ranks), else a RuntimeError with its text."""
    import pickle

    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(error).__name__}: {error}")


@contextlib.contextmanager
def options_inherited(shared: str, specific: str):
    """Options given under the `shared` prefix (``-solve_ksp_type cg``) also apply under `specific`
    (``-solve_l2_``) unless set there, for the duration of the block; `specific` wins. A level's
    solve thus reads ``-solve_l2_pc_type`` first, then ``-solve_pc_type``, then the defaults."""
    opts = _petsc().Options()
    added = []
    everything = opts.getAll()
    for key, value in everything.items():
        if key.startswith(shared) and not _is_specific(key, shared):
            name = specific + key[len(shared):]
            if name not in everything:
                opts.setValue(name, value)
                added.append(name)
    try:
        yield
    finally:
        for name in added:
            opts.delValue(name)


def _is_specific(key: str, shared: str) -> bool:
    """Whether ``key`` (without its dash) is a level-specific option, e.g. solve_l2_ksp_type."""
    rest = key[len(shared):]
    return rest.startswith("l") and rest[1:].split("_", 1)[0].isdigit()


def node_range(n_nodes: int, comm) -> tuple[int, int]:
    """(first, stop) of the nodes this rank owns: PETSc's split of n_nodes into size parts."""
    starts = node_starts(n_nodes, comm.getSize())
    rank = comm.getRank()
    return int(starts[rank]), int(starts[rank + 1])


def node_starts(n_nodes: int, size: int) -> np.ndarray:
    """The first node of every rank's range, and n_nodes: (size + 1,)."""
    base, extra = divmod(n_nodes, size)
    ranks = np.arange(size + 1)
    return ranks * base + np.minimum(ranks, extra)


def matrix_from_rows(local: sp.csr_matrix, n_global: int, block_size: int, comm, mat_type: str = "aij"):
    """PETSc Mat from this rank's rows (global column indices); `mat_type` "aij" or "baij"."""
    PETSc = _petsc()
    local = sp.csr_matrix(local)
    local.sort_indices()
    n_local = local.shape[0]
    sizes = ((n_local, n_global), (n_local, n_global))
    if mat_type == "aij":
        csr = (local.indptr.astype(PETSc.IntType), local.indices.astype(PETSc.IntType), local.data)
        A = PETSc.Mat().createAIJ(sizes, bsize=block_size, csr=csr, comm=comm)
    elif mat_type == "baij":
        bsr = local.tobsr(blocksize=(block_size, block_size))
        csr = (bsr.indptr.astype(PETSc.IntType), bsr.indices.astype(PETSc.IntType), bsr.data.reshape(-1))
        A = PETSc.Mat().createBAIJ(sizes, block_size, csr=csr, comm=comm)
    else:
        raise ValueError(f"mat_type must be 'aij' or 'baij', got {mat_type!r}")
    A.assemble()
    return A


def dense_matrix(local: np.ndarray, n_global: int, comm):
    """Square dense PETSc Mat from this rank's rows: SEQDENSE on one rank (LAPACK), ScaLAPACK on
    several (petsc4py 3.18's MPIDENSE has no factorization; MATSCALAPACK has LU and Cholesky)."""
    PETSc = _petsc()
    local = np.asfortranarray(local)
    A = PETSc.Mat().createDense(((len(local), n_global), (len(local), n_global)), array=local, comm=comm)
    A.assemble()
    if comm.getSize() == 1:
        return A
    with destroying(A):  # the dense staging copy goes as soon as ScaLAPACK holds the values
        return A.convert("scalapack", out=PETSc.Mat())


def nullspace(modes: np.ndarray, A):
    """PETSc NullSpace from orthonormal global columns `modes` (N dof, n), laid out like A's rows.
    The caller destroys it (a Mat given it by setNearNullSpace keeps its own reference)."""
    PETSc = _petsc()
    first, stop = A.getOwnershipRange()
    vectors = []
    for column in modes.T:
        v = A.createVecRight()
        v.setArray(column[first:stop])
        vectors.append(v)
    with destroying(*vectors):  # the NullSpace holds its own references
        return PETSc.NullSpace().create(vectors=vectors, comm=A.getComm())


def vector(A, values: np.ndarray):
    """Right vector of A holding this rank's part of the global array `values`."""
    first, stop = A.getOwnershipRange()
    v = A.createVecRight()
    v.setArray(np.asarray(values, dtype=float).reshape(-1)[first:stop])
    return v


def gather_vector(v) -> np.ndarray:
    """The whole vector on every rank."""
    parts = v.getComm().tompi4py().allgather(v.getArray().copy())
    return np.concatenate(parts)


def gather_matrix(A) -> sp.csr_matrix:
    """The whole matrix as scipy CSR on every rank (tests and small problems only)."""
    PETSc = _petsc()
    if A.getType() not in ("seqaij", "mpiaij"):
        A = A.convert("aij", out=PETSc.Mat())  # with out=: petsc4py 3.18 converts in place otherwise
    indptr, indices, data = A.getValuesCSR()
    first, _ = A.getOwnershipRange()
    parts = A.getComm().tompi4py().allgather((first, indptr, indices, data))
    n_rows, n_cols = A.getSize()
    rows = np.concatenate([start + np.repeat(np.arange(len(p) - 1), np.diff(p)) for start, p, _, _ in parts])
    cols = np.concatenate([c for _, _, c, _ in parts])
    vals = np.concatenate([v for _, _, _, v in parts])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_rows, n_cols))


def matrix_from_triplets(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, shape: tuple[int, int],
                         block_size: int, comm, owned: sp.csr_matrix | None = None):
    """PETSc AIJ from entries that any rank may hold (duplicates are summed): this rank's own rows
    `owned` (CSR, global columns; optional) plus triplets (global rows and columns) that may belong
    to any rank, each sent to the rank owning its row. Rows and columns are split by node ranges
    of `block_size` DOFs. Only the triplets travel: give a rank's own rows as `owned`."""
    PETSc = _petsc()
    n_rows, n_cols = shape
    size = comm.getSize()
    if size > 1:  # the entries of other ranks' rows travel; this rank's stay (no pickled copy)
        owner = np.searchsorted(node_starts(n_rows // block_size, size)[1:-1] * block_size, rows, side="right")
        rank = comm.getRank()
        away = np.flatnonzero(owner != rank)
        order = away[np.argsort(owner[away], kind="stable")]
        split = np.cumsum(np.bincount(owner[away], minlength=size))[:-1]
        outgoing = [np.split(a[order], split) for a in (rows, cols, values)]
        incoming = comm.tompi4py().alltoall([tuple(part[r] for part in outgoing) for r in range(size)])
        here = owner == rank
        del outgoing, order, away, owner
        rows, cols, values = (np.concatenate([a[here]] + [piece[j] for piece in incoming])
                              for j, a in enumerate((rows, cols, values)))
        del incoming, here
    r0, r1 = (b * block_size for b in node_range(n_rows // block_size, comm))
    c0, c1 = (b * block_size for b in node_range(n_cols // block_size, comm))
    local = sp.csr_matrix((values, (rows - r0, cols)), shape=(r1 - r0, n_cols))
    if owned is not None:
        local = sp.csr_matrix(local + owned)
    local.sum_duplicates()
    local.sort_indices()
    csr = (local.indptr.astype(PETSc.IntType), local.indices.astype(PETSc.IntType), local.data)
    A = PETSc.Mat().createAIJ(((r1 - r0, n_rows), (c1 - c0, n_cols)), bsize=block_size, csr=csr, comm=comm)
    A.assemble()
    return A


def symmetric_copy(K):
    """(K + K^T) / 2 as a new Mat, K destroyed: a product P^T A P is symmetric only to round-off,
    and on several ranks it keeps the product's intermediate data for reuse (P^T and K P: 300 MB
    per rank on a 147k-DOF plate, measured), which a level that is built once does not need. The
    sum is formed in the transpose (a new Mat without those data), in place where K's stored
    pattern lies in K^T's (it is symmetric in exact arithmetic; on 2 ranks in 3D a few stored
    entries of the product were not, measured), with the entries outside it inserted."""
    PETSc = _petsc()
    S = K.transpose(PETSc.Mat())  # with out=: 3.18 transposes in place otherwise
    S.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
    with destroying(K):
        S.axpy(1.0, K, structure=PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
    S.scale(0.5)
    return S


def release_freed_memory() -> None:
    """Give the heap memory freed by a level's build back to the system (glibc's malloc_trim): the
    patch loop's many small arrays fragment the heap, and glibc would otherwise keep what they
    freed (on a 147k-DOF plate, 580 MB of a rank's 1.1 GB after level 1), so that every later peak
    would sit on top of it. A no-op where there is no glibc."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        pass
