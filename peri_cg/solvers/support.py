"""What a static problem's refusals say: a piece its displacement conditions do not hold, and null
pivots whose cause is a stiffness contrast rather than a mechanism (issue 21).

* `check_held(labels, points, nodes, dof, fixed, where)`: an InputError naming the first piece
  whose rigid motion the prescribed DOFs leave free, saying whether no condition holds it or too
  few (and what they leave free), with the fix.
* `contrast_cause(error, diagonal, fixed)`: a SingularSystem or SingularBlock re-worded when the
  free DOFs' diagonal spans CONTRAST or more: the null pivots are then round-off.
"""
from __future__ import annotations

import numpy as np

from peri_cg.errors import InputError
from peri_cg.model import pieces

RIGID_FREE = {1: "a translation", 2: "a translation or the rotation", 3: "a translation or a rotation"}

# A stiffness contrast (largest over smallest diagonal entry of the free DOFs) from which null pivots
# are more likely round-off than a mechanism: the contrast bounds the condition number from below,
# and at 1e8 the round-off of the stiff part (1e-16 of it) is 1e-8 of the soft part's stiffness.
CONTRAST = 1e8


def check_held(labels: np.ndarray, points: np.ndarray, nodes: np.ndarray, dof: int, fixed: np.ndarray,
               where: str) -> None:
    """InputError naming the first piece (a label per node of `nodes`, level-0 indices, at `points`)
    whose rigid motion the constrained DOFs `fixed` (of these nodes, interleaved) leave free."""
    constrained = np.zeros(len(nodes) * dof, dtype=bool)
    constrained[fixed] = True
    constrained = constrained.reshape(len(nodes), dof)
    dim = points.shape[1]
    for piece in np.unique(labels):
        members = np.flatnonzero(labels == piece)
        if pieces.pins_rigid_motion(points[members], dof, dim, constrained[members]):
            continue
        held = constrained[members]
        if held.any():  # held, but not enough: say what the conditions leave free
            how = (f"is held by displacement conditions at only {np.count_nonzero(held.any(axis=1))} of its nodes "
                   f"({np.count_nonzero(held)} DOFs), which leave a rigid motion of it free "
                   f"({RIGID_FREE.get(dim, '')})")
            at = "two nodes" if dim == 2 else "three nodes not on one line"
            fix = f"prescribe every component at {at} or more of it" if dof > 1 else "prescribe the field at a node of it"
        else:
            how, fix = "is not held by any displacement condition", "prescribe a displacement on it"
        chosen = nodes[members]
        raise InputError(f"{where}: piece {piece} of the body ({len(chosen)} nodes: {chosen[:12].tolist()}"
                         f"{' ...' if len(chosen) > 12 else ''}) {how}, so the constrained problem is singular; "
                         f"{fix} or remove it from the body")


def contrast_cause(error: Exception, diagonal: np.ndarray, fixed: np.ndarray) -> Exception:
    """`error` (a singular system or block), re-worded when the free DOFs' stiffness contrast is
    CONTRAST or more: the null pivots are then the round-off of a condition number at least that
    large, and the fix is the contrast, not the horizon or the supports."""
    free = np.ones(len(diagonal), dtype=bool)
    free[fixed] = False
    d = np.asarray(diagonal)[free]
    if len(d) == 0 or not d.min() > 0 or d.max() / d.min() < CONTRAST:
        return error
    contrast = d.max() / d.min()
    head = str(error).split("; likely cause")[0]
    extra = {"field": "material"} if isinstance(error, InputError) else {}
    return type(error)(f"{head}; cause: a stiffness contrast of {contrast:.1e} (largest over smallest diagonal entry "
                       f"of K at the free DOFs), so K's condition number is at least {contrast:.1e} and its round-off "
                       f"(about {contrast * np.finfo(float).eps:.0e} of the soft part's stiffness) makes pivots vanish, "
                       f"not a zero-energy mechanism; fix: bring the materials' moduli within about {CONTRAST:.0e} "
                       f"of each other (or solve level 0 only)", **extra)
