"""A scene's pipeline run up to a stage, for benchmarks that time or inspect what that stage uses."""
from __future__ import annotations


def context_before(scene, stage: str, out: str):
    """The pipeline's context of the loaded `scene` with every step before `stage` run (files in `out`):
    its model, assembly and hierarchy, without the stage itself."""
    from petsc4py import PETSc

    from peri_cg.app import pipeline

    runner = pipeline.Runner(scene, out, PETSc.COMM_WORLD)
    runner.context.write_dir = out
    for step in runner.plan.steps:
        if step.name == stage:
            break
        runner.step(step)
    return runner.context
