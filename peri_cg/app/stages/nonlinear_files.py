"""The files of the nonlinear stage (app/stages/nonlinear.py), each written atomically by rank 0.

    nonlinear_iterations.json/.csv   one row per Newton iteration per level: level, load step, iteration,
                                     the relative residual before it, the step length, and its seconds
                                     (assemble, coarsen, solve, refine; solvers/newton.py Iteration)
    nonlinear/nonlinear_<j>.vtu      level 0's displacement (and material) at the end of load step j;
                                     nonlinear.pvd the ParaView series (timestep = load factor)
    nonlinear_convergence.png        relative residual against the iteration, log scale, one line per
                                     level and load step (the residual after the last iteration included)
"""
from __future__ import annotations

import dataclasses

from peri_cg.app.stages.damage_files import csv_text

COLUMNS = ("level", "step", "iteration", "residual", "alpha", "assemble_seconds", "coarsen_seconds", "solve_seconds",
           "refine_seconds")


def iteration_rows(results: dict) -> list[dict]:
    """One row per Newton iteration of every level (level 0 first)."""
    return [dict(level=m, **dataclasses.asdict(it)) for m, result in results.items() for it in result.iterations]


def histories(result) -> dict[int, list[float]]:
    """step -> the relative residuals of its iterations, with the converged residual after the last one."""
    out = {}
    for step in sorted({it.step for it in result.iterations}):
        out[step] = [it.residual for it in result.iterations_of(step)]
        if step <= len(result.residuals):
            out[step].append(result.residuals[step - 1])
    return out


def write_outputs(context, results: dict) -> list[str]:
    from peri_cg.files import cache as io

    body = context.model.body
    rows = iteration_rows(results)
    names = []

    def write(name, writer):
        context.write(name, writer)
        names.append(name)

    write("nonlinear_iterations.json", lambda path: io.atomic_json(path, {"columns": list(COLUMNS), "rows": rows}))
    write("nonlinear_iterations.csv", lambda path: io.atomic_text(path, csv_text(rows, COLUMNS)))
    entries = []
    for j, (factor, u) in enumerate(zip(results[0].load_factors, results[0].displacements), start=1):
        name = f"nonlinear/nonlinear_{j:04d}.vtu"
        data = {"displacement": u, "material": body.material}
        write(name, lambda path, data=data: io.write_vtu(path, body.points, data))
        entries.append((factor, name))
    write("nonlinear.pvd", lambda path: io.write_pvd(path, entries))
    write("nonlinear_convergence.png", lambda path: convergence_figure(results, context.plan.nonlinear, path,
                                                                       context.scene.name))
    return names


def convergence_figure(results: dict, settings: dict, path: str, title: str) -> None:
    """Relative residual (log scale) against the Newton iteration of each load step: a colour per
    step, a line style and marker per level (level 0 solid, thicker, larger markers; a re-coarsened
    level that takes level 0's iterates lies on it); iteration 0 is the converged state of the step
    before (0 at the first: drawn at 1e-16), the tolerance dotted; the legend right of the axes."""
    from matplotlib.ticker import MaxNLocator

    from peri_cg.app.plot import LEVEL_LINES, _figure, _save, outside_legend

    plt, fig, (ax,) = _figure(1, height=3.6, width=8.5)
    markers = "osD^v<>"
    for m, result in results.items():
        for step, history in histories(result).items():
            ax.semilogy(range(len(history)), [max(r, 1e-16) for r in history], marker=markers[m % len(markers)],
                        ms=5 if m == 0 else 3, color=f"C{(step - 1) % 10}",
                        linestyle=LEVEL_LINES[min(m, len(LEVEL_LINES) - 1)], linewidth=1.8 if m == 0 else 1.0,
                        label=f"level {m}, step {step}")
    ax.axhline(settings["tolerance"], color="0.4", linestyle=":", linewidth=1.0, label="tolerance")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("Newton iteration in the load step [-]")
    ax.set_ylabel("relative residual |R_free| / max(|R_fixed|, |f|) [-]")
    ax.set_title(f"{title}: Newton convergence, {settings['steps']} load steps, levels {settings['levels']}",
                 fontsize=9)
    ax.grid(alpha=0.3, which="both")
    outside_legend(ax, ncol=1 + sum(len(r.load_factors) + 1 for r in results.values()) // 24)
    _save(plt, fig, path)
