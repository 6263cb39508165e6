"""A hierarchy cache that proves itself: checked from its header, keyed by the model, probed against K^0.

* `check_header(path, n0, dof, levels)` reads the zip directory and every array's ``.npy`` header
  (`numpy.lib.format.read_array_header_*`: a few hundred bytes of each member, whatever its
  compression) before anything is decompressed, and refuses an archive whose arrays do not fit the
  model: a level count other than the scene's, node sets or volumes of another length than the
  level's nodes, operators of another shape than the level's DOFs, object arrays, or sizes above
  what the model implies (a dense n0-DOF square per level, a level-0 CSR of at most n0^2 entries).
* `model_key(model, K0)` hashes what the hierarchy was built from: the body's points, volumes and
  materials, the bonds, the laws and K^0's CSR arrays; the cache stores it and a run compares it
  with its own.
* `check_selection(levels, selection)`: the node sets and volumes are the scene's own selection.
* `probe(hierarchy, K0, seed)` checks that level 0 holds K^0 itself (its CSR arrays), then each
  built coarse level against K^0 with a random vector v:
  for the exact method K^m v = (K^0 S v)_c (S v the cached transfer's prolongation, one level-0
  solve per level; c the level's DOFs within level 0), for a Galerkin method (localized)
  K^m v = P^T K^0 P v with the cached P (no solve), and a localized level's error_bound must be
  finite and >= 0. A tampered level (K scaled by 2) misses by O(1), round-off by about 1e-15.
  A Galerkin level's P itself is then verified by its method (`Coarsener.verify`: its identity
  rows, rigid motions and certificate recomputed from K^0), since the probe only shows K^m is
  the Galerkin product of the stored P.

Each returns None when the cache is fine, or the reason it is not (logged by the caller, which
then rebuilds).
"""
from __future__ import annotations

import hashlib
import re
import zipfile

import numpy as np
import scipy.sparse as sp
from numpy.lib import format as npy_format

from peri_cg.linalg.blocks import storage_problem

# A probe whose relative residual exceeds this rejects the level. Measured round-off: 4e-16 to
# 7e-16 on the seed's bar's exact levels at stiffness contrasts 10 to 1e8 (one solve with a fresh
# factorization of K_ff against MUMPS's Schur complement); a level perturbed by 1e-9 of its largest
# entry misses by more. A false rejection only rebuilds the level.
PROBE_TOLERANCE = 1e-12


def _headers(path) -> dict:
    """name -> (shape, dtype) of every array in the archive, from the .npy headers alone."""
    out = {}
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if not info.filename.endswith(".npy"):
                raise ValueError(f"member {info.filename!r} is not an array")
            with archive.open(info) as f:
                version = npy_format.read_magic(f)
                read = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}
                if version not in read:
                    raise ValueError(f"member {info.filename!r} has .npy version {version}")
                shape, _, dtype = read[version](f)
            out[info.filename[:-4]] = (tuple(int(s) for s in shape), np.dtype(dtype))
    return out


def check_header(path, n0: int, dof: int | None, levels: int | None) -> str | None:
    try:
        headers = _headers(path)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as error:
        return f"unreadable header ({type(error).__name__}: {error})"
    n_dofs = n0 * (dof or 3)
    for name, (shape, dtype) in headers.items():
        if dtype.hasobject:
            return f"array {name!r} holds Python objects"
        size = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if size > 8 * n_dofs * n_dofs + 1024:
            return (f"array {name!r} of shape {shape} ({size / 2**20:.0f} MB) is larger than any array a model "
                    f"of {n0} nodes implies")
    if "n_levels" not in headers:
        return "no level count"
    count = max((int(m.group(1)) + 1 for m in map(re.compile(r"level(\d+)/").match, headers) if m), default=0)
    if levels is not None and count != levels + 1:
        return f"it holds {count} levels, the scene has {levels + 1}"
    for m in range(count):
        p = f"level{m}/"
        nodes = headers.get(p + "nodes", ((-1,), None))[0]
        if len(nodes) != 1 or not 0 < nodes[0] <= n0 or (m == 0 and nodes[0] != n0):
            return f"level {m}'s node set has shape {nodes}, the body {n0} nodes"
        if headers.get(p + "volumes", ((None,),))[0] != nodes:
            return f"level {m}'s volumes do not match its {nodes[0]} nodes"
        n_m = nodes[0] * (dof or 1)
        if p + "K" in headers and dof is not None and headers[p + "K"][0] != (n_m, n_m):
            return f"level {m}'s operator has shape {headers[p + 'K'][0]}, the level {n_m} DOFs"
        if p + "K_indptr" in headers and dof is not None and headers[p + "K_indptr"][0] != (n_m + 1,):
            return f"level {m}'s sparse operator has {headers[p + 'K_indptr'][0]} row pointers for {n_m} DOFs"
    return None


def check_contents(levels, dof: int | None) -> str | None:
    """Values the header cannot show: finite positive volumes, node indices in range and sorted,
    finite operators and stats (after the checksum held)."""
    n0 = levels[0].n_nodes
    for lev in levels:
        if not np.all(np.isfinite(lev.volumes)) or not np.all(lev.volumes > 0):
            return f"level {lev.index} has non-finite or non-positive volumes"
        nodes = np.asarray(lev.nodes)
        if nodes.size and (nodes.min() < 0 or nodes.max() >= n0 or np.any(np.diff(nodes) <= 0)):
            return f"level {lev.index}'s node indices are not sorted level-0 nodes"
        if dof is not None and lev.dof != dof:
            return f"level {lev.index} has {lev.dof} DOFs per node, the model {dof}"
        if lev.operator is not None:
            problem = storage_problem(lev.operator.array)
            if problem == "not finite":
                return f"level {lev.index}'s operator is not finite"
            if problem:
                return f"level {lev.index}'s sparse operator has {problem}"
        bound = lev.stats.get("error_bound") if lev.stats else None
        if bound is not None and not (np.isfinite(bound) and bound >= 0):
            return f"level {lev.index}'s error_bound {bound} is not finite and >= 0"
    return None


def check_selection(levels, selection) -> str | None:
    """The stored node sets and volumes against the scene's own selection (recomputed: cheap
    against any level's build): a file's volumes or nodes are never taken on trust."""
    if len(selection) != len(levels):
        return f"it holds {len(levels)} levels, the scene's selection {len(selection)}"
    for lev, (nodes, volumes) in zip(levels, selection):
        if len(lev.nodes) != len(nodes) or np.any(np.asarray(lev.nodes) != nodes):
            return f"level {lev.index}'s node set is not the scene's selection"
        if not np.allclose(lev.volumes, volumes, rtol=1e-12, atol=0.0):
            worst = float(np.max(np.abs(np.asarray(lev.volumes) - volumes) / np.abs(volumes)))
            return f"level {lev.index}'s volumes differ from the scene's selection (relative {worst:.1e})"
    return None


def csr_digest(K, digest=None):
    K = sp.csr_matrix(K)
    K.sort_indices()
    digest = digest or hashlib.sha256()
    for array in (K.indptr.astype(np.int64), K.indices.astype(np.int64), K.data.astype(float),
                  np.asarray(K.shape, dtype=np.int64)):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest


def model_key(model, K0) -> str:
    """SHA-256 of the body, bonds, laws and K^0 (its CSR arrays)."""
    body, bonds = model.body, model.bonds
    digest = hashlib.sha256()
    for array in (body.points, body.volumes, body.material, bonds.pairs, bonds.weights):
        digest.update(np.ascontiguousarray(array, dtype=float).tobytes())
    digest.update(repr((sorted((k, repr(v)) for k, v in model.materials.items()), model.mixing,
                        float(bonds.horizon))).encode())
    return csr_digest(K0, digest).hexdigest()


def probe(hierarchy, K0, seed: int) -> str | None:
    """The first built coarse level that misses the exact relation with K^0 (see the module)."""
    rng = np.random.default_rng(seed)
    level0 = hierarchy.levels[0]
    K = level0.operator.array if level0.operator is not None else None
    if K is None or csr_digest(sp.csr_matrix(K)).digest() != csr_digest(K0).digest():
        return "level 0's operator is not the model's K^0"
    exact = hierarchy.method.name == "exact"
    for lev in hierarchy.levels[1:]:
        if lev.operator is None:
            continue
        v = rng.standard_normal(lev.n_dofs)
        transfer = hierarchy.transfer(lev.index, 0)
        try:
            fine = K0 @ transfer.prolong(v)
            expected = fine[level0.dofs(level0.local(lev.nodes))] if exact else transfer.restrict(fine)
        finally:
            if exact and hasattr(transfer, "release"):
                transfer.release()  # one factorization per probe, not held for the run
        got = lev.operator @ v
        scale = max(np.linalg.norm(expected), np.linalg.norm(got), 1e-300)
        residual = float(np.linalg.norm(got - expected) / scale)
        if not residual <= PROBE_TOLERANCE:
            return (f"level {lev.index}'s operator does not match K^0 (random probe: relative residual "
                    f"{residual:.1e} > {PROBE_TOLERANCE:.0e})")
    return None
