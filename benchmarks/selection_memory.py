"""The pieces and the node selection of the distributed route, on 1 and 2 ranks: own memory per rank.

    .venv/bin/python benchmarks/selection_memory.py [--sizes 128 256 320] [--write docs/scaling.md]
    (one worker: [mpiexec -n R] .venv/bin/python benchmarks/selection_memory.py --worker N OUT.json)

Issue 12, item 2: "Node selection, volumes and masses are distributed too". On the bond-based
plate of benchmarks/distributed_scaling.py (2n x n nodes, horizon 3.015 h, clamped ends kept, levels
1-2), each worker meters (peri_cg/studies/footprint.py) the local model at the stencil's reach,
then

    pieces        partition.components: each rank's pieces and their meetings at ghost nodes
    serial rule   selection.level_nodes with Selection: every rank decides every node (what the
                  distributed route did before coarsening/distributed_selection.py)
    distributed   the same with DistributedSelection: each rank its owned nodes

and checks that both give the same node sets. The table: own MB per rank (the largest rank),
and bytes per DOF.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from _docs import write_section  # benchmarks/_docs.py
from scaling import run_worker  # benchmarks/scaling.py

STAGES = ["pieces", "serial rule", "distributed"]


def worker(n: int, out: str):
    import petsc4py

    petsc4py.init(sys.argv[:1])
    import numpy as np
    from petsc4py import PETSc

    import peri_cg as pc
    from peri_cg.coarsening.distributed_selection import DistributedSelection
    from peri_cg.linalg.petsc import release_freed_memory
    from peri_cg.coarsening.selection import level_nodes
    from peri_cg.model import partition
    from peri_cg.model.discretization import Discretization
    from peri_cg.studies.footprint import Stages

    comm = PETSc.COMM_WORLD
    h = 1.0 / n
    body = pc.grid((2.0, 1.0), h, thickness=10 * h)
    disc = Discretization(body, 3.015 * h, pc.BondBased(youngs_modulus=1e9))
    x = body.points[:, 0]
    keep = np.flatnonzero((x < 2 * h) | (x > 2.0 - 2 * h))
    stage = Stages(comm, before=release_freed_memory)
    local = disc.local(comm, disc.stencil())
    with stage("pieces"):
        _, labels = partition.components(local, body.n_nodes, comm)
    del local
    with stage("serial rule"):
        serial = level_nodes(body, 2, keep, labels, 2)
    with stage("distributed"):
        distributed = level_nodes(body, 2, keep, labels, 2, selection=DistributedSelection(body, comm))
    same = all(np.array_equal(a[0], b[0]) for a, b in zip(serial, distributed))
    if comm.getRank() == 0:
        with open(out, "w") as f:
            json.dump({"n": n, "ranks": comm.getSize(), "dofs": 2 * body.n_nodes, "same_nodes": same,
                       "stages": stage.rows}, f)


def run(n: int, ranks: int, folder: str) -> dict:
    out = os.path.join(folder, f"selection_{n}_{ranks}.json")
    return run_worker(__file__, [str(n), out], out, ranks)


def table(results: list[dict]) -> str:
    head = "| DOFs | ranks | " + " | ".join(f"{s} MB (B/DOF)" for s in STAGES) + " | same nodes |"
    lines = [head, "|---:|---:|" + "---:|" * len(STAGES) + "---|"]
    for r in results:
        cells = []
        for s in STAGES:
            mb = max(r["stages"][s]["own_mb"])
            cells.append(f"{mb:.0f} ({mb * 2**20 / r['dofs']:.0f})")
        lines.append(f"| {r['dofs']} | {r['ranks']} | " + " | ".join(cells) + f" | {'yes' if r['same_nodes'] else 'NO'} |")
    return "\n".join(lines) + "\n"


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(int(sys.argv[2]), sys.argv[3])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 320], help="n of the plates (2n x n nodes)")
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--write", help="put the table into this markdown file (between the markers)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        results = [run(n, ranks, folder) for n in args.sizes for ranks in args.ranks]
    text = (f"Command: `.venv/bin/python benchmarks/selection_memory.py --sizes {' '.join(map(str, args.sizes))}`; "
            f"{time.strftime('%Y-%m-%d')}; own MB per rank (the largest rank) and bytes per DOF.\n\n" + table(results))
    print(text)
    if args.write:
        write_section(args.write, "selection_memory", text)


if __name__ == "__main__":
    main()
