"""Reflection of a wave packet at the level-0 / coarse interface, against wavenumber, for each coarse model (1D).

    .venv/bin/python benchmarks/dynamics_reflection.py [--out DIR] [--no-write] [PETSc options]

A 1D chain (spacing h = 1, 600 nodes, the nonlocal scalar operator of peri_cg.Diffusion with delta = 3h
used as a wave operator, unit density): the left half keeps every node (level 0), the right half every
other node (the rest float: a coarse region), so the interface sits at x = 300. A right-going packet
u0 = exp(-(x - x0)^2 / (2 s^2)) cos(k x) (s = 12, x0 = 150; its velocity from the discrete dispersion
relation omega(k)^2 = sum_j K_ij cos(k (x_j - x_i)) / m_i) is run with central differences at
dt = 0.5 / omega_max until its reflection would be back at x0, T = 2 (300 - x0) / c_g(k). Level 0 has no
interface and reflects nothing, so

    R(k) = ||u_model(T) - u_level0(T)|| / ||u_level0(0)||   over the nodes x < 300 - 2 delta

is the spurious reflection of each coarse model; the damped bath at tau = 100, 1000 and 10000 (a sweep).
Below the table a sentence generated from it names the best passive choice (every model but the exact
one) per band of wavenumbers, with its numbers, and the best tau. The kernel windows and exponential sums are left out: their
dense n_c x n_c kernels over the window's support (thousands of steps here) do not fit in memory. Writes DIR/dynamics_reflection.png (default out/) and
the table to docs/dynamics.md between the reflection markers (unless --no-write).
"""
from __future__ import annotations

import sys

import petsc4py

petsc4py.init(sys.argv)

import argparse  # noqa: E402
import os  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import peri_cg as pc  # noqa: E402
from peri_cg.dynamics import approximations as ap  # noqa: E402
from peri_cg.dynamics import kernels as kr  # noqa: E402
from peri_cg.dynamics.integrators import CentralDifference  # noqa: E402
from peri_cg.dynamics.loads import Initial, no_load  # noqa: E402
from peri_cg.dynamics.systems import LinearSystem  # noqa: E402

from _docs import write_section  # noqa: E402  (benchmarks/_docs.py)

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "dynamics.md"
COMMAND = ".venv/bin/python benchmarks/dynamics_reflection.py"
N, INTERFACE, X0, WIDTH, HORIZON = 600, 300, 150.0, 12.0, 3.0
WAVENUMBERS = (0.1, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2, 1.4)
TAUS = (100.0, 1000.0, 10000.0)      # the damped bath's decay times swept


def chain():
    body = pc.grid([float(N)], 1.0)
    law = pc.Diffusion(1.0)
    K = pc.stiffness(body, pc.find_bonds(body, HORIZON * (1 + 1e-9)), law).tocsr()
    M = pc.lumped_mass(body, law)
    x = body.points[:, 0]
    coarse = np.flatnonzero((x < INTERFACE) | (np.arange(N) % 2 == 0))
    return x, K, M, kr.split(LinearSystem(M, K, label="chain"), coarse, label="coarse region")


def dispersion(K, M, x, k):
    """omega(k) of the interior and its group velocity (central difference in k)."""
    i = N // 2
    row = K[i].toarray().ravel()

    def omega(q):
        return np.sqrt(max(row @ np.cos(q * (x - x[i])) / M[i], 0.0))

    return omega(k), (omega(k + 1e-4) - omega(k - 1e-4)) / 2e-4


def models(s, dt, steps):
    spectrum = kr.modes(s)
    options = dict(dt=dt, spectrum=spectrum, fit_steps=steps)
    omega2, Phi = spectrum
    return [("exact", "-", ap.from_modal(kr.ModalModel(s, Phi, omega2, name="exact markovian"), "-")),
            ("guyan", "-", ap.make("guyan", s, "-")),
            ("craig_bampton", 16, ap.make("craig_bampton", s, 16, by="participation", **options)),
            ("craig_bampton", 64, ap.make("craig_bampton", s, 64, by="participation", **options)),
            ("block_krylov", 32, ap.make("block_krylov", s, 32)),
            *[("damped_bath", tau, ap.make("damped_bath", s, tau, **options)) for tau in TAUS]]


NAMES = {"exact": "the exact model", "guyan": "Guyan", "craig_bampton": "Craig-Bampton",
         "block_krylov": "block Krylov", "damped_bath": "the damped bath"}


def label(key) -> str:
    name, parameter = key
    if name == "damped_bath":
        return f"{NAMES[name]} (tau = {parameter:g})"
    return NAMES[name] if parameter == "-" else f"{NAMES[name]} {parameter}"


def bands(table, keys) -> str:
    """The model of `keys` that reflects least at each wavenumber, equal neighbours merged into bands."""
    best = []
    for k in WAVENUMBERS:
        key = min(keys, key=lambda key: table[k][key])
        if best and best[-1][0] == key:
            best[-1][1].append(k)
        else:
            best.append((key, [k]))
    parts = []
    for key, ks in best:
        values = [table[k][key] for k in ks]
        span = f"at k h = {ks[0]}" if len(ks) == 1 else f"from k h = {ks[0]} to {ks[-1]}"
        numbers = f"{values[0]:.1e}" if len(ks) == 1 else f"{min(values):.1e} to {max(values):.1e}"
        parts.append(f"{span} {label(key)} ({numbers})")
    return "; ".join(parts)


def best_passive(table, n_floating: int) -> str:
    """Sentences generated from the table: the passive choice (every model but the exact one) that
    reflects least per band of wavenumbers, the same among the truncated models (fewer auxiliary DOFs
    than the floating ones: not the bath, which keeps every mode), and the damped-bath tau sweep."""
    keys = [key for key in table[WAVENUMBERS[0]] if key[0] != "exact"]
    truncated = [key for key in keys if key[0] != "damped_bath"]
    baths = [key for key in keys if key[0] == "damped_bath"]
    worst = {key: max(table[k][key] for k in WAVENUMBERS if k <= 1.2) for key in baths}
    tau = min(worst, key=worst.get)
    sweep = ", ".join(f"tau = {key[1]:g}: {worst[key]:.1e}" for key in baths)
    falls = [np.median([table[k][a] / table[k][b] for k in WAVENUMBERS]) for a, b in zip(baths, baths[1:])]
    return (f"Least reflection per band (the exact model left out: it reflects round-off): {bands(table, keys)}. "
            f"Among the truncated models (Guyan, Craig-Bampton, block Krylov: fewer auxiliary DOFs than the "
            f"{n_floating} floating ones): {bands(table, truncated)}. Damped-bath tau sweep, largest R for "
            f"k h <= 1.2: {sweep}; the best tau is {'the largest tried, ' if tau == baths[-1] else ''}{tau[1]:g}. "
            f"R changes by " + " and ".join(f"{f:.2g}x" for f in falls) + " (median over k) from one tau to the next"
            + (": as 1/tau, since the bath keeps every floating mode, so without its damping it is the exact model "
               "and what it reflects is its damping, not a truncation." if all(f > 5 for f in falls) else "."))


def reflection(x, K, M, s, k, dt, built, level0):
    w, cg = dispersion(K, M, x, k)
    steps = int(np.ceil(2 * (INTERFACE - X0) / cg / dt))
    envelope = np.exp(-0.5 * ((x - X0) / WIDTH) ** 2)
    u0 = envelope * np.cos(k * x)
    v0 = w * envelope * np.sin(k * x) + cg * (x - X0) / WIDTH**2 * envelope * np.cos(k * x)
    u0[x >= INTERFACE - 4 * WIDTH] = v0[x >= INTERFACE - 4 * WIDTH] = 0.0
    integrator = CentralDifference(dt)
    reference = integrator.run(level0, no_load(N), steps, Initial(u0, v0), energies=False).observed[-1]
    left = x[s.coarse] < INTERFACE - 2 * HORIZON
    scale = np.linalg.norm(u0)
    out = {}
    for name, parameter, model in built:
        y0, y1 = np.zeros(model.system.n), np.zeros(model.system.n)
        y0[:s.n_c], y1[:s.n_c] = u0[s.coarse], v0[s.coarse]  # the packet is far from the floating nodes
        u = integrator.run(model.system, no_load(model.system.n), steps, Initial(y0, y1), energies=False).observed[-1]
        out[(name, parameter)] = float(np.linalg.norm((u - reference)[left]) / scale)
    return out


def figure(table, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=110)
    for key in table[WAVENUMBERS[0]]:
        ax.semilogy(WAVENUMBERS, [max(table[k][key], 1e-17) for k in WAVENUMBERS], "o-", markersize=4,
                    label=f"{key[0]} ({key[1]})")
    ax.set_xlabel("carrier wavenumber k h")
    ax.set_ylabel("reflection R(k) at the level-0 / coarse interface")
    ax.set_title("1D chain, delta = 3h, coarse = every other node beyond x = 300")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="out")
    parser.add_argument("--no-write", action="store_true")
    args, _ = parser.parse_known_args()
    t0 = time.perf_counter()
    x, K, M, s = chain()
    level0 = LinearSystem(M, K, observed=s.coarse)
    dt = 0.5 * level0.critical_step()
    longest = int(np.ceil(2 * (INTERFACE - X0) / dispersion(K, M, x, WAVENUMBERS[-1])[1] / dt))
    built = models(s, dt, longest)
    table = {k: reflection(x, K, M, s, k, dt, built, level0) for k in WAVENUMBERS}
    seconds = time.perf_counter() - t0
    path = os.path.join(args.out, "dynamics_reflection.png")
    figure(table, path)
    keys = list(table[WAVENUMBERS[0]])
    lines = [f"Reproduce: `{COMMAND}` ({seconds:.0f} s; figure `{path}`). R(k) = ||u_model - u_level0|| / ||u_0|| "
             f"on the nodes left of the interface when the reflection is back at x0 (level 0 reflects nothing).", "",
             "| k h | " + " | ".join(f"{n} ({p:g})" if isinstance(p, float) else f"{n} ({p})" for n, p in keys) + " |", "|---:|" + "---:|" * len(keys)]
    lines += [f"| {k} | " + " | ".join(f"{table[k][key]:.1e}" for key in keys) + " |" for k in WAVENUMBERS]
    lines += ["", best_passive(table, len(s.floating))]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section(DOC, "dynamics-reflection", text)


if __name__ == "__main__":
    main()
