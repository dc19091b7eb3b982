"""The fit's model with gravity: warm-started batch solves around an anchor, and the
Jacobian from implicit differentiation (membrane_jax._fit._model, _solve.curve_batch).

References are independent of the code under test: `solve` (cold-started batch, its
own program) for the forces, and central finite differences of `solve` for the
Jacobian.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import membrane_jax as mj
import numpy as np
import pytest
from membrane_jax import _fit
from membrane_jax._fit import fit, fit_batch
from membrane_jax import RESULTS
from membrane_jax._curves import curve_batch, make_config

H0, A, RE, RHO, G = 1e-3, 5.5e-3, 0.05, 1000.0, 9.81
DEPTH = np.linspace(0.5e-3, 6e-3, 24)
E = 1e6


def solve_forces(E):
    return np.asarray(mj.solve(E, H0, DEPTH, "stick", A, RE, RHO, G, n_segments=32).force)


@pytest.fixture(scope="module")
def anchor():
    cfg = make_config("stick", 32)
    return cfg, _fit._sequential_curve(cfg, DEPTH, E, H0, A, RE, RHO, G, verify=False)


@pytest.mark.parametrize(
    "theta", [0.0, pytest.param(0.05, marks=pytest.mark.slow), pytest.param(-0.2, marks=pytest.mark.slow)]
)
def test_forces_and_jacobian_match_solve(anchor, theta):
    cfg, anc = anchor
    F, J, (out, _, _, _) = _fit._model(
        jnp.asarray(math.log(E)), jnp.asarray([theta, 0.0, 0.0]), anc, jnp.asarray(DEPTH), H0, A, RE, RHO, G,
        float(DEPTH.max()), jnp.asarray(1.0), cfg=cfg,
    )
    assert np.all(np.asarray(out.result) == RESULTS.successful)
    E_t = E * math.exp(theta)
    np.testing.assert_allclose(np.asarray(F), solve_forces(E_t), rtol=1e-9)
    h = 1e-3
    fd = (solve_forces(E_t * math.exp(h)) - solve_forces(E_t * math.exp(-h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(J)[:, 0], fd, rtol=2e-6)
    # Without gravity dF/dlog E = F exactly; with it the Jacobian must differ from F
    # (else this test would not see the gravity term).
    assert np.max(np.abs(np.asarray(J)[:, 0] / np.asarray(F) - 1)) > 1e-3


def test_shifted_points_start_from_their_neighbours_roots_and_match_solve(anchor):
    # A depth offset of one grid step moves every point next to its neighbour's anchor
    # depth (within 10 %), where it starts from that point's root and scales (the first
    # point, not near any, starts cold): the forces and the Jacobian must be solve's.
    cfg, anc = anchor
    shift = 1.02 * (DEPTH[1] - DEPTH[0])
    dscale = float(DEPTH.max())
    F, J, (out, _, _, _) = _fit._model(
        jnp.asarray(math.log(E)), jnp.asarray([0.0, shift / dscale, 0.0]), anc, jnp.asarray(DEPTH), H0, A, RE,
        RHO, G, dscale, jnp.asarray(1.0), cfg=cfg,
    )
    assert np.all(np.asarray(out.result) == RESULTS.successful)

    def forces(Ei, shift):
        return np.asarray(mj.solve(Ei, H0, DEPTH + shift, "stick", A, RE, RHO, G, n_segments=32).force)

    np.testing.assert_allclose(np.asarray(F), forces(E, shift), rtol=1e-9)
    h = 1e-3
    fd = (forces(E * math.exp(h), shift) - forces(E * math.exp(-h), shift)) / (2 * h)
    np.testing.assert_allclose(np.asarray(J)[:, 0], fd, rtol=2e-6)


def test_standard_errors_match_a_difference_jacobian_of_solve():
    # The fit's covariance is (J^T W J)^-1 with the noise given (`absolute_sigma`), J its
    # model's implicit derivative (through the last Newton step's factors, ~3e-6). With
    # gravity and an unknown offset (two columns), it must be the covariance of the
    # Jacobian of `solve`'s forces by central differences at the fitted point.
    off = 0.2e-3
    F = solve_forces(E)
    Fn = F * (1 + 0.02 * np.random.default_rng(7).standard_normal(F.size))
    r = fit(DEPTH - off, Fn, H0, "stick", A, RE, RHO, G, sigma=0.02 * F, absolute_sigma=True, depth_offset=True)
    assert r.success, r.message
    d = DEPTH - off + r.depth_offset

    def forces(Ei, di):
        return np.asarray(mj.solve(Ei, H0, di, "stick", A, RE, RHO, G, n_segments=r.n_segments).force)

    h, hd = 1e-3, 1e-6
    J = np.stack([(forces(r.E * math.exp(h), d) - forces(r.E * math.exp(-h), d)) / (2 * h),
                  (forces(r.E, d + hd) - forces(r.E, d - hd)) / (2 * hd)], axis=1)
    cov = np.linalg.inv(J.T @ (r.weights[:, None] * J))
    np.testing.assert_allclose(r.covariance, cov, rtol=1e-4)
    assert r.E_stderr == pytest.approx(r.E * math.sqrt(cov[0, 0]), rel=1e-4)
    assert r.depth_offset == pytest.approx(off, abs=3 * r.depth_offset_stderr)


# Slow: 276 s measured in a 2-worker run, most of it compilation. The offset is also
# checked by test_fit.py::test_depth_offset_recovered (slow) and the CLI's offset checks.
@pytest.mark.slow
def test_offset_column_matches_solve():
    cfg = make_config("stick", 32)
    anc = _fit._sequential_curve(cfg, DEPTH, E, H0, A, RE, 0.0, G, verify=False)
    dscale = float(DEPTH.max())
    t1 = 0.01
    F, J, _ = _fit._model(
        jnp.asarray(math.log(E)), jnp.asarray([0.0, t1, 0.0]), anc, jnp.asarray(DEPTH), H0, A, RE, 0.0, G, dscale,
        jnp.asarray(1.0), cfg=cfg,
    )

    def forces(shift):
        return np.asarray(mj.solve(E, H0, DEPTH + shift, "stick", A, RE, 0.0, G, n_segments=32).force)

    np.testing.assert_allclose(np.asarray(F), forces(t1 * dscale), rtol=1e-9)
    h = 1e-4 * dscale
    fd = (forces(t1 * dscale + h) - forces(t1 * dscale - h)) / (2 * h) * dscale
    np.testing.assert_allclose(np.asarray(J)[:, 1], fd, rtol=1e-5)


@pytest.mark.slow
def test_noisy_gravity_fit_stops_at_the_same_optimum_from_two_starts():
    # At the noise floor of the forward solves Levenberg-Marquardt rejects every trial
    # step; the xtol stop must end the fit there (it ran to 21 steps before), and the
    # optimum must not depend on the start beyond the tolerance.
    F = solve_forces(E)
    rng = np.random.default_rng(3)
    Fn = F * (1 + 0.02 * rng.standard_normal(F.size))
    r1 = fit(DEPTH, Fn, H0, "stick", A, RE, RHO, G, sigma=F)
    r2 = fit(DEPTH, Fn, H0, "stick", A, RE, RHO, G, sigma=F, E0=2.0 * E)
    assert r1.success and r2.success, (r1.message, r2.message)
    assert r1.iterations <= 8
    assert r1.E == pytest.approx(r2.E, rel=5e-8)
    assert r1.E == pytest.approx(E, rel=0.05)
    # The fitted forces are those of the returned modulus (not of the step before it).
    for r in (r1, r2):
        np.testing.assert_allclose(r.fitted_force, solve_forces(r.E), rtol=1e-9)


@pytest.mark.slow
def test_vectorized_gravity_batch_matches_single_fits():
    # Curves of different moduli (one far from the others' segment count would be
    # fitted in its own chunk), one with bad data: the vmap-ed batch must give each
    # curve the fit `fit` gives it, to the fit's tolerance, and flag the bad one.
    rng = np.random.default_rng(5)
    moduli = [5e5, 1e6, 2e6]
    curves = [solve_forces(Ei) * (1 + 0.02 * rng.standard_normal(DEPTH.size)) for Ei in moduli]
    forces = curves + [np.zeros(DEPTH.size)]
    b = fit_batch([DEPTH] * 4, forces, H0, "stick", a=A, Re=RE, rho=RHO, g=G, vectorize=True)
    assert list(b.success) == [True, True, True, False]
    assert b.message[3].startswith("bad input")
    for i, Ei in enumerate(moduli):
        single = fit(DEPTH, curves[i], H0, "stick", A, RE, RHO, G)
        assert single.success
        assert b.E[i] == pytest.approx(single.E, rel=5e-8)
        assert b.E_stderr[i] == pytest.approx(single.E_stderr, rel=1e-6)
        assert b.E[i] == pytest.approx(Ei, rel=0.05)


# Slow: 120 s measured in a 2-worker run, most of it compilation.
@pytest.mark.slow
def test_warm_batch_lanes_that_fall_back_to_the_cold_start(anchor):
    # Lanes: a good warm start, no warm start (the refined guess), and a garbage warm
    # start whose direct attempt fails and goes on to the continuation (more
    # evaluations). Each must give `solve`'s force.
    cfg, (out_a, delta_a, G_a, _) = anchor
    pick = np.array([3, 10, 20])
    x_w = np.asarray(out_a.x)[pick].copy()
    x_w[2] = 5.0 * x_w[2] + 1.0
    scales = jax.tree_util.tree_map(lambda v: np.asarray(v)[pick], out_a.scales)
    use = jnp.asarray([True, False, True])
    ones = np.ones(3)
    out = curve_batch(cfg, True, jnp.asarray(A / RE * ones), jnp.asarray(np.asarray(delta_a)[pick]),
                      jnp.asarray(float(G_a) * ones), (jnp.asarray(x_w), scales, use))
    assert np.all(np.asarray(out.result) == RESULTS.successful)
    assert int(np.asarray(out.evals)[2]) > int(np.asarray(out.evals)[0])
    C = E * H0 / 3
    ref = np.asarray(mj.solve(E, H0, DEPTH[pick], "stick", A, RE, RHO, G, n_segments=32).force)
    np.testing.assert_allclose(C * RE * np.asarray(out.F), ref, rtol=1e-9)


@pytest.mark.slow
def test_fit_in_short_rounds_returns_the_forces_of_its_modulus(monkeypatch):
    # Rounds of 2 LM steps re-anchor often. The fitted forces (and each round's anchor)
    # must be those of the modulus the fit returns: optimistix's `Solution.aux` lags one
    # accepted step behind `Solution.value`; read from it, the fitted forces here are
    # 6.2e-8 from `solve` at the returned E instead of ~1e-12. (With rounds of 3 this fit
    # takes one round and would not re-anchor.)
    # Compiles a 2-step LM program (~3 min): slow.
    depth = np.linspace(0.5e-3, 6e-3, 20)
    F = np.asarray(mj.solve(E, H0, depth, "stick", rho=RHO).force)
    Fn = F * (1 + 0.02 * np.random.default_rng(0).standard_normal(F.size))
    r8 = fit(depth, Fn, H0, "stick", rho=RHO, sigma=F)
    monkeypatch.setattr(_fit, "_STEPS_PER_ANCHOR", 2)
    r2 = fit(depth, Fn, H0, "stick", rho=RHO, sigma=F)
    assert r8.success and r2.success, (r8.message, r2.message)
    assert r2.iterations > 2  # more than one round
    for r in (r8, r2):
        ref = np.asarray(mj.solve(r.E, H0, depth, "stick", rho=RHO).force)
        np.testing.assert_allclose(r.fitted_force, ref, rtol=1e-9)
    assert r2.E == pytest.approx(r8.E, rel=5e-8)
