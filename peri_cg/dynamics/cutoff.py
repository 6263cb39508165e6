"""Which case a dynamic scene is in: the load's frequency content against a coarse level's cut-off.

A coarse model of level m (Guyan, Craig-Bampton, a bath) is accurate for the frequencies the level
resolves and cannot be for the others. Two numbers decide it (issue 22):

    load frequency   the angular frequency omega_p below which `fraction` (99 %) of the load function's
                     spectral energy lies: |G(omega)|^2 of g(t) sampled over the run (FFT, zero-padded)
    level cut-off    the floating block's lowest fixed-interface frequency
                     omega_f = sqrt(lambda_min(K_ff, M_f)) (SLEPc shift-and-invert, spectra.lowest_modes
                     with k = 1; dense eigh for small blocks): below it the floating nodes follow the
                     retained ones quasi-statically, which is all that static condensation (Guyan) keeps;
                     its error grows as (omega / omega_f)^2

`classify(function, times, split, level)` returns a `Case` (frozen dataclass) whose `sentence()` says
it in one line, e.g. "the load's spectrum (99 % below 2.1e4 rad/s) lies below level 3's cut-off
8.7e4 rad/s: coarse models can be accurate". `load_frequency` and `level_cutoff` are the two parts.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import scipy.linalg as la

from peri_cg.dynamics import spectra
from peri_cg.linalg.blocks import dense

DENSE = 600        # floating DOFs up to which the lowest fixed-interface mode is a dense eigh
WELL_BELOW = 0.2   # omega_p / omega_f up to which static condensation errs about 4e-2 or less


@dataclasses.dataclass(frozen=True)
class Case:
    """The load's frequency content against a level's cut-off (rad/s)."""

    level: int
    load_frequency: float        # omega_p: `fraction` of the load's spectral energy lies below it
    cutoff: float                # omega_f = sqrt(lambda_min(K_ff, M_f)) of the level's floating block
    fraction: float = 0.99

    @property
    def below(self) -> bool:
        """The load's spectrum lies below the level's cut-off: coarse models can be accurate."""
        return self.load_frequency < self.cutoff

    @property
    def ratio(self) -> float:
        """omega_p / omega_f (< 1: below)."""
        return self.load_frequency / self.cutoff

    @property
    def static_error(self) -> float:
        """(omega_p / omega_f)^2: about the relative error of static condensation (Guyan) for this
        load, the floating block's quasi-static response missing its inertia (measured on the seed's
        bar and the plate pair: within 3x of Guyan's long-window error)."""
        return self.ratio**2

    def sentence(self) -> str:
        spectrum = f"the load's spectrum ({100 * self.fraction:g} % below {rate(self.load_frequency)} rad/s)"
        if self.ratio <= WELL_BELOW:
            return (f"{spectrum} lies well below level {self.level}'s cut-off {rate(self.cutoff)} rad/s: coarse "
                    f"models can be accurate (static condensation about {self.static_error:.0e})")
        if self.below:
            return (f"{spectrum} lies below level {self.level}'s cut-off {rate(self.cutoff)} rad/s but near it "
                    f"(ratio {self.ratio:.2f}): static condensation errs about {self.static_error:.0e}; accuracy "
                    f"needs the floating block's modes (craig_bampton, block_krylov) or a finer level")
        return (f"{spectrum} excites frequencies above level {self.level}'s cut-off {rate(self.cutoff)} rad/s: "
                f"no coarse model of this level can be both cheap and accurate")

    def as_dict(self) -> dict:
        return dict(level=self.level, load_frequency=self.load_frequency, cutoff=self.cutoff,
                    fraction=self.fraction, below=self.below, static_error=self.static_error,
                    sentence=self.sentence())


def rate(x: float) -> str:
    """2.1e4, 8.7e-3: two digits, the exponent without sign padding."""
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def load_frequency(function: Callable, times: np.ndarray, fraction: float = 0.99, pad: int = 8) -> float:
    """omega_p (rad/s): the angular frequency below which `fraction` of the spectral energy of
    g(t) = function(t), sampled at the uniform `times` of the run, lies (one-sided |FFT|^2,
    zero-padded to `pad` times the run for resolution; linear between FFT bins). A g that is zero
    over the run has no spectrum: ValueError. A g whose energy reaches the Nyquist frequency
    pi / dt returns at most that frequency."""
    times = np.asarray(times, dtype=float)
    if len(times) < 2:
        raise ValueError("the load's spectrum needs at least two sample times")
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must lie in (0, 1), got {fraction}")
    dt = float(times[1] - times[0])
    g = np.asarray([function(t) for t in times], dtype=float)
    g = g.reshape(len(times), -1)
    n = pad * len(times)
    energy = (np.abs(np.fft.rfft(g, n=n, axis=0)) ** 2).sum(axis=1)
    energy[1:(n + 1) // 2] *= 2.0          # one-sided: the negative frequencies' share (not DC, not Nyquist)
    total = energy.sum()
    if not total > 0.0:
        raise ValueError("the load function is zero over the run: it has no spectrum")
    d_omega = 2.0 * np.pi / (n * dt)
    # bin j holds the energy of [w_j - dw/2, w_j + dw/2] (DC: [0, dw/2]); linear within a bin
    edges = np.concatenate([[0.0], (np.arange(len(energy)) + 0.5) * d_omega])
    cumulative = np.concatenate([[0.0], np.cumsum(energy) / total])
    return float(min(np.interp(fraction, cumulative, edges), np.pi / dt))


def level_cutoff(split) -> float:
    """omega_f = sqrt(lambda_min(K_ff, M_f)) (rad/s) of a kernels.Split: the lowest fixed-interface
    frequency of the level's floating block (dense eigh up to DENSE floating DOFs, else SLEPc
    shift-and-invert for k = 1)."""
    if len(split.floating) <= DENSE:
        lam = la.eigh(dense(split.K_ff), np.diag(split.M_f), eigvals_only=True, subset_by_index=[0, 0])[0]
    else:
        lam = spectra.lowest_modes(split.K_ff, split.M_f, 1)[0][0]
    return float(np.sqrt(max(lam, 0.0)))


def classify(function: Callable, times: np.ndarray, split, level: int, fraction: float = 0.99,
             cutoff: float | None = None) -> Case:
    """The Case of a load function g(t) over the run's `times` against level `level` (its split);
    `cutoff` (rad/s) when already known (then `split` is not used)."""
    omega_f = level_cutoff(split) if cutoff is None else float(cutoff)
    return Case(level, load_frequency(function, times, fraction), omega_f, fraction)
