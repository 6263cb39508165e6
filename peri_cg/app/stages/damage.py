"""Stage damage: a quasi-static crack from the scene's [damage] section (issue 23), at level 0 or coarse-grained.

`read(scene)` checks the section's values for make_plan (app/plan.py), so `check` and `run` refuse
the same scenes with the same one-line error, and returns the plan's `damage` settings (None
without the section):

    critical_stretch = s0        or   energy_release_rate = G0  (J/m^2; s0 per material, damage/criteria.py)
    increments = N               load factors lambda_n = n / N on every boundary value of the scene
    rule = "all" | "largest"     which bonds above s0 break before the re-solve (damage/quasistatic.py)
    max_iterations = 100         solves per increment; past it the run stops, its state kept, incomplete
    monitor = "<region>"         the [[boundary]] whose load and displacement make the curve
    unbreakable = ["<region>"]   regions whose bonds never break (a bond with an end in one: grips, where a
                                 prescribed displacement concentrates the stretch)
    solver = "level0"            how every solve is done (SOLVERS): "level0", K^0 reassembled and factored
                                 after every change; "low_rank", one factorization of the intact K^0 and
                                 Woodbury updates (damage/lowrank.py); "coarse", the exact coarse-grained body
                                 (damage/coarse.py: level `level` of an exact hierarchy, a kept region of
                                 level 0 that grows by the certificate). All three break the same bonds in
                                 the same order (tests/test_damage_coarse.py); "low_rank" and "coarse" run on
                                 one process.
    level = 2, fraction = 0.5, radius = <horizon>, keep = ["<region>"]
                                 "coarse" only: the coarse level, the certificate's threshold (a bond whose
                                 stretch bound reaches fraction s0 moves into the kept region), the radius
                                 around a damaged bond's ends that joins it, regions kept from the start

The stage runs damage.quasistatic.run on the model's level-0 bonds (after the scene's cracks) and
writes its files (app/stages/damage_files.py); report.json's "damage" holds the settings, s0 and
its G0, the counts, the stop and the files, and report.md gets its table (`markdown`).
"""
from __future__ import annotations

import numpy as np

from peri_cg.app.stages import base
from peri_cg.app.stages.base import Context, Remap, Stage
from peri_cg.errors import InputError

DEFAULTS = {"rule": "all", "max_iterations": 100, "solver": "level0"}
SOLVERS = ("level0", "low_rank", "coarse")
COARSE_KEYS = {"level": "level = 2 (the coarse level of the exact hierarchy)",
               "fraction": "fraction = 0.5 (the certificate's threshold, a fraction of s0 in (0, 1])",
               "radius": "radius = 0.0 (the distance around a damaged bond's ends that joins the kept region)",
               "keep": 'keep = ["<region>"] (regions kept at level 0 from the start)'}


def read(scene) -> dict | None:
    """The [damage] settings, checked (a SceneError naming the field and the fix), or None."""
    from peri_cg.damage.criteria import DIFFUSION_REFUSAL, LPS_REFUSAL, RULES

    table = scene.data.get("damage")
    if table is None:
        return None
    given = [key for key in ("critical_stretch", "energy_release_rate") if key in table]
    if len(given) != 1:
        raise scene.error("damage", "give exactly one of critical_stretch (the stretch at which a bond breaks, e.g. "
                                    "1e-3) or energy_release_rate (G0 in J/m^2, e.g. 100.0)" +
                          (f"; both are given" if given else ""))
    value = table[given[0]]
    if not np.isfinite(value) or not value > 0:
        raise scene.error(f"damage.{given[0]}", f"must be a positive finite number, got {value!r}; give e.g. "
                                                f"{'1e-3' if given[0] == 'critical_stretch' else '100.0'}")
    for j, material in enumerate(scene.section("material")):
        if material["law"] in ("lps", "diffusion"):
            raise scene.error(f"material[{j}].law", LPS_REFUSAL if material["law"] == "lps" else DIFFUSION_REFUSAL)
    settings = dict(DEFAULTS, **{k: v for k, v in table.items() if k not in given}, criterion={given[0]: value})
    if "increments" not in table:
        raise scene.error("damage.increments", "missing; add increments = 20 (load steps up to the scene's "
                                               "boundary values)")
    for key in ("increments", "max_iterations"):
        if settings[key] < 1:
            raise scene.error(f"damage.{key}", f"must be an integer >= 1, got {settings[key]}; e.g. "
                                               f"{key} = {20 if key == 'increments' else 100}")
    if settings["rule"] not in RULES:  # the schema's choices already refuse it; kept for library callers
        raise scene.error("damage.rule", f"must be one of {list(RULES)}")
    boundary = [b["region"] for b in scene.section("boundary")]
    if not boundary:
        raise scene.error("damage", "needs a [[boundary]] problem to load; add a support and a displacement or force")
    if "monitor" in settings and settings["monitor"] not in boundary:
        raise scene.error("damage.monitor", f"{settings['monitor']!r} is no [[boundary]] region; use one of {boundary}")
    regions = [r["name"] for r in scene.section("region")]
    for key in ("unbreakable", "keep"):
        for j, name in enumerate(settings.get(key, [])):
            if name not in regions:
                raise scene.error(f"damage.{key}[{j}]", f"{name!r} is no [[region]]; use one of {regions}")
    read_coarse(scene, settings)
    return settings


def read_coarse(scene, settings: dict) -> None:
    """The coarse solver's keys: only with solver = "coarse", each in its range."""
    if settings["solver"] not in SOLVERS:  # the schema's choices already refuse it; kept for library callers
        raise scene.error("damage.solver", f"must be one of {list(SOLVERS)}")
    given = [key for key in COARSE_KEYS if key in settings]
    if settings["solver"] != "coarse":
        if given:
            raise scene.error(f"damage.{given[0]}", f"is a key of the coarse solver; add solver = \"coarse\" or "
                                                   f"remove it (solver is {settings['solver']!r})")
        return
    if settings.get("level", 2) < 1:
        raise scene.error("damage.level", f"must be an integer >= 1, got {settings['level']}; e.g. "
                                          f"{COARSE_KEYS['level']}")
    fraction = settings.get("fraction", 0.5)
    if not np.isfinite(fraction) or not 0.0 < fraction <= 1.0:
        raise scene.error("damage.fraction", f"must lie in (0, 1], got {fraction!r}; e.g. {COARSE_KEYS['fraction']}")
    radius = settings.get("radius", 0.0)
    if not np.isfinite(radius) or radius < 0:
        raise scene.error("damage.radius", f"must be a finite number >= 0, got {radius!r}; e.g. "
                                           f"{COARSE_KEYS['radius']}")


def coarse_keep(settings: dict, model) -> np.ndarray:
    """The nodes the coarse solver retains from the start: the problem's and the `keep` regions'."""
    keep = [model.problem.nodes_to_keep()] + [model.regions[name] for name in settings.get("keep", [])]
    return np.unique(np.concatenate(keep).astype(np.int64))


LEVEL_FIX = "use a lower damage.level"


def check_level(scene, plan, model, labels: np.ndarray) -> None:
    """`check`'s test of the coarse solver's level against the body (the node selection alone)."""
    settings = plan.damage
    if settings and settings["solver"] == "coarse":
        base.check_level(scene, model, settings.get("level", 2), coarse_keep(settings, model), labels,
                         "damage.level", LEVEL_FIX)


def make_solver(context: Context, settings: dict, bondset, s0: np.ndarray):
    """The quasistatic.run solver `settings["solver"]` names (read's SOLVERS)."""
    from peri_cg.damage import quasistatic
    from peri_cg.damage.coarse import CoarseExact
    from peri_cg.damage.lowrank import Level0LowRank

    kind, model, comm = settings["solver"], context.model, context.comm
    if kind == "level0":
        return quasistatic.Level0(bondset, comm)
    if comm.getSize() > 1:
        raise context.scene.error("damage.solver", f"{kind!r} runs on one process ({comm.getSize()} here); run "
                                                   f"without mpiexec or use solver = \"level0\"")
    if kind == "low_rank":
        return Level0LowRank(bondset, model.problem, comm)
    try:
        return CoarseExact(bondset, model.problem, s0, comm, levels=settings.get("level", 2),
                           radius=settings.get("radius"), fraction=settings.get("fraction", 0.5),
                           keep=coarse_keep(settings, model))
    except InputError as error:
        raise base.level_error(context.scene, error, "damage.level", LEVEL_FIX) from None


def solver_record(solver) -> dict:
    """What report.json keeps of the solver: its factorizations, counts and times (and the certificate)."""
    record = {"factorizations": int(solver.factorizations)}
    for name in ("counts", "times", "certificate"):
        if hasattr(solver, name):
            record[name] = {k: (float(v) if isinstance(v, (float, np.floating)) else int(v))
                            for k, v in getattr(solver, name).items()}
    return record


def run_damage(context: Context) -> None:
    from peri_cg.app.stages.damage_files import write_outputs
    from peri_cg.damage import criteria, quasistatic
    from peri_cg.damage.bondset import BondSet

    model, settings = context.model, context.plan.damage
    criterion = criteria.Criterion(**settings["criterion"])
    bondset = BondSet(model.body, model.bonds, model.materials, model.mixing)
    s0 = criterion.per_bond(model.body, model.bonds, model.materials)
    grips = np.zeros(model.body.n_nodes, dtype=bool)
    for name in settings.get("unbreakable", []):
        grips[model.regions[name]] = True
    held = grips[model.bonds.pairs].any(axis=1)
    s0[held] = np.inf
    dim, section = model.body.dim, model.body.section
    per_material = criterion.per_material(model.materials, dim, model.horizon, section)
    run = quasistatic.Settings(settings["increments"], settings["rule"], settings["max_iterations"],
                               settings.get("monitor"))
    solver = make_solver(context, settings, bondset, s0)
    result = quasistatic.run(bondset, model.problem, s0, run, context.comm, solver=solver)
    record = {
        "solver": settings["solver"], **solver_record(solver), "rule": run.rule, "increments": run.increments, "max_iterations": run.max_iterations,
        "criterion": settings["criterion"], "monitor": result.monitor,
        "materials": [{"material": int(i), "critical_stretch": s,
                       "energy_release_rate": criteria.energy_release_rate(s, model.materials[i], dim, model.horizon,
                                                                          section)}
                      for i, s in sorted(per_material.items())],
        "bonds": bondset.n_bonds, "unbreakable_bonds": int(np.count_nonzero(held)), "broken": len(result.broken),
        "solves": result.solves, "scaled": result.scaled,
        "increments_run": result.frames[-1][0] if result.frames else 0,
        "peak_load": max((c["load"] for c in result.curve), key=abs, default=0.0),
        "final_load": result.curve[-1]["load"] if result.curve else 0.0,
        "separated": result.separated, "complete": result.complete, "stop": result.stop,
        "seconds": result.seconds, "max_damage": float(bondset.damage().max()),
    }
    record["files"] = write_outputs(context, bondset, result)
    context.damage = record
    if not result.complete:
        fix = ("the crack left a mechanism the level-0 solver's pins did not remove (docs/damage.md section 3); "
               "a finer grid or a larger horizon factor gives the damaged nodes more bonds" if "refused" in result.stop
               else "raise damage.max_iterations or use more damage.increments (smaller load steps)")
        context.warn(f"damage: the run is incomplete: {result.stop}; the state so far is written; {fix}")


def markdown(report: dict) -> list[str]:
    """report.md's damage section: one table of the run."""
    d = report.get("damage")
    if not d:
        return []
    (key, value), = d["criterion"].items()
    s0 = ", ".join(f"{m['critical_stretch']:.4e} (G0 {m['energy_release_rate']:.4g})" for m in d["materials"])
    rows = [("criterion", f"{key} = {value:g}"), ("s0 per material (G0 J/m^2)", s0),
            ("solver (factorizations)", f"{d.get('solver', 'level0')} ({d.get('factorizations', '-')})"),
            ("rule", d["rule"]), ("increments run / given", f"{d['increments_run']} / {d['increments']}"),
            ("unbreakable bonds", d.get("unbreakable_bonds", 0)),
            ("solves (and increments scaled, K^0 unchanged)", f"{d['solves']} ({d.get('scaled', 0)})"),
            ("bonds broken / total", f"{d['broken']} / {d['bonds']}"),
            ("max node damage", f"{d['max_damage']:.3f}"),
            (f"peak load ({d['monitor']['condition']}, component {d['monitor']['component']})", f"{d['peak_load']:.6g}"),
            ("final load", f"{d['final_load']:.6g}"), ("separated", "yes" if d["separated"] else "no"),
            ("complete", "yes" if d["complete"] else "NO (state so far written)"), ("stop", d["stop"]),
            ("seconds", f"{d['seconds']:.2f}")]
    where = "on a coarse-grained body" if d.get("solver") == "coarse" else "at level 0"
    return (["", f"Damage (quasi-static crack {where}; damage_curve.csv/.json/.png, damage_bonds.csv/.json, "
                 "damage.pvd, damage_crack.png):", "", "| quantity | value |", "|---|---|"]
            + [f"| {name} | {value} |" for name, value in rows])


DAMAGE = Stage("damage", run_damage, wanted=lambda plan: getattr(plan, "damage", None) is not None,
               needs=("model",), provides=("damage",), writes=("damage",),
               errors=(Remap(InputError, "damage"),))
