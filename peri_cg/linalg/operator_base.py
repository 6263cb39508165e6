"""The level-operator interface: what every backend of a stiffness (scipy, numpy, PETSc) provides.

A hierarchy's levels hold their stiffness as a `LevelOperator`; everything downstream (methods,
solves, spectra, transfers, caches, reports) asks the operator, never the type of its storage.
Two backends: one process (`SparseOperator`: scipy CSR, `DenseOperator`: numpy; linalg/local.py)
and any communicator (`PetscOperator`: a distributed Mat; linalg/distributed.py). Each gives its
fastest kernel (scipy's SpGEMM on one process: 6.8 s against MatPtAP's 18 s for a level-1
Galerkin product at radius 6, measured), and the numbers agree to round-off.

Queries and products (whole vectors in and out on every rank):

    op @ x, x @ op         products with a vector or a block of columns (ndarray out)
    transpose_apply(x)     K^T x
    extended_product(x)    K x accumulated in extended precision (np.longdouble out), for
                           residuals and Rayleigh quotients that cancel (refinement, reactions)
    diagonal()             (n,) ndarray
    nonzeros, memory_bytes, symmetry_error(), node_graph(dof)  (pieces)
    block(rows, cols)      the sub-operator K[rows][:, cols], same backend; dense_block: ndarray
    row_block(rows)        K[rows] with every column, same backend
    local_entries(comm, block_size)  (rows, cols, values) of this rank's rows (global indices) in
                           the node-range split of `comm` (a distributed Mat: its own rows)
    dense_rows(rows)       K[rows] as a dense ndarray on every rank (a refinement region)
    to_dense(), array      the whole matrix (scipy CSR or ndarray) for files and tests

The kernels of the coarsening methods (each returns a new operator of the same backend):

    matmult(B), transpose_matmult(B)   K B and K^T B
    add(B, alpha)          K + alpha B
    diagonal_scale(left)   diag(left) K;   scaled(d): diag(d) K diag(d)
    galerkin(P, KP=None, block_size=1, tiles=None)  (P^T K P + (P^T K P)^T) / 2: THE Galerkin
                           product of the package (KP: K P if the caller has it already;
                           block_size: DOFs per node; tiles: a label per row, rows close in space
                           sharing one, for a backend that forms it by dense tiles)
    scaled_abs_row_sums(s) s_i sum_j |K_ij| s_j as an (n,) ndarray (Gershgorin bounds)
    norm_upper(rows)       an upper bound of ||K[rows]||_2 (rows: a boolean mask; None: all)
    norm_inf()             max_i sum_j |K_ij|
    certified_lambda_min(), largest_eigenvalue()   linalg/bounds.py, the same routines everywhere
    destroy()              free the storage now (PETSc; a no-op elsewhere)

Solvers: factor(prefix) (MUMPS or LAPACK, factor.py), factor_solver(comm), schur(keep) (MUMPS's
own Schur complement, or LAPACK), to_petsc(comm, block_size, prefix) (a new Mat the caller destroys).

`linalg.operator.as_operator` is the one place that looks at the storage type.
"""
from __future__ import annotations

import numpy as np


class LevelOperator:
    """Interface; see the module docstring. Subclasses store `array` and implement the methods."""

    kind = "abstract"
    stored = True  # whether `array` holds the matrix (a matrix-free operator has none to save)
    __array_ufunc__ = None  # ndarray @ operator defers to __rmatmul__

    @property
    def shape(self) -> tuple[int, int]:
        return self.array.shape

    @property
    def n(self) -> int:
        return self.shape[0]

    def dense_block(self, rows, cols) -> np.ndarray:
        return self.block(rows, cols).to_dense()

    def dense_rows(self, rows) -> np.ndarray:
        return self.dense_block(np.asarray(rows), np.arange(self.shape[1]))

    def transpose_apply(self, x) -> np.ndarray:
        return np.asarray(x).T @ self if np.ndim(x) == 1 else (np.asarray(x).T @ self).T

    def extended_product(self, x) -> np.ndarray:
        """K x with the products and sums in extended precision (np.longdouble: a 64-bit
        significand on x86-64, unit round-off 5.4e-20), as np.longdouble. For a residual K u - f
        or a Rayleigh quotient v^T K v whose terms cancel (a clamped end's reaction, the smallest
        eigenvalue of an ill-conditioned block): in working precision their round-off is eps times
        |K| |x|, so they vary with the factorization that produced u or v. The default (an
        operator known only by its products: matrix-free, distributed) is the working-precision
        product; where np.longdouble is double the same holds."""
        return np.asarray(self @ x, dtype=np.longdouble)

    def galerkin(self, P: LevelOperator, KP: LevelOperator | None = None, block_size: int = 1,
                 tiles: np.ndarray | None = None) -> LevelOperator:
        """Symmetric P^T K P (each backend: linalg/local.py, linalg/petsc_operator.py); `block_size`:
        the DOFs per node, for a backend whose kernel uses node blocks."""
        raise NotImplementedError

    def local_entries(self, comm, block_size: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This rank's rows of a matrix held whole on every process (node ranges of `comm`)."""
        import scipy.sparse as sp

        from peri_cg.linalg.petsc import node_range

        first, stop = (b * block_size for b in node_range(self.n // block_size, comm))
        rows = sp.coo_matrix(self.dense_rows(np.arange(first, stop)) if not self.stored else self.array[first:stop])
        keep = rows.data != 0
        return rows.row[keep] + first, rows.col[keep], rows.data[keep]

    def norm_inf(self) -> float:
        return float(self.scaled_abs_row_sums(np.ones(self.n)).max()) if self.n else 0.0

    def destroy(self) -> None:
        """Free the storage now (a distributed Mat); a no-op on one process."""

    def __rmatmul__(self, x):
        return np.asarray(x) @ self.array

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.shape[0]} x {self.shape[1]}, {self.nonzeros} nonzeros)"
