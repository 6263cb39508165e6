"""The stages of a run, in run order: the one place that order lives.

A stage runs only when the plan (app/plan.py, from the scene's outputs) wants it, and is
otherwise recorded as skipped with its reason; see app/stages/base.py for the declaration format
and app/pipeline.py for the runner. A new capability is a stage module and one line here.

    model                always: body, regions, materials, bonds, cracks, the problem; the outputs
                         checked against the model; the hierarchy cache looked up
    assemble             K^0, unless a cached hierarchy holds it
    coarsen              node sets of every level; operators K^m of the levels that are used
    solve level m        for m in outputs.solve_levels, plus level 0 when invariance is asked
    invariance           every solved level against level 0 (a warning when it misses the tolerance)
    dynamics             level 0 and the [[dynamics.model]] coarse models in time ([dynamics]; never otherwise)
    damage               a quasi-static crack at level 0 ([damage]; never otherwise)
    nonlinear            the geometrically nonlinear Newton solve, level 0 and re-coarsened ([nonlinear]; never otherwise)
    stability            SLEPc spectra of every level (outputs.stability; never otherwise)
    error_vs_runtime     every method and knob on the scene's problem against level 0 (outputs.error_vs_runtime)
    refine               rows of the solution operator for outputs.refine.region (explicit S)
    micromodulus_figure  log10 |C^m(x, .)| for m = 0..M (needs every level's operator)
    displacement_figure  u_component^m for the solved levels
    vtu                  level_<m>.vtu for the solved levels, and levels.pvd
    hierarchy_file       hierarchy.npz, reused by a later run of the same scene content
    report               report.json and report.md (always)
"""
from __future__ import annotations

from peri_cg.app.stages import (damage, dynamics, figures, files, model, nonlinear, refine, report, solve, stability,
                                 study)
from peri_cg.app.stages.base import NOT_REQUESTED, Context, Remap, Stage, StageRecord, Step, remapped, steps_of

REGISTRY: tuple[Stage, ...] = (
    model.MODEL,
    model.ASSEMBLE,
    model.COARSEN,
    solve.SOLVE,
    solve.INVARIANCE,
    dynamics.DYNAMICS,
    damage.DAMAGE,
    nonlinear.NONLINEAR,
    stability.STABILITY,
    study.ERROR_VS_RUNTIME,
    refine.REFINE,
    figures.MICROMODULUS_FIGURE,
    figures.DISPLACEMENT_FIGURE,
    files.VTU,
    files.HIERARCHY_FILE,
    report.REPORT,
)


def schedule(plan, registry: tuple[Stage, ...] | None = None) -> list[Step]:
    """The steps of a run of `plan`: every stage of `registry` (default REGISTRY), the per-level
    ones once per level, each wanted or skipped with its reason."""
    return [step for stage in (REGISTRY if registry is None else registry) for step in steps_of(stage, plan)]


__all__ = ["NOT_REQUESTED", "REGISTRY", "Context", "Remap", "Stage", "StageRecord", "Step", "remapped", "schedule"]
