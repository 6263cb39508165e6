"""What this process runs on: versions, MPI, PETSc/SLEPc configuration and BLAS.

`environment()` is what ``peri-cg info`` prints and what every report records with its results.
PETSc must be initialized first.
"""
from __future__ import annotations

import os
import sys

from peri_cg import __version__

# Packages PETSc may have been configured with, as (label, name for PETSc.Sys.hasExternalPackage).
EXTERNAL_PACKAGES = (("MUMPS", "mumps"), ("SuperLU_dist", "superlu_dist"), ("hypre", "hypre"),
                     ("ScaLAPACK", "scalapack"))


def environment() -> dict:
    """Versions, MPI, PETSc configuration and BLAS of this process (PETSc must be initialized).

    Meant for ``peri-cg info`` and for the reports that record with every result what produced it.
    """
    import mpi4py
    import numpy
    import petsc4py
    import scipy
    import slepc4py
    from mpi4py import MPI
    from petsc4py import PETSc
    from slepc4py import SLEPc

    def version(triple):
        return ".".join(str(part) for part in triple)

    petsc_dir = petsc4py.get_config().get("PETSC_DIR") or os.environ.get("PETSC_DIR", "")
    # slepc4py has no get_config(): its package sits in SLEPC_DIR/lib/python3/dist-packages.
    slepc_dir = os.environ.get("SLEPC_DIR") or os.path.abspath(
        os.path.join(os.path.dirname(slepc4py.__file__), *[os.pardir] * 4))
    return {
        "peri_cg": __version__,
        "PETSc": version(PETSc.Sys.getVersion()),
        "SLEPc": version(SLEPc.Sys.getVersion()),
        "petsc4py": petsc4py.__version__,
        "slepc4py": slepc4py.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "mpi4py": mpi4py.__version__,
        "MPI": MPI.Get_library_version().replace("\x00", "").strip().splitlines()[0].strip(),
        "ranks": PETSc.COMM_WORLD.getSize(),
        "PETSC_DIR": petsc_dir,
        "SLEPC_DIR": slepc_dir,
        "scalar": f"{numpy.dtype(PETSc.ScalarType).name}, {numpy.dtype(PETSc.IntType).itemsize * 8}-bit indices",
        "external": {label: bool(PETSc.Sys.hasExternalPackage(name)) for label, name in EXTERNAL_PACKAGES},
        "blas": _blas(),
        "python": sys.version.split()[0],
        "executable": sys.executable,
    }


def _blas() -> list[dict]:
    """BLAS libraries in this process: those threadpoolctl sees, then the system libblas.so.3.

    Debian's PETSc links the system libblas.so.3, whichever implementation the Debian
    alternative points to (the netlib reference BLAS unless e.g. libopenblas0-pthread is
    installed); threadpoolctl does not recognize the reference BLAS, and numpy's and scipy's
    wheels bring their own OpenBLAS. All are listed so that a slow dense kernel is visible.
    """
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # declared in pyproject.toml; tolerate a partial install
        found = []
    else:
        found = [{"api": info.get("internal_api"), "version": info.get("version"),
                  "architecture": info.get("architecture"), "threads": info.get("num_threads"),
                  "library": info.get("filepath")}
                 for info in threadpool_info() if info.get("user_api") == "blas"]
    try:
        with open("/proc/self/maps") as maps:  # Linux: the shared objects mapped into this process
            loaded = {line.split()[-1] for line in maps if line.rstrip().rsplit("/", 1)[-1].startswith("libblas.so")}
    except OSError:
        loaded = set()
    for path in sorted({os.path.realpath(p) for p in loaded}):
        lowered = path.lower()
        kind = next((name for key, name in (("openblas", "OpenBLAS"), ("blis", "BLIS"), ("mkl", "MKL"),
                                            ("atlas", "ATLAS"), ("/blas/", "reference (netlib)"))
                     if key in lowered), "unknown implementation")
        found.append({"api": f"system libblas.so.3 (PETSc, MUMPS): {kind}", "version": None, "architecture": None,
                      "threads": None, "library": path})
    return found


def format_environment(env: dict) -> list[str]:
    rows = [(name, str(env[name])) for name in
            ("peri_cg", "PETSc", "SLEPc", "petsc4py", "slepc4py", "numpy", "scipy", "mpi4py", "MPI", "ranks",
             "PETSC_DIR", "SLEPC_DIR", "scalar")]
    rows += [(label, "yes" if present else "no") for label, present in env["external"].items()]
    for entry in env["blas"] or [{"api": "none found", "library": ""}]:
        details = ", ".join(str(entry[key]) for key in ("version", "architecture") if entry.get(key))
        threads = f", {entry['threads']} threads" if entry.get("threads") else ""
        rows.append(("BLAS", f"{entry['api']}" + (f" {details}" if details else "") + threads
                     + (f" ({entry['library']})" if entry.get("library") else "")))
    rows += [("python", f"{env['python']} ({env['executable']})")]
    width = max(len(name) for name, _ in rows)
    return [f"{name:<{width}}  {value}" for name, value in rows]


def blas_kernel() -> str:
    """One line naming the BLAS libraries and kernels this process runs (for benchmark headers)."""
    return "; ".join(f"{b['api']} {b['architecture'] or ''} ({os.path.basename(b['library'] or '')})".replace(" ()", "")
                     for b in _blas()) or "unknown"


def machine() -> str:
    """One line naming the processor, the cores this process may run on and the system (for benchmark headers)."""
    import platform

    cpu = "unknown processor"
    try:
        with open("/proc/cpuinfo") as info:  # Linux
            cpu = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), cpu)
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cpu}, {cores} cores, {platform.system()} {platform.release()}"
