"""The ``peri-cg`` command line: one subcommand per job, each a small function.

    peri-cg [-h] [--version] COMMAND [command arguments] [PETSc options]
    mpiexec -n 2 peri-cg info

Arguments are split in two before anything else happens (`split_argv`): peri-cg's own
arguments come first (the command, its positionals, ``--long`` options and one-letter ``-x``
options); the first PETSc-style option (a single dash and a name of two or more characters,
such as ``-log_view``, ``-ksp_type`` or ``-help``) and everything after it go to PETSc's options
database, as does everything after a literal ``--``. So PETSc options go last:

    peri-cg info -log_view
    peri-cg info -- -options_file my.opts

PETSc is initialized here, in `main`, with those arguments (``petsc4py.init``), never when
peri_cg is imported. Output is printed on rank 0 only.

Adding a command: write ``cmd_NAME(args) -> int`` and a ``_add_NAME(subparsers)`` that registers
it with ``set_defaults(func=cmd_NAME)``, and list it in `COMMANDS`.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from peri_cg import __version__
from peri_cg.app.environment import environment, format_environment

# --- argument handling ----------------------------------------------------------------------

def is_petsc_option(token: str) -> bool:
    """A PETSc-style option: one dash, then a name of at least two characters (``-ksp_type``).

    ``-h`` and other one-letter options stay with peri-cg; so do ``--long`` options and negative
    numbers (``-1.5``).
    """
    return (len(token) > 2 and token[0] == "-" and token[1] != "-"
            and (token[1].isalpha() or token[1] == "_"))


def split_argv(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(peri-cg arguments, PETSc arguments): PETSc gets the first PETSc-style option onwards."""
    argv = list(argv)
    for position, token in enumerate(argv):
        if token == "--":
            return argv[:position], argv[position + 1:]
        if is_petsc_option(token):
            return argv[:position], argv[position:]
    return argv, []


def init_petsc(petsc_args: Sequence[str], program: str | None = None):
    """Initialize petsc4py and slepc4py with ``[program] + petsc_args``; returns the PETSc module.

    If PETSc is already initialized in this process (``main`` called from Python), the arguments
    are inserted into the existing options database instead.
    """
    program = program or (sys.argv[0] if sys.argv and sys.argv[0] else "peri-cg")
    already = "petsc4py.PETSc" in sys.modules
    import petsc4py

    petsc4py.init([program] + list(petsc_args))
    import slepc4py

    slepc4py.init([program] + list(petsc_args))
    from petsc4py import PETSc

    if already and petsc_args:
        PETSc.Options().insertString(" ".join(petsc_args))
    return PETSc


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="peri-cg", allow_abbrev=False,
        description="Multiscale coarse-graining of linear peridynamics on PETSc and SLEPc.",
        epilog="PETSc options (-log_view, -ksp_type cg, -help, ...) go after the peri-cg arguments, "
               "or after a literal '--'. Run under MPI with: mpiexec -n 2 peri-cg COMMAND.")
    parser.add_argument("--version", action="version", version=f"peri_cg {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``peri-cg`` (and ``python -m peri_cg``); returns the exit code."""
    own, petsc_args = split_argv(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)  # -h, --version and usage errors exit before PETSc starts
    args.petsc_options_before = options_before(petsc_args)
    init_petsc(petsc_args)
    return int(args.func(args) or 0)


def options_before(petsc_args: Sequence[str]) -> set[str]:
    """The options already in PETSc's database that this command does not give (main called again
    in one process): a run warns about the unused options of its own command only."""
    if "petsc4py.PETSc" not in sys.modules:
        return set()
    from petsc4py import PETSc

    given = {token[1:] for token in petsc_args if is_petsc_option(token)}
    return set(PETSc.Options().getAll()) - given


def _rank() -> int:
    from petsc4py import PETSc

    return PETSc.COMM_WORLD.getRank()


def _comm():
    from petsc4py import PETSc

    return PETSc.COMM_WORLD


def _print(*lines: str) -> None:
    """Print on rank 0 of COMM_WORLD only."""
    if _rank() == 0:
        print("\n".join(lines), flush=True)


# --- info -------------------------------------------------------------------------------------

def cmd_info(args) -> int:
    env = environment()
    _print(json.dumps(env, indent=2) if args.json else "\n".join(format_environment(env)))
    return 0


def _add_info(subparsers) -> None:
    parser = subparsers.add_parser(
        "info", help="versions of peri_cg, PETSc, SLEPc, MPI and friends; solver packages; BLAS",
        description="Print the versions, MPI library and ranks, PETSc/SLEPc installation and the "
                    "availability of MUMPS, SuperLU_dist and hypre.")
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    parser.set_defaults(func=cmd_info)


# --- run, verify, check --------------------------------------------------------------------

def _setup_logging(verbose: bool):
    import logging

    # Progress on rank 0 only; warnings on rank 0 (every rank sees the same ones); errors anywhere.
    if _rank() == 0:
        level = logging.INFO if verbose else logging.WARNING
    else:
        level = logging.ERROR
    logging.basicConfig(level=level, format="peri-cg: %(message)s")


# Exit codes: 2 bad input (scene, files, the output location, resources), 3 a numerical or solver
# failure, 1 a verify that missed its tolerance.
EXIT_INPUT, EXIT_NUMERICAL = 2, 3


def failure(error: BaseException) -> tuple[int, str] | None:
    """(exit code, one-line message) of an error a scene command reports instead of a traceback."""
    from petsc4py import PETSc

    from peri_cg.errors import InputError, NumericalError

    if isinstance(error, InputError):
        code, text = EXIT_INPUT, str(error)
    elif isinstance(error, NumericalError):
        code, text = EXIT_NUMERICAL, str(error)
    elif isinstance(error, PETSc.Error):
        code, text = EXIT_NUMERICAL, f"PETSc error {error.ierr} ({error}); check the PETSc options"
    elif isinstance(error, MemoryError):
        code, text = EXIT_NUMERICAL, ("out of memory; run `peri-cg check` for the estimates, and use fewer levels, "
                                      "the localized method or a larger spacing")
    elif isinstance(error, OSError):
        code, text = EXIT_INPUT, f"{error.filename or ''}: {error.strerror or error}".lstrip(": ")
    else:
        return None
    return code, " ".join(text.split())  # one line, whatever the error's own lines


def _scene_command(func):
    """Every failure is one line on stderr (rank 0) and a non-zero exit code, on every rank: bad input
    (a bad scene, a missing file, an unusable --out) exit 2, a numerical or solver failure exit 3."""
    def wrapped(args) -> int:
        _setup_logging(not getattr(args, "quiet", False))
        try:
            return func(args)
        except (Exception, MemoryError) as error:
            known = failure(error)
            if known is None:
                raise
            if _rank() == 0:
                print(f"peri-cg: error: {known[1]}", file=sys.stderr, flush=True)
            return known[0]
    return wrapped


def _runner(args, force_invariance: bool = False):
    from petsc4py import PETSc

    from peri_cg.app import pipeline
    from peri_cg.app import scene

    runner = pipeline.Runner(scene.load(args.scene), args.out, PETSc.COMM_WORLD, force_invariance)
    runner.options_before = getattr(args, "petsc_options_before", set())
    return runner


def _estimates(runner, model) -> None:
    """The stages' memory and time, printed (rank 0); a ResourceError when they do not fit."""
    from peri_cg.app import resources

    sizes = runner.level_sizes(model)
    rows = resources.estimates(runner.plan, model, sizes, runner.context.method or _method(runner))
    _print("estimated memory and time per stage:", *resources.format_estimates(rows))
    resources.guard(rows)
    return sizes


def _method(runner):
    import logging

    method, deprecated = runner.plan.coarsening.method, runner.plan.coarsening.deprecated
    for text in deprecated:  # `check`: on stderr (a run also lists them in report.json's warnings)
        logging.getLogger("peri_cg.app.cli").warning("%s", text)
    return method


@_scene_command
def cmd_run(args) -> int:
    from peri_cg.app import pipeline

    runner = _runner(args)
    report = runner.run()
    _print(pipeline.markdown(report), closing_line(report, runner.plan.out_dir))
    return 0


def closing_line(report: dict, out_dir: str) -> str:
    """How many files the run wrote, of each kind (`file_counts`; the list is report.json's `files`), and
    what it kept from an earlier run (a reused hierarchy.npz is not rewritten)."""
    from peri_cg.files.cache import HIERARCHY_FILE

    stage = next((s for s in report.get("stages", []) if s["name"] == "hierarchy_file"), None)
    kept = [HIERARCHY_FILE] if (HIERARCHY_FILE in report["files"] and stage is not None and not stage["ran"]
                                and stage["reason"].startswith("reused")) else []
    wrote = [name for name in report["files"] if name not in kept]
    counts = f": {file_counts(wrote)}" if wrote else ""
    return f"wrote {len(wrote)} file{'s' if len(wrote) != 1 else ''} to {out_dir}{counts}" + (
        f"; reused {', '.join(kept)} (same scene content, not rewritten)" if kept else "")


NAMED = ("report.json", "report.md", "hierarchy.npz")  # a run's own files: counted by name, the others by kind


def file_counts(names) -> str:
    """How many files of each kind: "1 report.json, 1 report.md, 124 .vtu, 2 .png" (report.json and
    report.md and the hierarchy by name, then the others by extension, most first; the full list is
    report.json's `files`)."""
    import collections
    import os

    kinds = collections.Counter(name if name in NAMED else (os.path.splitext(name)[1] or os.path.basename(name))
                                for name in names)
    order = sorted(kinds, key=lambda k: (k not in NAMED, NAMED.index(k) if k in NAMED else -kinds[k], k))
    return ", ".join(f"{kinds[k]} {k}" for k in order)


@_scene_command
def cmd_verify(args) -> int:
    from peri_cg.app import pipeline

    report = _runner(args, force_invariance=True).run()
    inv = report["invariance"]
    levels = max(r["level"] for r in report["levels"])
    _print(pipeline.markdown(report),
           f"invariance: max_rel_displacement_diff={inv['max_rel_displacement_diff']:.3e} "
           f"max_rel_end_force_diff={inv['max_rel_end_force_diff']:.3e} levels={levels}")
    return 0 if inv["passed"] else 1


@_scene_command
def cmd_check(args) -> int:
    import logging

    from peri_cg.app import pipeline
    from peri_cg.app import scene

    from peri_cg.app.outdir import check_writable, collective

    loaded = scene.load(args.scene)
    runner = pipeline.Runner(loaded, args.out)
    collective(_comm(), lambda: check_writable(runner.plan.out_dir))
    model = scene.build(loaded)
    for text in model.deprecated:  # deprecated boundary keys: on stderr (a run lists them in report.json's warnings)
        logging.getLogger("peri_cg.app.cli").warning("%s", text)
    runner.check_outputs(model)
    sizes = _estimates(runner, model)
    _print(f"{args.scene}: ok: {model.body.n_nodes} nodes, {model.bonds.n_bonds} bonds, {model.dof} DOF(s) per "
           f"node, level sizes {sizes}, solves on levels {runner.plan.solve_levels}, "
           f"operators on levels {runner.plan.operator_levels}")
    return 0


def _add_scene_commands(subparsers) -> None:
    for name, func, text in (
            ("run", cmd_run, "run a scene: build, coarsen, solve and write what its [outputs] ask for"),
            ("verify", cmd_verify, "run a scene with the invariance check on; exit 1 if it misses its tolerance"),
            ("check", cmd_check, "validate a scene (keys, types, regions, cracks, levels) without solving")):
        parser = subparsers.add_parser(name, help=text, description=text)
        parser.add_argument("scene", help="the scene file (TOML), see docs/scenes.md")
        parser.add_argument("--out", help="output directory (default: [outputs] dir of the scene)")
        parser.add_argument("--quiet", action="store_true", help="no progress messages")
        parser.set_defaults(func=func)


COMMANDS = [_add_info, _add_scene_commands]


if __name__ == "__main__":
    sys.exit(main())
