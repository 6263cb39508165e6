"""The stress suite (issue 5, section 3): extreme cases coarsened, solved on every level, checked.

    .venv/bin/python benchmarks/stress_suite.py                 (about 4 minutes on 2 cores)
    .venv/bin/python benchmarks/stress_suite.py --only contrast,crack --no-doc

Every case is a small body (2D plates of 64 x 32 nodes, a few 1D bars and 3D blocks, one 128 x 64
plate for six levels) with the left end clamped and the right end pulled; the cases and what is
measured on each (invariance across levels, SLEPc spectra and stability checks, the error against
an exactly refined level-0 reference) are in peri_cg/studies/stress.py. Outcomes: "correct",
"warned", or "refused: <reason>". A case whose invariance misses 1e-8 without any warning is a
FAILURE: it is printed and the exit code is 1. A "(strict)" mark says that stability.check
without warn_only would raise (what `[outputs] stability = true` does in a scene).

Writes the tables into docs/stability.md (between the stress-suite markers; the prose around them
is kept) and every number into out/stress_suite/results.json. Unless --no-roundoff or --only is
given, it also runs the round-off study (peri_cg/studies/roundoff.py, what
benchmarks/roundoff_study.py prints) and writes its tables between the roundoff markers. PETSc
options follow the script's own arguments.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import re
import sys
import time

from peri_cg.studies import roundoff
from peri_cg.studies.stress import TOL, cases, offset_volumes, run_case, sci

from _docs import write_section  # benchmarks/_docs.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "stability.md")


# --- reporting ----------------------------------------------------------------------------------

def tags(messages: list[str]) -> str:
    """'mechanism L0-3; invariance L1,2' from warning messages."""
    kinds = [("lost definiteness", "definiteness"), ("constrained problem is singular", "singular"),
             ("null eigenvalues but the rigid motions", "mechanism"), ("rigid motions are not null", "rigid not null"),
             ("the eigensolver found", "null missed"), ("unreachable", "unreachable"),
             ("exceeds the tolerance", "cond*eps>tol"), ("spectrum failed", "spectrum failed"),
             ("differs from level 0", "invariance")]
    found: dict[str, list[int]] = {}
    for text in messages:
        level = re.search(r"level (\d+)", text)
        for key, tag in kinds:
            if key in text:
                found.setdefault(tag, []).append(int(level.group(1)) if level else -1)
    return "; ".join(f"{tag} L{','.join(str(m) for m in sorted(set(ms)))}" for tag, ms in found.items())


def _reason(text: str, width: int = 110) -> str:
    text = text.replace("|", "/")
    return text if len(text) <= width else text[:width - 1] + "…"


def rows_of(rec: dict) -> list[dict]:
    """Table rows of a record: one, or one per level count for the many-levels case."""
    if rec["group"] != "levels" or "invariance_per_level" not in rec:
        return [rec]
    out = []
    for L in range(1, rec["levels"] + 1):
        sub = dict(rec, name=f"{rec['name']}, levels 1..{L}", levels=L,
                   invariance=max(rec["invariance_per_level"][1:L + 1]),
                   levels_data=rec["levels_data"][:L + 1],
                   warnings=[w for w in rec["warnings"] if int(re.search(r"level (\d+)", w).group(1)) <= L])
        if "error_vs_exact" in rec:
            sub["error_vs_exact"] = rec["error_vs_exact"][:L + 1]
        if sub["levels_data"]:
            sub["cond"] = max(d["cond"] for d in sub["levels_data"])
            sub["symmetry"] = max(d["symmetry"] for d in sub["levels_data"])
        sub["outcome"] = "warned" if sub["warnings"] else "correct"
        out.append(sub)
    return out


def table(records: list[dict]) -> str:
    head = ("| case | DOFs | L | invariance | vs exact: L0 / worst | symmetry | λ_max L0 | λ_min per level "
            "| null / rigid | cond (scaled) | warnings | outcome |")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for rec in records:
        for r in rows_of(rec):
            ld = r["levels_data"]
            exact = r.get("error_vs_exact")
            reference = r.get("reference") or ""
            vs = (f"{sci(exact[0])} / {sci(max(exact))}" if exact else "n/a" if reference.startswith("n/a")
                  else "none" if reference else "-")
            lam = " · ".join(sci(d["lambda_min"]) for d in ld) if ld else "-"
            null = " · ".join(f"{d['nullspace']}/{d['expected_nullspace']}" for d in ld) if ld else "-"
            outcome = r["outcome"]
            if outcome.startswith("refused"):
                outcome = "refused: " + _reason(outcome[len("refused: "):])
            elif r.get("strict_refusal"):
                outcome += " (strict)"
            if r.get("silent_without_invariance"):
                outcome += " †"
            if r.get("failure"):
                outcome = "**FAILURE** " + outcome
            inv = r.get("invariance")
            name = r["name"] + (f" ({r['ref_ratio']:.2g}× ref)" if r.get("ref_ratio") is not None else "")
            lines.append(f"| {name} | {r['dofs']} | {r['levels']} | {sci(inv)} | {vs} | {sci(r.get('symmetry'))} | "
                         f"{sci(ld[0]['lambda_max']) if ld else '-'} | {lam} | {null} | {sci(r.get('cond'))} | "
                         f"{tags(r['warnings']) or '-'} | {outcome} |")
    return "\n".join(lines)


def run_environment() -> dict:
    """What the results were measured with (peri_cg.app.environment), the machine and the date."""
    from peri_cg.app.environment import blas_kernel, environment, machine

    return {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "machine": machine(),
            "blas_kernel": blas_kernel(), **environment()}


def suite_block(records: list[dict], env: dict, command: str, seconds: float, volumes: str) -> str:
    n_fail = sum(r["failure"] for r in records)
    kinds = {}
    for r in records:
        kinds[r["outcome"].split(":")[0]] = kinds.get(r["outcome"].split(":")[0], 0) + 1
    lines = [f"Command: `{command}` — {env['date']}, {seconds:.0f} s.",
             f"Machine: {env['machine']}; Python {env['python']}, numpy {env['numpy']}, scipy {env['scipy']}, "
             f"PETSc {env['PETSc']}, SLEPc {env['SLEPc']}.",
             f"BLAS: {env['blas_kernel']}.", "",
             f"{len(records)} cases: " + ", ".join(f"{v} {k}" for k, v in sorted(kinds.items()))
             + f"; {n_fail} FAILURE(s) (invariance above {TOL:.0e} without a warning). "
             f"Level volumes of the 64 x 32 plate offset by 1e6 x its length against the same plate at the "
             f"origin: {volumes}.", "",
             table(records)]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", default="", help="comma-separated groups (contrast, horizon, lps, offset, "
                                                   "scale, crack, levels) or case-name substrings")
    parser.add_argument("--no-doc", action="store_true", help="do not write docs/stability.md")
    parser.add_argument("--no-roundoff", action="store_true",
                        help="skip the round-off study (what benchmarks/roundoff_study.py prints)")
    parser.add_argument("--json", default=os.path.join(ROOT, "out", "stress_suite", "results.json"))
    args, petsc_args = parser.parse_known_args(argv)
    import petsc4py

    petsc4py.init([sys.argv[0]] + petsc_args)
    import slepc4py

    slepc4py.init([sys.argv[0]] + petsc_args)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")

    t0 = time.perf_counter()
    chosen = cases()
    if args.only:
        keys = [k.strip() for k in args.only.split(",") if k.strip()]
        chosen = [c for c in chosen if c.group in keys or any(k in c.name for k in keys)]
    records = [run_case(case) for case in chosen]
    by_name = {r["name"]: r for r in records}
    for r in records:
        ref = by_name.get(r["ref"])
        if ref is not None and ref.get("invariance") and r.get("invariance") is not None:
            r["ref_ratio"] = r["invariance"] / ref["invariance"]
    volumes = offset_volumes()
    print(f"level volumes at offset 1e6 x length vs at the origin: {volumes}")
    failures = [r for r in records if r["failure"]]
    for r in failures:
        print(f"FAILURE: {r['name']}: invariance {sci(r['invariance'])} > {TOL:.0e} and no warning")
    unexpected = [r for r in records if not r["as_expected"]]
    for r in unexpected:
        print(f"note: {r['name']}: outcome {r['outcome'][:60]!r}, expected {r['expect']}")
    seconds = time.perf_counter() - t0
    env = run_environment()
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    roundoff_data = roundoff.run(log=print) if not args.no_roundoff and not args.only else None
    with open(args.json, "w") as out:
        json.dump({"environment": env, "cases": records, "roundoff": roundoff_data}, out, indent=1, default=float)
    total = time.perf_counter() - t0
    if not args.no_doc:
        command = ".venv/bin/python benchmarks/stress_suite.py" + (" " + " ".join(argv or sys.argv[1:])).rstrip()
        write_section(DOC, "stress-suite", suite_block(records, env, command.strip(), seconds, volumes))
        if roundoff_data is not None:
            write_section(DOC, "roundoff", roundoff.markdown(roundoff_data))
    print(f"{len(records)} cases in {seconds:.0f} s (total {total:.0f} s); {len(failures)} failure(s); "
          f"results in {args.json}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
