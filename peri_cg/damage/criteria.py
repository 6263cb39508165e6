"""The critical stretch s0 of the prototype microelastic brittle (PMB) law, and the laws that have none.

A bond breaks, for good, when its stretch s = n . (u_k - u_i) / |xi| exceeds s0 (tension only; a
compressed bond never breaks). s0 is given, or follows from a critical energy release rate G0: the
energy of every bond that crosses a unit area of a crack plane, each bond at the stretch s0,

    G0 = F s0^2,   F = (pi c / 2) int_0^delta w r^4 dr          (3D)
                   F = t c int_0^delta w r^3 dr                  (2D, thickness t)
                   F = (A c / 2) int_0^delta w r^2 dr            (1D, section A)

with the micromodulus convention of model/materials.py: C(xi) = c w(|xi|) xi (x) xi / |xi|^3, so a
bond (i, k) stores V_i V_k c w s^2 |xi| / 2 (each pair once). With the constant influence and the
calibrated c of `BondBased.bond_constant` these are the standard relations

    3D            s0 = sqrt(5 G0 / (9 K delta))                  Silling & Askari 2005, c = 18 K / (pi delta^4)
    plane stress  s0 = sqrt(4 pi G0 / (9 E delta))               Ha & Bobaru 2010, c = 9 E / (pi t delta^3)
    plane strain  s0 = sqrt(5 pi G0 / (12 E delta))              Ha & Bobaru 2010, c = 48 E / (5 pi t delta^3)
    1D            s0 = sqrt(3 G0 / (E delta))                    the same count on a bar, c = 2 E / (A delta^2)

(`closed_form`); `energy_factor` is the general F (any influence function), and tests check one
against the other. Between two materials a bond's s0 is the smaller of its ends' (the weaker
material's bond breaks first). LPS and diffusion are refused (`check_law`), each with its reason.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from peri_cg.errors import InputError
from peri_cg.model.materials import LPS, BondBased, Diffusion, radial_moment, resolve

RULES = ("all", "largest")

LPS_REFUSAL = ("a bond-stretch criterion for law 'lps' is not implemented: an LPS bond enters K^0 through its "
               "two families' dilatations and weighted volumes m_i as well as its own term, so breaking it changes "
               "every term of both families (not one rank-one bond term, the low-rank update issue 23 section 2 "
               "relies on), and the calibration of s0 to G0 differs; use law = 'bond_based' for a brittle crack")
DIFFUSION_REFUSAL = ("a diffusion law has no bond stretch (its DOF is a temperature, not a displacement), so "
                     "no critical-stretch criterion applies; remove [damage] or use law = 'bond_based'")


def check_law(law) -> None:
    """InputError unless `law` is a bond-based law (the one with a critical stretch here)."""
    if isinstance(law, LPS):
        raise InputError(LPS_REFUSAL)
    if isinstance(law, Diffusion):
        raise InputError(DIFFUSION_REFUSAL)
    if not isinstance(law, BondBased):
        raise InputError(f"damage needs a BondBased law, got {type(law).__name__}")


def positive(value, name: str) -> float:
    """A finite positive number, or an InputError naming `name` and the fix."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not np.isfinite(value) \
            or not value > 0:
        raise InputError(f"{name} must be a positive finite number, got {value!r}; give e.g. "
                         f"{'1e-3' if 'stretch' in name else '100.0 (J/m^2)'}")
    return float(value)


def energy_factor(law: BondBased, dim: int, delta: float, section: float = 1.0) -> float:
    """F of G0 = F s0^2 for this law (any influence function): see the module docstring."""
    check_law(law)
    c = law.bond_constant(dim, delta, section)
    if dim == 3:
        return 0.5 * np.pi * c * radial_moment(law.influence, delta, 4)
    if dim == 2:
        return section * c * radial_moment(law.influence, delta, 3)
    return 0.5 * section * c * radial_moment(law.influence, delta, 2)


def critical_stretch(G0: float, law: BondBased, dim: int, delta: float, section: float = 1.0) -> float:
    """s0 = sqrt(G0 / F) of the law, from the critical energy release rate G0."""
    G0 = positive(G0, "energy_release_rate")
    return float(np.sqrt(G0 / energy_factor(law, dim, delta, section)))


def energy_release_rate(s0: float, law: BondBased, dim: int, delta: float, section: float = 1.0) -> float:
    """G0 = F s0^2: the energy release rate a critical stretch stands for."""
    return float(energy_factor(law, dim, delta, section) * positive(s0, "critical_stretch") ** 2)


def closed_form(G0: float, law: BondBased, dim: int, delta: float) -> float:
    """The published s0(G0) of the constant-influence law (module docstring), as an independent check."""
    E = law.youngs(dim)
    if dim == 3:
        return float(np.sqrt(5.0 * G0 / (9.0 * (E / 1.5) * delta)))  # K = E / (3 (1 - 2 nu)), nu = 1/4
    if dim == 2:
        if law.plane == "stress":
            return float(np.sqrt(4.0 * np.pi * G0 / (9.0 * E * delta)))
        return float(np.sqrt(5.0 * np.pi * G0 / (12.0 * E * delta)))
    return float(np.sqrt(3.0 * G0 / (E * delta)))


@dataclasses.dataclass(frozen=True)
class Criterion:
    """The critical stretch: one value (`critical_stretch`) or from G0 per material (`energy_release_rate`)."""

    critical_stretch: float | None = None
    energy_release_rate: float | None = None

    def __post_init__(self):
        if (self.critical_stretch is None) == (self.energy_release_rate is None):
            raise InputError("damage needs exactly one of critical_stretch or energy_release_rate")
        if self.critical_stretch is not None:
            positive(self.critical_stretch, "critical_stretch")
        else:
            positive(self.energy_release_rate, "energy_release_rate")

    def per_material(self, laws: dict, dim: int, delta: float, section: float) -> dict[int, float]:
        """s0 of every material id (each law checked to have a criterion)."""
        for law in laws.values():
            check_law(law)
        if self.critical_stretch is not None:
            return {i: float(self.critical_stretch) for i in laws}
        return {i: critical_stretch(self.energy_release_rate, law, dim, delta, section) for i, law in laws.items()}

    def per_bond(self, body, bonds, materials) -> np.ndarray:
        """s0 of every bond: the smaller of its two ends' materials' values."""
        laws = resolve(materials, body.material)
        table = self.per_material(laws, body.dim, bonds.horizon, body.section)
        node = np.zeros(int(body.material.max()) + 1)
        for i, s0 in table.items():
            node[i] = s0
        node = node[body.material]
        return np.minimum(node[bonds.pairs[:, 0]], node[bonds.pairs[:, 1]])
