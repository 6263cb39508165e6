"""The distributed hierarchy on 1 and 2 ranks: time and peak memory per rank of every stage.

    .venv/bin/python benchmarks/distributed_scaling.py [--sizes 64 128 192] [--ranks 1 2] [--write docs/scaling.md]
    (one worker: [mpiexec -n R] .venv/bin/python benchmarks/distributed_scaling.py --worker N OUT.json [-log_view])

Issue 12, items 1-3 and the memory target: "2 ranks: peak memory per rank <= 0.6x the serial
peak on the largest 2D case that fits". The route is the distributed layout end to end
(coarsening/layout.py, coarsening/distributed_hierarchy.py): no rank holds all of K^0, P or
K^m; every rank holds the body's coordinates, volumes and ids. Body: a bond-based plate of
2n x n nodes (horizon 3.015 h), clamped left, pulled right; levels 1 and 2
at radius 1, group 1 (the PCMG variant of docs/multigrid.md), no certificate. Stages, each timed
and metered per rank (peri_cg/studies/footprint.py):

    K0            local model (owned nodes + ghosts, local bonds) and the distributed K^0
    pieces        the pieces cracks cut (partition.components: the local bond graphs, their chains gathered)
    selection     the node sets and volumes of levels 1-2 (coarsening/distributed_selection.py: each
                  rank decides its owned nodes; the sets, 1/2^(d m) of the nodes, replicated)
    level m       the local model out to the patch reach, patch solves, P (MPIAIJ), MatPtAP
    factor L0     MUMPS LDL^T of the constrained K^0 (distributed)
    solve MG      CG + PCMG over levels 0, 2 with the distributed P (set-up included)
    solve GAMG    CG + GAMG with the rigid near-nullspace (set-up included), for comparison
    smoothed level  the node sets again and the smoothed level (coarsening/smoothed.py, sweeps 0:
                  P_0 and P^T K^0 P, no patch solves) at level SMOOTHED[dim], once the localized
                  levels are freed
    solve MG smoothed  CG + PCMG over levels 0 and that level

Each (n, ranks) runs in a fresh worker process (one BLAS thread per process, as benchmarks/scaling.py).
Between stages the worker gives freed heap memory back to the system (`release_freed_memory`,
glibc's malloc_trim; the hierarchy's build does so itself), so that each stage's peak is what is
live plus its own work, not what glibc kept of an earlier stage's; `--no-trim` leaves that out.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from peri_cg.studies.cost_model import CLUSTER, fit, message_seconds, per_rank, split_by_ranks
from peri_cg.studies.footprint import Stages, max_op, status

from _docs import write_section  # benchmarks/_docs.py
from scaling import run_worker  # benchmarks/scaling.py

# The coarse levels of each dimension (2D: levels 1-2, radius 1, group 1; 3D: level 1, radius 1,
# group 2, as benchmarks/scaling.py), and the stages each worker meters.
LEVELS = {2: ([1, 2], 1, 1), 3: ([1], 1, 2)}
# The coarse level of the smoothed PCMG (coarsening/smoothed.py, no smoothing step): the two-level
# cycle of docs/multigrid.md that was fastest in each dimension.
SMOOTHED = {2: 2, 3: 1}


def stages_of(dim: int) -> list[str]:
    return (["K0", "pieces", "selection"] + [f"level {m}" for m in LEVELS[dim][0]]
            + ["factor L0", "solve MG", "solve GAMG", "smoothed level", "solve MG smoothed"])


def worker(dim: int, n: int, out: str):
    import petsc4py

    petsc4py.init(sys.argv[:1] + [a for a in sys.argv if a.startswith("-log")])
    import slepc4py

    slepc4py.init(sys.argv[:1])
    from petsc4py import PETSc

    import peri_cg as pc
    from peri_cg.coarsening.distributed_hierarchy import hierarchy_on
    from peri_cg.linalg.petsc import release_freed_memory
    from peri_cg.coarsening.localized import Localized
    from peri_cg.coarsening.smoothed import Smoothed
    from peri_cg.linalg import petsc as pp
    from peri_cg.model import partition
    from peri_cg.model.discretization import Discretization
    from peri_cg.solvers.multigrid import krylov_solve, solve_multigrid
    from peri_cg.solvers.problem import Displacement, Problem
    from peri_cg.solvers.systems import in_place_system

    comm = PETSc.COMM_WORLD
    trim = "--no-trim" not in sys.argv
    stage = Stages(comm, before=release_freed_memory if trim else None)
    base = comm.tompi4py().allreduce(status("VmRSS"), op=max_op())
    h = 1.0 / n
    levels, radius, group = LEVELS[dim]
    if dim == 2:
        body = pc.grid((2.0, 1.0), h, thickness=10 * h)
        disc = Discretization(body, 3.015 * h, pc.BondBased(youngs_modulus=1e9))
    else:
        body = pc.grid((2.0, 1.0, 1.0), h)
        disc = Discretization(body, 2.015 * h, pc.LPS.from_youngs(1e9, 0.25))
    x = body.points[:, 0]
    left, right = np.flatnonzero(x < 2 * h), np.flatnonzero(x > 2.0 - 2 * h)
    problem = Problem([Displacement("left", left, [0.0] * dim), Displacement("right", right, [2e-3] + [None] * (dim - 1))],
                      body.volumes, dim, body.points)
    with stage("K0"):
        local = disc.local(comm, disc.stencil())
        ghosts = comm.tompi4py().allgather(len(local.nodes) - local.n_owned)
        K0 = partition.distributed_stiffness(local, body.n_nodes, disc.materials, comm, disc.mixing)
    with stage("pieces"):
        _, labels = partition.components(local, body.n_nodes, comm)
        del local
    with stage("selection"):
        hierarchy = hierarchy_on(disc, K0, labels, comm, levels[-1], problem.nodes_to_keep(),
                                 Localized(radius=radius, group=group, certify=False), build=[])
    for m in levels:
        with stage(f"level {m}"):
            hierarchy[m]
    with hierarchy:
        finest = hierarchy[0]
        fixed, values = problem.constraints(finest)
        system = in_place_system(finest.operator, problem.load(finest), fixed, values, dim, comm, None)
        with pp.destroying(system.A, system.b, system.x), stage("factor L0"):
            with pp.destroying(PETSc.KSP().create(comm)) as ksp:
                ksp.setOperators(system.A)
                ksp.setType("preonly")
                ksp.getPC().setType("cholesky")
                ksp.getPC().setFactorSolverType("mumps")
                ksp.setUp()
        with stage("solve MG"):
            mg_solution, mg = solve_multigrid(hierarchy, problem, comm, levels=[0, levels[-1]])
        with stage("solve GAMG"):
            gamg_solution, gamg = krylov_solve(finest, problem, comm, "gamg_", lambda ksp, A, owned: ksp.getPC().setType("gamg"))
        agree = float(np.abs(mg_solution.u - gamg_solution.u).max() / np.abs(gamg_solution.u).max())
        nnz = [int(hierarchy[m].operator.mat.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"]) for m in [0] + levels]
        hierarchy.method.release()  # the localized levels' Mats, before the smoothed level is built
        K0 = K0.duplicate(copy=True)  # the smoothed hierarchy's own (closing this one destroys K^0)
    coarse = SMOOTHED[dim]
    with stage("smoothed level"):
        smoothed = hierarchy_on(disc, K0, labels, comm, coarse, problem.nodes_to_keep(), Smoothed(0),
                                build=[coarse])
    with smoothed, stage("solve MG smoothed"):
        smoothed_solution, mg_smoothed = solve_multigrid(smoothed, problem, comm, levels=[0, coarse])
    agree = max(agree, float(np.abs(smoothed_solution.u - gamg_solution.u).max() / np.abs(gamg_solution.u).max()))
    if comm.getRank() == 0:
        from peri_cg.app.environment import blas_kernel

        record = {"dim": dim, "n": n, "ranks": comm.getSize(), "dofs": dim * body.n_nodes, "nonzeros": nnz,
                  "blas": blas_kernel(), "date": time.strftime("%Y-%m-%d"),
                  "ghost_nodes": ghosts, "mg": {k: mg[k] for k in ("iterations", "setup_seconds", "solve_seconds",
                                                                   "operator_complexity")},
                  "gamg": {k: gamg[k] for k in ("iterations", "setup_seconds", "solve_seconds", "operator_complexity")},
                  "mg_smoothed": {k: mg_smoothed[k] for k in ("iterations", "setup_seconds", "solve_seconds",
                                                              "operator_complexity")},
                  "mg_vs_gamg_solution": agree, "base_mb": base, "stages": stage.rows}
        with open(out, "w") as f:
            json.dump(record, f)


def run(dim: int, n: int, ranks: int, folder: str, trim: bool = True) -> dict:
    out = os.path.join(folder, f"distributed_{dim}d_{n}_{ranks}.json")
    return run_worker(__file__, [str(dim), str(n), out] + ([] if trim else ["--no-trim"]), out, ranks)


def smoothed_iterations(record: dict) -> str:
    return str(record["mg_smoothed"]["iterations"]) if "mg_smoothed" in record else "-"


def peak(record: dict) -> float:
    """The largest peak RSS of any rank over all stages (MB)."""
    return max(max(row["peak_mb"]) for row in record["stages"].values())


def tables(results: list[dict]) -> str:
    lines = []
    for dim in sorted({r.get("dim", 2) for r in results}):
        rs = [r for r in results if r.get("dim", 2) == dim]
        lines += dimension_tables(rs, dim) + model_tables(rs, dim)
    return "\n".join(lines) + "\n"


def dimension_tables(results: list[dict], dim: int) -> list[str]:
    stages = stages_of(dim)
    levels = LEVELS[dim][0]
    body = ("a bond-based plate of 2n x n nodes, levels 1-2 at radius 1, group 1" if dim == 2 else
            "an LPS block of 2n x n x n nodes, level 1 at radius 1, group 2")
    head = ("| DOFs | ranks | ghosts per rank | " + " | ".join(stages)
            + " | peak MB per rank | MG its, smoothed (GAMG) |")
    lines = [f"**{dim}D** ({body}). Seconds / own MB of each stage (largest over the ranks), and the largest peak "
             "of any rank.", "", head, "|" + "---:|" * (len(stages) + 5)]
    for r in results:
        cells = [f"{r['stages'][s]['seconds']:.2f} / {max(r['stages'][s]['own_mb']):.0f}" for s in stages]
        lines.append(f"| {r['dofs']} | {r['ranks']} | {max(r['ghost_nodes'])} | " + " | ".join(cells)
                     + f" | {peak(r):.0f} | {r['mg']['iterations']}, {smoothed_iterations(r)} ({r['gamg']['iterations']}) |")
    lines += ["", f"{dim}D: the peak of each stage (MB, the largest rank): what is live during it, the stage's own work "
              "included.", "", "| DOFs | ranks | " + " | ".join(stages) + " |", "|" + "---:|" * (len(stages) + 2)]
    for r in results:
        lines.append(f"| {r['dofs']} | {r['ranks']} | " + " | ".join(f"{max(r['stages'][s]['peak_mb']):.0f}" for s in stages)
                     + " |")
    lines += ["", f"{dim}D: peak memory per rank, 2 ranks against 1 (target <= 0.6), and the total set-up + solve time "
              f"of PCMG, the hierarchy's build included (localized: selection + level{'s' if len(levels) > 1 else ''} "
              f"{'-'.join(map(str, levels))} + solve MG; smoothed: smoothed level, its selection included, + solve MG "
              f"smoothed), against GAMG's:", "",
              "| DOFs | peak 1 rank MB | peak 2 ranks MB | ratio | target | PCMG localized s (1 / 2 ranks) "
              "| PCMG smoothed s (1 / 2) | GAMG s (1 / 2) |",
              "|---:|---:|---:|---:|---|---:|---:|---:|"]
    by = {(r["dofs"], r["ranks"]): r for r in results}
    for dofs in sorted({r["dofs"] for r in results}):
        one, two = by.get((dofs, 1)), by.get((dofs, 2))
        if not (one and two):
            continue
        ratio = peak(two) / peak(one)

        def seconds(r, names):
            return sum(r["stages"][s]["seconds"] for s in names if s in r["stages"])

        localized = ["selection"] + [f"level {m}" for m in levels] + ["solve MG"]
        smoothed = ["smoothed level", "solve MG smoothed"]
        lines.append(f"| {dofs} | {peak(one):.0f} | {peak(two):.0f} | {ratio:.2f} | {'met' if ratio <= 0.6 else 'missed'} "
                     f"| {seconds(one, localized):.2f} / {seconds(two, localized):.2f} "
                     f"| {seconds(one, smoothed):.2f} / {seconds(two, smoothed):.2f} "
                     f"| {seconds(one, ['solve GAMG']):.2f} / {seconds(two, ['solve GAMG']):.2f} |")
    return lines + [""]


# How each stage of the distributed route scales to the cluster (peri_cg/studies/cost_model.py):
# local work over owned + halo nodes, a global MUMPS factorization, O(N) on every rank, or
# "mixed": a replicated part and a local one, told apart by the 1- and 2-rank runs of the largest size.
KINDS = {"K0": "local", "pieces": "mixed", "selection": "mixed", "factor L0": "factorization", "solve MG": "local",
         "solve GAMG": "local", "smoothed level": "mixed", "solve MG smoothed": "local"}


def model_tables(results: list[dict], dim: int) -> list[str]:
    """The fits c N^p of every stage (1-rank runs) and the cost per rank at 1e8 DOFs on the cluster."""
    serial = [r for r in results if r["ranks"] == 1]
    if len(serial) < 2:
        return []
    stages = stages_of(dim)
    t, m = fit(serial, stages, "seconds"), fit(serial, stages, "own_mb")
    big = serial[-1]
    n0 = big["dofs"]
    pair = next((r for r in results if r["ranks"] == 2 and r["dofs"] == n0), None)
    c = CLUSTER
    halo, patch_halo, mb, message = message_seconds(dim)
    lines = [f"**{dim}D fits** (1 rank, {len(serial)} sizes): seconds = c N^p and the stage's own MB = c N^p; and the "
             f"cost per rank at N = {c['N']:.0e} DOFs on {c['ranks']} ranks ({c['N'] / c['ranks']:.0f} DOFs per rank), "
             f"scaled from the largest run ({n0} DOFs) by each stage's law: local stages over owned + halo nodes (halo "
             f"{halo:.2f} of the owned nodes for the horizon, {patch_halo:.2f} for the patches; {mb:.2f} MB per rank "
             f"per halo exchange, {message * 1e3:.3f} ms), the level-0 MUMPS factorization by nested dissection at "
             f"parallel efficiencies {c['mumps_efficiency']} (time) and {c['mumps_memory_efficiency']} (memory), the "
             "replicated stages whole on every rank.", "",
             "| stage | kind | time p | time c | memory p | memory c | s per rank at 1e8 | GB per rank at 1e8 |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name in stages:
        kind = KINDS.get(name, "local")
        seconds, gb = big["stages"][name]["seconds"], max(big["stages"][name]["own_mb"]) / 1024
        if kind == "mixed" and pair is None:
            kind = "replicated"  # no 2-rank run to tell the parts apart: the whole stage on every rank
        if kind == "mixed":
            two = pair["stages"][name]
            (t_rep, t_div), (m_rep, m_div) = (split_by_ranks(seconds, two["seconds"]),
                                              split_by_ranks(gb, max(two["own_mb"]) / 1024))
            replicated, divided = per_rank("replicated", t_rep, m_rep, n0, dim), per_rank("local", t_div, m_div, n0, dim)
            s_rank, gb_rank = replicated[0] + divided[0], replicated[1] + divided[1]
            kind = f"mixed ({m_rep / gb:.0%} of the memory replicated)" if gb > 0 else kind
        else:
            s_rank, gb_rank = per_rank(kind, seconds, gb, n0, dim, patches=name.startswith("level"))
        if name.startswith("solve"):
            s_rank += 4 * big[name.split()[1].lower()]["iterations"] * message  # about 4 halo exchanges per iteration
        lines.append(f"| {name} | {kind} | {t[name][0]:.2f} | {t[name][1]:.2e} | {m[name][0]:.2f} | {m[name][1]:.2e} | "
                     f"{s_rank:.3g} | {gb_rank:.3g} |")
    # On every rank: the body's coordinates, volumes and material ids, level 0's node list and volumes,
    # the pieces (int32), and each coarse level's nodes, volumes and pieces (1/2^(d m) of the nodes).
    per_node = (dim + 2) * 8 + 16 + 4 + 20 * sum(2.0 ** (-dim * m) for m in range(1, LEVELS[dim][0][-1] + 1))
    lines.append(f"| body and level arrays | replicated | - | - | 1.00 | {per_node / dim / 2**20:.2e} | - | "
                 f"{c['N'] / dim * per_node / 2**30:.3g} |")
    return lines + [""]


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 192], help="n of the 2D plates (2n x n nodes)")
    parser.add_argument("--sizes3d", type=int, nargs="*", default=[], help="n of the 3D blocks (2n x n x n nodes)")
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--write", help="put the tables into this markdown file (between the markers)")
    parser.add_argument("--keep", help="keep the workers' JSON records in this folder")
    parser.add_argument("--no-trim", action="store_true", help="do not give freed heap memory back between stages")
    parser.add_argument("--render", nargs="+", metavar="FOLDER",
                        help="no runs: the tables from the records kept (--keep) in these folders")
    args = parser.parse_args()
    from peri_cg.app.environment import blas_kernel

    results = []
    if args.render:
        import glob

        files = sorted(f for folder in args.render for f in glob.glob(os.path.join(folder, "distributed_*d_*.json")))
        for f in files:
            with open(f) as handle:
                results.append(json.load(handle))
        results.sort(key=lambda r: (r["dim"], r["dofs"], r["ranks"]))
        args.sizes = sorted({r["n"] for r in results if r["dim"] == 2})
        args.sizes3d = sorted({r["n"] for r in results if r["dim"] == 3})
    with tempfile.TemporaryDirectory() as scratch:
        folder = args.keep or scratch
        os.makedirs(folder, exist_ok=True)
        for dim, sizes in () if args.render else ((2, args.sizes), (3, args.sizes3d)):
            for n in sizes:
                for ranks in args.ranks:
                    t0 = time.perf_counter()
                    results.append(run(dim, n, ranks, folder, not args.no_trim))
                    print(f"{dim}D n={n} ranks={ranks}: {time.perf_counter() - t0:.1f} s, peak {peak(results[-1]):.0f} MB",
                          flush=True)
    first = results[0] if results else {}  # what the workers recorded (a render keeps their BLAS and date)
    flags = (f" --sizes3d {' '.join(map(str, args.sizes3d))}" if args.sizes3d else "") + (" --no-trim" if args.no_trim else "")
    text = (f"Command: `.venv/bin/python benchmarks/distributed_scaling.py --sizes {' '.join(map(str, args.sizes))}{flags}`; "
            f"BLAS: {first.get('blas', blas_kernel())}; {first.get('date', time.strftime('%Y-%m-%d'))}; "
            f"2 shared cores.\n\n" + tables(results))
    print(text)
    if args.write:
        write_section(args.write, "distributed", text)


if __name__ == "__main__":
    main()
