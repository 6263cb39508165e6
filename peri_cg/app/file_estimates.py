"""Time of the file outputs of a run (figures, VTU files, the refined rows, the cache file) for
app/resources.py's estimates: small next to the solves on a big body, most of a small scene's run."""
from __future__ import annotations

# A matplotlib figure, a VTU file, a value of a CSV table (formatted), measured on the shipped scenes.
FIGURE_SECONDS, VTU_SECONDS, CSV_VALUE_SECONDS = 1.0, 0.01, 1.5e-6
DYNAMICS_FIGURE_SECONDS = 0.6  # a panel figure of the dynamics' histories, energies or errors (0.3-1.3 s measured)


def output_estimates(plan, model, sizes: list[int]) -> list[dict]:
    """The figures, the VTU files, the refined rows and the cache file: small next to the solves on a
    big body, most of a small scene's run."""
    dof, n0 = model.dof, model.body.n_nodes * model.dof
    rows = []
    if plan.refine is not None:
        rows.append({"stage": "refine", "bytes": 0.0, "seconds": 0.3 + 1e-5 * n0})
    if plan.micromodulus_node is not None:
        rows.append({"stage": "micromodulus_figure", "bytes": 0.0,
                     "seconds": FIGURE_SECONDS * (1 + 0.5 * (len(sizes) - 1)) + 2e-5 * n0})
    if plan.displacement_component is not None:
        rows.append({"stage": "displacement_figure", "bytes": 0.0, "seconds": FIGURE_SECONDS + 2e-5 * n0})
    if plan.vtu:
        nodes = sum(sizes[m] for m in plan.solve_levels)
        rows.append({"stage": "vtu", "bytes": 0.0, "seconds": VTU_SECONDS * len(plan.solve_levels) + 2e-6 * nodes})
    if plan.hierarchy_file:
        # the levels the run builds (at most dense), not every level of the hierarchy
        entries = sum((sizes[m] * dof) ** 2 for m in plan.operator_levels if m > 0) + 2 * n0 * 30
        rows.append({"stage": "hierarchy_file", "bytes": 0.0, "seconds": 0.05 + 8.0 * entries / 2e8})
    return rows
