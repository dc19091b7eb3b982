"""Thin gravity layers at small depth: cold starts that failed until the unrefined
guess took its strains from the tension (`_shooting.guess_nodes`), cross-checked
against SciPy `solve_bvp`.

At 3 um depth on a stiff membrane (E = 1 MPa, h0 1 mm, a/Re 0.5, Re 50 mm, gravity)
the deformation sits in layers ~80 times thinner than Re - a, and the membrane is drawn
in towards the punch: its strains (~5e-7) are a hundred times below the slope's
`alpha^2 / 2`. From the slope's strains, stick and slip ended in `no_convergence`
after 210 and 422 evaluations (the stability map's gravity failures at <= 6 um).
"""

from __future__ import annotations

import membrane_jax
import pytest

from reference_scipy import reference_solve

CASE = dict(E=1e6, h0=1e-3, depth=3e-6, a=0.025, Re=0.05, rho=1000.0, g=9.81)


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_small_depth_gravity_layer_matches_reference(contact):
    _matches_reference(contact, CASE)


def _matches_reference(contact, case):
    """The cold start succeeds and agrees with solve_bvp (tol 1e-10) to 1e-8 in F and P0."""
    sol = membrane_jax.solve(contact=contact, throw=False, **case)
    assert bool(sol.success), membrane_jax.RESULTS.message(int(sol.result))
    ref = reference_solve(case["E"], case["h0"], case["depth"], contact, case["a"], case["Re"],
                          case["rho"], case["g"], tol=1e-10)
    assert ref["success"], ref["tol_met"]
    assert abs(float(sol.force) / ref["force"] - 1.0) < 1e-8
    assert abs(float(sol.pressure) / ref["pressure"] - 1.0) < 1e-8


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["slip", "stick"])
def test_soft_wide_punch_layer_matches_reference(contact):
    # Outside issue 2's box (a = 15 mm, Re = 50 mm; E = 3 kPa, h0 0.2 mm, depth 0.1 mm,
    # k (1 - a) = 167, 256 segments): slip ended in no_convergence at 64-256 segments
    # until session 18 (measured after: slip 20 evaluations, stick 11).
    case = dict(E=3e3, h0=2e-4, depth=1e-4, a=0.015, Re=0.05, rho=1000.0, g=9.81)
    _matches_reference(contact, case)
