"""The block march that replaces the dense LU beyond `DENSE_MAX_SEGMENTS` segments.

- `march_solve` must give the dense solution `J^-1 r` of the same Jacobian (built from
  the same sensitivities) to rounding, for every contact law: it only reorders the
  elimination.
- With the march forced on (`DENSE_MAX_SEGMENTS = 0`), the whole cold start and the
  implicit derivatives `root_sensitivities` must reproduce the dense path.
- A thin gravity boundary layer (k (Re - a)/Re = 131, 256 segments: reported as not
  attempted before the march) is solved and agrees with SciPy `solve_bvp` (independent
  collocation) to a relative 1e-8.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import membrane_jax
import numpy as np
import pytest
from membrane_jax import _shooting as sh
from membrane_jax._solve import MAX_DECAY_NUMBER, decay_number, make_config, segments_for


def _state(contact, N):
    cfg = make_config(contact, N)
    C = 1e6 * 1e-3 / 3.0
    params = sh.Params(jnp.asarray(0.11), jnp.asarray(0.12), jnp.asarray(1000 * 9.81 * 0.05**2 / C),
                       jnp.asarray(1.0 if contact == "stick" else 0.0))
    scales, _, _ = sh.cold_start_points(cfg, params)
    x = sh.refined_start(cfg, params, scales)
    return cfg, params, scales, x


@pytest.mark.parametrize("contact", ["stick", "slip", "rounded"])
@pytest.mark.parametrize("N", [16, 64])
def test_march_solve_matches_dense(contact, N):
    cfg, params, scales, x = _state(contact, N)
    r = jnp.asarray(np.random.default_rng(N).normal(size=x.shape))

    @jax.jit
    def both(x, r):
        edge, Y = sh.unpack(cfg, x, params, scales)
        end = sh.propagate(cfg, Y, edge.P0, edge.R0, params.G, scales.state)
        S = sh.approximate_sensitivities(cfg, Y, edge.P0, edge.R0, params.G, scales.state)
        J = sh._jacobian_from_sensitivities(cfg, x, (cfg, params, scales), end, S)
        factors = sh.march_factor(*sh._block_jacobian(cfg, x, params, scales, end, S))
        return J, sh.march_solve(cfg, factors, r)

    J, march = both(x, r)
    dense = np.linalg.solve(np.asarray(J), np.asarray(r))
    march = np.asarray(march)
    assert np.max(np.abs(march - dense)) <= 1e-11 * np.max(np.abs(dense))
    # And it is a solution of the system itself.
    assert np.max(np.abs(np.asarray(J) @ march - np.asarray(r))) <= 1e-11 * np.max(np.abs(np.asarray(r))) * np.max(
        np.abs(np.asarray(J))
    ) * 10


@pytest.mark.parametrize("contact", ["stick", pytest.param("slip", marks=pytest.mark.slow)])
def test_forced_march_reproduces_dense_path(contact, monkeypatch):
    cfg, params, _, _ = _state(contact, 16)

    def run():
        x, conv, _, _, scales = jax.jit(lambda p: sh.continuation_solve(cfg, p))(params)
        dx, _ = jax.jit(lambda v, p: sh.root_sensitivities(cfg, v, p, scales, exact=True))(x, params)
        return np.asarray(x), bool(conv), np.asarray(dx)

    x_dense, conv_dense, dx_dense = run()
    monkeypatch.setattr(sh, "DENSE_MAX_SEGMENTS", 0)
    assert sh.uses_march(cfg)
    x_march, conv_march, dx_march = run()
    assert conv_dense and conv_march
    # Both converged to the Newton tolerance (1e-9, scaled unknowns of order 1).
    np.testing.assert_allclose(x_march, x_dense, rtol=0, atol=1e-8 * np.max(np.abs(x_dense)))
    np.testing.assert_allclose(dx_march, dx_dense, rtol=0, atol=1e-7 * np.max(np.abs(dx_dense)))


def test_ladder_reaches_8192_segments():
    a = np.full(8, 0.1)
    delta = np.full(8, 0.1e-3 / 0.055)
    # Gravity numbers chosen for decay numbers ~ 50, 150, 300, 550, 1200, 2500, 5000 and
    # beyond the limit.
    k_target = np.array([50.0, 150.0, 300.0, 550.0, 1200.0, 2500.0, 5000.0, 2.0 * MAX_DECAY_NUMBER])
    G = np.array([1.0])
    ks = []
    Gs = []
    for k in k_target:
        lo, hi = 1e-6, 1e12
        for _ in range(200):  # bisection in log G on the guess's decay number
            mid = np.sqrt(lo * hi)
            if decay_number(np.array([0.1]), delta[:1], np.array([mid]))[0] < k:
                lo = mid
            else:
                hi = mid
        Gs.append(mid)
        ks.append(decay_number(np.array([0.1]), delta[:1], np.array([mid]))[0])
    G = np.array(Gs)
    seg = segments_for(a, delta, G, "slip")
    np.testing.assert_allclose(ks, k_target, rtol=1e-3)
    np.testing.assert_array_equal(seg, [128, 256, 512, 1024, 2048, 4096, 8192, 0])
    assert 6250.0 < MAX_DECAY_NUMBER < 6350.0  # 8192 / 1.3


@pytest.mark.parametrize("contact", ["stick"])
def test_thin_boundary_layer_matches_reference(contact):
    from reference_scipy import reference_solve

    E, h0, depth, a, Re = 3e3, 3e-3, 0.1e-3, 5.5e-3, 5.5e-3 / 0.0909
    C = E * h0 / 3.0
    G = 1000.0 * 9.81 * Re**2 / C
    k = decay_number(np.array([a / Re]), np.array([depth / Re]), np.array([G]))[0]
    assert 100.0 < k < 200.0  # beyond the dense LU's 128 segments
    assert segments_for(np.array([a / Re]), np.array([depth / Re]), np.array([G]), contact)[0] == 256
    sol = membrane_jax.solve(E=E, h0=h0, depth=depth, contact=contact, a=a, Re=Re, throw=False)
    assert bool(sol.success), membrane_jax.RESULTS.message(int(sol.result))
    ref = reference_solve(E, h0, depth, contact, a, Re, 1000.0, 9.81, n_nodes=2001)
    assert ref["tol_met"] <= 1e-9, ref["tol_met"]
    assert abs(float(sol.force) / ref["force"] - 1.0) < 1e-8
    assert abs(float(sol.pressure) / ref["pressure"] - 1.0) < 1e-8


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["stick", "slip", "rounded"])
def test_thinnest_box_layer_matches_reference(contact):
    # The box's thinnest gravity layer (issue 2: E = 3 kPa, h0 0.2 mm, depth 0.1 mm,
    # a/Re 0.05, k (Re - a)/Re = 727; the tension falls towards the clamp, where the
    # local k reaches ~4000). Until the Newton tangents followed the layer
    # (`jacobian_substeps_needed`) and the guess took the tension's strains, it did
    # not converge (stick: 82 evaluations at 1024 segments; slip: 294 at 512).
    from reference_scipy import reference_solve

    E, h0, depth, a, Re = 3e3, 2e-4, 0.1e-3, 5.5e-3, 0.11
    G = 1000.0 * 9.81 * Re**2 / (E * h0 / 3.0)
    k = decay_number(np.array([a / Re]), np.array([depth / Re]), np.array([G]))[0]
    assert 700.0 < k < MAX_DECAY_NUMBER
    assert segments_for(np.array([a / Re]), np.array([depth / Re]), np.array([G]), contact)[0] == 1024
    sol = membrane_jax.solve(E=E, h0=h0, depth=depth, contact=contact, a=a, Re=Re, throw=False)
    assert bool(sol.success), membrane_jax.RESULTS.message(int(sol.result))
    ref = reference_solve(E, h0, depth, contact, a, Re, 1000.0, 9.81, tol=1e-9)
    assert ref["success"] and ref["tol_met"] <= 1e-9, ref["tol_met"]
    assert abs(float(sol.force) / ref["force"] - 1.0) < 1e-8
    assert abs(float(sol.pressure) / ref["pressure"] - 1.0) < 1e-8


@pytest.mark.slow
def test_a_layer_beyond_1024_segments_matches_reference():
    # A stability-map case beyond the old limit (k (Re - a)/Re = 787, 1024 segments;
    # boundary_layer_too_thin until session 20): E = 1 kPa, h0 0.55 mm, depth 5.2 um,
    # a/Re 0.1, k = 1536, 2048 segments.
    from reference_scipy import reference_solve

    E, h0, depth, a, Re = 1e3, 5.47723e-4, 5.21001e-6, 5e-3, 0.05
    G = 1000.0 * 9.81 * Re**2 / (E * h0 / 3.0)
    k = decay_number(np.array([a / Re]), np.array([depth / Re]), np.array([G]))[0]
    assert 1400.0 < k < MAX_DECAY_NUMBER
    assert segments_for(np.array([a / Re]), np.array([depth / Re]), np.array([G]), "stick")[0] == 2048
    sol = membrane_jax.solve(E=E, h0=h0, depth=depth, contact="stick", a=a, Re=Re, throw=False)
    assert bool(sol.success), membrane_jax.RESULTS.message(int(sol.result))
    ref = reference_solve(E, h0, depth, "stick", a, Re, 1000.0, 9.81, tol=1e-9, n_nodes=4001)
    assert ref["success"] and ref["tol_met"] <= 1e-9, ref["tol_met"]
    assert abs(float(sol.force) / ref["force"] - 1.0) < 1e-8
    assert abs(float(sol.pressure) / ref["pressure"] - 1.0) < 1e-8


@pytest.mark.slow
def test_a_layer_beyond_2048_segments_matches_reference():
    # A stability-map case beyond the session-20 limit (k (Re - a)/Re = 1575, 2048
    # segments; boundary_layer_too_thin until session 25): slip, E = 100 kPa, h0 0.1 mm,
    # depth 1 um, a/Re 0.1, k = 1707, 4096 segments (session 25, measured: 23
    # evaluations; solve_bvp ~200 s).
    from reference_scipy import reference_solve

    E, h0, depth, a, Re = 1e5, 1e-4, 1e-6, 5e-3, 0.05
    G = 1000.0 * 9.81 * Re**2 / (E * h0 / 3.0)
    k = decay_number(np.array([a / Re]), np.array([depth / Re]), np.array([G]))[0]
    assert 1600.0 < k < MAX_DECAY_NUMBER
    assert segments_for(np.array([a / Re]), np.array([depth / Re]), np.array([G]), "slip")[0] == 4096
    sol = membrane_jax.solve(E=E, h0=h0, depth=depth, contact="slip", a=a, Re=Re, throw=False)
    assert bool(sol.success), membrane_jax.RESULTS.message(int(sol.result))
    ref = reference_solve(E, h0, depth, "slip", a, Re, 1000.0, 9.81, tol=1e-9, n_nodes=4001)
    assert ref["success"] and ref["tol_met"] <= 1e-9, ref["tol_met"]
    assert abs(float(sol.force) / ref["force"] - 1.0) < 1e-8
    assert abs(float(sol.pressure) / ref["pressure"] - 1.0) < 1e-8
    assert abs(float(sol.force_membrane) / ref["force_membrane"] - 1.0) < 1e-8
