"""Gradients of the force: implicit differentiation vs central finite differences,
the exact no-gravity laws dF/dE = F/E and dF/dh0 = F/h0, and jacfwd over a batch.

The solves use the solver's own mesh choice, so that the finite differences reuse the
default-run batch programs of `helpers.batch_solve`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import membrane_jax
import numpy as np
import pytest

import helpers as h

ARGS = ("E", "h0", "depth", "a", "rho")
FD_STEP = 1e-5  # relative central-difference step
FD_TOL = 1e-6  # relative agreement

POINTS = {
    "stick": [h.case(1e6, 6e-3), h.case(1e5, 2e-3)],
    "slip": [h.case(1e6, 6e-3)],
}
# The slip gradient and the second stick point are slow (tests/test_derivative.py covers
# more cases, without a fixed mesh).
_SLOW = {"slip": pytest.mark.slow}


@functools.cache
def _value_and_grad(contact):
    def force(E, h0, depth, a, rho, Re, g):
        sol = membrane_jax.solve(E, h0, depth, contact, a, Re, rho, g, throw=False,
                                 n_segments=h.SEGMENTS)
        return sol.force

    return jax.value_and_grad(force, argnums=(0, 1, 2, 3, 4))


def _grad(contact, c):
    F, g = _value_and_grad(contact)(*(jnp.asarray(c[k]) for k in ARGS), c["Re"], c["g"])
    return float(F), {k: float(v) for k, v in zip(ARGS, g, strict=True)}


def _finite_differences(contact, c):
    """Central differences for all ARGS in one batched solve (2 * 5 lanes + centre)."""
    cases = [c]
    for k in ARGS:
        step = FD_STEP * c[k]
        cases += [dict(c, **{k: c[k] + step}), dict(c, **{k: c[k] - step})]
    sol = h.batch_solve(contact, cases)
    assert np.all(sol.success), sol.message
    F = sol.force
    return F[0], {k: (F[1 + 2 * j] - F[2 + 2 * j]) / (2 * FD_STEP * c[k])
                  for j, k in enumerate(ARGS)}


@pytest.mark.parametrize(
    "contact,c",
    [pytest.param(k, c, id=f"{k}-{h.label(c)}", marks=_SLOW.get(k, ()) if i == 0 else pytest.mark.slow)
     for k, cs in POINTS.items() for i, c in enumerate(cs)],
)
def test_grad_vs_finite_differences(contact, c):
    F, grad = _grad(contact, c)
    F_fd, fd = _finite_differences(contact, c)
    assert np.isfinite(F) and h.rel(F, F_fd) < 1e-10
    for k in ARGS:
        assert np.isfinite(grad[k]), k
        # compare in relative terms of the force sensitivity x dF/dx / F
        err = abs(grad[k] - fd[k]) / abs(fd[k])
        assert err < FD_TOL, f"dF/d{k}: grad {grad[k]!r} vs FD {fd[k]!r} (rel {err:.2e})"


@pytest.mark.parametrize("contact", ["stick", pytest.param("slip", marks=pytest.mark.slow)])
def test_grad_exact_without_gravity(contact):
    """rho g = 0: F = C Re f(a/Re, d/Re), so dF/dE = F/E and dF/dh0 = F/h0 exactly."""
    c = h.case(1e6, 2e-3, rho=0.0)
    F, grad = _grad(contact, c)
    assert abs(grad["E"] * c["E"] / F - 1.0) < 1e-9, grad["E"] * c["E"] / F
    assert abs(grad["h0"] * c["h0"] / F - 1.0) < 1e-9, grad["h0"] * c["h0"] / F
    # rho multiplies G: the force still depends on it at rho = 0 (one-sided), and
    # the gradient must be finite there
    assert np.isfinite(grad["rho"])



@pytest.mark.slow
def test_grad_exact_at_1024_segments():
    """At 1024 segments (a fixed mesh, under `jit`) the implicit derivative is still
    exact: dF/dE = F/E without gravity."""
    def force(E):
        return membrane_jax.solve(E=E, h0=1e-3, depth=6e-3, rho=0.0, throw=False, n_segments=1024).force

    F = float(force(1e6))
    dF = float(jax.jit(jax.grad(force))(1e6))
    assert np.isfinite(F) and abs(dF * 1e6 / F - 1.0) < 1e-9, dF * 1e6 / F

def test_jacfwd_over_depths():
    """jax.jacfwd over a batch of depths: diagonal = per-case grads, off-diagonal = 0."""
    depths = jnp.array([0.5e-3, 2e-3, 6e-3, 12e-3])
    c = h.case(1e6, 6e-3)

    def forces(d):
        return membrane_jax.solve(c["E"], c["h0"], d, "stick", c["a"], c["Re"], c["rho"],
                                  c["g"], throw=False, n_segments=h.SEGMENTS).force

    J = np.asarray(jax.jacfwd(forces)(depths))
    assert J.shape == (4, 4)
    off = J - np.diag(np.diag(J))
    assert np.all(off == 0.0), off
    for i, d in enumerate(np.asarray(depths)):
        _, grad = _grad("stick", dict(c, depth=float(d)))
        assert h.rel(J[i, i], grad["depth"]) < 1e-9, (i, J[i, i], grad["depth"])
    assert np.all(np.diag(J) > 0)  # deeper is harder
