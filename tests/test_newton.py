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

import dataclasses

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
    # residual (one fixed Dopri8 step per segment and its tangents), which is itself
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


@pytest.fixture(scope="module")
def converged16():
    """A converged 16-segment stick state (E 1 MPa, h0 1 mm, a/Re 0.11, d/Re 0.12, gravity)."""
    cfg = _solve.make_config("stick", 16)
    C = 1e6 * 1e-3 / 3.0
    params = sh.Params(jnp.asarray(0.11), jnp.asarray(0.12), jnp.asarray(1000 * 9.81 * 0.05**2 / C), jnp.asarray(1.0))
    x, converged, _, _, scales = jax.jit(lambda p: sh.continuation_solve(cfg, p))(params)
    assert bool(converged)
    return cfg, params, x, scales


def test_tolerances_are_traced_and_used_by_the_integration(converged16):
    # The config's tolerances are its leaves, traced in a compiled program: one program
    # integrates at any rtol (one cache entry), and the step control takes the tolerances it
    # is given (rtol, and atol = rtol / 100: fewer steps at looser ones), not the values
    # it was compiled with.
    cfg, params, x, scales = converged16

    @jax.jit
    def steps(c):
        edge, Y = sh.unpack(c, x, params, scales)
        return sh._integrate_segments(c, sh._primal_vf(c), Y, (edge.P0, edge.R0, params.G, scales.state))[1]

    tight = np.asarray(steps(_solve.make_config("stick", 16, rtol=1e-12)))
    loose = np.asarray(steps(_solve.make_config("stick", 16, rtol=1e-6)))
    assert steps._cache_size() == 1
    assert loose.sum() < tight.sum(), (loose, tight)


def test_segment_out_of_steps_is_a_failed_point_not_a_truncated_state(converged16):
    # At many segments each segment's ODE step cap is small (`segment_max_steps`:
    # the segments of a pass run in lockstep, so the cap bounds the cost of one bad
    # Newton iterate). A segment that runs out of steps must come back as NaN (the
    # Newton loop then rejects the trial point), never as the state where the
    # integration stopped. Here: a converged 16-segment state, propagated with a cap
    # of 1 step (too few at rtol 1e-10) and with the default cap.
    cfg, params, x, scales = converged16

    def ends(c):
        edge, Y = sh.unpack(c, x, params, scales)
        end, steps = sh._integrate_segments(c, sh._primal_vf(c), Y, (edge.P0, edge.R0, params.G, scales.state))
        return np.asarray(end), np.asarray(steps), np.asarray(sh.residual(x, (c, params, scales)))

    end, steps, r = ends(cfg)
    assert np.all(np.isfinite(end)) and np.max(np.abs(r)) < 1e-8
    assert steps.max() > 1  # so that one step is too few

    end1, steps1, r1 = ends(dataclasses.replace(cfg, max_steps=1))
    short = steps > 1
    assert np.all(np.isnan(end1[short])) and np.all(np.isfinite(end1[~short]))
    assert not np.all(np.isfinite(r1))
    # The caps `solve` uses: 512 steps per segment up to 128 segments, fewer as
    # segments shorten, never below 64.
    assert [sh.segment_max_steps(N) for N in _solve.SEGMENT_LADDER] == [512, 512, 512, 512, 256, 128, 64, 64, 64, 64]
