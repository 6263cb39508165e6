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


# --- PETSc options that nothing used ------------------------------------------------------------

# Read by PETSc only when it finalizes (after any report): never "unused" while a run goes on.
READ_AT_FINALIZE = frozenset({"options_left", "options_view"})
# Options PETSc reads when it starts (no object's -help lists them), for the nearest-name search.
GLOBAL_OPTIONS = ("help", "version", "info", "log_view", "log_view_memory", "log_trace", "log_all", "history",
                  "options_file", "options_left", "options_view", "options_monitor", "malloc_debug", "malloc_dump",
                  "malloc_view", "memory_view", "objects_dump", "on_error_abort", "on_error_attach_debugger",
                  "fp_trap", "check_pointer_intensity", "no_signal_handler", "start_in_debugger")


def _petsc_library():
    """The PETSc shared library this process runs (ctypes), for the C calls petsc4py 3.18 lacks."""
    import ctypes

    with open("/proc/self/maps") as maps:  # Linux: the library petsc4py loaded, so the same options database
        for line in maps:
            path = line.split()[-1]
            if "libpetsc" in os.path.basename(path) and ".so" in path:
                return ctypes.CDLL(path)
    raise OSError("the PETSc library is not mapped in this process")


def unused_options() -> list[tuple[str, str | None]]:
    """(name without its dash, value) of every option of PETSc's database that nothing has read so
    far: PETSc's own list (PetscOptionsLeftGet, what -options_left prints at the end), less the
    options PETSc reads only when it finalizes."""
    import ctypes

    import numpy
    from petsc4py import PETSc

    lib = _petsc_library()
    index = ctypes.c_int64 if numpy.dtype(PETSc.IntType).itemsize == 8 else ctypes.c_int32
    n, names, values = index(), ctypes.POINTER(ctypes.c_char_p)(), ctypes.POINTER(ctypes.c_char_p)()
    if lib.PetscOptionsLeftGet(None, ctypes.byref(n), ctypes.byref(names), ctypes.byref(values)):
        raise OSError("PetscOptionsLeftGet failed")
    try:
        left = [(names[i].decode(), values[i].decode() if values[i] else None) for i in range(n.value)]
    finally:
        lib.PetscOptionsLeftRestore(None, ctypes.byref(n), ctypes.byref(names), ctypes.byref(values))
    return [(name, value) for name, value in left if name not in READ_AT_FINALIZE]


_KNOWN: list[str] = []  # known_options() of this process (PETSc prints an object's -help once per process)


def known_options() -> list[str]:
    """The option names (without a prefix or dash) that PETSc's solvers read: what ``-help`` prints
    for a KSP with a MUMPS Cholesky factor and for a SLEPc EPS (with its ST, BV, DS and RG), captured
    from a small solve on this process, plus the options PETSc reads when it starts."""
    import ctypes
    import re
    import tempfile

    from petsc4py import PETSc

    if _KNOWN:
        return list(_KNOWN)
    options = PETSc.Options()
    had_help = options.hasName("help")
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    saved = os.dup(1)
    objects = []
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 1)
        try:
            if not had_help:
                options.setValue("-help", "")
            A = PETSc.Mat().createAIJ([2, 2], nnz=1, comm=PETSc.COMM_SELF)
            objects.append(A)
            A.setValue(0, 0, 2.0)
            A.setValue(1, 1, 2.0)
            A.assemble()
            ksp = PETSc.KSP().create(PETSc.COMM_SELF)
            objects.append(ksp)
            ksp.setOperators(A)  # the default Krylov method: its -help lists the tolerances too
            ksp.getPC().setType("cholesky")
            if PETSc.Sys.hasExternalPackage("mumps"):
                ksp.getPC().setFactorSolverType("mumps")
            ksp.setFromOptions()
            ksp.setUp()
            try:
                from slepc4py import SLEPc

                eps = SLEPc.EPS().create(PETSc.COMM_SELF)
                objects.append(eps)
                eps.setOperators(A)
                eps.setFromOptions()
            except ImportError:
                pass
        finally:
            for obj in reversed(objects):
                obj.destroy()
            if not had_help:
                options.delValue("-help")
            libc.fflush(None)  # PETSc's stdout is C's: flushed into the capture before it is undone
            os.dup2(saved, 1)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    _KNOWN[:] = sorted(set(re.findall(r"^\s*-([A-Za-z][A-Za-z0-9_]*)", text, flags=re.M)) | set(GLOBAL_OPTIONS))
    return list(_KNOWN)


def nearest_option(name: str, known: list[str]) -> str | None:
    """The valid option nearest to `name` (difflib): a known name after any prefix of `name` that
    ends in an underscore (``solve_``, ``solve_l1_``), so that a misspelt ``solve_ksp_tpye`` is
    ``solve_ksp_type``; None when nothing is close."""
    import difflib

    best, nearest = 0.8, None  # difflib's ratio of the part after the prefix, at least 0.8
    for cut in [0] + [i + 1 for i, c in enumerate(name) if c == "_"]:
        rest = name[cut:]
        for option in difflib.get_close_matches(rest, known, n=1, cutoff=best):
            ratio = difflib.SequenceMatcher(None, rest, option).ratio()
            if option != rest and ratio >= best:
                best, nearest = ratio, name[:cut] + option
    return nearest


def unused_option_warnings(ignore=()) -> list[str]:
    """One warning per PETSc option that nothing read (misspelt, or for a solver the run does not
    use), naming the nearest valid option; [] when every option was read (or PETSc cannot say).
    Options named in `ignore` are left out (those an earlier command of this process set)."""
    try:
        left = [(name, value) for name, value in unused_options() if name not in set(ignore)]
    except (OSError, AttributeError, ValueError):  # no /proc, no libpetsc symbol: no warning rather than a failed run
        return []
    if not left:
        return []
    try:
        known = known_options()
    except Exception:  # noqa: BLE001 - a failed -help capture costs the suggestions, never the run
        known = list(GLOBAL_OPTIONS)
    out = []
    for name, value in left:
        given = f"-{name}" + (f" {value}" if value not in (None, "") else "")
        cuts = [0] + [i + 1 for i, c in enumerate(name) if c == "_"]
        nearest = nearest_option(name, known)
        if any(name[cut:] in known for cut in cuts):
            hint = ("a valid option name, but no solver of this run read it: its prefix is not one this run uses, "
                    "or its stage did not run")
        elif nearest:
            hint = f"misspelt? the nearest valid option is -{nearest}"
        else:
            hint = "no valid option is near it; check its spelling and its prefix (solve_ for the static solves)"
        out.append(f"PETSc option {given} was not used (PETSc's unused options, as -options_left lists them): {hint}")
    return out
