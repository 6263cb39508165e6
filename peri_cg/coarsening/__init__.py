"""Coarsening: the hierarchy of levels, node selection, and the methods that build each level.

    hierarchy.py   Level, Hierarchy, coarsen: which levels exist and when each is built
    selection.py   node sets and aggregated volumes of every level (any method)
    distributed_selection.py  the same rules across MPI ranks, each rank its owned nodes
    base.py        the method protocol (Coarsener, LevelBuild, Transfer)
    methods.py     the registry: scene name -> method class
    exact.py       Silling's exact condensation (Schur complements)
"""
from peri_cg.coarsening.base import Coarsener, LevelBuild
from peri_cg.coarsening.exact import SCHUR_FROM, Exact
from peri_cg.coarsening.hierarchy import Hierarchy, Level, coarsen
from peri_cg.coarsening.methods import METHODS, make
from peri_cg.coarsening.selection import FLOATING, aggregate_volumes, lattice_index, level_nodes, select_retained

__all__ = ["Coarsener", "Exact", "FLOATING", "Hierarchy", "LevelBuild", "Level", "METHODS", "SCHUR_FROM",
           "aggregate_volumes", "coarsen", "lattice_index", "level_nodes", "make", "select_retained"]
