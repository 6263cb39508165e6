"""Memory and time of a run's stages, estimated from the sizes before anything is spent.

`body_bytes(n, dim, horizon_over_spacing)` is checked before a grid body is allocated (a body too
large is refused from its node count alone); `estimates(plan, model, sizes, method)` gives each
stage's bytes and seconds from the level-0 nodes, bonds and DOFs, each level's DOFs and the
coarsening method's own `estimate(n0, nonzeros0, n_m, dim)` (coarsening/base.py); `guard` refuses
a run whose memory does not fit MemAvailable (/proc/meminfo), naming the first stage that does
not fit and the remedy. The numbers and the rates they assume are in docs/sizing.md.
"""
from __future__ import annotations

import math

from peri_cg.errors import InputError

# Sustained rate of the dense and sparse kernels (MUMPS, LAPACK) the estimates' flops run at,
# calibrated on the demo (docs/sizing.md): the times are rough, within a small factor.
FLOPS_PER_SECOND = 1.0e10
# Bytes per bond of the model stage (pairs, lengths, weights, volumes: about 6 arrays of 8 bytes) and
# per node (points, volumes, materials, the neighbour search's tree).
BOND_BYTES, NODE_BYTES = 64, 120
# The share of MemAvailable a run may plan to use.
USABLE = 0.8


class ResourceError(InputError):
    """A run would not fit the machine: the message names the stage, the need and the remedy."""


def available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo, in bytes (None where there is no /proc)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def bonds_per_node(dim: int, horizon_over_spacing: float) -> float:
    """Nodes within a horizon of delta = r h on a grid: the ball's volume in cells."""
    r = max(float(horizon_over_spacing), 1.0)
    return {1: 2 * r, 2: math.pi * r * r, 3: 4.0 / 3.0 * math.pi * r**3}[dim]


def body_bytes(n_nodes: float, dim: int, horizon_over_spacing: float) -> float:
    return n_nodes * (NODE_BYTES + BOND_BYTES * bonds_per_node(dim, horizon_over_spacing))


def check_body(n_nodes: float, dim: int, horizon_over_spacing: float, field: str = "body") -> None:
    """ResourceError before allocating a body whose nodes and bonds alone exceed the free memory."""
    need, free = body_bytes(n_nodes, dim, horizon_over_spacing), available_bytes()
    if free is not None and need > USABLE * free:
        raise ResourceError(f"{n_nodes:.3g} nodes with their bonds need about {_size(need)}, more than the "
                            f"{_size(free)} of free memory; use a larger body.spacing or a smaller body.extent",
                            field=field)


def estimates(plan, model, sizes: list[int], method, n_bonds: int | None = None) -> list[dict]:
    """[{stage, bytes, seconds}] of the model, assemble, coarsen (per built level) and solve stages
    (all ranks together: on one machine they share its memory); `n_bonds` default: the model's."""
    dof, dim = model.dof, model.body.dim
    n_bonds = model.bonds.n_bonds if n_bonds is None else n_bonds
    n0 = model.body.n_nodes * dof
    nonzeros0 = (model.body.n_nodes + 2 * n_bonds) * dof * dof
    rows = [{"stage": "model", "bytes": body_bytes(model.body.n_nodes, dim, 0) + BOND_BYTES * n_bonds,
             "flops": 50.0 * n_bonds},
            {"stage": "assemble", "bytes": 2 * 12.0 * nonzeros0, "flops": 100.0 * n_bonds * dof * dof}]
    for m in plan.operator_levels:
        if m > 0:
            e = method.estimate(n0, nonzeros0, sizes[m] * dof, dim)
            rows.append({"stage": f"coarsen level {m}", "bytes": float(e["bytes"]), "flops": float(e["flops"])})
    for m in plan.solve_levels:
        n_m = sizes[m] * dof
        if m == 0:  # a sparse factorization: fill and work of nested dissection
            fill = 8.0 if dim <= 2 else 40.0
            rows.append({"stage": "solve level 0", "bytes": 12.0 * nonzeros0 * fill,
                         "flops": 2500.0 * n0 ** (1.5 if dim <= 2 else 2.0)})
        else:  # the level's factor, as its method stores the level (its operator counts with coarsen)
            e = method.solve_estimate(n0, nonzeros0, n_m, dim)
            rows.append({"stage": f"solve level {m}", "bytes": float(e["bytes"]), "flops": float(e["flops"])})
    for row in rows:
        row["seconds"] = row.pop("flops") / FLOPS_PER_SECOND
    return rows


def guard(rows: list[dict]) -> None:
    """ResourceError naming the first stage at which the memory held so far exceeds the usable share of
    MemAvailable (the model, K^0 and the built levels are held for the whole run; a solve's factor
    only during the solve)."""
    free = available_bytes()
    if free is None:
        return
    held = 0.0
    for row in rows:
        transient = row["stage"].startswith("solve")
        need = held + row["bytes"]
        if need > USABLE * free:
            raise ResourceError(f"stage {row['stage']!r} would need about {_size(need)} in all, more than the "
                                f"{_size(free)} of free memory; remedy: fewer coarsening levels or fewer solve "
                                f"levels, a coarser localized tolerance (coarsening.tolerance), method = "
                                f"'localized', or a larger spacing", field="coarsening")
        if not transient:
            held = need


def format_estimates(rows: list[dict]) -> list[str]:
    total = sum(r["bytes"] for r in rows)
    return ([f"  {r['stage']:<18} about {_size(r['bytes']):>9}, {r['seconds']:.2g} s" for r in rows]
            + [f"  {'(all stages)':<18} about {_size(total):>9} of {_size(available_bytes() or 0)} free, "
               f"{sum(r['seconds'] for r in rows):.2g} s"])


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} TB"
