"""Output files of a run, every one written atomically, and the on-disk hierarchy cache.

Atomic writes
-------------
`atomic_write(path, write)` calls ``write(tmp)`` with a fresh temporary file
``<dir>/.<name>.<random>.part`` in the directory of `path`, fsyncs it and renames it onto `path`
with `os.replace` (atomic on POSIX). If the writer raises anything (KeyboardInterrupt included)
the temporary file is removed and `path` is untouched. A process killed mid-write (SIGKILL, power
loss) can leave a stray ``.part`` file behind, but `path` itself holds either its previous complete
content or nothing: never a truncated file. `atomic_text`, `atomic_json`, `write_vtu`, `write_pvd`
and `save_hierarchy` all go through it.

ParaView files
--------------
`write_vtu` writes one VTU file per level (meshio, one ``vertex`` cell per node, points and vector
point data padded to 3 components so that ParaView shows them as vectors); `write_pvd` writes a
ParaView collection (``.pvd``) that lists them, one ``DataSet`` per (timestep, file).

Hierarchy cache (``hierarchy.npz``, format version 2)
-----------------------------------------------------
One uncompressed NumPy ``.npz`` archive (`np.savez`, read with ``allow_pickle=False``) holding:

=======================  =======================================================================
``version``              int64 scalar, `FORMAT_VERSION`
``key``                  unicode scalar: hex digest of the scene content that determines the
                         hierarchy (chosen by the caller, e.g. SHA-256 of the relevant scene parts)
``model_key``            unicode scalar: the content key of the model (files/trust.py `model_key`:
                         body, bonds, laws, K^0), when the writer gave it
``method``               unicode scalar: the coarsening method's registered name ("exact", ...)
``method/<field>``       the method's own fields (`Coarsener.cache_fields`; exact: ``schur_from``)
``n_levels``             int64 scalar
``level<m>/index``       int64 scalar m
``level<m>/nodes``       (n_m,) level-0 indices of the nodes of level m
``level<m>/volumes``     (n_m,) level-m volumes
``level<m>/dof``         int64 scalar, DOFs per node
``level<m>/seconds``     float64 scalar, time it took to build the level's operator
``level<m>/K_data``      a sparse K (level 0): its CSR arrays ``data``, ``indices``, ``indptr``
``level<m>/K_indices``   and the (2,) int64 ``shape``
``level<m>/K_indptr``
``level<m>/K_shape``
``level<m>/K``           a dense K (coarse levels)
``level<m>/stats/<name>``  float64 scalars the method measured (error_bound, ...)
``level<m>/transfer/<name>``  the method's transfer of the level, if it stores one (localized: P in CSR)
``checksum``             unicode scalar: SHA-256 hex digest over every other array, in sorted
                         name order; for each array the name, the dtype string (``dtype.str``),
                         the shape and the C-ordered bytes (see `checksum`)
=======================  =======================================================================

An unbuilt level stores no K at all; after loading, it is built on first access as usual.
`load_hierarchy` returns None, and logs why, when the file is missing, unreadable or truncated,
has headers that do not fit the model (read before anything is decompressed), another key or
format version, fails its checksum, holds non-finite or inconsistent values, was built from
another model, or a level fails its random probe against K^0 (files/trust.py).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import secrets
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable, Iterable

import meshio
import numpy as np
import scipy.sparse as sp

from peri_cg.model.body import Body
from peri_cg.coarsening.hierarchy import Hierarchy, Level
from peri_cg.coarsening.methods import METHODS
from peri_cg.linalg.blocks import from_arrays, to_arrays
from peri_cg.errors import InputError, PeriCGError

log = logging.getLogger(__name__)

FORMAT_VERSION = 2
HIERARCHY_FILE = "hierarchy.npz"


# --- atomic writes ---------------------------------------------------------------------------

def atomic_write(path, write: Callable[[str], None]) -> Path:
    """Run ``write(tmp)`` on a temporary file next to `path`, then fsync and rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = str(path.parent / f".{path.name}.{secrets.token_hex(6)}.part")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))  # usual mode, unlike mkstemp
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_directory(path.parent)
    return path


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable too (best effort: not every platform can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_text(path, text: str) -> Path:
    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    return atomic_write(path, write)


def _jsonable(obj):
    """`json` fallback for numpy scalars and arrays (and paths)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def strict(obj):
    """`obj` with numpy values as Python ones and every non-finite number as None (strict JSON); in a
    table, a key whose number was not finite gets a sibling ``<key>_reason`` saying what it was."""
    if isinstance(obj, (np.ndarray, np.generic, Path)):
        obj = _jsonable(obj)
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            out[key] = strict(value)
            if isinstance(value, (float, np.floating)) and not np.isfinite(value):
                out[f"{key}_reason"] = f"not a finite number ({float(value)})"
        return out
    if isinstance(obj, (list, tuple)):
        return [strict(value) for value in obj]
    return obj


def atomic_json(path, obj) -> Path:
    """Strict JSON with indent=2 (`strict`: numpy values as Python ones, NaN and inf as null)."""
    return atomic_text(path, json.dumps(strict(obj), indent=2, allow_nan=False) + "\n")


# --- ParaView --------------------------------------------------------------------------------

def _pad3(array: np.ndarray) -> np.ndarray:
    return np.hstack([array, np.zeros((len(array), 3 - array.shape[1]), dtype=array.dtype)])


def write_vtu(path, points: np.ndarray, point_data: dict) -> Path:
    """Point cloud as VTU: one vertex cell per node; points and (n, k<3) data padded to 3 components."""
    points = np.asarray(points, dtype=float)
    points = points.reshape(-1, 1) if points.ndim == 1 else points
    if points.ndim != 2 or not 1 <= points.shape[1] <= 3:
        raise ValueError(f"write_vtu: points must be (n, 1..3), got shape {points.shape}")
    n = len(points)
    data = {}
    for name, values in point_data.items():
        values = np.asarray(values)
        if values.shape[:1] != (n,) or values.ndim > 2:
            raise ValueError(f"write_vtu: point data {name!r} has shape {values.shape}; need ({n},) or ({n}, k)")
        data[name] = _pad3(values) if values.ndim == 2 and values.shape[1] < 3 else values
    mesh = meshio.Mesh(_pad3(points), [("vertex", np.arange(n).reshape(-1, 1))], point_data=data)
    return atomic_write(path, lambda tmp: meshio.write(tmp, mesh, file_format="vtu"))


def write_pvd(path, entries: Iterable[tuple[float, str]]) -> Path:
    """ParaView collection of (timestep or level, file) entries; files relative to the .pvd's folder."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    collection = ET.SubElement(root, "Collection")
    for timestep, filename in entries:
        ET.SubElement(collection, "DataSet", timestep=format(float(timestep), "g"), group="", part="0", file=str(filename))
    ET.indent(root)
    text = '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
    return atomic_text(path, text)


# --- hierarchy cache -------------------------------------------------------------------------

def checksum(arrays: dict) -> str:
    """SHA-256 over the arrays in sorted name order: name, dtype, shape and bytes of each."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(name.encode())
        digest.update(array.dtype.str.encode())
        digest.update(repr(array.shape).encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _hierarchy_arrays(hierarchy: Hierarchy, key: str, model_key: str | None = None) -> dict:
    arrays = {"version": np.int64(FORMAT_VERSION), "key": np.str_(key), "method": np.str_(hierarchy.method.name),
              "n_levels": np.int64(len(hierarchy.levels))}
    if model_key is not None:
        arrays["model_key"] = np.str_(model_key)
    arrays.update({f"method/{name}": value for name, value in hierarchy.method.cache_fields().items()})
    for m, level in enumerate(hierarchy.levels):
        p = f"level{m}/"
        arrays.update({p + "index": np.int64(level.index), p + "nodes": np.asarray(level.nodes),
                       p + "volumes": np.asarray(level.volumes), p + "dof": np.int64(level.dof),
                       p + "seconds": np.float64(level.seconds)})
        if level.operator is not None and level.operator.stored:
            arrays.update({p + name: value for name, value in operator_arrays(level.operator).items()})
            arrays.update({f"{p}stats/{name}": np.float64(value) for name, value in level.stats.items()
                           if isinstance(value, (int, float)) and not isinstance(value, bool)})
            if hasattr(level.transfer, "cache_arrays"):
                arrays.update({f"{p}transfer/{name}": value for name, value in level.transfer.cache_arrays().items()})
    arrays = {name: np.asarray(value) for name, value in arrays.items()}
    arrays["checksum"] = np.asarray(checksum(arrays))
    return arrays


def save_hierarchy(path, hierarchy: Hierarchy, key: str, model_key: str | None = None) -> Path:
    """Write the hierarchy (node sets, volumes and the operators built so far) to `path` atomically;
    `model_key` (files/trust.py `model_key`) is the content key of the model it was built from."""
    if not isinstance(key, str) or not re.fullmatch(r"[0-9a-fA-F]+", key):
        raise ValueError(f"save_hierarchy: key must be a hex string (a hash of the scene), got {key!r}")
    arrays = _hierarchy_arrays(hierarchy, key, model_key)

    def write(tmp):
        with open(tmp, "wb") as f:  # a file object: given a name, np.savez would append ".npz"
            np.savez(f, **arrays)

    return atomic_write(path, write)


def load_hierarchy(path, key: str, body: Body, dof: int | None = None, levels: int | None = None,
                   model_key: str | None = None, K0=None, seed: int = 0, method=None, selection=None,
                   rejected: list | None = None, load_solution=None) -> Hierarchy | None:
    """The hierarchy cached at `path` for `key`, or None (logged) if it cannot be trusted.

    Before anything is decompressed the archive's headers must fit the body (and `dof`, and the
    scene's `levels` + 1 levels); after the checksum its values must be finite and consistent; with
    `model_key` it must have been built from the same model, and with `K0` each coarse level must
    pass a random probe against K^0 (files/trust.py). A file is a hint, not a source of truth:
    with `method` (the scene's) a file whose method or options differ is rejected; with
    `selection` (the scene's (nodes, volumes) per level, `coarsening.selection.level_nodes`) its
    node sets and volumes must be those; and each sparse level's P and bounds are verified and
    recomputed from K^0 by the method itself (`Coarsener.verify`). A missing file is logged at
    INFO, a rejected one at WARNING and its reason appended to `rejected` (the run then rebuilds it
    and says so in its report)."""
    from peri_cg.files import trust

    path = Path(path)

    def reject(reason: str):
        (log.info if reason == "no such file" else log.warning)("hierarchy cache %s not used: %s", path, reason)
        if rejected is not None and reason != "no such file":
            rejected.append(reason)
        return None

    if not path.is_file():
        return reject("no such file")
    reason = trust.check_header(path, body.n_nodes, dof, levels)
    if reason:
        return reject(reason)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except Exception as error:  # truncated or corrupted archives fail in many ways
        return reject(f"unreadable ({type(error).__name__}: {error})")
    try:
        version, stored_key = int(arrays["version"]), str(arrays["key"])
        if version != FORMAT_VERSION:
            return reject(f"format version {version}, this version reads {FORMAT_VERSION}")
        if stored_key != key:
            return reject(f"made for another scene (key {stored_key[:12]}..., wanted {key[:12]}...)")
        stored_sum = str(arrays.pop("checksum"))
        if checksum(arrays) != stored_sum:
            return reject("checksum mismatch")
        stored_levels = [_level(arrays, m) for m in range(int(arrays["n_levels"]))]
        stored_method = _method(arrays)
        if method is not None and stored_method.describe() != method.describe():
            return reject(f"it claims {stored_method.describe()}, the scene asks for {method.describe()}")
        method = method if method is not None else stored_method  # the scene's own object verifies
        for m, level in enumerate(stored_levels):
            fields = _fields(arrays, f"level{m}/transfer/")
            level.transfer = method.transfer_from_cache(fields, m) if fields else None
    except InputError as error:
        return reject(f"its coarsening method cannot be rebuilt ({error})")
    except (KeyError, ValueError, TypeError, IndexError) as error:
        return reject(f"incomplete or inconsistent ({type(error).__name__}: {error})")
    if not stored_levels or stored_levels[0].n_nodes != body.n_nodes:
        return reject(f"level 0 has {stored_levels[0].n_nodes if stored_levels else 0} nodes, the body "
                      f"{body.n_nodes}")
    reason = trust.check_contents(stored_levels, dof) or (
        trust.check_selection(stored_levels, selection) if selection is not None else None)
    if model_key is not None and str(arrays.get("model_key", "")) != model_key:
        reason = reason or "built from another model (its content key differs: body, bonds, laws or K^0)"
    if reason:
        return reject(reason)
    try:
        hierarchy = Hierarchy(body, stored_levels, method)
        hierarchy.load_solution = load_solution  # a tolerance of the scene's loads is verified on them
        reason = trust.probe(hierarchy, K0, seed) if K0 is not None else None
        for lev in hierarchy.levels[1:]:
            if reason is None and K0 is not None and lev.operator is not None:
                reason = method.verify(hierarchy, lev.index)
    except (ValueError, IndexError, TypeError, ArithmeticError, PeriCGError) as error:
        return reject(f"its levels cannot be used ({type(error).__name__}: {error})")
    if reason:
        hierarchy.close()
        return reject(reason)
    log.info("hierarchy loaded from %s (%d levels, %d built)", path, len(stored_levels),
             sum(lev.built for lev in stored_levels))
    return hierarchy


def operator_arrays(operator) -> dict:
    """A level operator's storage as named arrays (linalg.blocks.to_arrays)."""
    return to_arrays(operator.array)


def _operator(arrays: dict, p: str):
    return from_arrays(arrays, p)


def _level(arrays: dict, m: int) -> Level:
    p = f"level{m}/"
    stats = {name: float(value) for name, value in _fields(arrays, p + "stats/").items()}
    return Level(int(arrays[p + "index"]), arrays[p + "nodes"], arrays[p + "volumes"], _operator(arrays, p),
                 int(arrays[p + "dof"]), float(arrays[p + "seconds"]), stats=stats)


def _fields(arrays: dict, prefix: str) -> dict:
    return {key[len(prefix):]: value for key, value in arrays.items() if key.startswith(prefix)}


def _method(arrays: dict):
    name = str(arrays["method"])
    if name not in METHODS or not METHODS[name].scene:
        raise InputError(f"unknown method {name!r}")
    return METHODS[name].method.from_cache(_fields(arrays, "method/"))
