"""From a validated scene to the library's objects: body, regions, materials, bonds, cracks, problem.

`build(scene)` checks what needs the geometry (a region that selects no node, a crack outside the
body, ...), raising a `SceneError` that names the field; the scene's shape (keys, types, choices)
was checked by app/schema.py when it was loaded.
"""
from __future__ import annotations

import dataclasses
import difflib
import os
from typing import Any

import numpy as np

from peri_cg.app.schema import NUM, REGION_SHAPES, Scene, SceneError
from peri_cg.app.words import boundary_conditions
from peri_cg.errors import InputError
from peri_cg.model import bonds as bonds_mod
from peri_cg.model import pieces
from peri_cg.model.body import Ball, Body, Box, grid
from peri_cg.model.materials import LPS, BondBased, Diffusion

@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """What a scene describes, as library objects."""

    scene: Scene
    body: Body
    bonds: "bonds_mod.Bonds | None"  # None on the distributed route: each rank finds its own (model/partition.py)
    materials: dict
    tags: np.ndarray         # material ids of the mesh/text file (all 0 for a grid), before assignment
    mixing: str
    regions: dict            # name -> level-0 node indices
    problem: Any             # problem.Problem
    cracks: list
    dof: int
    horizon: float = 0.0
    volume_correction: bool = False
    physics: str = "solid"   # "solid" or "diffusion": the words of its keys, reports, figures, files (app/words.py)
    deprecated: tuple = ()   # one warning line per deprecated boundary key (file, old key, new key)

    def discretization(self):
        """What each rank of the distributed route builds its part of the model from."""
        from peri_cg.model.discretization import Discretization

        return Discretization(self.body, self.horizon, self.materials, self.cracks, self.volume_correction,
                              self.mixing)


def _vector(scene: Scene, field: str, value, length: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise scene.error(field, f"must be an array of {length} numbers, got {value!r}") from None
    if array.size != length:
        raise scene.error(field, f"has {array.size} entries; this {scene.dim}D scene needs {length}")
    return array


def _region(scene: Scene, field: str, table: dict):
    """A Box or Ball from an inline region table."""
    shapes = [k for k in table if k in REGION_SHAPES]
    if len(shapes) != 1:
        raise scene.error(field, f"give exactly one of {sorted(REGION_SHAPES)}, got {sorted(table)}")
    shape = shapes[0]
    value = table[shape]
    if shape in ("box", "interval"):
        if not (isinstance(value, list) and len(value) == 2):
            raise scene.error(f"{field}.{shape}", "must be [[lower corner], [upper corner]]")
        lo = _vector(scene, f"{field}.{shape}[0]", value[0], scene.dim)
        hi = _vector(scene, f"{field}.{shape}[1]", value[1], scene.dim)
        if np.any(hi < lo):
            raise scene.error(f"{field}.{shape}", f"upper corner {hi.tolist()} is below the lower {lo.tolist()}; "
                                                  f"swap them")
        return Box(lo, hi)
    if set(value) != {"center", "radius"}:
        raise scene.error(f"{field}.{shape}", "must be { center = [...], radius = r }")
    radius = value["radius"]
    if isinstance(radius, bool) or not isinstance(radius, NUM) or not radius > 0:
        raise scene.error(f"{field}.{shape}.radius", f"must be a positive number, got {radius!r}")
    return Ball(_vector(scene, f"{field}.{shape}.center", value["center"], scene.dim), float(radius))


# Two nodes nearer than this share of the spacing are refused as coincident (docs/scenes.md): the
# bond between them would be 1e6 times stiffer than the others, and K^0's condition number with it.
COINCIDENT = 1e-6


def _check_coincident(scene: Scene, body: Body) -> None:
    from scipy.spatial import cKDTree

    if body.n_nodes < 2:
        return
    distance, index = cKDTree(body.points).query(body.points, k=2)
    i = int(np.argmin(distance[:, 1]))
    if distance[i, 1] < COINCIDENT * body.h:
        raise scene.error("body", f"nodes {i} and {int(index[i, 1])} are {distance[i, 1]:.3g} apart, below "
                                  f"{COINCIDENT:.0e} of the spacing {body.h:.3g}: near-coincident nodes ruin the "
                                  f"precision of K; merge or remove them in the node file")


def _check_thickness(scene: Scene, body: Body) -> None:
    """A solid whose nodes lie on a line (2D) or a plane (3D), one node thick: no bond has a component
    across it, so no level has stiffness there (refused here, for `check` as for `run`)."""
    from peri_cg.coarsening.selection import spanned

    dims, _ = spanned(body.points, body.h)
    if body.n_nodes > 1 and dims < scene.dim:
        shape = "a line" if dims <= 1 else "a plane"
        raise scene.error("body", f"its {body.n_nodes} nodes lie on {shape}, one node thick: a {scene.dim}D solid has "
                                  f"no stiffness across it, so every level is singular; give the body two or more "
                                  f"nodes across (extent at least two spacings), or make the scene {dims}D")


def _check_size(scene: Scene, extent: np.ndarray, spacing: float, origin) -> None:
    """Before a grid is allocated: its node count against the free memory, and its distance from the
    origin against its size (coordinates of 1e8 body sizes keep no digit of a bond's length)."""
    from peri_cg.app.resources import ResourceError, check_body

    horizon = scene.section("horizon")
    ratio = float(horizon["factor"]) if "factor" in horizon else float(horizon.get("delta", spacing)) / spacing
    try:
        check_body(float(np.prod(np.maximum(np.rint(extent / spacing), 1.0))), scene.dim, ratio)
    except ResourceError as error:
        raise scene.error("body.extent", str(error)) from None
    if origin is not None and np.abs(origin).max() > FAR_FROM_ORIGIN * spacing:
        raise scene.error("body.origin", f"is {np.abs(origin).max():.3g} from the origin, more than "
                                         f"{FAR_FROM_ORIGIN:.0e} spacings: coordinates that large lose the digits of "
                                         f"the bond lengths; move the body nearer the origin")


# A body farther from the origin than this many spacings is refused (docs/scenes.md): the float64
# coordinates would keep fewer than 4 digits of a bond's length.
FAR_FROM_ORIGIN = 1e12


def _body(scene: Scene) -> Body:
    from peri_cg.model.readers import from_mesh, from_text

    table = scene.section("body")
    dim = scene.dim
    kind = table["kind"]
    thickness, area = float(table.get("thickness", 1.0)), float(table.get("area", 1.0))
    for key in ("thickness", "area", "spacing"):
        if key in table and not table[key] > 0:
            raise scene.error(f"body.{key}", f"must be positive, got {table[key]}")
    try:
        if kind == "grid":
            for key in ("extent", "spacing"):
                if key not in table:
                    raise scene.error(f"body.{key}", "missing; a grid body needs extent and spacing")
            extent = _vector(scene, "body.extent", table["extent"], dim)
            origin = _vector(scene, "body.origin", table["origin"], dim) if "origin" in table else None
            _check_size(scene, extent, float(table["spacing"]), origin)
            body = grid(extent, float(table["spacing"]), origin, thickness=thickness, area=area)
        else:
            if "file" not in table:
                raise scene.error("body.file", f"missing; a '{kind}' body needs file = 'path'")
            path = table["file"]
            if not os.path.isabs(path):
                path = os.path.join(os.path.dirname(os.path.abspath(scene.source)), path)
            if os.path.isdir(path):
                raise scene.error("body.file", f"{path} is a directory, not a node file; name the file")
            if not os.path.isfile(path):
                raise scene.error("body.file", f"{path} does not exist; give a path relative to the scene file")
            if kind == "mesh":
                body = from_mesh(path, dim=dim, thickness=thickness, area=area,
                                 material_key=table.get("material_key"))
            else:
                body = from_text(path, dim=dim, thickness=thickness, area=area)
            if "spacing" in table:
                body = dataclasses.replace(body, spacing=float(table["spacing"]))
    except SceneError:
        raise
    except InputError as error:
        raise scene.error("body", str(error)) from None
    for j, hole in enumerate(table.get("exclude", [])):
        try:
            body = body.without(_region(scene, f"body.exclude[{j}]", hole))
        except SceneError:
            raise
        except InputError as error:
            raise scene.error(f"body.exclude[{j}]", str(error)) from None
    return body


def _law(scene: Scene, j: int, table: dict):
    field = f"material[{j}]"
    law = table["law"]
    common = {"density": float(table.get("density", 1.0)), "influence": table.get("influence", "constant")}
    allowed = {"bond_based": {"youngs_modulus", "bulk_modulus", "plane"},
               "lps": {"bulk_modulus", "shear_modulus", "youngs_modulus", "poisson_ratio", "plane"},
               "diffusion": {"conductivity"}}[law]
    constants = {"youngs_modulus", "bulk_modulus", "shear_modulus", "poisson_ratio", "conductivity", "plane"}
    for key in sorted(constants & set(table) - allowed):
        raise scene.error(f"{field}.{key}", f"does not apply to law '{law}'; it takes {sorted(allowed)}")
    for key in ("youngs_modulus", "bulk_modulus", "shear_modulus", "conductivity", "density"):
        if key in table and not table[key] > 0:
            raise scene.error(f"{field}.{key}", f"must be positive, got {table[key]}; moduli, conductivities "
                                                f"and densities are positive")
    if law == "bond_based" and "bulk_modulus" in table and scene.dim != 3:
        raise scene.error(f"{field}.bulk_modulus", "is for 3D bond-based materials; give youngs_modulus in 1D and 2D")
    try:
        if law == "bond_based":
            return BondBased(youngs_modulus=table.get("youngs_modulus"), bulk_modulus=table.get("bulk_modulus"),
                             plane=table.get("plane", "stress"), **common)
        if law == "lps":
            if scene.dim == 1:
                raise scene.error(f"{field}.law", "'lps' needs a 2D or 3D body; use 'bond_based' in 1D")
            plane = table.get("plane", "strain")
            if "poisson_ratio" in table or "youngs_modulus" in table:
                if {"youngs_modulus", "poisson_ratio"} - set(table):
                    raise scene.error(field, "give youngs_modulus and poisson_ratio together, or bulk_modulus "
                                             "and shear_modulus")
                return LPS.from_youngs(table["youngs_modulus"], table["poisson_ratio"], plane=plane, **common)
            if {"bulk_modulus", "shear_modulus"} - set(table):
                raise scene.error(field, "an 'lps' material needs bulk_modulus and shear_modulus")
            return LPS(table["bulk_modulus"], table["shear_modulus"], plane=plane, **common)
        if "conductivity" not in table:
            raise scene.error(f"{field}.conductivity", "missing; a 'diffusion' material needs it")
        return Diffusion(table["conductivity"], **common)
    except SceneError:
        raise
    except InputError as error:
        raise scene.error(field, str(error)) from None


def _named_regions(scene: Scene, body: Body) -> dict:
    regions = {}
    for j, table in enumerate(scene.section("region")):
        name = table["name"]
        if name in regions or name == "all":
            raise scene.error(f"region[{j}].name", f"'{name}' is used twice (or is the reserved 'all'); "
                                                    f"give each region its own name")
        nodes = body.select(_region(scene, f"region[{j}]", {k: v for k, v in table.items() if k != "name"}))
        if len(nodes) == 0:
            raise scene.error(f"region[{j}]", f"region '{name}' selects no node of the body; enlarge it or "
                                              f"check its coordinates against the body's extent")
        regions[name] = nodes
    return regions


def resolve_region(scene: Scene, field: str, value, body: Body, regions: dict,
                   tags: np.ndarray | None = None) -> np.ndarray:
    """Level-0 nodes of a region: "all", a [[region]] name, an inline shape, or { tag = k }: the
    nodes whose material id in the mesh/text file (gmsh physical group, Peridigm block) is k
    (`tags`, the file's ids; by default the body's material ids, which are the file's until
    `build` assigns the scene's materials)."""
    tags = body.material if tags is None else tags
    if isinstance(value, dict) and "tag" in value:
        if set(value) != {"tag"} or not isinstance(value["tag"], int) or isinstance(value["tag"], bool):
            raise scene.error(field, "a tag region is { tag = <integer> } and nothing else")
        nodes = np.flatnonzero(tags == value["tag"])
        if len(nodes) == 0:
            raise scene.error(field, f"no node has tag {value['tag']}; the file's tags are "
                                     f"{np.unique(tags).tolist()}")
        return nodes
    if isinstance(value, str):
        if value == "all":
            return np.arange(body.n_nodes)
        if value not in regions:
            close = difflib.get_close_matches(value, list(regions), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; defined regions: {sorted(regions)}"
            raise scene.error(field, f"no region named '{value}'{hint}")
        return regions[value]
    nodes = body.select(_region(scene, field, value))
    if len(nodes) == 0:
        raise scene.error(field, "selects no node of the body; enlarge it or check its coordinates")
    return nodes


def _cracks(scene: Scene, body: Body) -> list:
    cracks = []
    lo, hi = body.points.min(axis=0) - body.h, body.points.max(axis=0) + body.h
    for j, table in enumerate(scene.section("crack")):
        field = f"crack[{j}]"
        kind = {1: "point", 2: "segment", 3: "polygon"}[scene.dim]
        given = [k for k in ("point", "segment", "polygon") if k in table]
        if given != [kind]:
            raise scene.error(field, f"a {scene.dim}D scene takes cracks as {kind} = ..., got {given or 'nothing'}")
        value = table[kind]
        if kind == "point":
            x = _vector(scene, f"{field}.point", value, 1)
            vertices, crack = x[None, :], bonds_mod.PointCrack(float(x[0]))
        else:
            if not isinstance(value, list) or len(value) < (2 if kind == "segment" else 3):
                raise scene.error(f"{field}.{kind}", f"needs {'2 end points' if kind == 'segment' else '3 or more vertices'}")
            if kind == "segment" and len(value) != 2:
                raise scene.error(f"{field}.segment", "needs exactly 2 end points")
            vertices = np.stack([_vector(scene, f"{field}.{kind}[{i}]", v, scene.dim) for i, v in enumerate(value)])
            crack = (bonds_mod.SegmentCrack(*vertices) if kind == "segment" else bonds_mod.PolygonCrack(vertices))
            try:  # degenerate geometry (zero length, collinear or non-planar vertices) shows on any call
                crack.cuts(np.zeros((0, scene.dim)), np.zeros((0, scene.dim)))
            except InputError as error:
                raise scene.error(f"{field}.{kind}", f"{error}; give the crack a proper extent") from None
        if np.any(vertices.max(axis=0) < lo) or np.any(vertices.min(axis=0) > hi):
            raise scene.error(field, f"lies outside the body (bounding box {lo.tolist()} - {hi.tolist()}); "
                                     f"move it into the body")
        cracks.append(crack)
    return cracks


def _solves_statics(scene: Scene) -> bool:
    """Does the scene ask for a static solve (app/plan.py's rule: solve_levels, or invariance; or a
    [damage] run, whose first increment is one; or a [nonlinear] one, whose first iteration is one)?"""
    outputs = scene.section("outputs")
    return (bool(outputs.get("solve_levels")) or bool(outputs.get("invariance", False)) or "damage" in scene.data
            or "nonlinear" in scene.data)


def build(scene: Scene, bonds: bool = True) -> Model:
    """The library objects of a scene, checked against its geometry; `bonds=False` leaves the
    bonds out (Model.bonds None: the distributed route finds them rank by rank)."""
    from peri_cg.solvers.problem import Problem

    body = _body(scene)
    if body.dim != scene.dim:
        raise scene.error("scene.dimension", f"is {scene.dim} but the body is {body.dim}D")
    _check_coincident(scene, body)
    regions = _named_regions(scene, body)

    # Materials: later entries win where regions overlap; ids follow the order of [[material]].
    materials, assignments = {}, []
    for j, table in enumerate(scene.section("material")):
        materials[j] = _law(scene, j, table)
        region = table.get("region", "all")
        nodes = resolve_region(scene, f"material[{j}].region", region, body, regions)
        assignments.append(nodes)
    if not materials:
        raise scene.error("material", "no [[material]] given; add at least one")
    material = np.zeros(body.n_nodes, dtype=np.int64)
    covered = np.zeros(body.n_nodes, dtype=bool)
    for j, nodes in enumerate(assignments):
        material[nodes] = j
        covered[nodes] = True
    if not covered.all():
        raise scene.error("material", f"{np.count_nonzero(~covered)} nodes have no material; give the first "
                                      f"material region = 'all'")
    tags = body.material
    body = dataclasses.replace(body, material=material)
    kinds = {type(law) for law in materials.values()}
    if len(kinds) > 1:
        raise scene.error("material", "all materials of a scene must use the same law")
    influences = [table.get("influence", "constant") for table in scene.section("material")]
    if len(set(influences)) > 1:  # the bond weights w(|xi|) are those of the first material (assemble)
        j = next(j for j, value in enumerate(influences) if value != influences[0])
        raise scene.error(f"material[{j}].influence",
                          f"all materials must use the same influence function, got {influences}; "
                          f"give each material influence = {influences[0]!r}")
    dof = 1 if kinds == {Diffusion} else scene.dim
    if dof > 1:
        _check_thickness(scene, body)

    horizon = scene.section("horizon")
    if ("factor" in horizon) == ("delta" in horizon):
        raise scene.error("horizon", "give exactly one of factor (times the spacing) or delta")
    delta = float(horizon["delta"]) if "delta" in horizon else float(horizon["factor"]) * body.h
    if not delta > 0:
        raise scene.error("horizon", f"must be positive, got {delta}")
    correction = bool(horizon.get("volume_correction", False))
    cracks = _cracks(scene, body)
    if bonds:
        try:
            found = bonds_mod.find_bonds(body, delta, correction)
        except InputError as error:
            raise scene.error("horizon", str(error)) from None
        bonds = bonds_mod.cut(body, found, cracks)
    else:
        bonds = None

    physics = "diffusion" if kinds == {Diffusion} else "solid"
    conditions, deprecated = boundary_conditions(
        scene, dof, physics, lambda field, name: resolve_region(scene, field, name, body, regions))
    try:
        problem = Problem(conditions, body.volumes, dof, body.points)
        if bonds is not None and _solves_statics(scene):  # what the run's solve refuses, `check` refuses too
            problem.check_level_0(pieces.from_pairs(body.n_nodes, bonds.pairs))
    except InputError as error:
        raise scene.error("boundary", str(error)) from None
    mixing = scene.section("bonds").get("mixing", "harmonic")
    return Model(scene, body, bonds, materials, tags, mixing, regions, problem, cracks, dof, delta, correction,
                 physics, tuple(deprecated))
