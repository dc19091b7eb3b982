"""Cold-start guesses that scale correctly with depth and gravity.

The guess profile is the exact small-slope solution of a membrane under a uniform
isotropic tension `T` on the liquid: `T lap(z) - G z = -P0`, i.e.
`z = c0 + c1 K0(k R) + c2 I0(k R)` with `k = sqrt(G / T)` (for `G -> 0`:
`z = c0 + c1 log R + c2 R^2`). The three constants meet `z(R0) = -d`, `z(1) = 0`
and zero volume change (eqs. 4, 7, 10 with `r ~ R`); `T` follows from the mean
stretch that the profile's slope implies, by a short fixed-point iteration. This
reproduces the boundary layers of width `1/k` that soft membranes form near the punch
and the clamp, where a parabola (paper eq. 9) is far off.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.special as jss

from ._custom_types import Array

# Abramowitz & Stegun 9.8.5–9.8.8 (relative error < 2e-7): good enough for a guess.
_K0_SMALL = (-0.57721566, 0.42278420, 0.23069756, 0.03488590, 0.00262698, 0.00010750, 0.00000740)
_K1_SMALL = (1.0, 0.15443144, -0.67278579, -0.18156897, -0.01919402, -0.00110404, -0.00004686)
_K0_LARGE = (1.25331414, -0.07832358, 0.02189568, -0.01062446, 0.00587872, -0.00251540, 0.00053208)
_K1_LARGE = (1.25331414, 0.23498619, -0.03655620, 0.01504268, -0.00780353, 0.00325614, -0.00068245)


def _poly(coeffs, t):
    out = jnp.zeros_like(t)
    for c in reversed(coeffs):
        out = out * t + c
    return out


def k0e(x: Array) -> Array:
    """Exponentially scaled modified Bessel function `exp(x) K0(x)`, x > 0."""
    xs = jnp.minimum(x, 2.0)
    small = (-jnp.log(xs / 2.0) * jss.i0(xs) + _poly(_K0_SMALL, (xs / 2.0) ** 2)) * jnp.exp(xs)
    xl = jnp.maximum(x, 2.0)
    large = _poly(_K0_LARGE, 2.0 / xl) / jnp.sqrt(xl)
    return jnp.where(x <= 2.0, small, large)


def k1e(x: Array) -> Array:
    """Exponentially scaled modified Bessel function `exp(x) K1(x)`, x > 0."""
    xs = jnp.minimum(x, 2.0)
    small = (
        jnp.log(xs / 2.0) * jss.i1(xs) + _poly(_K1_SMALL, (xs / 2.0) ** 2) / xs
    ) * jnp.exp(xs)
    xl = jnp.maximum(x, 2.0)
    large = _poly(_K1_LARGE, 2.0 / xl) / jnp.sqrt(xl)
    return jnp.where(x <= 2.0, small, large)


def _basis(R: Array, R0: Array, a: Array, k: Array):
    """Values, slopes and `int_R0^1 R f dR` of the two decaying/growing solutions."""
    small = k * (1.0 - a) < 1e-2
    k = jnp.where(small, 1.0, k)
    # G -> 0: log R and R^2.
    f1_0, d1_0 = jnp.log(R), 1.0 / R
    f2_0, d2_0 = R**2, 2.0 * R
    i1_0 = (-0.25) - (R0**2 / 2 * jnp.log(R0) - R0**2 / 4)
    i2_0 = (1.0 - R0**4) / 4
    # G > 0: K0(kR)/K0(ka) and I0(kR)/I0(k), scaled so nothing overflows.
    e1 = jnp.exp(-k * (R - a))
    f1_g = k0e(k * R) / k0e(k * a) * e1
    d1_g = -k * k1e(k * R) / k0e(k * a) * e1
    e2 = jnp.exp(k * (R - 1.0))
    f2_g = jss.i0e(k * R) / jss.i0e(k) * e2
    d2_g = k * jss.i1e(k * R) / jss.i0e(k) * e2
    i1_g = (R0 * k1e(k * R0) * jnp.exp(-k * (R0 - a)) - k1e(k) * jnp.exp(-k * (1.0 - a))) / (
        k * k0e(k * a)
    )
    i2_g = (jss.i1e(k) - R0 * jss.i1e(k * R0) * jnp.exp(k * (R0 - 1.0))) / (k * jss.i0e(k))
    pick = lambda x0, xg: jnp.where(small, x0, xg)
    return (
        (pick(f1_0, f1_g), pick(d1_0, d1_g), pick(i1_0, i1_g)),
        (pick(f2_0, f2_g), pick(d2_0, d2_g), pick(i2_0, i2_g)),
    )


def _profile(R: Array, R0, a, delta, k):
    """`z`, `dz/dR` on `R` and the constant `c0` of the guess profile."""
    (f1, d1, i1), (f2, d2, i2) = _basis(R, R0, a, k)
    (f1a, _, _), (f2a, _, _) = _basis(R0, R0, a, k)
    (f1b, _, _), (f2b, _, _) = _basis(jnp.ones_like(R0), R0, a, k)
    one = jnp.ones_like(R0)
    A = jnp.array([[one, f1a, f2a], [one, f1b, f2b], [(1 - R0**2) / 2, i1, i2]])
    b = jnp.stack([-delta, 0.0 * one, a**2 * delta / 2])
    c = jnp.linalg.solve(A, b)
    return c[0] + c[1] * f1 + c[2] * f2, c[1] * d1 + c[2] * d2, c


def profile_guess(R: Array, R0, a, delta, G, n_fixed_point: int = 8):
    """Guess `(z, dz/dR, mean strain, tension, P0)` on the grid `R` (nondimensional).

    **Arguments:**

    - `R`: increasing grid on [R0, 1] (material radius / Re), used for the averages.
    - `R0`, `a`, `delta`, `G`: punch-edge radius, punch radius, depth (all / Re) and
      gravity number.

    **Returns:** profile `z`, slope, the uniform strain `e`, the tension `T` (/ C) and
    the pressure constant `P0` (/ (C/Re)).
    """
    length = 1.0 - R0

    def mean_strain(dz):
        integrand = 0.5 * dz**2
        return jnp.sum(0.5 * (integrand[1:] + integrand[:-1]) * jnp.diff(R)) / length

    _, dz, c = _profile(R, R0, a, delta, 0.0)
    e = mean_strain(dz)

    def step(e, _):
        T = 5.0 * e
        k = jnp.sqrt(G / T)
        _, dz, _ = _profile(R, R0, a, delta, k)
        e_new = mean_strain(dz)
        return jnp.sqrt(e * e_new), None

    e, _ = jax.lax.scan(step, e, None, length=n_fixed_point)
    T = 5.0 * e
    k = jnp.sqrt(G / T)
    z, dz, c = _profile(R, R0, a, delta, k)
    small = k * (1.0 - a) < 1e-2
    # T lap(z) - G z = -P0: P0 = G c0 on the Bessel basis, -4 T c2 on (log R, R^2).
    P0 = jnp.where(small, -4.0 * T * c[2] + G * c[0], G * c[0])
    return z, dz, e, T, P0
