"""What a stage is: a declaration (`Stage`) the runner walks, and the `Context` the stages share.

A stage module declares each of its stages once, e.g.

    INVARIANCE = Stage(
        "invariance", run_invariance,                      # run(context), or run(context, m) per level
        wanted=lambda plan: plan.invariance,               # from the scene's outputs (app/plan.py)
        needs=("hierarchy", "solutions"),                  # Context fields earlier stages provide
        writes=("levels", "invariance", "warnings"))       # the report sections it fills

and app/stages/__init__.py lists it, once, at its place in the run order. Optional fields:
`provides` (the Context fields it sets), `reuse(context)` (a reason to skip found only at run
time, e.g. a cached hierarchy), `errors` (exceptions reported as a SceneError about a field,
`Remap`) and `per_level` (one stage per level m = 0..levels, named with ``{m}``).
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import os
from typing import Any, Callable

log = logging.getLogger(__name__)

NOT_REQUESTED = "not requested by the scene's outputs"


def always(plan, *level) -> bool:
    return True


@dataclasses.dataclass(frozen=True)
class Remap:
    """An exception a stage may raise, reported as a SceneError about `field` (the error's own
    field, when it names one), its message followed by `hint`."""

    error: type[BaseException]
    field: str
    hint: str = ""


@contextlib.contextmanager
def remapped(scene, rules: tuple[Remap, ...]):
    """Errors matching `rules` leave as the scene's SceneError about the rule's field; a SceneError
    and anything else pass unchanged."""
    from peri_cg.app.scene import SceneError

    try:
        yield
    except SceneError:
        raise
    except tuple(rule.error for rule in rules) as error:
        rule = next(rule for rule in rules if isinstance(error, rule.error))
        raise scene.error(getattr(error, "field", None) or rule.field, f"{error}{rule.hint}") from None


def level_error(scene, error, field: str, fix: str):
    """The node selection's "the body gives at most N levels" (field coarsening.levels) as an error of
    `field`, the key that asked for the level, ending with `fix`; any other error as it is."""
    if getattr(error, "field", None) != "coarsening.levels":
        return error
    return scene.error(field, str(error).replace("; ask for fewer levels", f"; {fix}"))


def check_level(scene, model, m: int, keep, labels, field: str, fix: str) -> None:
    """Level m of the node selection alone (no operator), with the nodes `keep` retained: what a stage
    that coarsens on its own checks before it runs (`check` and `run` alike); too deep a level is
    `level_error`'s error of `field`."""
    from peri_cg.coarsening.selection import level_nodes
    from peri_cg.errors import InputError

    try:
        level_nodes(model.body, m, keep, labels, model.dof)
    except InputError as error:
        raise level_error(scene, error, field, fix) from None


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    run: Callable[..., None]
    wanted: Callable[..., bool] = always
    needs: tuple[str, ...] = ()
    provides: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    reuse: Callable[[Context], str | None] | None = None
    errors: tuple[Remap, ...] = ()
    per_level: bool = False


@dataclasses.dataclass(frozen=True)
class Step:
    """One stage in one run (for level `level` if the stage is per level): wanted, or skipped and why."""

    stage: Stage
    name: str
    level: int | None
    reason: str  # "" when the plan wants it

    @property
    def wanted(self) -> bool:
        return not self.reason

    def run(self, context: Context) -> None:
        if self.level is None:
            self.stage.run(context)
        else:
            self.stage.run(context, self.level)


def steps_of(stage: Stage, plan) -> list[Step]:
    levels = range(plan.levels + 1) if stage.per_level else [None]
    out = []
    for m in levels:
        wanted = stage.wanted(plan) if m is None else stage.wanted(plan, m)
        name = stage.name if m is None else stage.name.format(m=m)
        out.append(Step(stage, name, m, "" if wanted else NOT_REQUESTED))
    return out


@dataclasses.dataclass
class StageRecord:
    name: str
    ran: bool
    seconds: float = 0.0
    reason: str = ""


@dataclasses.dataclass(eq=False)
class Context:
    """What the stages of one run share: the inputs, then what each stage provides (None until then).

    model       the scene's library objects (app/build.py Model)
    keep        level-0 nodes kept on every level
    key         the hierarchy cache key;  cache: the cache file;  reused: the reason a stage skips
                because the cache holds its work (None without a usable cache)
    built_before  levels whose operator the cache held
    K0          the assembled level-0 stiffness (None when the cache holds it; a PETSc Mat across
                the ranks on the distributed route)
    n_bonds     the body's bonds (counted across the ranks on the distributed route)
    disc, local, pieces  the distributed route's Discretization, this rank's local model (until
                the assemble stage) and the piece of every node (app/stages/distributed.py)
    parts       K0 in rank-one parts, when the coarsening method needs them (localized)
    method      the coarsening method of the scene (plan.coarsening.method, parsed once by app/plan.py)
    hierarchy   the coarsening hierarchy (loaded or built)
    solutions   level -> problem.Solution, filled by the solve stages
    refined     level-0 displacements reconstructed in the refine region (NaN elsewhere)
    found       level -> report entries the stages add (forces, invariance, spectrum)
    refine_record, warnings, notes, files, records: the report's refine, warnings, notes (no action
                needed), files and stages
    model_key   content key of the model (files/trust.py), checked against and stored in the cache
    estimates   memory and time per stage (app/resources.py), from the model stage
    write_dir   where `write` puts files: the run's staging directory (app/outdir.py)
    error_vs_runtime  the rows of the error_vs_runtime stage
    recommendation    what it recommends per number of loads and error (studies.error_runtime)
    dynamics    the dynamics stage's settings and rows (report.json "dynamics")
    report      the report (report.json), made by the report stage
    """

    scene: Any
    plan: Any
    comm: Any
    model: Any = None
    keep: Any = None
    key: str | None = None
    cache: str | None = None
    reused: str | None = None
    built_before: set = dataclasses.field(default_factory=set)
    K0: Any = None
    n_bonds: int | None = None
    disc: Any = None
    local: Any = None
    pieces: Any = None
    parts: Any = None
    method: Any = None
    hierarchy: Any = None
    solutions: dict = dataclasses.field(default_factory=dict)
    refined: Any = None
    found: dict = dataclasses.field(default_factory=lambda: collections.defaultdict(dict))
    refine_record: dict | None = None
    error_vs_runtime: list | None = None
    recommendation: list | None = None
    dynamics: dict | None = None
    damage: dict | None = None  # the damage stage's record (report.json "damage", app/stages/damage.py)
    nonlinear: dict | None = None  # the nonlinear stage's record (report.json "nonlinear", app/stages/nonlinear.py)
    warnings: list = dataclasses.field(default_factory=list)
    notes: list = dataclasses.field(default_factory=list)  # statements that need no action (report "notes")
    files: list = dataclasses.field(default_factory=list)
    records: list = dataclasses.field(default_factory=list)
    report: dict | None = None
    model_key: str | None = None  # content key of the model (files/trust.py), stored in the cache
    estimates: list | None = None  # memory and time per stage (app/resources.py), from the model stage
    write_dir: str | None = None  # where `write` puts files: the run's staging directory (app/outdir.py)

    @property
    def rank0(self) -> bool:
        return self.comm.getRank() == 0

    def write(self, name: str, writer: Callable[[str], Any]) -> str:
        """`writer(path)` for the file `name` of the output directory, on rank 0; listed on every rank.

        Collective: a failed write (a full disk) is an OutputError on every rank, not a hang."""
        from peri_cg.app.outdir import collective

        directory = self.write_dir or self.plan.out_dir
        path = os.path.join(directory, name)

        def write():
            os.makedirs(directory, exist_ok=True)
            writer(path)

        collective(self.comm, write)
        self.files.append(name)
        return path

    def warn(self, text: str) -> None:
        self.warnings.append(text)
        if self.rank0:
            log.warning("%s", text)
