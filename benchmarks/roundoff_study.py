"""Round-off across levels (issue 5, section 4): how the invariance error grows with levels and contrast.

    .venv/bin/python benchmarks/roundoff_study.py            (under a minute; prints the tables)
    .venv/bin/python benchmarks/stress_suite.py              (runs this too and writes docs/stability.md)

The study (a 40 x 40 plate with a stiff disc or layer at contrast 1e3, 1e6, 1e9, levels 1..5, both
coarsening routes, the solve with and without scaling and refinement, errors against an exactly
refined reference) is peri_cg/studies/roundoff.py; this script prints one line per body as it
goes, then the markdown tables of docs/stability.md. PETSc options may follow.
"""
from __future__ import annotations

import logging
import sys

from peri_cg.studies import roundoff


def main() -> int:
    import petsc4py

    petsc4py.init(sys.argv)
    import slepc4py

    slepc4py.init(sys.argv)
    logging.basicConfig(level=logging.ERROR)
    print(roundoff.markdown(roundoff.run(log=print)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
