"""The plan of a run: what a scene's [outputs] need, checked against its [coarsening] levels.

`make_plan(scene)` reads the outputs once (solved levels, levels whose operator is built,
figures, files, spectra); every stage of the registry (app/stages) decides from it whether it
runs (`Stage.wanted(plan)`), and `Plan.steps` lists them with the reasons of those left out.
"""
from __future__ import annotations

import dataclasses
import os
import re
import warnings

from peri_cg.app.scene import Scene
from peri_cg.app.stages.base import Remap, remapped
from peri_cg.coarsening.base import Coarsener
from peri_cg.coarsening.methods import METHODS, Entry, from_scene, scene_methods
from peri_cg.coarsening.selection import DEFAULT_FLOATING
from peri_cg.errors import InputError


@dataclasses.dataclass
class CoarseningSpec:
    """A scene's [coarsening] table, parsed and validated once (`coarsening_spec`, by `make_plan`):
    every stage reads it from the plan, never the table again."""

    levels: int
    method: Coarsener       # built once, its options checked (InputError naming the field)
    entry: Entry            # what the method can do (coarsening/methods.py)
    keep: list              # the names of the regions kept on every level
    floating: str           # the rule for pieces cut loose (coarsening/selection.py)
    deprecated: list[str]   # one line per deprecated key (file, old key, new key and value)


def coarsening_spec(scene: Scene) -> CoarseningSpec:
    """The scene's coarsening, validated: the levels, the method with its options (types by the
    scene schema, ranges by the method's constructor), the kept regions' names, the floating rule;
    each deprecated key one warning line naming the file."""
    table = scene.section("coarsening")
    levels = table.get("levels", 0)
    if levels < 0:
        raise scene.error("coarsening.levels", f"must be >= 0, got {levels}")
    with remapped(scene, (Remap(InputError, "coarsening"),)), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DeprecationWarning)
        method = from_scene(table)
    deprecated = []
    for warning in caught:
        if issubclass(warning.category, DeprecationWarning):
            deprecated.append(f"{scene.source}: {warning.message}")
        else:  # not ours to turn into report warnings: passed on as they came
            warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    return CoarseningSpec(levels, method, METHODS[method.name], list(table.get("keep", [])),
                          table.get("floating", DEFAULT_FLOATING), deprecated)


@dataclasses.dataclass
class Plan:
    levels: int
    solve_levels: list[int]
    operator_levels: list[int]
    invariance: bool
    tolerance: float
    refine: dict | None
    micromodulus_node: list | None
    displacement_component: int | None
    vtu: bool
    hierarchy_file: bool
    out_dir: str
    stability: bool = False
    stability_warn_only: bool = False
    error_vs_runtime: bool = False
    dynamics: dict | None = None        # the [dynamics] settings (app/stages/dynamics.py read)
    route: str = "replicated"           # "distributed" or "replicated" (`route` below)
    route_note: str = ""                # why a run on several ranks takes the replicated route
    coarsening: CoarseningSpec | None = None  # the parsed [coarsening] table (`coarsening_spec`)
    damage: dict | None = None          # the [damage] settings (app/stages/damage.py read)
    nonlinear: dict | None = None       # the [nonlinear] settings (app/stages/nonlinear.py read)

    @property
    def steps(self) -> list:
        """Every stage of the registry (app/stages), in run order, each wanted by this plan or
        skipped with its reason: what a run of this plan does, before anything runs."""
        from peri_cg.app.stages import schedule

        return schedule(self)


def make_plan(scene: Scene, out_dir: str | None = None, force_invariance: bool = False, ranks: int = 1) -> Plan:
    """Which stages the scene's outputs need (checked against the coarsening levels), and the
    route of a run on `ranks` ranks."""
    outputs = scene.section("outputs")
    check_name(scene)
    spec = coarsening_spec(scene)  # the method and its options, before anything runs
    levels = spec.levels
    invariance = bool(outputs.get("invariance", False)) or force_invariance
    solve_levels = outputs.get("solve_levels", list(range(levels + 1)) if invariance else [])
    for j, m in enumerate(solve_levels):
        if not isinstance(m, int) or isinstance(m, bool) or not 0 <= m <= levels:
            raise scene.error(f"outputs.solve_levels[{j}]", f"must be a level from 0 to coarsening.levels = "
                                                           f"{levels}, got {m!r}")
    if invariance and not scene.section("boundary"):
        raise scene.error("outputs.invariance", "needs a [[boundary]] problem to solve; add one or drop it")
    solve = sorted(set(solve_levels) | ({0} if invariance else set()))
    if solve and not scene.section("boundary"):
        raise scene.error("outputs.solve_levels", "there is no [[boundary]] problem to solve; add one")
    figure = outputs.get("micromodulus_figure")
    displacement = outputs.get("displacement_figure")
    if displacement is not None and not solve:
        raise scene.error("outputs.displacement_figure", "needs outputs.solve_levels (nothing is solved)")
    refine = outputs.get("refine")
    if refine is not None:
        source = refine.get("level", max(solve) if solve else levels)
        if not 1 <= source <= levels or source not in solve:
            raise scene.error("outputs.refine.level", f"must be a solved coarse level (1..{levels} and in "
                                                      f"solve_levels), got {source}")
        refine = dict(refine, level=source)
    from peri_cg.app.stages.dynamics import read as read_dynamics

    dynamics = read_dynamics(scene, levels, outputs)  # with [dynamics], error_vs_runtime is the dynamic table
    if outputs.get("error_vs_runtime") and dynamics is None and not scene.section("boundary"):
        raise scene.error("outputs.error_vs_runtime", "needs a [[boundary]] problem to solve; add one or drop it")
    stability = outputs.get("stability", False)
    if isinstance(stability, dict):
        unknown = sorted(set(stability) - {"warn_only"})
        if unknown or not isinstance(stability.get("warn_only", False), bool):
            raise scene.error("outputs.stability", f"is true/false or {{ warn_only = true/false }}, got {stability!r}")
        stability, warn_only = True, stability.get("warn_only", False)
    else:
        stability, warn_only = bool(stability), False
    if stability and levels > 0 and not spec.entry.stored:
        stored = " or ".join(repr(name) for name in scene_methods() if METHODS[name].stored)
        raise scene.error("outputs.stability", f"the spectra need stored levels (shift and invert factors K^m), and the "
                                               f"{spec.method.name} method's levels are matrix-free; use method {stored} "
                                               f"for the spectra, or drop outputs.stability")
    operators = set(solve) | (set(range(levels + 1)) if figure is not None or stability else set())
    if refine is not None:
        operators |= {0, refine["level"]}
    if dynamics is not None:
        operators |= {0} | {m for spec in dynamics["models"] for m in spec["levels"]}
    component = None
    if displacement is not None:
        component = displacement.get("component", 0)
    plan = Plan(levels, solve, sorted(operators), invariance, float(outputs.get("tolerance", 1e-10)), refine,
                figure["node"] if figure else None, component, bool(outputs.get("vtu", False)),
                bool(outputs.get("hierarchy_file", False)),
                out_dir or outputs.get("dir", os.path.join("out", scene.name)), stability, warn_only,
                bool(outputs.get("error_vs_runtime", False)) and dynamics is None, dynamics)
    plan.coarsening = spec
    from peri_cg.app.stages.damage import read as read_damage

    plan.damage = read_damage(scene)
    from peri_cg.app.stages.nonlinear import read as read_nonlinear

    plan.nonlinear = read_nonlinear(scene)
    plan.route, plan.route_note = route(scene, plan, ranks)
    return plan


def check_name(scene: Scene) -> None:
    """scene.name names the default output directory out/<name>: one plain directory name, so that
    the files stay inside out/ (no ``/`` or ``\\``, not ``..``), are not hidden (no leading dot) and
    can be created (no control character, at most 255 bytes). A SceneError naming the field and a fix."""
    name = scene.name
    problems = [text for bad, text in (
        (not name.strip(), "it is empty"),
        ("/" in name or "\\" in name, "a '/' or '\\' would put the files outside out/"),
        (name.startswith("."), "a leading dot ('..', '.name') would put the files outside out/ or hide them"),
        (any(ord(c) < 32 or ord(c) == 127 for c in name), "it holds a control character"),
        (len(name.encode("utf-8", "surrogatepass")) > 255, "it is longer than a file name may be (255 bytes)"))
        if bad]
    if not problems:
        return
    fixed = re.sub(r"[/\\\x00-\x1f\x7f]+", "_", name).lstrip(".").strip()[:64] or "scene"
    raise scene.error("scene.name", f"{name!r} names the output directory out/<name> and {problems[0]}; give a plain "
                                    f"name, e.g. name = {fixed!r} (or choose the directory with [outputs] dir or --out)")


def route(scene: Scene, plan: Plan, ranks: int) -> tuple[str, str]:
    """(route, note) of a run on `ranks` ranks, from ``[parallel] route`` ("auto" by default):

    * "distributed": every rank builds only its part of the model (owned nodes and ghosts), the
      rows of K^0 it owns and its share of every level (coarsening/layout.py); no rank holds
      all of K^0, of P or of K^m.
    * "replicated": every rank builds the whole model and K^0, and every level on COMM_SELF (the
      level-0 and coarse solves and the spectra are distributed).
    * "auto": "distributed" on several ranks when the scene needs nothing it lacks (`blockers`),
      else "replicated", with a note of why.
    """
    asked = scene.section("parallel").get("route", "auto")
    blocking = blockers(scene, plan)
    if asked == "distributed" and blocking:
        raise scene.error("parallel.route", f"'distributed' cannot run this scene: {blocking[0]}; drop that "
                                            f"output or set route = 'replicated' (or 'auto')")
    if asked == "distributed" or (asked == "auto" and ranks > 1 and not blocking):
        return "distributed", ""
    if asked == "auto" and ranks > 1:
        return "replicated", (f"replicated route on {ranks} ranks (every rank assembles all of K^0): {blocking[0]}; "
                              f"see docs/scaling.md for what the distributed route runs")
    return "replicated", ""


def blockers(scene: Scene, plan: Plan) -> list[str]:
    """What of a scene the distributed route does not run (each with its field), in scene order."""
    method = plan.coarsening.method.name
    out = []
    if plan.levels > 0 and not plan.coarsening.entry.distributed:
        distributed = sorted(name for name in scene_methods() if METHODS[name].distributed)
        out.append(f"coarsening.method = {method!r} builds every level on each rank (the distributed route coarsens "
                   f"with method {' or '.join(repr(name) for name in distributed)})")
    replicated_only = {"outputs.error_vs_runtime": plan.error_vs_runtime,
                       "outputs.hierarchy_file": plan.hierarchy_file,
                       "[dynamics]": plan.dynamics is not None, "[damage]": plan.damage is not None,
                       "[nonlinear]": plan.nonlinear is not None}
    for field, wanted in replicated_only.items():
        if wanted:
            out.append(f"{field} runs on the replicated route only")
    return out
