"""Moved to `peri_cg.examples` (the one catalogue of example bodies, issue 19).

Kept only because benchmarks/bench_multigrid.py and benchmarks/scaling.py import
`peri_cg.studies.bodies`; delete this module once they import `peri_cg.examples` instead.
"""
from peri_cg.examples import (E0, bar_crack, bb, block, inclusion, inclusion3d, layer, ring_crack,  # noqa: F401
                              segment1d)
