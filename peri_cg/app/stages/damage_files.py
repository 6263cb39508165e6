"""The files of the damage stage (app/stages/damage.py), each written atomically by rank 0.

    damage_curve.json/.csv   one row per solve: increment, iteration, load factor, displacement and load
                             of the monitored boundary, bonds broken so far, equilibrium (no bond above s0)
    damage_curve.png         load against displacement: every solve (the drops at fixed displacement are
                             the re-solves of an increment), the equilibrium points joined
    damage_bonds.json/.csv   every broken bond in the order broken: index, end nodes and their
                             coordinates, increment, iteration, its stretch and s0
    damage/damage_<n>.vtu    displacement, damage (fraction of each node's bonds broken) and material at the
                             end of increment n; damage.pvd the ParaView series (timestep = increment)
    damage_crack.png         the body's nodes coloured by damage, the broken bonds drawn over it and the scene's
                             [[crack]] segments in black (1D: damage along x)
"""
from __future__ import annotations

import io as _io

import numpy as np

COLUMNS = ("increment", "iteration", "factor", "displacement", "load", "broken", "equilibrium")
BOND_COLUMNS = ("bond", "i", "k", "increment", "iteration", "stretch", "critical_stretch")


def csv_text(rows: list[dict], columns) -> str:
    out = _io.StringIO()
    out.write(",".join(columns) + "\n")
    for r in rows:
        out.write(",".join(repr(r[c]) if isinstance(r[c], float) else str(r[c]).lower() if isinstance(r[c], bool)
                           else str(r[c]) for c in columns) + "\n")
    return out.getvalue()


def write_outputs(context, bondset, result) -> list[str]:
    from peri_cg.files import cache as io

    body = bondset.body
    points = body.points
    bonds = []
    for r in result.broken:
        row = dict(r)
        row["x_i"], row["x_k"] = points[r["i"]].tolist(), points[r["k"]].tolist()
        bonds.append(row)
    names = []

    def write(name, writer):
        context.write(name, writer)
        names.append(name)

    write("damage_curve.json", lambda path: io.atomic_json(path, {"monitor": result.monitor, "rows": result.curve}))
    write("damage_curve.csv", lambda path: io.atomic_text(path, csv_text(result.curve, COLUMNS)))
    write("damage_bonds.json", lambda path: io.atomic_json(path, bonds))
    write("damage_bonds.csv", lambda path: io.atomic_text(path, csv_text(result.broken, BOND_COLUMNS)))
    entries = []
    for n, u, damage in result.frames:
        name = f"damage/damage_{n:04d}.vtu"
        data = {"displacement": u, "damage": damage, "material": body.material}
        write(name, lambda path, data=data: io.write_vtu(path, points, data))
        entries.append((n, name))
    write("damage.pvd", lambda path: io.write_pvd(path, entries))
    write("damage_curve.png", lambda path: curve_figure(result, path))
    cracks = getattr(context.model, "cracks", [])
    write("damage_crack.png", lambda path: crack_figure(bondset, result, path, context.scene.name, cracks))
    return names


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str) -> None:
    from peri_cg.files.cache import atomic_write

    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    finally:
        plt.close(fig)


def curve_figure(result, path: str) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    d = np.array([c["displacement"] for c in result.curve])
    f = np.array([c["load"] for c in result.curve])
    eq = np.array([c["equilibrium"] for c in result.curve], dtype=bool)
    ax.plot(d, f, "-", color="0.6", lw=0.8, label="every solve")
    ax.plot(d[eq], f[eq], "o-", color="C0", ms=3, label="equilibrium (no bond above s0)")
    m = result.monitor
    ax.set_xlabel(f"displacement of '{m['condition']}', component {m['component']} [m]")
    ax.set_ylabel(f"load on '{m['condition']}', component {m['component']} [N]")
    ax.set_title(f"load-displacement: {len(result.broken)} bonds broken, {result.solves} solves"
                 + (" (incomplete)" if not result.complete else ""), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(plt, fig, path)


def crack_figure(bondset, result, path: str, title: str, cracks=()) -> None:
    """The damage of every node, the broken bonds (red) and the scene's own 2D cracks (black)."""
    from matplotlib.collections import LineCollection

    plt = _pyplot()
    body = bondset.body
    damage = bondset.damage()
    p = body.points
    if body.dim == 1:
        fig, ax = plt.subplots(figsize=(7.0, 2.6))
        ax.plot(p[:, 0], damage, ".-", ms=3)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("damage (bonds broken)")
    else:
        span = np.ptp(p[:, :2], axis=0)
        width = 7.0
        fig, ax = plt.subplots(figsize=(width, max(2.0, min(7.0, width * span[1] / max(span[0], 1e-300) + 0.8))))
        size = max(0.3, 3000.0 / body.n_nodes)
        hit = damage > 0
        ax.scatter(p[~hit, 0], p[~hit, 1], s=size, color="0.75", linewidths=0)
        art = ax.scatter(p[hit, 0], p[hit, 1], c=damage[hit], s=4 * size, cmap="viridis", vmin=0.0,
                         vmax=max(0.5, float(damage.max())), linewidths=0, zorder=3)
        broken = bondset.bonds.pairs[~bondset.intact]
        if len(broken):
            ax.add_collection(LineCollection(np.stack([p[broken[:, 0], :2], p[broken[:, 1], :2]], axis=1),
                                             colors="red", linewidths=0.3, alpha=0.35, zorder=2))
        for crack in cracks:
            if hasattr(crack, "a") and hasattr(crack, "b"):
                ax.plot([crack.a[0], crack.b[0]], [crack.a[1], crack.b[1]], "k-", lw=1.5, zorder=4)
        fig.colorbar(art, ax=ax, label="damage (fraction of bonds broken)")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    what = "damage along the bar" if body.dim == 1 else "crack path: broken bonds red, the scene's cracks black"
    ax.set_title(f"{title}: {len(result.broken)} broken bonds; {what}", fontsize=9)
    _save(plt, fig, path)
