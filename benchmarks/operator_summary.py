"""The main job (issue 2 stage): assemble the default body's operators and summarize them.

Run it with either of

    make demo                                        # sets everything up first, then runs this
    mpiexec -n 2 .venv/bin/python benchmarks/operator_summary.py    # distributed: each rank assembles its own rows

(as root, Open MPI also wants OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1, which
the Makefile exports). PETSc options work as usual, e.g. ``-log_view`` breaks the cost down by
stage (bond search, then one stage per operator). Two options of this script:

    -demo_spacing 0.025     node spacing h (the extents must be whole multiples of it)
    -demo_ratio 3.015       horizon over spacing, delta / h

The default body is the seed's composite bar with a crack: a 2D bar 4.0 m x 1.0 m (thickness
1 m), spacing h = 0.025 m, horizon delta = 3.015 h, a stiff layer 0.4 <= y <= 0.6 with 10x the
Young's modulus (and, for diffusion, 10x the conductivity), and a crack segment from (2.0, 0.0)
to (2.0, 0.3) that removes every bond crossing it. Operators, each assembled with
`peri_cg.model.assembly.stiffness_matrix` (rigid-body near-nullspace attached):

    bond-based  PMB, plane stress (nu = 1/3 by the model), E = 1 GPa, layer 10 GPa
    LPS         plane strain, nu = 0.3, E = 1 GPa, layer 10 GPa
    diffusion   conductivity 1 W/(m K), layer 10 W/(m K)

Rank 0 prints one row per operator: nodes, bonds, DOFs, global nonzeros (A.getInfo), symmetry
error ||A - A^T||_F / ||A||_F, rigid-body residual max_j ||A r_j|| / (||A||_inf ||r_j||) over the
near-nullspace vectors r_j (||A||_inf bounds ||A||_2 from above for a symmetric A), and the
assembly time (max over ranks, including the PETSc conversion); the bond search time is printed
once, since all three operators share the bonds. The same numbers go to out/demo.json.
"""
import json
import os
import sys
import time

import petsc4py

petsc4py.init(sys.argv)
from mpi4py import MPI  # noqa: E402
from petsc4py import PETSc  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg.model import assembly as assemble  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "out")

LENGTH, HEIGHT = 4.0, 1.0
LAYER = pc.Box([0.0, 0.4], [LENGTH, 0.6])           # material 1, 10x stiffer
CRACK = pc.SegmentCrack((2.0, 0.0), (2.0, 0.3))
E, CONTRAST, NU_LPS, CONDUCTIVITY = 1.0e9, 10.0, 0.3, 1.0

OPERATORS = {
    "bond-based": [pc.BondBased(youngs_modulus=E, plane="stress"),
                   pc.BondBased(youngs_modulus=CONTRAST * E, plane="stress")],
    "LPS": [pc.LPS.from_youngs(E, NU_LPS, plane="strain"),
            pc.LPS.from_youngs(CONTRAST * E, NU_LPS, plane="strain")],
    "diffusion": [pc.Diffusion(CONDUCTIVITY), pc.Diffusion(CONTRAST * CONDUCTIVITY)],
}


def timed(comm, work):
    """(result, seconds): the slowest rank's wall time of work()."""
    comm.barrier()
    start = time.perf_counter()
    result = work()
    elapsed = time.perf_counter() - start
    return result, comm.tompi4py().allreduce(elapsed, op=MPI.MAX)


def default_body(spacing):
    return pc.grid([LENGTH, HEIGHT], spacing).with_materials([(LAYER, 1)])


def symmetry_error(A):
    At = A.transpose(PETSc.Mat())  # with out=: petsc4py 3.18 transposes A in place otherwise
    At.axpy(-1.0, A)
    return At.norm(PETSc.NormType.FROBENIUS) / A.norm(PETSc.NormType.FROBENIUS)


def rigid_body_residual(A):
    norm = A.norm(PETSc.NormType.INFINITY)
    worst = 0.0
    for r in A.getNearNullSpace().getVecs():
        y = A.createVecLeft()
        A.mult(r, y)
        worst = max(worst, y.norm() / (norm * r.norm()))
    return worst


def main():
    comm = PETSc.COMM_WORLD
    opts = PETSc.Options()
    spacing = opts.getReal("demo_spacing", 0.025)
    ratio = opts.getReal("demo_ratio", 3.015)
    horizon = ratio * spacing

    body = default_body(spacing)
    with PETSc.Log.Stage("bond search"):
        (all_bonds, bonds), search_seconds = timed(comm, lambda: _bonds(body, horizon))
    n_components, _ = pc.components(body.n_nodes, bonds)

    rows = []
    for name, materials in OPERATORS.items():
        with PETSc.Log.Stage(f"assemble {name}"):
            A, seconds = timed(comm, lambda: assemble.stiffness_matrix(body, bonds, materials, comm=comm,
                                                                  prefix=f"{name.lower().replace('-', '_')}_"))
        info = A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)
        rows.append({"operator": name, "nodes": body.n_nodes, "bonds": bonds.n_bonds, "dofs": A.getSize()[0],
                     "block_size": A.getBlockSize(), "nonzeros": int(info["nz_used"]),
                     "symmetry_error": symmetry_error(A), "rigid_body_residual": rigid_body_residual(A),
                     "near_nullspace_vectors": len(A.getNearNullSpace().getVecs()), "assemble_seconds": seconds})
        A.destroy()

    summary = {"body": {"extent": [LENGTH, HEIGHT], "spacing": spacing, "horizon": horizon,
                        "layer_nodes": int((body.material == 1).sum()), "crack": [list(CRACK.a), list(CRACK.b)],
                        "bonds_before_crack": all_bonds.n_bonds, "bonds_cut": all_bonds.n_bonds - bonds.n_bonds,
                        "components": int(n_components)},
               "ranks": comm.getSize(), "bond_search_seconds": search_seconds, "operators": rows}
    if comm.getRank() == 0:
        print(report(summary), flush=True)
        os.makedirs(OUT, exist_ok=True)
        with open(os.path.join(OUT, "demo.json"), "w") as handle:
            json.dump(summary, handle, indent=2)
    return summary


def _bonds(body, horizon):
    found = pc.find_bonds(body, horizon)
    return found, pc.cut(body, found, [CRACK])


def report(summary):
    b = summary["body"]
    lines = [f"peri_cg {pc.__version__} demo: composite bar {b['extent'][0]:g} x {b['extent'][1]:g} with a crack, "
             f"h = {b['spacing']:g}, delta = {b['horizon']:.5g}, {summary['ranks']} rank(s)",
             f"  stiff layer 0.4 <= y <= 0.6: {b['layer_nodes']} nodes; crack (2, 0)-(2, 0.3) cut "
             f"{b['bonds_cut']} of {b['bonds_before_crack']} bonds; {b['components']} connected component(s)",
             f"  bond search {summary['bond_search_seconds']:.3f} s (cKDTree and crack cut)", ""]
    header = ("operator", "nodes", "bonds", "DOFs", "nonzeros", "sym. error", "rigid-body res.", "assemble s")
    table = [header] + [(r["operator"], str(r["nodes"]), str(r["bonds"]), str(r["dofs"]), str(r["nonzeros"]),
                         f"{r['symmetry_error']:.1e}", f"{r['rigid_body_residual']:.1e}",
                         f"{r['assemble_seconds']:.3f}") for r in summary["operators"]]
    widths = [max(len(row[c]) for row in table) for c in range(len(header))]
    for number, row in enumerate(table):
        cells = [row[0].ljust(widths[0])] + [cell.rjust(width) for cell, width in zip(row[1:], widths[1:])]
        lines.append("  ".join(cells))
        if number == 0:
            lines.append("  ".join("-" * width for width in widths))
    lines += ["", "sym. error = ||A - A^T||_F / ||A||_F",
              "rigid-body res. = max_j ||A r_j|| / (||A||_inf ||r_j||) over the near-nullspace vectors r_j",
              "  (2 translations and 1 rotation in 2D; the constant for diffusion)"]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
