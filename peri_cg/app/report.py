"""The report of a run: `collect` makes report.json's dict from what the stages found, `markdown`
renders report.md from it, one function per section (docs/scenes.md describes both)."""
from __future__ import annotations

import dataclasses

import numpy as np


def collect(context) -> dict:
    """report.json: the scene, versions, model, stages, levels and what the outputs asked for."""
    from petsc4py import PETSc

    from peri_cg.app.environment import environment

    scene, model, hierarchy = context.scene, context.model, context.hierarchy
    levels = [level_record(context, lev) for lev in hierarchy.levels]
    break_even(levels)
    exact = [f"level {r['level']}: built exact: {r['exact_level']}" for r in levels if r.get("exact_level")] + [
        f"level {r['level']}: localized on the distributed route, but one process would build it exact (so a serial run "
        f"differs by this level's approximation): {r['exact_on_one_process']}" for r in levels
        if r.get("exact_on_one_process")]
    notes = list(context.notes) + denser_notes(levels) + exact + break_even_notes(levels)
    physics = getattr(model, "physics", "solid")
    return {
        "scene": scene.name, "source": scene.source, "scene_sha256": scene.digest,
        "versions": environment(), "ranks": context.comm.getSize(),
        "petsc_options": PETSc.Options().getAll(),
        "model": {"nodes": model.body.n_nodes, "bonds": context.n_bonds, "dof": model.dof,
                  "horizon": model.horizon, "dimension": model.body.dim, "physics": physics,
                  "field": words(physics)["field"], "end_forces": words(physics)["end"]},
        "parallel": {"route": context.plan.route, "rows_per_rank": rows_per_rank(context)},
        "stages": [dataclasses.asdict(s) for s in context.records],
        "estimates": context.estimates,
        "levels": levels,
        "invariance": invariance_summary(levels, context.plan),
        "refine": context.refine_record,
        "error_vs_runtime": context.error_vs_runtime,
        "recommendation": context.recommendation,
        "dynamics": context.dynamics,
        "damage": context.damage,
        "nonlinear": context.nonlinear,
        "coarsening": hierarchy.method.describe(),
        "counts": dict(hierarchy.counts),
        "warnings": list(context.warnings) + [w for w in getattr(model, "deprecated", ()) if w not in context.warnings],
        "notes": notes,
        "files": sorted(set(context.files) | {"report.json", "report.md"}),
    }


def words(physics: str) -> dict:
    """The words of a physics ("solid", "diffusion"): app/words.py WORDS. report.json keeps its keys
    for every physics (`end_forces` holds a diffusion scene's heat rates, `max_abs_displacement` its
    largest |T|); its `model.physics`, `model.field` and `model.end_forces` say what they measure,
    and report.md speaks the physics' words."""
    from peri_cg.app.words import WORDS

    return WORDS.get(physics, WORDS["solid"])


def _words(report: dict) -> dict:
    return words((report.get("model") or {}).get("physics", "solid"))


def rows_per_rank(context) -> list[int] | None:
    """The rows of K^0 each rank holds on the distributed route (None on the replicated one: all)."""
    if context.plan.route != "distributed":
        return None
    first, stop = context.hierarchy.levels[0].operator.mat.getOwnershipRange()
    return context.comm.tompi4py().allgather(stop - first)


def level_record(context, lev) -> dict:
    """A level's sizes and build, then what the stages found on it (forces, invariance, spectrum)."""
    record = {"level": lev.index, "nodes": lev.n_nodes, "dofs": lev.n_dofs, "built": lev.built,
              "nonzeros": lev.nonzeros, "build_seconds": lev.seconds,
              "error_bound": float(lev.stats.get("error_bound", 0.0)) if lev.built else None,
              "reused_from_cache": lev.index in context.built_before}
    if lev.built:  # what a tolerance chose, and for what (coarsening/localized.py)
        record.update({key: lev.stats[key] for key in ("radius", "radii_tried", "tolerance_target",
                                                       "load_error_interval", "exact_level", "radius_predicted",
                                                       "exact_on_one_process")
                       if key in lev.stats})
    level0 = context.hierarchy.levels[0]
    if lev.built and level0.built and level0.nonzeros:
        record["nonzeros_vs_level_0"] = lev.nonzeros / level0.nonzeros
    record.update(context.found.get(lev.index, {}))
    return record


def break_even(levels: list[dict]) -> None:
    """Per solved coarse level, the loads after which it pays as their solver (in each record):
    level 0 costs F_0 + n s_0 for n loads (its factorization, then a solve each), level m
    B_m + F_m + n s_m with its build B_m (0 if it came from the cache). `break_even_loads` is the
    smallest n with level m no dearer (1 if it pays at once), None if its solve is no faster
    (it never pays as a solver); `factor_entries_vs_level_0` the factors' size against level 0's."""
    base = next((r for r in levels if r["level"] == 0 and "load_seconds" in r), None)
    if base is None:
        return
    for r in levels:
        if r["level"] == 0 or "load_seconds" not in r:
            continue
        if base["factor_entries"] and r["factor_entries"]:
            r["factor_entries_vs_level_0"] = r["factor_entries"] / base["factor_entries"]
        build = 0.0 if r.get("reused_from_cache") else float(r["build_seconds"] or 0.0)
        extra, saved = build + r["factor_seconds"] - base["factor_seconds"], base["load_seconds"] - r["load_seconds"]
        r["break_even_loads"] = 1 if extra <= 0 and saved >= 0 else (
            int(np.ceil(extra / saved)) if saved > 0 else None)


def break_even_notes(levels: list[dict]) -> list[str]:
    notes = []
    for r in levels:
        if "break_even_loads" not in r:
            continue
        costs = (f"build {r['build_seconds']:.3g} s, factorization {r['factor_seconds']:.3g} s, a load "
                 f"{r['load_seconds']:.2g} s")
        n = r["break_even_loads"]
        notes.append(f"level {r['level']}: " + (f"pays for itself as a solver from {n} loads ({costs}, against level "
                                                 f"0's factorization and load)" if n is not None else
                                                 f"never pays as a solver: a load costs no less than on level 0 "
                                                 f"({costs})"))
    return notes


def denser_notes(levels: list[dict]) -> list[str]:
    """A note for each coarse level with more nonzeros than level 0: unless its measured
    break-even says otherwise (a dense factorization of few DOFs can still beat level 0's sparse
    one), it does not pay as the solver of a load; what it is for instead."""
    notes = []
    for r in levels:
        if r["level"] == 0 or r.get("nonzeros_vs_level_0", 0.0) <= 1.0:
            continue
        head = f"level {r['level']}: {r['nonzeros']} nonzeros, {r['nonzeros_vs_level_0']:.1f}x level 0's: denser than level 0"
        if r.get("break_even_loads") is not None:
            notes.append(f"{head}, yet its factorization and loads are cheaper (it pays from {r['break_even_loads']} "
                         f"loads, below)")
        else:
            notes.append(f"{head}, so it does not pay as the solver of a load; its uses are C^m (the micromodulus), "
                         f"refinement to level 0 and a preconditioner's coarse level")
    return notes


def invariance_summary(levels: list[dict], plan) -> dict | None:
    """The largest differences to level 0, and whether every level is within what its method
    promises: an exact level (error bound 0) the invariance tolerance (round-off), an approximate
    level its own end-force error estimate (app/stages/solve.py `judge_difference`), not the
    round-off tolerance. An approximate level without a finite estimate cannot pass."""
    if not plan.invariance:
        return None
    du = max((r.get("max_rel_displacement_diff", 0.0) for r in levels), default=0.0)
    df = max((r.get("rel_end_force_diff", 0.0) for r in levels), default=0.0)
    approximate = [r for r in levels if r["level"] and (r.get("error_bound") or 0.0) > 0.0]
    exact = [r for r in levels if r not in approximate]
    exact_ok = all(max(r.get("max_rel_displacement_diff", 0.0), r.get("rel_end_force_diff", 0.0)) <= plan.tolerance
                   for r in exact)
    within = [r["level"] for r in approximate
              if r.get("rel_end_force_diff", 0.0) <= r.get("end_force_error_estimate", float("nan"))]
    return {"max_rel_displacement_diff": du, "max_rel_end_force_diff": df, "tolerance": plan.tolerance,
            "approximate_levels": [r["level"] for r in approximate], "within_estimate": within,
            "passed": bool(exact_ok and len(within) == len(approximate))}


# --- report.md ---------------------------------------------------------------------------------

def markdown(report: dict) -> str:
    """report.md: error against run time, level by level, then the stages."""
    sections = (heading, levels_table, costs_table, end_forces, invariance, refinement, stability, error_vs_runtime,
                dynamics, damage, nonlinear, warning_items, stages)
    return "\n".join(line for section in sections for line in section(report)) + "\n"


def error_vs_runtime(report: dict) -> list[str]:
    from peri_cg.studies.error_runtime import HEADER, SweepRow, format_row

    rows = report.get("error_vs_runtime")
    if not rows:
        return []
    from peri_cg.studies.error_runtime import recommendation_lines

    lines = ["", "Error against run time (every method and knob on this problem, against level 0; "
                 "error_vs_runtime.json, error_vs_runtime.png; * on the Pareto front for one load):", "", HEADER]
    lines += [format_row(SweepRow(**r)) + (" *" if r.get("pareto") else "") for r in rows]
    if report.get("recommendation"):
        lines += ["", "What to use (the cheapest level that delivered the error, for that many loads):", ""]
        lines += recommendation_lines(report["recommendation"])
    return lines


def heading(report: dict) -> list[str]:
    model = report["model"]
    return [f"# {report['scene']}", "",
            f"{model['nodes']} level-0 nodes, {model['bonds']} bonds, horizon {model['horizon']:.6g}, "
            f"{report['ranks']} rank(s), {(report.get('parallel') or {}).get('route', 'replicated')} route; scene sha256 "
            f"`{report['scene_sha256'][:16]}`"]


def levels_table(report: dict) -> list[str]:
    method = [f"Coarsening: {report['coarsening']}.", ""] if report.get("coarsening") else []
    w = _words(report)
    lines = [""] + method + [f"| level | nodes | DOFs | nonzeros | build s | solve s | max rel {w['delta_field']} vs level 0 | "
                             f"rel {w['delta_end']} vs level 0 | error bound |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in report["levels"]:
        def fmt(key, spec):
            return format(r[key], spec) if key in r else "-"
        lines.append(f"| {r['level']} | {r['nodes']} | {r['dofs']} | {r['nonzeros'] if r['built'] else '-'} | "
                     f"{r['build_seconds']:.3f} | {fmt('solve_seconds', '.3f')} | "
                     f"{fmt('max_rel_displacement_diff', '.2e')} | {fmt('rel_end_force_diff', '.2e')} | "
                     f"{format(r['error_bound'], '.1e') if r.get('error_bound') is not None else '-'} |")
    return lines


def costs_table(report: dict) -> list[str]:
    """What a solve costs on each solved level, and after how many loads a coarse level pays."""
    rows = [r for r in report["levels"] if "load_seconds" in r]
    if not rows:
        return []
    lines = ["", "What a solve costs (a coarse level pays as the solver of n loads once its build, factorization and n "
                 "loads cost less than level 0's factorization and n loads):", "",
             "| level | nonzeros vs level 0 | factor entries | vs level 0 | factorization s | a load s | pays from |",
             "|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        n = r.get("break_even_loads", "-") if r["level"] else "-"
        lines.append(f"| {r['level']} | {r.get('nonzeros_vs_level_0', 1.0):.2f} | {r['factor_entries']} | "
                     f"{r.get('factor_entries_vs_level_0', 1.0 if r['level'] == 0 else float('nan')):.2f} | "
                     f"{r['factor_seconds']:.3g} | {r['load_seconds']:.2g} | "
                     f"{'never' if n is None else (str(n) + ' loads' if n != '-' else '-')} |")
    return lines


def end_forces(report: dict) -> list[str]:
    forces = [r for r in report["levels"] if "end_forces" in r]
    if not forces:
        return []
    names = forces[0]["end_forces"]
    w = _words(report)
    title = ("End forces (force each boundary condition applies to the body):" if w["end"] == "force" else
             f"{w['ends'].capitalize()} ({w['end']} each boundary condition puts into the body):")
    lines = ["", title, "",
             "| level | " + " | ".join(names) + " |", "|---:|" + "---|" * len(names)]
    for r in forces:
        lines.append(f"| {r['level']} | " + " | ".join(
            "[" + ", ".join(f"{v:.6e}" for v in f) + "]" for f in r["end_forces"].values()) + " |")
    return lines


def invariance(report: dict) -> list[str]:
    inv = report.get("invariance")
    if not inv:
        return []
    w = _words(report)
    field, end = (("max_rel_displacement_diff", "max_rel_end_force_diff") if w["end"] == "force" else
                  (f"max rel {w['field']} diff", f"max rel {w['ends'][:-1]} diff"))
    approximate = inv.get("approximate_levels", [])
    verdict = f"{'pass' if inv['passed'] else 'FAIL'} at tolerance {inv['tolerance']:.0e}"
    if approximate:
        outside = [m for m in approximate if m not in inv.get("within_estimate", [])]
        verdict = (f"{'pass' if inv['passed'] else 'FAIL'}: exact levels at tolerance {inv['tolerance']:.0e}, "
                   f"approximate level(s) {', '.join(map(str, approximate))} against their own estimated end "
                   f"{w['end']} error (an approximation, not round-off)"
                   + (f"; outside it: level(s) {', '.join(map(str, outside))}" if outside else ""))
    return ["", f"Invariance: {field} = {inv['max_rel_displacement_diff']:.3e}, "
                f"{end} = {inv['max_rel_end_force_diff']:.3e} ({verdict})"]


def refinement(report: dict) -> list[str]:
    r = report.get("refine")
    if not r:
        return []
    diff = r.get("max_rel_displacement_diff")
    return ["", "Refinement to level 0 in a region (outputs.refine):", "",
            f"| from level | level-0 nodes in the region | max rel {_words(report)['delta_field']} vs the level-0 solve |",
            "|---:|---:|---:|",
            f"| {r['from_level']} | {r['nodes']} | {format(diff, '.2e') if diff is not None else '-'} |"]


def stability(report: dict) -> list[str]:
    spectra = [r["stability"] for r in report["levels"] if "stability" in r]
    if not spectra:
        return []
    rule = next((s["time_step_rule"] for s in spectra if s.get("time_step_rule")), "central differences 2/omega_max")
    lines = ["", "Stability (SLEPc): eigenvalues of K^m, nullspace, constrained condition number, "
                 f"critical time step dt_crit of the explicit integrator ({rule}, in the scene's time unit, "
                 "s in SI):", "",
             "| level | lambda_min | lambda_max | null dim (rigid) | cond (constrained) | symmetry | dt_crit [s] |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for s in spectra:
        cond = f"{s['condition_constrained']:.2e}" if s["condition_constrained"] is not None else "-"
        dt = f"{s['critical_time_step']:.3e}" if s["critical_time_step"] is not None else "-"
        lines.append(f"| {s['level']} | {s['smallest'][0]:.3e} | {s['lambda_max']:.3e} | {s['nullspace_dim']} "
                     f"({s['expected_nullspace_dim']}{', rigid' if s['nullspace_is_rigid'] else ', NOT rigid'}) | "
                     f"{cond} | {s['symmetry_error']:.1e} | {dt} |")
    return lines


def warning_items(report: dict) -> list[str]:
    lines = ["", "Warnings:", ""] + [f"- {w}" for w in report["warnings"]] if report.get("warnings") else []
    return lines + (["", "Notes:", ""] + [f"- {n}" for n in report["notes"]] if report.get("notes") else [])


def stages(report: dict) -> list[str]:
    lines = ["", "| stage | ran | seconds | reason skipped |", "|---|---|---:|---|"]
    for s in report["stages"]:
        lines.append(f"| {s['name']} | {'yes' if s['ran'] else 'no'} | {s['seconds']:.3f} | {s['reason']} |")
    return lines


def damage(report: dict) -> list[str]:
    from peri_cg.app.stages.damage import markdown as damage_markdown

    return damage_markdown(report)


def nonlinear(report: dict) -> list[str]:
    from peri_cg.app.stages.nonlinear import markdown as nonlinear_markdown

    return nonlinear_markdown(report)


def dynamics(report: dict) -> list[str]:
    """The dynamics stage's rows: level 0 (the reference) and every coarse model on its level; with
    initial fields, each model's initial_error (the part of the initial state it cannot represent)."""
    d = report.get("dynamics")
    if not d:
        return []
    started = bool(d.get("initial"))
    lines = ["", f"Dynamics: {d['integrator']}, dt = {d['dt']:.4e} ({d['limit_rule']} of level 0 = {d['limit']:.4e}), "
                 f"{d['steps']} steps to t = {d['end_time']:.4e}, {d['free_dofs']} free level-0 DOFs; errors at "
                 f"the retained DOFs over the short window ({d['short_window_steps']} steps) and the whole run "
                 f"(dynamics_history.csv/.png, dynamics_energy.csv/.png, dynamics_*.pvd):", "",
             "| approximation | knob | level | dt | steps | set-up s | s per simulated s | cost vs level 0 | "
             "work vs level 0 | memory bytes | error short | error long | energy drift |"
             + (" initial error |" if started else ""),
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if started else "")]
    number = lambda value, form: "-" if value is None else format(value, form)  # noqa: E731
    for r in d["rows"]:
        lines.append(f"| {r.get('model', r['method'])} | {r.get('knob', r['parameter'])} | {r['level']} | "
                     f"{number(r.get('dt', d['dt']), '.3e')} | {r.get('steps', d['steps'])} | "
                     f"{r['setup_seconds']:.3f} | {number(r.get('seconds_per_time'), '.3g')} | "
                     f"{number(r.get('cost_ratio'), '.3g')} | {number(r.get('work_ratio'), '.3g')} | "
                     f"{r['memory_bytes']} | {r['error_short']:.2e} | {r['error_long']:.2e} | "
                     f"{r['energy_drift']:.1e} |"
                     + (f" {number(r.get('initial_error'), '.2e')} |" if started else ""))
    shared = {r["level"]: r["shared_setup_seconds"] for r in d["rows"] if r.get("shared_setup_seconds")}
    if shared:
        lines += ["", "Shared set-up (each level's fixed-interface eigendecomposition, computed once and charged to "
                      "no model): " + ", ".join(f"level {m} {t:.3f} s" for m, t in sorted(shared.items()))]
    if d.get("error_vs_runtime"):
        level0 = d["error_vs_runtime"][0]["run_seconds"]
        lines += ["", "Dynamic error against run time (set-up + steps x s/step; dynamics_error_vs_runtime.json, "
                      ".png):", "", "| approximation | knob | level | run s | x level 0 | error long |",
                  "|---|---|---:|---:|---:|---:|"]
        lines += [f"| {r.get('model', r['method'])} | {r.get('knob', r['parameter'])} | {r['level']} | "
                  f"{r['run_seconds']:.3f} | "
                  f"{r['run_seconds'] / level0:.2f} | {r['error_long']:.2e} |" for r in d["error_vs_runtime"]]
    return lines
