"""The cost model of docs/scaling.md: stage costs fitted as c N^p, and scaled to a cluster.

Used by benchmarks/scaling.py (the replicated route) and benchmarks/distributed_scaling.py (the
distributed one). A record is one worker's JSON: ``dofs``, and per stage ``seconds`` and
``own_mb`` (per rank, the largest over the ranks).

* `fit(records, stages, key)`: per stage (p, c) of key = c N^p (np.polyfit in log-log), from
  1-rank records of several sizes.
* `halo_fraction(n, dim, width)`: ghost nodes over owned nodes of a square / cube subdomain.
* `split_by_ranks(one, two)`: the part of a stage every rank does whole and the part that divides,
  from its costs on 1 and 2 ranks (a stage of "mixed" kind).
* `per_rank(...)`: a stage's time and memory per rank at CLUSTER["N"] DOFs on CLUSTER["ranks"]
  ranks, scaled from a measured size by its asymptotic law (LAWS), under the assumptions listed
  in docs/scaling.md: local stages weakly scaled over owned + halo nodes, the global sparse
  factorizations (MUMPS) at a parallel efficiency, and replicated stages whole on every rank.
"""
from __future__ import annotations

import numpy as np

# The cluster of the extrapolation and its assumptions (docs/scaling.md discusses them).
CLUSTER = {"N": 1e8, "ranks": 1024, "bandwidth": 10e9, "latency": 2e-6, "mumps_efficiency": 0.1,
           "mumps_memory_efficiency": 0.5, "halo": {2: 3, 3: 2}, "patch_halo": {2: 9, 3: 6}}

# Asymptotic (time, memory) exponents in N of a MUMPS factorization of a global matrix: nested
# dissection (George 1973: 2D N^1.5 flops and N log N fill, taken as N^1.1; 3D N^2 and N^4/3).
# Every other stage is linear (fixed horizon, patch radius and iteration count).
FACTORIZATION_LAWS = {2: (1.5, 1.1), 3: (2.0, 4 / 3)}


def fit(records: list[dict], stages: list[str], key: str) -> dict:
    """Per stage: (p, c) of key = c N^p (N DOFs) from the records (1-rank runs of several sizes)."""
    N = np.array([r["dofs"] for r in records], float)
    out = {}
    for name in stages:
        y = np.array([max(r["stages"][name][key] if key == "seconds" else max(r["stages"][name][key]), 1e-4)
                      for r in records])
        p, logc = np.polyfit(np.log(N), np.log(y), 1)
        out[name] = (float(p), float(np.exp(logc)))
    return out


def halo_fraction(n_local_nodes: float, dim: int, width: float) -> float:
    """Ghost nodes over owned nodes of a square / cube subdomain of n nodes, halo `width` nodes."""
    side = n_local_nodes ** (1.0 / dim)
    return ((side + 2 * width) ** dim - side**dim) / side**dim


def message_seconds(dim: int) -> tuple[float, float, float, float]:
    """(halo fraction for the horizon, for the patches, MB per rank per mat-vec, seconds per
    halo exchange) of a square / cube subdomain of the cluster's DOFs per rank."""
    c = CLUSTER
    nodes = c["N"] / dim / c["ranks"]
    halo, patch_halo = halo_fraction(nodes, dim, c["halo"][dim]), halo_fraction(nodes, dim, c["patch_halo"][dim])
    ghost_bytes = halo * nodes * dim * 8
    return halo, patch_halo, ghost_bytes / 1e6, ghost_bytes / c["bandwidth"] + 3**dim * c["latency"]


def per_rank(kind: str, seconds: float, gb: float, n0: float, dim: int, patches: bool = False) -> tuple[float, float]:
    """(seconds, GB) per rank at CLUSTER["N"] on CLUSTER["ranks"] of a stage measured at n0 DOFs
    (on one rank). `kind`: "local" (weakly scaled, owned + halo nodes; `patches`: the patch halo),
    "factorization" (a global MUMPS factorization at the parallel efficiencies), or "replicated"
    (the whole stage on every rank)."""
    c = CLUSTER
    N, p = c["N"], c["ranks"]
    halo, patch_halo, _, _ = message_seconds(dim)
    if kind == "factorization":
        qt, qm = FACTORIZATION_LAWS[dim]
        return (seconds * (N / n0) ** qt / (c["mumps_efficiency"] * p),
                gb * (N / n0) ** qm / (c["mumps_memory_efficiency"] * p))
    if kind == "replicated":
        return seconds * N / n0, gb * N / n0
    extra = 1 + (patch_halo if patches else halo)
    return seconds * N / p / n0 * extra, gb * N / p / n0 * extra


def split_by_ranks(one: float, two: float) -> tuple[float, float]:
    """(replicated a, divided b) of a cost measured on 1 and 2 ranks, one = a + b and two = a + b / 2,
    each part kept within [0, one]."""
    a = min(max(2.0 * two - one, 0.0), one)
    return a, one - a
