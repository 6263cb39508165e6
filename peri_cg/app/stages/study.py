"""Stage error_vs_runtime: every coarsening method and knob on the scene's problem, against level 0.

`[outputs] error_vs_runtime = true` runs studies.error_runtime.sweep on the scene's body and
problem: the exact method (where its dense levels fit in memory), the localized method at
tolerances 1e-2 ... 1e-10, the probing method at loads tolerances 1e-4 and 1e-6 and the implicit
method at tolerances 1e-4, 1e-7, 1e-10, each level built and solved. Writes error_vs_runtime.json
(one row per method, knob and level, `pareto` on the one-load front), error_vs_runtime.png, a table
in report.md, and report.json's `recommendation`: for 1-1000 loads and an end-force error of
1e-2, 1e-4 or 1e-6, the cheapest row that delivered it.
"""
from __future__ import annotations

import dataclasses

from peri_cg.app.stages.base import Context, Stage

TOLERANCES = (1e-2, 1e-4, 1e-6, 1e-8, 1e-10)


def run_error_vs_runtime(context: Context) -> None:
    from peri_cg.app.plot import error_vs_runtime as plot
    from peri_cg.files import cache as io
    from peri_cg.model.assembly import stiffness, stiffness_parts
    from peri_cg.studies import error_runtime

    model = context.model
    K0 = context.K0 if context.K0 is not None else stiffness(model.body, model.bonds, model.materials, model.mixing)
    parts = context.parts or stiffness_parts(model.body, model.bonds, model.materials, model.mixing)
    variants = error_runtime.default_variants(radii=(), tolerances=TOLERANCES)
    rows = error_runtime.sweep(model.body, K0, model.dof, model.problem, context.plan.levels, context.comm,
                               parts=parts, keep=context.keep, variants=variants)
    context.error_vs_runtime = [dataclasses.asdict(r) for r in rows]
    context.recommendation = error_runtime.recommendation(rows)
    for r in error_runtime.bound_misses(rows):
        context.warn(f"error_vs_runtime: {r.method} ({r.parameter}) level {r.level}: end-force error "
                     f"{r.rel_end_force_diff:.1e} above its force bound {r.force_bound:.1e}")
    context.write("error_vs_runtime.json", lambda path: io.atomic_json(path, context.error_vs_runtime))
    context.write("error_vs_runtime.png", lambda path: plot(rows, path, title=context.scene.name))


ERROR_VS_RUNTIME = Stage("error_vs_runtime", run_error_vs_runtime, wanted=lambda plan: plan.error_vs_runtime,
                         needs=("model", "keep"), writes=("error_vs_runtime", "recommendation", "files"))
