"""Stage nonlinear: the geometrically nonlinear Newton solve of the scene's [nonlinear] section (issue 23
section 4; the model and the solver: docs/nonlinear.md), at level 0 and with every Newton step on a
re-coarsened tangent.

`read(scene)` checks the section's values for make_plan (app/plan.py), so `check` and `run` refuse
the same scenes with the same one-line error, and returns the plan's `nonlinear` settings (None
without the section):

    steps = N                  load steps: at step j the scene's boundary values times j/N (required)
    tolerance = 1e-10          Newton's relative residual (free DOFs over the reactions' or the load's norm)
    max_iterations = 25        Newton iterations per load step; past them the level's run stops, its
                               converged steps kept and written, incomplete
    line_search = false        backtracking on the potential (solvers/newton.py)
    levels = [0]               the levels Newton runs on: 0 factors the tangent T_ff at every iteration;
                               m > 0 re-coarsens the tangent at every iteration with the exact method
                               (level m of the body's exact hierarchy, refined to level 0). Level 0 always
                               runs, first: the reference of the agreement max|u_m - u_0| / max|u_0|

The stage runs solvers.newton.newton on the model's level-0 body, bonds (after the scene's cracks),
materials and problem for each level and writes its files (app/stages/nonlinear_files.py);
report.json's "nonlinear" holds the settings and a row per level, and report.md gets its table
(`markdown`).
"""
from __future__ import annotations

import contextlib

import numpy as np
from threadpoolctl import threadpool_limits

from peri_cg.app.stages import base
from peri_cg.app.stages.base import Context, Remap, Stage
from peri_cg.errors import InputError, NumericalError

DEFAULTS = {"tolerance": 1e-10, "max_iterations": 25, "line_search": False, "levels": [0]}
TIMES = ("assemble", "coarsen", "solve", "refine")  # the seconds of a Newton iteration (newton.Iteration)
# A coarse level of at most this many DOFs solves its dense Cholesky on one BLAS thread: threads cost more
# than they give there (measured on the shipped cantilever's level 1, 208 DOFs, on 2 shared cores: 0.07-0.26 s
# a solve with OpenBLAS's threads, 0.001 s with one).
SMALL_DENSE = 2000


def read(scene) -> dict | None:
    """The [nonlinear] settings, checked (a SceneError naming the field and the fix), or None."""
    table = scene.data.get("nonlinear")
    if table is None:
        return None
    for j, material in enumerate(scene.section("material")):
        if material["law"] == "diffusion":
            raise scene.error(f"material[{j}].law", "a diffusion law is linear (its tangent is K at every state); "
                                                    "[nonlinear] is for solids: use law = \"bond_based\" or \"lps\", "
                                                    "or remove [nonlinear]")
    settings = dict(DEFAULTS, **table)
    if "steps" not in table:
        raise scene.error("nonlinear.steps", "missing; add steps = 5 (load steps up to the scene's boundary values)")
    for key, example in (("steps", 5), ("max_iterations", 25)):
        if isinstance(settings[key], bool) or settings[key] < 1:
            raise scene.error(f"nonlinear.{key}", f"must be an integer >= 1, got {settings[key]}; e.g. "
                                                  f"{key} = {example}")
    tolerance = settings["tolerance"]
    if not np.isfinite(tolerance) or not tolerance > 0:
        raise scene.error("nonlinear.tolerance", f"must be a positive finite number, got {tolerance!r}; e.g. "
                                                 f"tolerance = 1e-10")
    levels = settings["levels"]
    if not levels:
        raise scene.error("nonlinear.levels", "is empty; give the levels to run Newton on, e.g. levels = [0, 1]")
    for j, m in enumerate(levels):
        if not isinstance(m, int) or isinstance(m, bool) or m < 0:
            raise scene.error(f"nonlinear.levels[{j}]", f"must be an integer >= 0 (a level), got {m!r}; e.g. "
                                                        f"levels = [0, 1]")
        if m in levels[:j]:
            raise scene.error(f"nonlinear.levels[{j}]", f"level {m} is given twice; give each level once")
    if not scene.section("boundary"):
        raise scene.error("nonlinear", "needs a [[boundary]] problem to load; add a support and a displacement or "
                                       "force")
    return dict(settings, levels=[0] + sorted(m for m in levels if m > 0), given_levels=list(levels))


def level_field(settings: dict, m: int) -> tuple[str, str]:
    """(field, fix) of Newton level m's errors: the entry of nonlinear.levels that asked for it (level 0,
    run first whether asked or not: the section's levels)."""
    given = settings["given_levels"]
    field = f"nonlinear.levels[{given.index(m)}]" if m in given else "nonlinear.levels"
    return field, f"use a lower level in {field}"


def check_level(scene, plan, model, labels: np.ndarray) -> None:
    """`check`'s and the run's test of the deepest Newton level against the body (the node selection
    alone, with the problem's nodes kept, as solvers/newton.py coarsens)."""
    settings = getattr(plan, "nonlinear", None)
    if settings and max(settings["levels"]) > 0:
        deepest = max(settings["levels"])
        base.check_level(scene, model, deepest, model.problem.nodes_to_keep(), labels, *level_field(settings, deepest))


def level_dofs(model, m: int) -> int:
    """The DOFs of level m of the exact hierarchy Newton re-coarsens (the node selection alone)."""
    from peri_cg.coarsening.selection import level_nodes
    from peri_cg.model.bonds import components

    if m == 0:
        return model.body.n_nodes * model.dof
    labels = components(model.body.n_nodes, model.bonds)[1]
    return len(level_nodes(model.body, m, model.problem.nodes_to_keep(), labels, model.dof)[m][0]) * model.dof


def level_record(result, m: int, dofs: int, reference=None) -> dict:
    """report.json's row of one level's Newton run (`reference`: level 0's NewtonResult, for m > 0)."""
    iterations = result.iterations
    steps_tried = sorted({it.step for it in iterations})
    mean = {name: float(np.mean([getattr(it, f"{name}_seconds") for it in iterations])) if iterations else 0.0
            for name in TIMES}
    record = {"level": m, "dofs": dofs, "complete": result.complete, "load_factors": list(result.load_factors),
              "residuals": list(result.residuals),
              "iterations_per_step": [len(result.iterations_of(step)) for step in steps_tried],
              "iterations": len(iterations),
              "seconds": float(sum(getattr(it, f"{name}_seconds") for it in iterations for name in TIMES)),
              "mean_seconds": mean,
              "max_abs_displacement": float(np.abs(result.u).max()),
              "forces": {name: np.asarray(f).tolist() for name, f in (result.forces[-1] if result.forces else {}).items()}}
    if reference is not None:
        level0 = reference.iterations
        step0 = float(np.mean([it.solve_seconds for it in level0])) if level0 else 0.0
        record["level0_step_seconds"] = step0
        record["recoarsen_vs_level0_step"] = mean["coarsen"] / step0 if step0 > 0 else None
        record["same_iterations"] = [(it.step, it.iteration) for it in iterations] == \
                                    [(it.step, it.iteration) for it in level0]
        both = result.complete and reference.complete
        scale = float(np.abs(reference.u).max())
        record["agreement"] = (float(np.abs(result.u - reference.u).max()) / scale if both and scale > 0 else None)
    return record


def run_nonlinear(context: Context) -> None:
    from peri_cg.app.stages.nonlinear_files import write_outputs
    from peri_cg.solvers.newton import newton

    scene, model, settings = context.scene, context.model, context.plan.nonlinear
    if context.comm.getSize() > 1:
        raise scene.error("nonlinear", f"the Newton solve runs on one process ({context.comm.getSize()} here); run "
                                       f"without mpiexec")
    results, rows = {}, []
    for m in settings["levels"]:
        try:
            dofs = level_dofs(model, m)
            with (threadpool_limits(1, user_api="blas") if 0 < dofs <= SMALL_DENSE and m > 0
                  else contextlib.nullcontext()):
                result = newton(model.body, model.bonds, model.materials, model.problem, steps=settings["steps"],
                                tolerance=settings["tolerance"], max_iterations=settings["max_iterations"],
                                line_search=settings["line_search"], levels=m, mixing=model.mixing,
                                prefix=f"nonlinear{m}_")
        except InputError as error:
            raise base.level_error(scene, error, *level_field(settings, m)) from None
        results[m] = result
        rows.append(level_record(result, m, dofs, results[0] if m > 0 else None))
        if not result.complete:
            step = len(result.load_factors) + 1
            last = result.iterations_of(step)
            context.warn(f"nonlinear: level {m}: load step {step} of {settings['steps']} did not converge in "
                         f"{settings['max_iterations']} Newton iterations (relative residual "
                         f"{last[-1].residual if last else float('nan'):.3g}); the {len(result.load_factors)} converged "
                         f"steps are written; raise nonlinear.max_iterations or use more nonlinear.steps (smaller "
                         f"load steps)")
    record = {key: settings[key] for key in ("steps", "tolerance", "max_iterations", "line_search")}
    record.update(levels=settings["levels"], complete=all(r["complete"] for r in rows), rows=rows)
    record["files"] = write_outputs(context, results)
    context.nonlinear = record


def markdown(report: dict) -> list[str]:
    """report.md's nonlinear section: one row per level."""
    d = report.get("nonlinear")
    if not d:
        return []

    def number(value, form=".3g"):
        return "–" if value is None else format(value, form)

    lines = ["", f"Nonlinear (geometrically nonlinear Newton, {d['steps']} load steps, tolerance {d['tolerance']:g}"
                 f"{', line search' if d['line_search'] else ''}; nonlinear_iterations.csv/.json, nonlinear.pvd, "
                 "nonlinear_convergence.png; seconds are means per Newton iteration):", "",
             "| level | DOFs | complete | steps converged | iterations per step | final residual | assemble s | "
             "re-coarsen s | solve s | refine s | re-coarsening / level-0 step | max rel du vs level 0 |",
             "|---|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in d["rows"]:
        t = r["mean_seconds"]
        lines.append(f"| {r['level']} | {r['dofs']} | {'yes' if r['complete'] else 'NO (state so far written)'} | "
                     f"{len(r['load_factors'])} / {d['steps']} | {', '.join(map(str, r['iterations_per_step']))} | "
                     f"{number(r['residuals'][-1] if r['residuals'] else None, '.2e')} | {t['assemble']:.4f} | "
                     f"{t['coarsen']:.4f} | {t['solve']:.4f} | {t['refine']:.4f} | "
                     f"{number(r.get('recoarsen_vs_level0_step'))} | {number(r.get('agreement'), '.2e')} |")
    return lines


NONLINEAR = Stage("nonlinear", run_nonlinear, wanted=lambda plan: getattr(plan, "nonlinear", None) is not None,
                  needs=("model",), provides=("nonlinear",), writes=("nonlinear",),
                  errors=(Remap(InputError, "nonlinear"), Remap(NumericalError, "nonlinear",
                                                                "; use more nonlinear.steps (smaller load steps)")))
