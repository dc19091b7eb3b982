"""One case from each regime of the stability map, solved by `solve` with its default
mesh choice, against SciPy `solve_bvp` (tests/reference_scipy.py, independent of the
solver), with the outcome `sweep` gives for the same cases.

Regimes: the paper's case; a soft membrane whose gravity layer needs a finer mesh
(refinement); slip at a small punch pushed 20 punch radii deep (continuation along
the edge law and the loading path); a soft deep case that folds over the punch
(`edge_folded`); a layer too thin for the ladder (`boundary_layer_too_thin`, reported
and not raised on by `sweep`).
"""

from __future__ import annotations

import membrane_jax as mj
import numpy as np
import pytest
from membrane_jax import RESULTS

import helpers as h

# (label, contact, E, h0, depth, a, Re, rho)
SUCCESS_CASES = [
    ("paper", "stick", 1e6, 1e-3, 6e-3, 5.5e-3, 0.05, 1000.0),
    ("soft-shallow-slip", "slip", 1e4, 1e-3, 1e-3, 5.5e-3, 0.05, 1000.0),
    ("small-punch-deep-slip", "slip", 1e6, 1e-4, 20e-3, 1e-3, 0.05, 0.0),
]


@pytest.fixture(scope="module")
def reference():
    pool = h.ReferencePool(
        (contact, h.case(E, d, h0=h0, a=a, Re=Re, rho=rho)) for _, contact, E, h0, d, a, Re, rho in SUCCESS_CASES
    )
    yield pool
    pool.close()


@pytest.mark.parametrize("label,contact,E,h0,depth,a,Re,rho", SUCCESS_CASES, ids=[c[0] for c in SUCCESS_CASES])
def test_matches_solve_bvp(reference, label, contact, E, h0, depth, a, Re, rho):
    sol = mj.solve(E=E, h0=h0, depth=depth, contact=contact, a=a, Re=Re, rho=rho)
    ref = reference.get(contact, h.case(E, depth, h0=h0, a=a, Re=Re, rho=rho))
    assert ref["success"]
    assert bool(sol.success)
    for ours, theirs in ((sol.force, ref["force"]), (sol.pressure, ref["pressure"]), (sol.R0, ref["R0"])):
        assert float(ours) == pytest.approx(theirs, rel=1e-8)
    assert float(sol.first_integral_error) < 1e-6


def test_soft_deep_case_folds():
    sol = mj.solve(E=300.0, h0=1e-3, depth=10e-3, throw=False)
    assert int(sol.result) == RESULTS.edge_folded
    assert np.isnan(float(sol.force))


def test_too_thin_layer_is_reported_by_solve_and_sweep():
    """A layer beyond the ladder: `solve` reports it; `sweep` reports it in its grid
    (with an ordinary case beside it) instead of raising."""
    E = np.array([1e9, 3.0])  # 64 segments; beyond the ladder
    kw = dict(h0=1e-3, depth=1e-6)
    sol = mj.solve(E=E, throw=False, **kw)
    assert int(sol.result[1]) == RESULTS.boundary_layer_too_thin
    sw = mj.sweep(E=E, **kw)
    np.testing.assert_array_equal(np.asarray(sw.result), np.asarray(sol.result))
    assert bool(sw.success[0]) == bool(sol.success[0])
    if bool(sol.success[0]):
        assert float(sw.force[0]) == pytest.approx(float(sol.force[0]), rel=1e-12)
