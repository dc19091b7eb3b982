"""The cold-start Newton machinery: its approximate Jacobian and the chunked batches.

- The Newton Jacobians (`residual_and_jacobian`: tangents of fixed explicit
  Runge-Kutta steps per segment, for the accurate and the coarse phase) are compared with the exact Jacobian of the residual
  (`jax.jacfwd` through `propagate`'s accurate custom JVP) at a converged state: a
  wrong column order or a missing sensitivity would show as an O(1) difference. The
  residual it returns must be the accurate one, bit for bit (the coarse one: to
  rounding, 1e-14).
- `solve` splits batches into chunks of `CHUNK` lanes (padding the last one); with a
  chunk of 2, a 3-case batch must give the single solves' results (to the solver
  tolerance: a batch takes its own Newton path) and keep the lanes in order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import membrane_jax
import numpy as np
import pytest
from membrane_jax import _shooting as sh
from membrane_jax import _solve


@pytest.mark.parametrize("contact", ["stick", pytest.param("slip", marks=pytest.mark.slow)])
@pytest.mark.parametrize("coarse, bound", [(False, 1e-6), (True, 1e-2)])
def test_newton_jacobian_matches_exact(contact, coarse, bound):
    # Accurate phase (Dopri8 tangents): only a structural error (column order, a missing
    # sensitivity) could exceed 1e-6. Coarse phase: the exact Jacobian of the coarse
    # residual (one unrolled Dopri8 step per segment and its tangents), which is itself
    # within 1e-2 of the accurate one.
    cfg = sh.ShootingConfig(contact=contact)
    C = 1e6 * 1e-3 / 3.0
    params = sh.Params(jnp.asarray(0.11), jnp.asarray(0.12), jnp.asarray(1000 * 9.81 * 0.05**2 / C),
                       jnp.asarray(1.0 if contact == "stick" else 0.0))
    x, converged, _, _, scales = jax.jit(lambda p: sh.continuation_solve(cfg, p))(params)
    assert bool(converged)
    args = (cfg, params, scales)
    r_approx, J_approx = jax.jit(lambda v: sh.residual_and_jacobian(cfg, v, args, coarse))(x)
    r_exact = jax.jit(lambda v: sh.residual(v, args))(x)
    J_exact = jax.jit(jax.jacfwd(lambda v: sh.residual(v, args)))(x)
    if coarse:
        # The coarse residual is another discretisation: near the accurate one only.
        r_coarse = jax.jit(lambda v: sh.coarse_residual(v, args))(x)
        # Same arithmetic in two XLA programs (with and without tangents), fused
        # differently: equal to rounding (measured 8.9e-16 since the strain-form
        # tensions), far below the 1e-9-level gap to the accurate residual.
        np.testing.assert_allclose(np.asarray(r_approx), np.asarray(r_coarse), rtol=0, atol=1e-14)
        assert float(jnp.max(jnp.abs(r_coarse - r_exact))) < 1e-7
        J_coarse = jax.jit(jax.jacfwd(lambda v: sh.coarse_residual(v, args)))(x)
        own = float(jnp.max(jnp.abs(J_approx - J_coarse)) / jnp.max(jnp.abs(J_coarse)))
        assert own < 1e-12, own  # same arithmetic, forward-mode AD: rounding only
    else:
        np.testing.assert_array_equal(np.asarray(r_approx), np.asarray(r_exact))
    err = float(jnp.max(jnp.abs(J_approx - J_exact)) / jnp.max(jnp.abs(J_exact)))
    assert err < bound, err  # measured: accurate 4.3e-11 (stick), coarse 1.1e-5 (stick, Tsit5 tangents)


def test_chunked_batch_matches_single_solves(monkeypatch):
    monkeypatch.setattr(_solve, "CHUNK", 2)
    E = np.array([1e6, 3e6, 1e7])
    depth = np.array([2e-3, 6e-3, 4e-3])
    batch = membrane_jax.solve(E, 1e-3, depth, throw=False, n_segments=16)
    assert batch.force.shape == (3,) and np.all(np.asarray(batch.success))
    for i in range(3):
        one = membrane_jax.solve(E[i], 1e-3, depth[i], throw=False, n_segments=16)
        for f in ("force", "pressure", "R0", "edge_angle"):
            a, b = float(getattr(one, f)), float(getattr(batch, f)[i])
            assert abs(a - b) <= 1e-9 * abs(a), (i, f, a, b)
