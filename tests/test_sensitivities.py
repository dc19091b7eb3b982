"""Segment sensitivities across thin gravity layers (many decay lengths per segment).

A flat, equibiaxially stretched membrane at the hydrostatic level `z = P0 / G` is an
exact fixed point of the ODEs, so the state itself allows one long step per segment;
its perturbations grow and decay like `exp(+-k R)`, `k^2 = G lam^2 / T_s`. Here a
segment spans `k h ~ 8` decay lengths, as the flat middle of a soft membrane's thin
gravity layer does (measured on E = 3 kPa, depth 0.1 mm: `k h` up to 10.6 at 512
segments, where one step per segment made the Newton Jacobian singular).

- The exact sensitivities (`propagate_with_sensitivities`, the variational equations
  behind every derivative `solve` returns) must match central finite differences of
  the accurate end states: the step control has to follow the tangents, not only the
  state.
- The Newton Jacobian's fixed-step tangents (`approximate_sensitivities`) must stay
  close to them: more steps where a segment spans many decay lengths
  (`jacobian_substeps_needed`), one step per segment as before without gravity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from membrane_jax import _shooting as sh
from membrane_jax._ode import mesh_map

N_SEG = 4
R0 = 0.1
STRAIN = 1e-3
Z_LEVEL = 2e-3


def _flat_layer(kh_target: float):
    """Config, scaled segment start states, P0, G and scales of the flat fixed point,
    with G chosen so that the widest segment spans `kh_target` decay lengths."""
    cfg = sh.ShootingConfig(contact="stick", n_segments=N_SEG)
    T_s, _ = cfg.material.tensions_from_strains(jnp.asarray(STRAIN), jnp.asarray(STRAIN))
    g, _ = mesh_map(jnp.linspace(0.0, 1.0, N_SEG + 1), cfg.mesh_cluster)
    h_max = float(jnp.max(jnp.diff(g))) * (1.0 - R0)
    k = kh_target / h_max
    G = k**2 * float(T_s) / (1.0 + STRAIN) ** 2
    P0 = G * Z_LEVEL
    scales = jnp.array([STRAIN, STRAIN, 1e-2, Z_LEVEL, 1e-4])
    y = jnp.array([STRAIN, STRAIN, 0.0, Z_LEVEL, 0.0]) / scales
    Y0 = jnp.broadcast_to(y, (N_SEG, 5))
    return cfg, Y0, jnp.asarray(P0), jnp.asarray(R0), jnp.asarray(G), scales


def _finite_difference_sensitivities(cfg, Y0, P0, R0, G, scales, step=1e-6):
    """Central differences of the accurate end states w.r.t. the 5 start components."""
    prop = jax.jit(lambda Y: sh.propagate(cfg, Y, P0, R0, G, scales))
    cols = []
    for j in range(5):
        e = jnp.zeros(5).at[j].set(step)
        cols.append((prop(Y0 + e) - prop(Y0 - e)) / (2 * step))
    return jnp.stack(cols, axis=2)  # (n_segments, 5, 5)


def test_flat_layer_is_a_fixed_point():
    # The premise: the state does not move (only the volume integral V grows), so a
    # step control on the state alone would take the longest steps it is allowed.
    cfg, Y0, P0, R0, G, scales = _flat_layer(8.0)
    end = jax.jit(lambda Y: sh.propagate(cfg, Y, P0, R0, G, scales))(Y0)
    np.testing.assert_allclose(np.asarray(end)[:, :4], np.asarray(Y0)[:, :4], rtol=0, atol=1e-12)


def test_exact_sensitivities_follow_the_tangents():
    cfg, Y0, P0, R0, G, scales = _flat_layer(8.0)
    _, S, _ = jax.jit(lambda Y: sh.propagate_with_sensitivities(cfg, Y, P0, R0, G, scales))(Y0)
    S_fd = np.asarray(_finite_difference_sensitivities(cfg, Y0, P0, R0, G, scales))
    S = np.asarray(S)[:, :, :5]
    # The growing mode amplifies by ~e^8 = 3e3 over the widest segment.
    assert np.max(np.abs(S_fd)) > 1e3
    err = np.max(np.abs(S - S_fd)) / np.max(np.abs(S_fd))
    assert err < 1e-6, err


def test_newton_tangents_take_enough_steps():
    cfg, Y0, P0, R0, G, scales = _flat_layer(8.0)
    n_sub = np.asarray(jax.jit(lambda Y: sh.jacobian_substeps_needed(cfg, Y, R0, G, scales))(Y0))
    assert np.all(n_sub >= 2) and np.max(n_sub) >= 6, n_sub
    S_approx = jax.jit(lambda Y: sh.approximate_sensitivities(cfg, Y, P0, R0, G, scales))(Y0)
    S_fd = np.asarray(_finite_difference_sensitivities(cfg, Y0, P0, R0, G, scales))
    err = np.max(np.abs(np.asarray(S_approx)[:, :, :5] - S_fd)) / np.max(np.abs(S_fd))
    # Dopri8 steps of k h <= 1.5: ~1e-4 per step on exp(k h). Measured with one step
    # per segment (before jacobian_substeps_needed): 0.10; and the exact sensitivities
    # with the step control on the state alone: 4.5e-5.
    assert err < 1e-3, err


def test_one_tangent_step_without_gravity():
    cfg, Y0, P0, R0, _, scales = _flat_layer(8.0)
    n_sub = np.asarray(jax.jit(lambda Y: sh.jacobian_substeps_needed(cfg, Y, R0, jnp.asarray(0.0), scales))(Y0))
    np.testing.assert_array_equal(n_sub, np.ones(N_SEG))


def test_thin_flag_is_fixed_per_solve_from_the_target():
    # The Newton tangents' substeps are switched on by `Scales.thin`, computed once per
    # solve from the target's guess: on in the box's thinnest layer (k (1 - a) = 727),
    # off in the default case, in the default batch's fold case (E = 300 Pa,
    # k (1 - a) = 13: substeps there turned its `no_convergence_steep` into
    # `no_convergence`) and without gravity.
    from membrane_jax._solve import make_config

    def flag(E, h0, depth, a, Re, rho=1000.0, g=9.81):
        G = rho * g * Re**2 / (E * h0 / 3.0)
        p = sh.Params(jnp.asarray(a / Re), jnp.asarray(depth / Re), jnp.asarray(G), jnp.asarray(1.0))
        return bool(sh.cold_start_scales(make_config("stick", 16), p).thin)

    assert flag(3e3, 2e-4, 1e-4, 5.5e-3, 0.11)
    assert not flag(1e6, 1e-3, 6e-3, 5.5e-3, 0.05)
    assert not flag(300.0, 1e-3, 6e-3, 5.5e-3, 0.05)
    assert not flag(3e3, 2e-4, 1e-4, 5.5e-3, 0.11, rho=0.0)
