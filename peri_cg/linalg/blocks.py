"""Small matrices that are either dense (ndarray) or sparse (scipy): the one place outside the
level-operator types (linalg/local.py) that looks at which they are.

    block_key(A)            a hashable key of A's size, pattern and values (reused factorizations)
    spd_solver(A, limit)    (x = A^-1 b, bytes) of an SPD block: LAPACK Cholesky up to `limit` rows
                            (or dense), sparse LU above
    lu_solver(A)            x = A^-1 b of a fixed square matrix: sparse LU or dense LU
    dense(A)                A as an ndarray
    block_diagonal(A, d)    [[A, 0], [0, diag(d)]], A's kind (a sparse K^m stays sparse: dynamics)
    stored_bytes(A)         the bytes of A's storage (values, and the CSR indices of a sparse one)
    principal_block(A, i)   A[i][:, i], same kind
    to_arrays(A), from_arrays(arrays, prefix)  a stored matrix as named arrays (CSR parts, or one
                            array) and back (files/cache.py)
    storage_problem(A)      what is wrong with a stored matrix's arrays (not finite, columns out of
                            range), or None (files/trust.py)
"""
from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def block_key(A) -> tuple:
    """The block's size, pattern and values, each row's to 10 digits of that row's largest (the
    nearest multiple of 1e-10 of it), with those largest to 10 significant digits. Per row, not of
    the whole block: a block may be another times a factor (a patch inside a stiffer material),
    and at a stiffness contrast the soft rows' entries lie far below the block's largest. Two
    blocks share a key only if their diagonally scaled matrices agree to 1e-10, which bounds what
    a reused factorization changes in a corrector; the contrast does not enter that bound.

    The quantized values are formed in one array and hashed where they lie (SHA-1 of the buffer):
    a bytes copy and an absolute-value temporary, each a fresh block-sized array, were most of
    the 18 ms a key of a 1,100-row block cost, more than the factorization it saves on the seed's
    bar; now 10 ms (measured)."""
    if sp.issparse(A):
        A = sp.csr_matrix(A)
        A.sort_indices()
        rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
        largest = np.zeros(A.shape[0])
        np.maximum.at(largest, rows, np.abs(A.data))
        values, scale = A.data, (1e10 / np.where(largest > 0, largest, 1.0))[rows]
        pattern = (hash(A.indptr.tobytes()), hash(A.indices.tobytes()))
    else:
        A = np.asarray(A)
        largest = np.maximum(A.max(axis=1), -A.min(axis=1))
        values, scale = A, (1e10 / np.where(largest > 0, largest, 1.0))[:, None]
        pattern = ()
    scaled = values * scale
    np.rint(scaled, out=scaled)
    scaled += 0.0  # no -0.0
    mantissa, exponent = np.frexp(largest)
    magnitude = np.stack([np.round(mantissa * 2.0**33), exponent]).astype(np.int64)
    digest = hashlib.sha1(scaled).digest()  # hashed where it lies (a bytes copy would be a fresh block)
    return (A.shape[0], hash(magnitude.tobytes()), digest) + pattern


def spd_solver(A, limit: int):
    """(solver x = A^-1 b, its bytes) for an SPD block A: dense (an ndarray, or sparse up to
    `limit` rows) by LAPACK Cholesky, else sparse LU."""
    if not sp.issparse(A) or A.shape[0] <= limit:
        import scipy.linalg as la

        cho = la.cho_factor(dense(A), lower=True, check_finite=False)
        return (lambda rhs: la.cho_solve(cho, rhs, check_finite=False)), A.shape[0] ** 2 * 8
    lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A")
    return lu.solve, 12 * (lu.L.nnz + lu.U.nnz)


def lu_solver(A):
    """A solver for a fixed square matrix: sparse LU or dense LU."""
    if sp.issparse(A):
        return spla.splu(sp.csc_matrix(A)).solve
    import scipy.linalg as la

    lu = la.lu_factor(np.asarray(A))
    return lambda b: la.lu_solve(lu, b)


def dense(A) -> np.ndarray:
    return A.toarray() if sp.issparse(A) else np.asarray(A)


def block_diagonal(A, d: np.ndarray):
    if sp.issparse(A):
        return sp.block_diag([A, sp.diags(d)], format="csr") if len(d) else sp.csr_matrix(A)
    import scipy.linalg as la

    return la.block_diag(np.asarray(A), np.diag(d))


def stored_bytes(A) -> int:
    return int(sum(np.asarray(v).nbytes for key, v in to_arrays(A).items() if key != "K_shape"))


def principal_block(A, index: np.ndarray):
    return A[index][:, index] if sp.issparse(A) else np.asarray(A)[np.ix_(index, index)]


def to_arrays(A) -> dict:
    """A stored matrix as named arrays: CSR parts (K_data, K_indices, K_indptr, K_shape) for a
    sparse one, one array (K) for a dense one."""
    if sp.issparse(A):
        A = sp.csr_matrix(A)
        return {"K_data": A.data, "K_indices": A.indices, "K_indptr": A.indptr,
                "K_shape": np.asarray(A.shape, dtype=np.int64)}
    return {"K": np.asarray(A)}


def from_arrays(arrays: dict, prefix: str = ""):
    """The matrix of `to_arrays` under `prefix` (None if there is none)."""
    if prefix + "K_data" in arrays:
        return sp.csr_matrix((arrays[prefix + "K_data"], arrays[prefix + "K_indices"], arrays[prefix + "K_indptr"]),
                             shape=tuple(int(s) for s in arrays[prefix + "K_shape"]))
    return arrays.get(prefix + "K")


def storage_problem(A) -> str | None:
    """"not finite" or "column indices out of range" for a stored matrix's arrays, else None."""
    data = A.data if sp.issparse(A) else np.asarray(A)
    if not np.all(np.isfinite(data)):
        return "not finite"
    if sp.issparse(A) and A.indices.size and (A.indices.min() < 0 or A.indices.max() >= A.shape[1]):
        return "column indices out of range"
    return None
