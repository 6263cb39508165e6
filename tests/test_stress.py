"""A fast subset of benchmarks/stress_suite.py: extreme cases must be right, or warned, or refused clearly.

Each test runs one case of the suite (a 32 x 16 plate, 3 levels) through `peri_cg.studies.stress.run_case`:
coarsen, solve on every level, compare with level 0, SLEPc spectra + stability.check of every
level, and an exactly-refined level-0 reference. "failure" in a record means an invariance error
above 1e-8 with no warning at all: never allowed.
"""
import sys

import numpy as np
import pytest

import peri_cg as pc
from peri_cg.errors import InputError
from peri_cg.studies import stress

pytestmark = [pytest.mark.petsc, pytest.mark.slepc]
P = (32, 16)
BOX = ((20, 4), (27, 11))  # a block of 8 x 8 nodes inside the plate, away from the boundary conditions


@pytest.fixture(scope="module", autouse=True)
def slepc(PETSc):
    slepc4py = pytest.importorskip("slepc4py")
    slepc4py.init(sys.argv[:1])


@pytest.fixture(scope="module")
def ss():
    return stress


def run(ss, name, build, **kw):
    return ss.run_case(ss.Case(name, "test", build, **kw), log=lambda *a: None)


def text(rec) -> str:
    return (rec["error"] + " " + " ".join(rec["warnings"])).lower()


def assert_right_or_warned(rec):
    assert not rec["failure"], f"{rec['name']}: invariance {rec.get('invariance')} with no warning"
    if rec["outcome"] == "correct":
        assert rec["invariance"] <= 1e-8
        assert max(rec["error_vs_exact"]) <= 1e-8  # right, not merely consistent across levels
    else:
        assert rec["warnings"] or rec["error"]


def test_contrast_1e6_inclusion_is_invariant_or_warned(ss):
    rec = run(ss, "inclusion 1e6", lambda: ss.block(P, laws=ss.bb(1e6), region=ss.inclusion))
    assert_right_or_warned(rec)
    assert rec["invariance"] <= 1e-8 or rec["warnings"]
    # the level-0 answer itself is within the round-off the spectra predict (cond * eps)
    assert rec["error_vs_exact"][0] <= max(1e-10, 10 * rec["cond"] * np.finfo(float).eps)


def test_contrast_1e12_layer_is_not_taken_for_a_mechanism(ss):
    """At contrast 1e12 the soft plate's low modes lie below 1e-10 lambda_max: still not null."""
    rec = run(ss, "layer 1e12", lambda: ss.block(P, laws=ss.bb(1e12), region=ss.layer))
    assert rec["outcome"] == "correct", rec["warnings"]
    assert all(d["nullspace"] == 3 and d["rigid"] for d in rec["levels_data"])


def test_horizon_1_01_is_refused_or_warned_as_a_mechanism(ss):
    rec = run(ss, "delta/h 1.01", lambda: ss.block(P, horizon=1.01))
    assert rec["outcome"].startswith(("refused", "warned"))
    assert "mechanism" in text(rec) or "singular" in text(rec)
    assert any("mechanism" in w for w in rec["stability_warnings"])  # the spectra name the cause
    assert not rec["failure"]


def test_lps_nu_0_499_is_symmetric_and_invariant_or_warned(ss):
    rec = run(ss, "LPS 0.499", lambda: ss.block(P, laws={0: pc.LPS.from_youngs(ss.E0, 0.499)}))
    assert rec["symmetry"] <= 1e-13
    assert_right_or_warned(rec)


def test_offset_far_from_origin_keeps_the_relative_invariance(ss):
    here = run(ss, "origin", lambda: ss.block(P))
    far = run(ss, "offset", lambda: ss.block(P, offset=1e6))
    assert here["outcome"] == far["outcome"] == "correct"
    assert far["invariance"] <= 100 * max(here["invariance"], 1e-15)
    assert far["error_vs_exact"][0] <= 100 * max(here["error_vs_exact"][0], 1e-15)


@pytest.mark.parametrize("h", [1e-6, 1e3])
def test_length_scale_does_not_change_the_dimensionless_error(ss, h):
    unit = run(ss, "unit", lambda: ss.block(P, laws=ss.bb(1e3), region=ss.inclusion))
    scaled = run(ss, f"h {h}", lambda: ss.block(P, h=h, laws=ss.bb(1e3), region=ss.inclusion))
    assert scaled["outcome"] == unit["outcome"] == "correct"
    assert scaled["invariance"] <= 100 * max(unit["invariance"], 1e-15)
    assert scaled["cond"] == pytest.approx(unit["cond"], rel=1e-6)  # the same problem in other units


def test_crack_leaving_one_bond_is_never_silent(ss):
    """One bond into an 8 x 8 block: two zero-energy modes, so level 0 has no unique answer."""
    rec = run(ss, "1 bond", lambda: ss.block(P, crack=ss.ring_crack(*BOX, left_bonds=1, nx=P[0])))
    assert not rec["failure"]
    assert rec["outcome"] != "correct"
    assert any("mechanism" in w for w in rec["stability_warnings"])
    three = run(ss, "3 bonds", lambda: ss.block(P, crack=ss.ring_crack(*BOX, left_bonds=3, nx=P[0])))
    assert_right_or_warned(three)


def test_loose_piece_keep_and_refuse(ss):
    build = lambda: ss.block(P, crack=ss.ring_crack(*BOX, nx=P[0]))  # noqa: E731
    kept = run(ss, "keep", build, pin_loose=True)
    assert kept["outcome"] == "correct" and kept["invariance"] <= 1e-8
    unheld = run(ss, "keep, unheld", build)
    assert unheld["outcome"].startswith("refused") and "not held by any displacement condition" in unheld["error"]
    s = build()
    K0 = pc.stiffness(s.body, s.bonds, s.materials)
    from peri_cg.coarsening.hierarchy import coarsen

    named = r"piece \d+ of the body \(64 nodes: \[[\d, ]+\]( \.\.\.)?\) is not held .*floating = 'keep'"
    with pytest.raises(InputError, match=named):
        coarsen(s.body, K0, 2, 3, s.problem.nodes_to_keep(), floating="refuse")
