"""Serial = parallel on every shipped scene (issue 12, item 3).

    .venv/bin/python benchmarks/serial_parallel.py [--scenes bar_1d plate_hole_2d ...] [--ranks 2]
                                                [--tolerance 1e-12] [--keep DIR [--reuse]]

Runs each scene of data/scenes/*.toml twice with the CLI, ``python -m peri_cg run SCENE --out DIR``
serially and under ``mpiexec --oversubscribe -n RANKS``, each run in its own temporary output
directory, then compares every number of the two report.json files with
`peri_cg.studies.agreement.compare`:

    |a - b| <= tolerance * max(|a|, |b|, scale)

The scale is chosen per family of quantities (details in that module's docstring):

* values that should be zero are measured against the largest magnitude of their family on the
  same level, in either report: a level's end forces (every region and component) form one family,
  so a transverse reaction of 1e-9 N is compared against the 1e5 N pull it is the round-off of; a
  level's eigenvalues (smallest, lambda_max, constrained extremes, the rigid motions' Rayleigh
  quotient) form one, since a symmetric eigenvalue's absolute accuracy is eps * ||K|| (Weyl);
* dimensionless relative errors (max_rel_displacement_diff, rel_end_force_diff, error_bound,
  rigid_residual, symmetry_error, the dynamics' error_*/energy_*) have scale 1: they are round-off
  ratios whose absolute, not relative, agreement is what two equally accurate runs can give;
* everything else is relative to itself (the components of a vector share their largest as scale);
  nothing is grouped across levels.

Timings, memory, estimates, versions, paths, rank counts, PETSc options, notes and file lists are
not compared; strings and booleans must be equal. `--keep DIR` keeps the runs (and their wall
times); `--keep DIR --reuse` compares them again without rerunning.

data/scenes/plate_localized_2d.toml (80,000 nodes; its level 1 alone takes ~1000 s) is run as a
reduced copy written to the temporary directory: the same keys, its geometry scaled by 1/8
(extent [0.5, 0.25], same spacing: 50 x 25 = 1,250 nodes; the disc, the crack and the imposed
displacement scaled, the clamped and pulled end slabs kept 3 spacings wide): about 35 s a run here
(1/4, 5,000 nodes, took more than 8 minutes serially). The table says "(reduced)".

The serial run takes the replicated route; the parallel run takes the route of `[parallel] route`
("auto": distributed where the scene allows it, e.g. plate_distributed_2d), shown per row.

Prints one row per scene: the parallel run's route, numbers compared, the largest relative difference and its key, the serial
and parallel wall times, PASS/FAIL at the tolerance; then every failing number. Exit code 1 on
any FAIL (or a run that failed).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from peri_cg.files import scene_toml  # noqa: E402
from peri_cg.studies import agreement  # noqa: E402

SCENES = ROOT / "data" / "scenes"
REDUCED = {"plate_localized_2d": 0.125}  # scene -> geometry factor of its reduced copy


# --- a reduced copy of a scene ---------------------------------------------------------------

def _scale_points(value, f):
    if isinstance(value, list):
        return [_scale_points(v, f) for v in value]
    return value * f if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def _scale_region(region: dict, f: float) -> dict:
    out = dict(region)
    for key in ("box", "interval"):
        if key in out:
            out[key] = _scale_points(out[key], f)
    for key in ("disc", "sphere", "ball"):
        if key in out:
            out[key] = {"center": _scale_points(out[key]["center"], f), "radius": out[key]["radius"] * f}
    return out


def reduced_scene(data: dict, f: float) -> dict:
    """The scene with its geometry scaled by f, its spacing kept; thin [[region]] slabs on a face of
    the body keep their width (the clamp and the pull stay 3 spacings wide)."""
    data = json.loads(json.dumps(data))  # a deep copy
    body = data["body"]
    old_extent = list(body["extent"])
    origin = body.get("origin", [0.0] * len(old_extent))
    body["extent"] = _scale_points(old_extent, f)
    if "origin" in body:
        body["origin"] = _scale_points(origin, f)
    for material in data.get("material", []):
        if isinstance(material.get("region"), dict):
            material["region"] = _scale_region(material["region"], f)
    for crack in data.get("crack", []):
        for key in ("segment", "polygon", "point"):
            if key in crack:
                crack[key] = _scale_points(crack[key], f)
    for region in data.get("region", []):
        if "box" in region:
            lo, hi = region["box"]
            new_lo, new_hi = _scale_points(lo, f), _scale_points(hi, f)
            for axis, extent in enumerate(old_extent):
                width = hi[axis] - lo[axis]
                if width < 0.1 * extent:  # a slab on a face: keep its width
                    if abs(lo[axis] - origin[axis]) < 1e-12:
                        new_hi[axis] = new_lo[axis] + width
                    elif abs(hi[axis] - origin[axis] - extent) < 1e-12:
                        new_lo[axis] = new_hi[axis] - width
            region["box"] = [new_lo, new_hi]
        else:
            region.update(_scale_region(region, f))
    for boundary in data.get("boundary", []):
        if "displacement" in boundary:
            boundary["displacement"] = _scale_points(boundary["displacement"], f)
    data.get("scene", {})["description"] = f"reduced copy (geometry x {f}) for benchmarks/serial_parallel.py"
    return data


def scene_file(name: str, workdir: Path) -> tuple[Path, str]:
    """(the scene to run, a label): the shipped file, or its reduced copy in workdir."""
    path = SCENES / f"{name}.toml"
    if name not in REDUCED:
        return path, name
    with open(path, "rb") as handle:
        data = tomllib.load(handle)
    copy = workdir / f"{name}_reduced.toml"
    copy.write_text(scene_toml.dumps(reduced_scene(data, REDUCED[name])))
    return copy, f"{name} (reduced)"


# --- the comparison --------------------------------------------------------------------------

def run_pair(name: str, ranks: int, tolerance: float, workdir: Path, python: str | None = None,
             reuse: bool = False):
    """(label, Agreement, serial seconds, parallel seconds, the parallel run's route) for one scene. With `reuse`, the runs
    kept in workdir by an earlier --keep are compared again instead of rerun (when all are there)."""
    scene, label = scene_file(name, workdir)
    runs = [(1, workdir / f"{name}_serial"), (ranks, workdir / f"{name}_ranks{ranks}")]
    results = []
    for n, out in runs:
        timing = out / "wall_seconds.json"
        if reuse and timing.is_file() and (out / "report.json").is_file():
            report = json.loads((out / "report.json").read_text())
            seconds = json.loads(timing.read_text())["seconds"]
        else:
            report, seconds = agreement.run_scene(scene, out, n, python)
            timing.write_text(json.dumps({"seconds": seconds, "ranks": n}))
        results.append((report, seconds))
    (serial, t1), (parallel, tn) = results
    route = (parallel.get("parallel") or {}).get("route", "replicated")
    return label, agreement.compare(serial, parallel, tolerance), t1, tn, route


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", metavar="NAME",
                        help="scene names (stems of data/scenes/*.toml); default: all")
    parser.add_argument("--ranks", type=int, default=2, help="ranks of the parallel run (default 2)")
    parser.add_argument("--tolerance", type=float, default=agreement.TOLERANCE, help="default 1e-12")
    parser.add_argument("--keep", metavar="DIR", help="write the runs under DIR (kept) instead of a temporary directory")
    parser.add_argument("--reuse", action="store_true",
                        help="with --keep: compare the runs already kept there again (rerun what is missing)")
    parser.add_argument("--python", default=sys.executable, help="the interpreter that runs peri_cg")
    args = parser.parse_args(argv)
    names = args.scenes or sorted(p.stem for p in SCENES.glob("*.toml"))
    unknown = [n for n in names if not (SCENES / f"{n}.toml").is_file()]
    if unknown:
        parser.error(f"no such scene(s) in {SCENES}: {', '.join(unknown)}")
    if agreement.mpiexec() is None:
        print("serial_parallel: mpiexec is not on PATH", file=sys.stderr)
        return 2

    failed = False
    details = []
    header = (f"| scene | route on {args.ranks} ranks | numbers | largest rel diff | at key | serial s | "
              f"{args.ranks} ranks s | at {args.tolerance:.0e} |")
    print(f"serial vs mpiexec -n {args.ranks}, |a-b| <= {args.tolerance:g} * max(|a|, |b|, scale)")
    print(header)
    print("|---|---|---:|---:|---|---:|---:|---|")
    with tempfile.TemporaryDirectory(prefix="serial_parallel_") as tmp:
        root = Path(args.keep) if args.keep else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for name in names:
            workdir = root / name
            workdir.mkdir(parents=True, exist_ok=True)
            try:
                label, result, t1, tn, route = run_pair(name, args.ranks, args.tolerance, workdir, args.python,
                                                   args.reuse and bool(args.keep))
            except (RuntimeError, OSError) as error:
                failed = True
                print(f"| {name} | - | - | - | run failed | - | - | FAIL |", flush=True)
                details.append(f"{name}: {error}")
                continue
            verdict = "PASS" if result.passed else "FAIL"
            failed |= not result.passed
            print(f"| {label} | {route} | {result.compared} | {result.worst:.2e} | {result.worst_key} | {t1:.1f} | {tn:.1f} | "
                  f"{verdict} |", flush=True)
            if not result.passed:
                details.append(f"{label}: {result.summary()}")
    for text in details:
        print(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
