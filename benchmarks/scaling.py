"""Time and peak memory per DOF of every stage, 2D and 3D, 1 and 2 ranks, and fitted constants.

    .venv/bin/python benchmarks/scaling.py [--quick] [--write docs/scaling.md]
    (one worker: [mpiexec -n R] .venv/bin/python benchmarks/scaling.py --worker DIM N OUT.json [-log_view])

Each (dimension, size, ranks) runs in a fresh worker process, so that every peak is its own: before
each stage the worker resets the kernel's peak-RSS counter (``echo 5 > /proc/self/clear_refs``)
and after it reads VmHWM: per rank, "peak" is the process's peak during the stage (all that is
live, the stage's transient included), "own" that peak less the resident set at the stage's
start (what the stage itself needs), "grown" what it leaves behind. Stages, in order:

    bonds         neighbour search (replicated: every rank)
    K0 serial     scipy assembly of the whole K^0 (replicated: what every rank does today)
    parts         the rank-one parts of K^0 that the localized method needs (replicated)
    K0 dist.      model.assembly.stiffness_matrix: each rank its rows (distributed)
    selection     node sets, volumes and pieces of every level (coarsen, nothing built; replicated)
    patches       the localized prolongation P of the coarse level (patch solves; replicated)
    PtAP          MatPtAP(K^0, P) in PETSc on all ranks (distributed)
    factor L0     MUMPS LDL^T of the constrained K^0 (distributed); factor Lm: of K^m
    solve MG      CG + the PCMG V-cycle to 1e-10 (distributed), set-up included
    spectra       SLEPc: lambda_max and the lowest modes of K^0 (shift-and-invert, MUMPS)

2D: bond-based plate (2n x n nodes, horizon 3.015 h), coarse level 2, radius 1; 3D: LPS block
(2n x n x n, horizon 2.015 h), coarse level 1, radius 1, group 2. The fits are np.polyfit of
log(seconds) and log(MB) against log(DOFs) on the 1-rank runs. docs/scaling.md discusses them.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from peri_cg.studies.cost_model import CLUSTER, FACTORIZATION_LAWS, fit, message_seconds, per_rank
from peri_cg.studies.footprint import Stages, max_op, status

from _docs import write_section  # benchmarks/_docs.py

STAGES = ["bonds", "K0 serial", "parts", "K0 dist.", "selection", "patches", "PtAP", "factor L0", "factor Lm", "solve MG",
          "spectra"]
DISTRIBUTED = ["K0 dist.", "PtAP", "factor L0", "solve MG", "spectra"]
SIZES = {2: [32, 64, 96, 128], 3: [6, 8, 10, 12]}


def worker(dim: int, n: int, out: str):
    import petsc4py

    petsc4py.init(sys.argv[:1] + [a for a in sys.argv if a.startswith("-log")])
    from petsc4py import PETSc

    import peri_cg as pc
    from peri_cg import examples
    from peri_cg.coarsening import coarsen
    from peri_cg.coarsening.localized import Localized
    from peri_cg.linalg import petsc as pp
    from peri_cg.model.assembly import stiffness_matrix, stiffness_parts
    from peri_cg.solvers.multigrid import interpolation, solve_multigrid
    from peri_cg.solvers.systems import in_place_system
    from peri_cg.solvers.stability import level_spectrum

    comm = PETSc.COMM_WORLD
    stage = Stages(comm)
    base = comm.tompi4py().allreduce(status("VmRSS"), op=max_op())  # the interpreter, numpy, PETSc
    shape, horizon = ((2 * n, n), 3.015) if dim == 2 else ((2 * n, n, n), 2.015)
    laws = {0: pc.BondBased(youngs_modulus=examples.E0)} if dim == 2 else {0: pc.LPS.from_youngs(examples.E0, 0.25)}
    coarse, method = ((2, Localized(radius=1, certify=False)) if dim == 2 else
                      (1, Localized(radius=1, group=2, certify=False)))
    with stage("bonds"):
        setup = examples.block(shape, h=1.0 / n, laws=laws, horizon=horizon)
    body, bonds, problem = setup.body, setup.bonds, setup.problem
    with stage("K0 serial"):
        K0 = pc.stiffness(body, bonds, laws)
    with stage("parts"):
        parts = stiffness_parts(body, bonds, laws)
    with stage("K0 dist."):
        A = stiffness_matrix(body, bonds, laws, comm)
    A.destroy()
    with stage("selection"):
        h = coarsen(body, K0, dim, coarse, problem.nodes_to_keep(), method, parts=parts, build=[])
    with stage("patches"):
        h[coarse]
    level0, levelm = h[0], h[coarse]
    f0, v0 = problem.constraints(level0)
    system = in_place_system(level0.operator, problem.load(level0), f0, v0, dim, comm, None)
    with pp.destroying(system.A, system.b, system.x) as (A0, _, _):
        with pp.destroying(interpolation(h, problem, 0, coarse, comm)) as Pm:  # P~ of solvers/multigrid.py
            nnz_P = int(Pm.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])
            with stage("PtAP"):
                Am = A0.ptap(Pm)
            with pp.destroying(Am):
                for name, M in (("factor L0", A0), ("factor Lm", Am)):
                    with stage(name), pp.destroying(PETSc.KSP().create(comm)) as ksp:
                        ksp.setOperators(M)
                        ksp.setType("preonly")
                        ksp.getPC().setType("cholesky")
                        ksp.getPC().setFactorSolverType("mumps")
                        ksp.setUp()  # MUMPS LDL^T (the Mat is not flagged SPD)
    with stage("solve MG"):
        _, stats = solve_multigrid(h, problem, comm, levels=[0, coarse])
    with stage("spectra"):
        level_spectrum(level0, body.points, None, None, comm)
    if comm.getRank() == 0:
        record = {"dim": dim, "n": n, "ranks": comm.getSize(), "dofs": level0.n_dofs, "nnz0": level0.nonzeros,
                  "nnz_m": levelm.nonzeros, "nnz_P": nnz_P, "iterations": stats["iterations"],
                  "base_mb": base, "stages": stage.rows}
        with open(out, "w") as f:
            json.dump(record, f)


def run(dim: int, n: int, ranks: int, folder: str) -> dict:
    out = os.path.join(folder, f"scaling_{dim}d_{n}_{ranks}.json")
    return run_worker(__file__, [str(dim), str(n), out], out, ranks)


def run_worker(script: str, args: list[str], out: str, ranks: int) -> dict:
    """Run `script --worker ARGS` in a fresh process (under mpiexec on `ranks` > 1) and return the
    JSON record it wrote to `out`. One BLAS thread per process (docs/multigrid.md), and large
    blocks always mmap-ed, so that a freed array leaves the resident set at once and each stage's
    own peak is its own (glibc otherwise keeps freed memory for the next stage to reuse). Also
    used by distributed_scaling.py and selection_memory.py."""
    cmd = [sys.executable, os.path.abspath(script), "--worker"] + args
    if ranks > 1:
        cmd = ["mpiexec", "--oversubscribe", "-n", str(ranks)] + cmd
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MALLOC_MMAP_THRESHOLD_="131072")
    subprocess.run(cmd, check=True, env=env)
    with open(out) as f:
        return json.load(f)


def peak(record: dict) -> float:
    """The process's peak RSS over all stages, MB, on the rank where it is largest."""
    return max(max(v["peak_mb"]) for v in record["stages"].values())


REPLICATED = ["bonds", "K0 serial", "parts", "selection", "patches"]
GLOBAL = ["factor L0", "factor Lm", "spectra"]    # MUMPS factorizations of a global matrix


def cluster_model(serial: list[dict], dim: int) -> list[str]:
    """Per rank at N DOFs on `ranks` ranks, scaled from the largest 1-rank run by the asymptotic laws
    (peri_cg/studies/cost_model.py): today (the replicated stages whole on every rank) and with every
    stage distributed (local work over owned + halo nodes; MUMPS at a parallel efficiency e)."""
    c, big = CLUSTER, serial[-1]
    N, p, n0 = c["N"], c["ranks"], big["dofs"]
    halo, patch_halo, mb, message = message_seconds(dim)
    lines = [f"**{dim}D on {p} ranks, N = {N:.0e} DOFs** ({N / p:.0f} DOFs per rank; halo {halo:.2f} of the owned "
             f"nodes for the horizon, {patch_halo:.2f} for the patches; {mb:.2f} MB per rank per "
             f"mat-vec: {message * 1e3:.3f} ms at {c['bandwidth'] / 1e9:.0f} GB/s and {c['latency'] * 1e6:.0f} us "
             f"per neighbour), scaled from {n0} DOFs", "",
             "| stage | law (time, memory) | today: s per rank | today: GB per rank | distributed: s per rank | "
             "distributed: GB per rank |", "|---|---|---:|---:|---:|---:|"]
    for name in STAGES:
        qt, qm = FACTORIZATION_LAWS[dim] if name in GLOBAL else (1.0, 1.0)
        t0, m0 = big["stages"][name]["seconds"], max(big["stages"][name]["own_mb"]) / 1024
        if name == "solve MG":  # its PCMG set-up (PtAP, coarse factorization) is in those two rows
            t0 = max(t0 - big["stages"]["PtAP"]["seconds"] - big["stages"]["factor Lm"]["seconds"], 0.1 * t0)
        dist_t, dist_m = per_rank("factorization" if name in GLOBAL else "local", t0, m0, n0, dim, name == "patches")
        if name == "solve MG":
            dist_t += 4 * big["iterations"] * message  # about 4 halo exchanges per CG iteration
        today_t, today_m = per_rank("replicated", t0, m0, n0, dim) if name in REPLICATED else (dist_t, dist_m)
        lines.append(f"| {name} | N^{qt:.2g}, N^{qm:.2g} | {today_t:.3g} | {today_m:.3g} | {dist_t:.3g} | {dist_m:.3g} |")
    return lines + [""]


def tables(results: list[dict]) -> str:
    lines = []
    for dim in (2, 3):
        for ranks in (1, 2):
            rs = [r for r in results if r["dim"] == dim and r["ranks"] == ranks]
            if not rs:
                continue
            lines += [f"**{dim}D, {ranks} rank{'s' if ranks > 1 else ''}**: seconds / own MB of each stage (largest over "
                      "the ranks), and the process's peak", "",
                      "| DOFs | " + " | ".join(STAGES) + " | peak MB | CG its |", "|---:|" + "---:|" * (len(STAGES) + 2)]
            for r in rs:
                cells = [f"{r['stages'][s]['seconds']:.2f} / {max(r['stages'][s]['own_mb']):.0f}" for s in STAGES]
                lines.append(f"| {r['dofs']} | " + " | ".join(cells) + f" | {peak(r):.0f} | {r['iterations']} |")
            lines.append("")
        serial = [r for r in results if r["dim"] == dim and r["ranks"] == 1]
        if len(serial) >= 2:
            t, m = fit(serial, STAGES, "seconds"), fit(serial, STAGES, "own_mb")
            lines += [f"**{dim}D fits (1 rank)**: seconds = c N^p and the stage's own peak MB = c N^p; extrapolated to N = 1e8 DOFs on one "
                      "rank (what the replicated stages would cost on every rank)", "",
                      "| stage | time p | time c | s at 1e8 | memory p | memory c | GB at 1e8 |", "|---|---:|---:|---:|---:|---:|---:|"]
            for s in STAGES:
                (pt, ct), (pm, cm) = t[s], m[s]
                lines.append(f"| {s} | {pt:.2f} | {ct:.2e} | {ct * 1e8**pt:.3g} | {pm:.2f} | {cm:.2e} | "
                             f"{cm * 1e8**pm / 1024:.3g} |")
            lines.append("")
            lines += cluster_model(serial, dim)
    for dim in (2, 3):
        one = [r for r in results if r["dim"] == dim and r["ranks"] == 1]
        two = {r["n"]: r for r in results if r["dim"] == dim and r["ranks"] == 2}
        both = [r for r in one if r["n"] in two]
        if both:
            r1, r2 = both[-1], two[both[-1]["n"]]
            ratio = peak(r2) / peak(r1)
            own = {s: max(r2["stages"][s]["own_mb"]) / max(max(r1["stages"][s]["own_mb"]), 1e-3) for s in DISTRIBUTED}
            lines.append(f"{dim}D, {r1['dofs']} DOFs: peak RSS per rank {peak(r1):.0f} MB on 1 rank, {peak(r2):.0f} MB "
                         f"on 2 ranks: ratio {ratio:.2f} (target <= 0.6: {'met' if ratio <= 0.6 else 'missed'}); above "
                         f"the process's base ({r1['base_mb']:.0f} MB): {(peak(r2) - r2['base_mb']) / (peak(r1) - r1['base_mb']):.2f}; "
                         "own memory per rank of the distributed stages, 2 ranks / 1 rank: "
                         + ", ".join(f"{s} {v:.2f}" for s, v in own.items()) + ".")
            lines.append("")
    return "\n".join(lines)


def main():
    if "--worker" in sys.argv:
        i = sys.argv.index("--worker")
        worker(int(sys.argv[i + 1]), int(sys.argv[i + 2]), sys.argv[i + 3])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two sizes per dimension")
    parser.add_argument("--write", help="put the tables into this markdown file between the markers")
    parser.add_argument("--folder", default="/tmp", help="where the workers write their JSON records")
    parser.add_argument("--render", help="only the tables, from the scaling_results.json of an earlier run")
    args = parser.parse_args()
    from peri_cg.app.environment import blas_kernel

    results = []
    if args.render:
        with open(args.render) as f:
            results = json.load(f)
    for dim in () if args.render else (2, 3):
        for n in SIZES[dim][:2] if args.quick else SIZES[dim]:
            for ranks in (1, 2):
                results.append(run(dim, n, ranks, args.folder))
                print(json.dumps({k: v for k, v in results[-1].items() if k != "stages"}), flush=True)
    text = (f"Command: `.venv/bin/python benchmarks/scaling.py{' --quick' if args.quick else ''}`; BLAS: {blas_kernel()}; "
            f"{time.strftime('%Y-%m-%d')}; 2 shared cores.\n\n" + tables(results))
    print(text)
    with open(os.path.join(args.folder, "scaling_results.json"), "w") as f:
        json.dump(results, f)
    if args.write:
        write_section(args.write, "scaling", text)


if __name__ == "__main__":
    main()
