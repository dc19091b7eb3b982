"""Thin gravity layers at small depth, cross-checked against SciPy `solve_bvp`.

At 3 um depth on a stiff membrane (E = 1 MPa, h0 1 mm, a/Re 0.5, Re 50 mm, gravity)
the deformation sits in layers ~80 times thinner than Re - a, and the membrane is drawn
in towards the punch: its strains (~5e-7) are a hundred times below the slope's
`alpha^2 / 2` (the cold start's guess takes them from the gravity layer's tension).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import membrane_jax
import numpy as np
import pytest
from membrane_jax._guess import decay_number
from membrane_jax._solve import segments_for

from reference_scipy import reference_solve

CASE = dict(E=1e6, h0=1e-3, depth=3e-6, a=0.025, Re=0.05, rho=1000.0, g=9.81)


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_small_depth_gravity_layer_matches_reference(contact):
    _matches_reference(contact, CASE)


def _matches_reference(contact, case, ref_tol=1e-10):
    """The cold start succeeds and agrees with solve_bvp (tol `ref_tol`) to 1e-8 in F and P0."""
    sol = membrane_jax.solve(contact=contact, throw=False, **case)
    assert bool(sol.success), membrane_jax.RESULTS.message(int(sol.result))
    ref = reference_solve(case["E"], case["h0"], case["depth"], contact, case["a"], case["Re"],
                          case["rho"], case["g"], tol=ref_tol)
    assert ref["success"], ref["tol_met"]
    assert abs(float(sol.force) / ref["force"] - 1.0) < 1e-8
    assert abs(float(sol.pressure) / ref["pressure"] - 1.0) < 1e-8


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["slip", "stick"])
def test_soft_wide_punch_layer_matches_reference(contact):
    # A wide punch (a = 15 mm, Re = 50 mm; E = 3 kPa, h0 0.2 mm, depth 0.1 mm,
    # k (1 - a) = 167): a thin layer on both sides of a short membrane.
    _matches_reference(contact, WIDE_PUNCH)


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_hoop_compressed_layer_under_a_small_punch_matches_reference(contact):
    # a/Re = 0.02, 5.2 um deep, E h0 = 1 N/m: the taut solution has T_phi down to
    # ~-400 times the smallest T_s, and the mesh the decay length asks for (2048
    # segments) and twice it do not resolve the path; the second cold retry (8192) does.
    # solve_bvp meets tol 1e-9 here, not 1e-10.
    _matches_reference(contact, HOOP_COMPRESSED, ref_tol=1e-9)


@pytest.mark.slow
def test_finest_rung_case_matches_reference():
    # 1 um under a 1 mm punch on a 1 kPa membrane (h0 0.1 mm): the first mesh is 8192
    # segments, the continuation stalls there and on 16384, and the root comes from the
    # ladder's top rung, 32768. solve_bvp meets tol 1e-8 here, not 1e-9.
    _matches_reference("stick", dict(HOOP_COMPRESSED, E=1e3, depth=1e-6), ref_tol=1e-8)


HOOP_COMPRESSED = dict(E=1e4, h0=1e-4, depth=5.210007309586914e-06, a=1e-3, Re=0.05, rho=1000.0,
                       g=9.81)
WIDE_PUNCH = dict(E=3e3, h0=2e-4, depth=1e-4, a=0.015, Re=0.05, rho=1000.0, g=9.81)


@pytest.mark.slow
def test_gradient_in_a_thin_layer_matches_finite_differences():
    # The implicit-differentiation gradient where the Newton tangents take substeps
    # (`_shooting.thin_layer`) and the exact sensitivities control their steps on the
    # tangents: jax.grad of the force in E, h0 and depth against central differences
    # of batched solves (relative step 1e-5), all at the segment count the concrete
    # default picks, to a relative 1e-6.
    c = WIDE_PUNCH
    a, delta = c["a"] / c["Re"], c["depth"] / c["Re"]
    G = c["rho"] * c["g"] * c["Re"] ** 2 / (c["E"] * c["h0"] / 3.0)
    assert decay_number(np.array([a]), np.array([delta]), np.array([G]))[0] > 100.0
    n = int(segments_for(np.array([a]), np.array([delta]), np.array([G]), "stick")[0])

    def force(E, h0, depth):
        return membrane_jax.solve(E, h0, depth, "stick", c["a"], c["Re"], c["rho"], c["g"],
                                  throw=False, n_segments=n).force

    x0 = np.array([c["E"], c["h0"], c["depth"]])
    F, grad = jax.value_and_grad(force, argnums=(0, 1, 2))(*(jnp.asarray(v) for v in x0))
    step = 1e-5
    lanes = [x0] + [x0 * (1.0 + sign * step * np.eye(3)[i]) for i in range(3) for sign in (1.0, -1.0)]
    lanes = np.array(lanes)
    sol = membrane_jax.solve(lanes[:, 0], lanes[:, 1], lanes[:, 2], "stick", c["a"], c["Re"], c["rho"],
                             c["g"], throw=False, n_segments=n)
    assert np.all(np.asarray(sol.success)), sol.message
    Fb = np.asarray(sol.force)
    assert abs(float(F) / Fb[0] - 1.0) < 1e-10
    for i, name in enumerate(("E", "h0", "depth")):
        fd = (Fb[1 + 2 * i] - Fb[2 + 2 * i]) / (2.0 * step * x0[i])
        err = abs(float(grad[i]) / fd - 1.0)
        assert err < 1e-6, f"dF/d{name}: grad {float(grad[i])!r} vs FD {fd!r} (rel {err:.2e})"
