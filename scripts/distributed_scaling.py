"""The distributed hierarchy on 1 and 2 ranks: time and peak memory per rank of every stage.

    .venv/bin/python scripts/distributed_scaling.py [--sizes 64 128 192] [--ranks 1 2] [--write docs/scaling.md]
    (one worker: [mpiexec -n R] .venv/bin/python scripts/distributed_scaling.py --worker N OUT.json [-log_view])

Issue 12, items 1-3 and the memory target: "2 ranks: peak memory per rank <= 0.6x the serial
peak on the largest 2D case that fits". The route is coarsening/distributed.py end to end: no
rank holds all of K^0, P or K^m; every rank holds the body's coordinates, volumes and ids. Body: a
bond-based plate of 2n x n nodes (horizon 3.015 h), clamped left, pulled right; levels 1 and 2
at radius 1, group 1 (the PCMG variant of docs/multigrid.md), no certificate. Stages, each timed
and metered per rank (peri_cg/studies/footprint.py):

    K0            local model (owned nodes + ghosts, local bonds) and the distributed K^0
    selection     pieces (partition.components) and the node sets of levels 1-2 (replicated, O(N))
    level m       the local model out to the patch reach, patch solves, P (MPIAIJ), MatPtAP
    factor L0     MUMPS LDL^T of the constrained K^0 (distributed)
    solve MG      CG + PCMG over levels 0, 2 with the distributed P (set-up included)
    solve GAMG    CG + GAMG with the rigid near-nullspace (set-up included), for comparison

Each (n, ranks) runs in a fresh worker process (one BLAS thread per process, as scripts/scaling.py).
Between stages the worker gives freed heap memory back to the system (`release_freed_memory`,
glibc's malloc_trim; the hierarchy's build does so itself), so that each stage's peak is what is
live plus its own work, not what glibc kept of an earlier stage's; `--no-trim` leaves that out.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from peri_cg.files.cache import atomic_text
from peri_cg.studies.footprint import Stages, max_op, status

BEGIN, END = "<!-- distributed:begin -->", "<!-- distributed:end -->"
STAGES = ["K0", "selection", "level 1", "level 2", "factor L0", "solve MG", "solve GAMG"]


def worker(n: int, out: str):
    import petsc4py

    petsc4py.init(sys.argv[:1] + [a for a in sys.argv if a.startswith("-log")])
    import slepc4py

    slepc4py.init(sys.argv[:1])
    from petsc4py import PETSc

    import peri_cg as pc
    from peri_cg.coarsening.distributed import Discretization, DistributedLocalized, hierarchy_on, release_freed_memory
    from peri_cg.linalg import petsc as pp
    from peri_cg.model import partition
    from peri_cg.solvers.multigrid import krylov_solve, solve_multigrid_distributed
    from peri_cg.solvers.problem import Displacement, Problem
    from peri_cg.solvers.systems import in_place_system

    comm = PETSc.COMM_WORLD
    trim = "--no-trim" not in sys.argv
    stage = Stages(comm, before=release_freed_memory if trim else None)
    base = comm.tompi4py().allreduce(status("VmRSS"), op=max_op())
    h = 1.0 / n
    body = pc.grid((2.0, 1.0), h, thickness=10 * h)
    disc = Discretization(body, 3.015 * h, pc.BondBased(youngs_modulus=1e9))
    x = body.points[:, 0]
    left, right = np.flatnonzero(x < 2 * h), np.flatnonzero(x > 2.0 - 2 * h)
    problem = Problem([Displacement("left", left, [0.0, 0.0]), Displacement("right", right, [2e-3, None])],
                      body.volumes, 2, body.points)
    with stage("K0"):
        local = disc.local(comm, disc.stencil())
        ghosts = comm.tompi4py().allgather(len(local.nodes) - local.n_owned)
        K0 = partition.distributed_stiffness(local, body.n_nodes, disc.materials, comm, disc.mixing)
    with stage("selection"):
        _, labels = partition.components(local, body.n_nodes, comm)
        del local
        hierarchy = hierarchy_on(disc, K0, labels, comm, 2, problem.nodes_to_keep(),
                                 DistributedLocalized(disc, radius=1, group=1, certify=False), build=[])
    for m in (1, 2):
        with stage(f"level {m}"):
            hierarchy[m]
    with hierarchy:
        finest = hierarchy[0]
        fixed, values = problem.constraints(finest)
        system = in_place_system(finest.operator, problem.load(finest), fixed, values, 2, comm, None)
        with pp.destroying(system.A, system.b, system.x), stage("factor L0"):
            with pp.destroying(PETSc.KSP().create(comm)) as ksp:
                ksp.setOperators(system.A)
                ksp.setType("preonly")
                ksp.getPC().setType("cholesky")
                ksp.getPC().setFactorSolverType("mumps")
                ksp.setUp()
        with stage("solve MG"):
            mg_solution, mg = solve_multigrid_distributed(hierarchy, problem, comm, levels=[0, 2])
        with stage("solve GAMG"):
            gamg_solution, gamg = krylov_solve(finest, problem, comm, "gamg_", lambda ksp, A, owned: ksp.getPC().setType("gamg"))
        agree = float(np.abs(mg_solution.u - gamg_solution.u).max() / np.abs(gamg_solution.u).max())
        nnz = [int(hierarchy[m].operator.mat.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"]) for m in range(3)]
    if comm.getRank() == 0:
        record = {"n": n, "ranks": comm.getSize(), "dofs": 2 * body.n_nodes, "nonzeros": nnz,
                  "ghost_nodes": ghosts, "mg": {k: mg[k] for k in ("iterations", "setup_seconds", "solve_seconds",
                                                                   "operator_complexity")},
                  "gamg": {k: gamg[k] for k in ("iterations", "setup_seconds", "solve_seconds", "operator_complexity")},
                  "mg_vs_gamg_solution": agree, "base_mb": base, "stages": stage.rows}
        with open(out, "w") as f:
            json.dump(record, f)


def run(n: int, ranks: int, folder: str, trim: bool = True) -> dict:
    out = os.path.join(folder, f"distributed_{n}_{ranks}.json")
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(n), out] + ([] if trim else ["--no-trim"])
    if ranks > 1:
        cmd = ["mpiexec", "--oversubscribe", "-n", str(ranks)] + cmd
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MALLOC_MMAP_THRESHOLD_="131072")
    subprocess.run(cmd, check=True, env=env)
    with open(out) as f:
        return json.load(f)


def peak(record: dict) -> float:
    """The largest peak RSS of any rank over all stages (MB)."""
    return max(max(row["peak_mb"]) for row in record["stages"].values())


def tables(results: list[dict]) -> str:
    head = "| DOFs | ranks | ghosts per rank | " + " | ".join(STAGES) + " | peak MB per rank | MG its (GAMG) |"
    lines = ["Seconds / own MB of each stage (largest over the ranks), and the largest peak of any rank.", "",
             head, "|" + "---:|" * (len(STAGES) + 5)]
    for r in results:
        cells = [f"{r['stages'][s]['seconds']:.2f} / {max(r['stages'][s]['own_mb']):.0f}" for s in STAGES]
        lines.append(f"| {r['dofs']} | {r['ranks']} | {max(r['ghost_nodes'])} | " + " | ".join(cells)
                     + f" | {peak(r):.0f} | {r['mg']['iterations']} ({r['gamg']['iterations']}) |")
    lines += ["", "The peak of each stage (MB, the largest rank): what is live during it, the stage's own work included.",
              "", "| DOFs | ranks | " + " | ".join(STAGES) + " |", "|" + "---:|" * (len(STAGES) + 2)]
    for r in results:
        lines.append(f"| {r['dofs']} | {r['ranks']} | " + " | ".join(f"{max(r['stages'][s]['peak_mb']):.0f}" for s in STAGES)
                     + " |")
    lines += ["", "Peak memory per rank, 2 ranks against 1 (target <= 0.6), and the total set-up + solve time of "
              "PCMG (hierarchy build included: levels 1-2 + solve MG) against GAMG's:", "",
              "| DOFs | peak 1 rank MB | peak 2 ranks MB | ratio | target | PCMG total s (1 / 2 ranks) | GAMG s (1 / 2) |",
              "|---:|---:|---:|---:|---|---:|---:|"]
    by = {(r["dofs"], r["ranks"]): r for r in results}
    for dofs in sorted({r["dofs"] for r in results}):
        one, two = by.get((dofs, 1)), by.get((dofs, 2))
        if not (one and two):
            continue
        ratio = peak(two) / peak(one)

        def mg_total(r):
            return sum(r["stages"][s]["seconds"] for s in ("level 1", "level 2", "solve MG"))

        lines.append(f"| {dofs} | {peak(one):.0f} | {peak(two):.0f} | {ratio:.2f} | {'met' if ratio <= 0.6 else 'missed'} "
                     f"| {mg_total(one):.2f} / {mg_total(two):.2f} | {one['stages']['solve GAMG']['seconds']:.2f} / "
                     f"{two['stages']['solve GAMG']['seconds']:.2f} |")
    return "\n".join(lines) + "\n"


def write_between(path: str, text: str):
    """Replace what lies between the markers BEGIN and END of the file with `text` (atomically)."""
    with open(path) as f:
        head, rest = f.read().split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    atomic_text(path, head + BEGIN + "\n" + text + END + tail)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(int(sys.argv[2]), sys.argv[3])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 192])
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--write", help="put the tables into this markdown file (between the markers)")
    parser.add_argument("--keep", help="keep the workers' JSON records in this folder")
    parser.add_argument("--no-trim", action="store_true", help="do not give freed heap memory back between stages")
    args = parser.parse_args()
    from peri_cg.app.environment import blas_kernel

    results = []
    with tempfile.TemporaryDirectory() as scratch:
        folder = args.keep or scratch
        os.makedirs(folder, exist_ok=True)
        for n in args.sizes:
            for ranks in args.ranks:
                t0 = time.perf_counter()
                results.append(run(n, ranks, folder, not args.no_trim))
                print(f"n={n} ranks={ranks}: {time.perf_counter() - t0:.1f} s, peak {peak(results[-1]):.0f} MB",
                      flush=True)
    flags = " --no-trim" if args.no_trim else ""
    text = (f"Command: `.venv/bin/python scripts/distributed_scaling.py --sizes {' '.join(map(str, args.sizes))}{flags}`; "
            f"BLAS: {blas_kernel()}; {time.strftime('%Y-%m-%d')}; 2 shared cores.\n\n" + tables(results))
    print(text)
    if args.write:
        write_between(args.write, text)


if __name__ == "__main__":
    main()
