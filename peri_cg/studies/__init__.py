"""Study code: error measurements across levels, reused by the scripts and by future studies.

invariance  solve on every level and compare with level 0 (`compare`, `run_levels`, the measures)
stress      the stress suite's extreme cases and their runner (`cases`, `run_case`)
roundoff    round-off growth with levels and contrast (`run`, `markdown`)

The reference solver they measure against is `peri_cg.solvers.reference`. Importing initializes
neither PETSc nor SLEPc.
"""
from peri_cg.studies.invariance import (LevelResult, compare, displacement_difference, force_difference,
                                        invariance_error, relative_difference, run_levels, table)

__all__ = ["LevelResult", "compare", "displacement_difference", "force_difference", "invariance_error",
           "relative_difference", "run_levels", "table"]
