"""Shared set-up of the test suite: PETSc start-up, MPI behaviour, and a catalogue of small cases.

* petsc4py is initialized once per session with only the program name (never pytest's argv,
  which PETSc would try to read as options).
* Under ``mpiexec -n N`` (N > 1) only tests marked ``mpi`` run, and ranks > 0 print nothing but
  their failures (to stderr, tagged with the rank).
* `CASES` is a catalogue of small bodies (1D bar, 2D plate, plate with a crack, composite plate,
  3D block) with bond-based, LPS and diffusion laws; the fixtures ``case``, ``solid_case`` and
  ``diffusion_case`` run a test once per entry.
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest

import peri_cg as pc

# --- PETSc and MPI ---------------------------------------------------------------------------

_WORLD = {"rank": 0, "size": 1, "petsc": False}


def _start_petsc():
    try:
        import petsc4py

        petsc4py.init(sys.argv[:1])  # the program name only: pytest's options are not PETSc's
        from petsc4py import PETSc
    except ImportError:  # the PETSc tests skip themselves; find the MPI rank from the launcher
        for rank, size in (("OMPI_COMM_WORLD_RANK", "OMPI_COMM_WORLD_SIZE"), ("PMI_RANK", "PMI_SIZE")):
            if size in os.environ:
                _WORLD.update(rank=int(os.environ[rank]), size=int(os.environ[size]))
        return
    _WORLD.update(rank=PETSc.COMM_WORLD.getRank(), size=PETSc.COMM_WORLD.getSize(), petsc=True)


class _FailuresOnly:
    """Reporter for ranks > 0: silent, except for failures, which go to stderr with the rank."""

    def __init__(self, rank: int):
        self.rank = rank
        self.failures = []

    def pytest_runtest_logreport(self, report):
        if report.failed:
            self.failures.append(report)

    def pytest_collectreport(self, report):
        if report.failed:
            self.failures.append(report)

    def pytest_sessionfinish(self, session, exitstatus):
        for report in self.failures:
            sys.stderr.write(f"\n[rank {self.rank}] FAILED {report.nodeid}\n{report.longreprtext}\n")
        if self.failures:
            sys.stderr.write(f"[rank {self.rank}] {len(self.failures)} failed\n")
        sys.stderr.flush()


@pytest.hookimpl(trylast=True)  # after the terminal plugin has registered its reporter
def pytest_configure(config):
    _start_petsc()
    rank = _WORLD["rank"]
    if rank > 0:
        reporter = config.pluginmanager.getplugin("terminalreporter")
        if reporter is not None:  # as with `-p no:terminal`
            config.pluginmanager.unregister(reporter)
        config.pluginmanager.register(_FailuresOnly(rank), "peri_cg_rank_reporter")


def pytest_collection_modifyitems(config, items):
    if _WORLD["size"] > 1:  # under mpiexec: the distributed checks only
        keep = [item for item in items if item.get_closest_marker("mpi")]
        dropped = [item for item in items if not item.get_closest_marker("mpi")]
        if dropped:
            config.hook.pytest_deselected(items=dropped)
        items[:] = keep


@pytest.fixture(scope="session")
def PETSc():
    """The PETSc module (initialized once by this conftest); skips when petsc4py is missing."""
    if not _WORLD["petsc"]:
        pytest.skip("petsc4py is not installed")
    from petsc4py import PETSc as module

    return module


# --- the catalogue of cases ------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Case:
    """A small body on a grid with spacing h, its horizon (in spacings), law(s) and cracks.

    shape        cells per axis
    materials    a law, or a dict id -> law for composites (with `regions`, later wins)
    regions      ((region, id), ...) passed to Body.with_materials; regions in units of h
    cracks       crack objects in units of h (scaled on build); none cuts a piece loose
    """

    name: str
    shape: tuple
    horizon: float
    materials: object
    h: float = 0.5
    regions: tuple = ()
    cracks: tuple = ()
    correction: bool = False
    mixing: str = "harmonic"
    thickness: float = 0.2
    area: float = 0.3

    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def kind(self) -> str:
        law = self.materials if not isinstance(self.materials, dict) else next(iter(self.materials.values()))
        return type(law).__name__

    @property
    def dof(self) -> int:
        return 1 if self.kind == "Diffusion" else self.dim

    @property
    def n_rigid(self) -> int:
        """Dimension of the rigid motions: the constant for diffusion, else translations + rotations."""
        return 1 if self.kind == "Diffusion" else {1: 1, 2: 3, 3: 6}[self.dim]

    def body(self) -> pc.Body:
        body = pc.grid(np.asarray(self.shape, float) * self.h, self.h, thickness=self.thickness, area=self.area)
        if self.regions:
            body = body.with_materials([(_scaled_region(r, self.h), i) for r, i in self.regions])
        return body

    def build(self):
        """(body, bonds) with the cracks applied."""
        body = self.body()
        bonds = pc.find_bonds(body, self.horizon * self.h, volume_correction=self.correction)
        if self.cracks:
            bonds = pc.cut(body, bonds, [_scaled_crack(c, self.h) for c in self.cracks])
        return body, bonds

    def stiffness(self, body=None, bonds=None):
        if body is None:
            body, bonds = self.build()
        return pc.stiffness(body, bonds, self.materials, mixing=self.mixing)


def _scaled_region(region, h):
    if isinstance(region, pc.Box):
        return pc.Box(np.multiply(region.lo, h), np.multiply(region.hi, h))
    if isinstance(region, pc.Ball):
        return pc.Ball(np.multiply(region.center, h), region.radius * h)
    return lambda points: region(points / h)


def _scaled_crack(crack, h):
    if isinstance(crack, pc.PointCrack):
        return pc.PointCrack(crack.position * h)
    if isinstance(crack, pc.SegmentCrack):
        return pc.SegmentCrack(np.multiply(crack.a, h), np.multiply(crack.b, h))
    return pc.PolygonCrack(np.multiply(crack.vertices, h))


BB1 = pc.BondBased(youngs_modulus=2.0)
BB_STRESS = pc.BondBased(youngs_modulus=3.0, plane="stress")
BB_STRAIN = pc.BondBased(youngs_modulus=3.0, plane="strain")
BB3 = pc.BondBased(bulk_modulus=1.5)
LPS2 = pc.LPS.from_youngs(3.0, 0.3)
LPS3 = pc.LPS.from_youngs(3.0, 0.2)
DIFF = pc.Diffusion(conductivity=1.7)

# A partial crack: it enters at the bottom edge and stops inside, so the plate stays connected.
_PLATE_CRACK = (pc.SegmentCrack((4.0, -1.0), (4.0, 3.3)),)
# A tilted planar quadrilateral crack inside the block, not reaching its faces.
_BLOCK_CRACK = (pc.PolygonCrack([(x, y, 1.45 + 0.1 * x + 0.15 * y) for x, y in
                                 [(0.7, 0.9), (3.3, 1.1), (3.1, 3.3), (0.9, 3.0)]]),)
_INCLUSION = ((pc.Ball((3.0, 2.5), 1.6), 1),)
_LAYER = ((pc.Box((-1, -1, -1), (1.9, 9, 9)), 1), (pc.Ball((1.0, 1.0, 1.0), 0.9), 2))

CATALOGUE = [
    Case("bar1d-bb", (12,), 2.5, BB1),
    Case("bar1d-bb-vc", (12,), 3.0, BB1, correction=True),
    Case("bar1d-diffusion", (12,), 2.5, DIFF),
    Case("plate2d-bb-stress", (6, 5), 2.0, BB_STRESS),
    Case("plate2d-bb-strain-vc", (6, 5), 2.0, BB_STRAIN, correction=True),
    Case("plate2d-bb-conical", (6, 5), 2.5, pc.BondBased(youngs_modulus=3.0, influence="conical")),
    Case("plate2d-crack-bb", (8, 6), 2.0, BB_STRESS, cracks=_PLATE_CRACK),
    Case("plate2d-composite-bb", (6, 5), 2.0, {0: BB_STRESS, 1: pc.BondBased(youngs_modulus=30.0)},
         regions=_INCLUSION),
    Case("plate2d-lps", (6, 5), 2.0, LPS2),
    Case("plate2d-lps-nu045-vc", (6, 5), 2.0, pc.LPS.from_youngs(3.0, 0.45), correction=True),
    Case("plate2d-lps-stress", (6, 5), 2.0, pc.LPS.from_youngs(3.0, 0.2, plane="stress")),
    Case("plate2d-crack-lps", (8, 6), 2.0, LPS2, cracks=_PLATE_CRACK),
    Case("plate2d-composite-lps-inverse", (6, 5), 2.5,
         {0: pc.LPS.from_youngs(3.0, 0.1, influence="inverse"), 1: pc.LPS.from_youngs(20.0, 0.4, influence="inverse")},
         regions=_INCLUSION),
    Case("plate2d-diffusion", (6, 5), 2.0, DIFF),
    Case("plate2d-crack-composite-bb", (8, 6), 2.0,
         {0: BB_STRESS, 1: pc.BondBased(youngs_modulus=30.0, plane="stress")},
         regions=_INCLUSION, cracks=_PLATE_CRACK, mixing="min"),
    Case("plate2d-crack-composite-diffusion", (8, 6), 2.0,
         {0: DIFF, 1: pc.Diffusion(conductivity=9.0)}, regions=_INCLUSION, cracks=_PLATE_CRACK, mixing="geometric"),
    Case("block3d-bb", (4, 4, 4), 1.8, BB3),
    Case("block3d-bb-composite-crack", (4, 4, 4), 1.8,
         {0: BB3, 1: pc.BondBased(youngs_modulus=10.0), 2: pc.BondBased(youngs_modulus=0.5)},
         regions=_LAYER, cracks=_BLOCK_CRACK, mixing="arithmetic"),
    Case("block3d-lps", (4, 4, 4), 1.8, LPS3),
    Case("block3d-lps-conical-vc", (4, 4, 4), 2.0, pc.LPS.from_youngs(3.0, 0.1, influence="conical"), correction=True),
    Case("block3d-crack-lps-composite", (4, 4, 4), 1.8,
         {0: LPS3, 1: pc.LPS.from_youngs(9.0, 0.45), 2: pc.LPS.from_youngs(1.0, 0.05)},
         regions=_LAYER, cracks=_BLOCK_CRACK),
    Case("block3d-diffusion", (4, 4, 4), 1.8, DIFF),
]
CASES = {case.name: case for case in CATALOGUE}


def _cases(select):
    chosen = [c for c in CATALOGUE if select(c)]
    return pytest.fixture(params=chosen, ids=[c.name for c in chosen])


@_cases(lambda c: True)
def case(request) -> Case:
    return request.param


@_cases(lambda c: c.kind != "Diffusion")
def solid_case(request) -> Case:
    """Bond-based and LPS cases."""
    return request.param


@_cases(lambda c: c.kind == "Diffusion")
def diffusion_case(request) -> Case:
    return request.param


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


# --- small independent helpers -----------------------------------------------------------------

def voigt(eps: np.ndarray) -> np.ndarray:
    """Voigt vector with engineering shear strains (the convention of classical_stiffness)."""
    d = eps.shape[0]
    if d == 1:
        return eps.reshape(1)
    if d == 2:
        return np.array([eps[0, 0], eps[1, 1], 2 * eps[0, 1]])
    return np.array([eps[0, 0], eps[1, 1], eps[2, 2], 2 * eps[1, 2], 2 * eps[0, 2], 2 * eps[0, 1]])


def random_strain(rng, dim: int) -> np.ndarray:
    a = rng.standard_normal((dim, dim))
    return 0.5 * (a + a.T)



def bar_scene(name: str, spacing: float, grip: float, levels: int, dynamics: dict, **body) -> dict:
    """A scene (as parsed TOML) of a unit 1D bond-based bar (E = rho = 1) clamped on its left `grip`,
    a region `right` of the same width at its other end, `levels` coarsening levels and the
    [dynamics] table `dynamics`; `body` adds keys to [body] (e.g. area)."""
    return {"scene": {"name": name, "dimension": 1},
            "body": {"kind": "grid", "extent": [1.0], "spacing": spacing, **body},
            "horizon": {"factor": 3.015},
            "material": [{"name": "m", "law": "bond_based", "youngs_modulus": 1.0, "density": 1.0}],
            "region": [{"name": "left", "box": [[0.0], [grip]]}, {"name": "right", "box": [[1.0 - grip], [1.0]]}],
            "boundary": [{"region": "left", "displacement": [0.0]}],
            "coarsening": {"levels": levels},
            "dynamics": dynamics}
