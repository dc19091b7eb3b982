"""The refined cold-start guess (`_guess.refine_profile`, `guess_nodes(refined=True)`).

- Its two linear solves against closed forms derived here, not in the package:
  the Föppl–von Kármán in-plane displacement for a constant slope `c`
  (`u = -c^2/8 R log R + B R + D/R`), and the membrane profile under a uniform tension
  without gravity (`z = c0 + c1 log R + c2 R^2`, `P0 = -4 T c2`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import membrane_jax
import numpy as np
import pytest
from membrane_jax import _guess


def _grid(a, n=801, beta=0.7):
    u = np.linspace(0.0, 1.0, n)
    return a + (1.0 - a) * (u - beta * np.sin(2 * np.pi * u) / (2 * np.pi))


@pytest.mark.parametrize("theta", [1.0, 0.0])
def test_inplane_displacement_matches_closed_form(theta):
    a, c = 0.11, 0.3
    # u = k R log R + B R + D / R with k = -c^2/8; u(1) = 0 gives D = -B. At a:
    # stick u(a) = 0; free u'(a) + c^2/2 = u(a)/a (equal linear strains), i.e.
    # u'(a) - u(a)/a = k - 2 D / a^2 = -c^2/2 (the log terms cancel).
    k = -(c**2) / 8.0
    B = -k * a * np.log(a) / (a - 1.0 / a) if theta == 1.0 else -(k + c**2 / 2.0) * a**2 / 2.0
    errors = []
    for n in (801, 3201):
        R = _grid(a, n)
        e_s, e_phi, alpha = jax.jit(_guess.inplane_strains)(jnp.asarray(R), jnp.full(R.shape, c), a, theta)
        u = k * R * np.log(R) + B * R - B / R
        du = k * (np.log(R) + 1.0) + B + B / R**2
        lam_s = np.sqrt((1.0 + du) ** 2 + c**2)
        errors.append([
            np.max(np.abs(np.asarray(e_phi) - u / R)) / np.max(np.abs(u / R)),
            np.max(np.abs(np.asarray(e_s) / (lam_s - 1.0) - 1.0)),
            np.max(np.abs(np.asarray(alpha) / np.arctan2(c, 1.0 + du) - 1.0)),
        ])
    errors = np.array(errors)
    # Measured at 801 points: stick 7e-7, 1.1e-3, 8e-5; free 4e-4, 4e-4, 2e-5. The
    # one-sided differences at the ends are first order: 4x the points, ~4x smaller.
    assert np.all(errors[0] < [1e-3, 2e-3, 2e-4]), errors[0]
    assert np.all(errors[1] < 0.35 * errors[0]), errors


def test_uniform_tension_profile_matches_closed_form():
    a, delta, T = 0.11, 0.12, 0.7
    R = _grid(a, n=2001)
    z, P0 = jax.jit(_guess.variable_tension_profile)(jnp.asarray(R), jnp.full(R.shape, T), a, delta, 0.0)
    # z(a) = -delta, z(1) = 0, int_a^1 R z dR = a^2 delta / 2, on (1, log R, R^2).
    A = np.array(
        [
            [1.0, np.log(a), a**2],
            [1.0, 0.0, 1.0],
            [(1 - a**2) / 2, -0.25 - (a**2 / 2 * np.log(a) - a**2 / 4), (1 - a**4) / 4],
        ]
    )
    c0, c1, c2 = np.linalg.solve(A, [-delta, 0.0, a**2 * delta / 2])
    np.testing.assert_allclose(np.asarray(z), c0 + c1 * np.log(R) + c2 * R**2, rtol=0, atol=1e-5 * delta)
    np.testing.assert_allclose(float(P0), -4.0 * T * c2, rtol=1e-4)


@pytest.mark.parametrize("k", [0.5, 3.0, 40.0])
def test_gravity_profile_matches_scipy_bessel_closed_form(k):
    # With gravity the guess profile under a uniform tension is
    # z = c0 + c1 K0(kR)/K0(ka) + c2 I0(kR)/I0(k) with z(a) = -delta, z(1) = 0 and
    # int_a^1 R z dR = a^2 delta / 2; here from scipy.special and scipy.integrate.quad,
    # against `_guess._profile` (Abramowitz & Stegun polynomials, relative error < 2e-7).
    special = pytest.importorskip("scipy.special")
    integrate = pytest.importorskip("scipy.integrate")
    a, delta = 0.11, 0.12
    R = _grid(a, n=401)
    f1 = lambda r: special.k0e(k * r) / special.k0e(k * a) * np.exp(-k * (r - a))
    f2 = lambda r: special.i0e(k * r) / special.i0e(k) * np.exp(k * (r - 1.0))
    d1 = lambda r: -k * special.k1e(k * r) / special.k0e(k * a) * np.exp(-k * (r - a))
    d2 = lambda r: k * special.i1e(k * r) / special.i0e(k) * np.exp(k * (r - 1.0))
    quad = lambda f: integrate.quad(lambda r: r * f(r), a, 1.0, epsabs=0.0, epsrel=1e-12, limit=200)[0]
    A = np.array([[1.0, f1(a), f2(a)], [1.0, f1(1.0), f2(1.0)], [(1 - a**2) / 2, quad(f1), quad(f2)]])
    c = np.linalg.solve(A, [-delta, 0.0, a**2 * delta / 2])
    z, dz, c_ours = jax.jit(_guess._profile)(R[None], jnp.full((1, 1), a), jnp.full((1, 1), a),
                                             jnp.full((1, 1), delta), jnp.full((1, 1), k))
    np.testing.assert_allclose(np.asarray(c_ours)[0], c, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(z)[0], c[0] + c[1] * f1(R) + c[2] * f2(R), rtol=0, atol=1e-6 * delta)
    # The slope: relative 1e-6 (five times the polynomials' 2e-7), measured ~1.3e-7 at k = 0.5.
    np.testing.assert_allclose(np.asarray(dz)[0], c[1] * d1(R) + c[2] * d2(R), rtol=1e-6, atol=1e-6 * delta)
