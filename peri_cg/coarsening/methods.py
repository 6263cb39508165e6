"""The registry of coarsening methods: adding a method is one entry here.

Each entry maps a name (the scene's ``[coarsening] method = "<name>"``) to a `Coarsener` class
(coarsening/base.py: the protocol) and declares what the method can do; the plan, the stages,
the cache and the studies read the entry, never a method's name:

    scene        a scene's method (levels exact or certified: invariance, reports, caches), or
                 only a preconditioner's hierarchy (solvers/multigrid.py)
    distributed  builds its levels on any layout (coarsening/layout.py): the distributed route
                 runs it with the code that runs it on one process
    stored       its levels are stored matrices (spectra by shift and invert); False: matrix-free

The method's own keys of the [coarsening] table are its class's `SCHEMA`; the contract tests
(tests/test_methods.py) run every entry, on both layouts where it is distributed.
"""
from __future__ import annotations

import dataclasses

from peri_cg.coarsening.base import Coarsener
from peri_cg.coarsening.exact import Exact
from peri_cg.coarsening.implicit import Implicit
from peri_cg.coarsening.localized import Localized
from peri_cg.coarsening.probing import Probing
from peri_cg.coarsening.smoothed import Smoothed
from peri_cg.errors import InputError


@dataclasses.dataclass(frozen=True)
class Entry:
    method: type[Coarsener]
    scene: bool = True
    distributed: bool = False
    stored: bool = True


METHODS: dict[str, Entry] = {
    "exact": Entry(Exact),  # dense levels, built on every process (the replicated route)
    "localized": Entry(Localized, distributed=True),
    "probing": Entry(Probing),  # the localized level from one factorization of K_ff (replicated layout)
    "implicit": Entry(Implicit, distributed=True, stored=False),
    "smoothed": Entry(Smoothed, scene=False, distributed=True),
}

COMMON_KEYS = ("levels", "method", "keep", "floating")
DEFAULT_METHOD = "exact"


def scene_methods() -> list[str]:
    return sorted(name for name, entry in METHODS.items() if entry.scene)


def entry(name: str, scene: bool = False) -> Entry:
    """The registry entry `name` (InputError naming coarsening.method if unknown, or if `scene`
    and it is a preconditioner's hierarchy only)."""
    if name not in METHODS or (scene and not METHODS[name].scene):
        why = (f"{name!r} is a preconditioner's hierarchy (solvers/multigrid.py), not a scene method"
               if name in METHODS else f"coarsening method {name!r} is unknown")
        raise InputError(f"{why}; use one of {scene_methods() if scene else sorted(METHODS)}", field="coarsening.method")
    return METHODS[name]


def entry_of(method: Coarsener) -> Entry:
    """The registry entry of a method object (by its name)."""
    found = METHODS.get(method.name)
    if found is None or not isinstance(method, found.method):
        raise InputError(f"coarsening method {method.name!r} is not registered; add it to METHODS "
                         f"(coarsening/methods.py)", field="coarsening.method")
    return found


def make(name: str = DEFAULT_METHOD, **options) -> Coarsener:
    """The method `name` with its options (InputError naming the field for a bad one)."""
    return entry(name).method(**options)


def from_scene(table: dict) -> Coarsener:
    """The method of a scene's [coarsening] table: `method` (default "exact") and its own keys."""
    options = {key: value for key, value in table.items() if key not in COMMON_KEYS}
    return entry(table.get("method", DEFAULT_METHOD), scene=True).method(**options)
