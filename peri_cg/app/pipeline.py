"""Run a scene: the stages its outputs need, and nothing else, with a report of each.

The stages and their order are in the registry (app/stages/__init__.py); which of them a scene
needs is its plan (app/plan.py). The runner walks the registry: it records every stage, times
the ones that run under a PETSc log stage of the same name (`-log_view` shows one per stage and
level), skips the others with their reason, and reports the errors a stage declares as a
SceneError about the scene's field.

Under MPI every rank runs the stages (the level-0 and coarse solves are distributed, see
problem.solve); rank 0 alone writes files, each atomically. `run` is the entry point: the one
place the communicator defaults to PETSc.COMM_WORLD; everything below gets it passed.
"""
from __future__ import annotations

import dataclasses
import logging
import time

from peri_cg.app.outdir import OutputDir
from peri_cg.app.plan import Plan, make_plan
from peri_cg.app.progress import running
from peri_cg.app.report import markdown
from peri_cg.app.scene import Model, Scene
from peri_cg.app.stages import Context, StageRecord, Step, remapped
from peri_cg.app.stages import model as model_stages

log = logging.getLogger(__name__)

__all__ = ["Plan", "Runner", "StageRecord", "make_plan", "markdown", "run"]


class Runner:
    """Runs the stages of one scene and collects the report; `comm` is needed to `run`.

    After `run`: `.model`, `.hierarchy` (closed: its factorizations freed), `.solutions`, `.stages`.
    """

    def __init__(self, scene: Scene, out_dir: str | None = None, comm=None, force_invariance: bool = False):
        self.scene = scene
        self.plan = make_plan(scene, out_dir, force_invariance, 1 if comm is None else comm.getSize())
        self.context = Context(scene, self.plan, comm)
        # PETSc options this run does not answer for (set by an earlier command of this process): cli.main
        self.options_before: set[str] = set()

    def run(self) -> dict:
        context = self.context
        if context.comm is None:
            raise TypeError("Runner.run needs a communicator: Runner(scene, out_dir, comm), or pipeline.run(scene)")
        # Checked writable and locked before any stage; written to a staging directory swapped in at
        # the end: the previous complete set of files, or this run's, never a mix (app/outdir.py).
        with OutputDir(self.plan.out_dir, context.comm) as out:
            context.write_dir = out.staging
            try:
                for step in self.plan.steps:
                    self.step(step)
            finally:  # MUMPS factors of the transfers, freed on every rank however the run ends
                if context.hierarchy is not None:
                    context.hierarchy.close()
            report = context.report
            report["stages"] = [dataclasses.asdict(s) for s in context.records]  # with the report stage's seconds
            out.commit(report["files"])
            context.write_dir = None
        context.comm.barrier()
        return report

    def step(self, step: Step) -> None:
        """One stage: recorded, and run (timed, in its PETSc log stage) unless skipped."""
        from petsc4py import PETSc

        context = self.context
        reason = step.reason or (step.stage.reuse(context) if step.stage.reuse else None) or ""
        record = StageRecord(step.name, not reason, reason=reason)
        context.records.append(record)
        if reason:
            return
        missing = [name for name in step.stage.needs if getattr(context, name) is None]
        if missing:  # the registry's order is wrong: a programming error, not the scene's
            raise RuntimeError(f"stage {step.name!r} needs {missing}, which no earlier stage provided")
        if step.name == "report":  # every solver has read its options by now: PETSc's unused ones are warnings
            from peri_cg.app.environment import unused_option_warnings

            for text in unused_option_warnings(self.options_before):
                context.warn(text)
        if context.rank0:
            log.info("stage %s ...", step.name)
        log_stage = PETSc.Log.Stage(step.name)
        log_stage.push()
        t0 = time.perf_counter()
        try:
            with remapped(context.scene, step.stage.errors), running(f"stage {step.name}", context.comm):
                step.run(context)
        finally:
            record.seconds = time.perf_counter() - t0
            log_stage.pop()

    # -- what the stages found, and the model checks `peri-cg check` uses ---------------------
    model = property(lambda self: self.context.model)
    hierarchy = property(lambda self: self.context.hierarchy)
    solutions = property(lambda self: self.context.solutions)
    stages = property(lambda self: self.context.records)

    def keep_nodes(self, model: Model):
        return model_stages.keep_nodes(self.scene, self.plan, model)

    def check_outputs(self, model: Model) -> None:
        model_stages.check_outputs(self.scene, self.plan, model)

    def level_sizes(self, model: Model) -> list[int]:
        return model_stages.level_sizes(self.scene, self.plan, model)


def run(scene: Scene, out_dir: str | None = None, comm=None, force_invariance: bool = False) -> dict:
    """Run the scene on `comm` (default PETSc.COMM_WORLD) and return its report."""
    from petsc4py import PETSc

    return Runner(scene, out_dir, PETSc.COMM_WORLD if comm is None else comm, force_invariance).run()
