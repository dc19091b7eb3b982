"""The membrane's governing ODEs (docs/model.md, eqs. 1–2), nondimensional.

Lengths are divided by `Re`, tensions by `C = E h0 / 3`, pressure by `C / Re`; the
gravity number is `G = rho g Re^2 / C`. The state is
`(e_s, e_phi, alpha, z, V)` with the strains `e = lam - 1` in place of the stretches,
because at small depth `lam - 1 ~ (d/Re)^2` and `1 + e` would lose those digits.

The independent variable is a mesh coordinate `u` in [0, 1]:
`R = R0 + (1 - R0) g(u)`, `g(u) = u - beta sin(2 pi u) / (2 pi)`, which clusters the
shooting nodes near the punch and the clamp where boundary layers form for soft
membranes. The state is also divided componentwise by fixed scales so that one
relative/absolute tolerance fits every component.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._custom_types import Array, Scalar
from ._material import AbstractMaterial

# `sincos`: Cody-Waite reduction by pi/2 in three parts, then the Cephes minimax
# polynomials for |r| <= pi/4 (relative error ~1e-16). XLA's float64 sin and cos on
# the CPU are scalar library calls, and took ~85 % of a residual evaluation; these are
# a few vectorised multiply-adds.
_PIO2 = (1.57079625129699707031e0, 7.54978941586159635336e-8, 5.39030285815811905290e-15)
_SIN = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
        -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
        2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)


def _poly(coefficients, x):
    out = jnp.full_like(x, coefficients[0])
    for c in coefficients[1:]:
        out = out * x + c
    return out


@jax.custom_jvp
def sincos(x: Array) -> tuple[Array, Array]:
    """`(sin x, cos x)` to ~1 ulp for |x| up to ~1e5 (elementwise arithmetic only;
    NaN in, NaN out)."""
    v = x * (2.0 / jnp.pi)
    # The nearest integer by truncation (XLA's floor and round are library calls on
    # the CPU, a conversion is one instruction); non-finite x stays NaN through r.
    ji = jnp.where(jnp.abs(v) < 1e15, v + jnp.where(v >= 0.0, 0.5, -0.5), 0.0).astype(jnp.int64)
    j = ji.astype(x.dtype)
    r = ((x - j * _PIO2[0]) - j * _PIO2[1]) - j * _PIO2[2]
    r = jnp.where(jnp.abs(v) < 1e15, r, jnp.nan)
    r2 = r * r
    s = r + r * r2 * _poly(_SIN, r2)
    c = 1.0 - 0.5 * r2 + r2 * r2 * _poly(_COS, r2)
    q = ji & 3
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def mesh_map(u: Array, beta: float) -> tuple[Array, Array]:
    """`g(u)` and `g'(u)` for the node-clustering map (dimensionless)."""
    two_pi = 2.0 * jnp.pi
    s, c = sincos(two_pi * u)
    return u - beta * s / two_pi, 1.0 - beta * c


def rhs_R(R: Scalar, y, P0: Scalar, G: Scalar, material: AbstractMaterial) -> tuple:
    """`dy/dR` for the physical (unscaled) state `y = (e_s, e_phi, alpha, z, V)`.

    **Arguments:**

    - `R`: material radius / `Re`.
    - `y`: `(lam_s - 1, lam_phi - 1, alpha [rad], z / Re, V / Re^3)`, a sequence (or
      an array with the state on its leading axis).
    - `P0`: pressure constant / (`C / Re`); the liquid pushes with `p = P0 - G z`.
    - `G`: gravity number `rho g Re^2 / C`.
    - `material`: the strain-energy law.

    **Returns:** `dy/dR` as a tuple of its 5 components: scaled and combined per
    component, their common terms are computed once per fused kernel (see
    `_core.rk_step`).
    """
    e_s, e_phi, alpha, z = y[0], y[1], y[2], y[3]
    lam_s = 1.0 + e_s
    lam_phi = 1.0 + e_phi
    r = R * lam_phi
    T_s, dTs_dlam_s, dTs_dlam_phi = material.tension_s_derivatives_from_strains(e_s, e_phi)
    # T_phi - T_s without cancellation: with a pre-stretch both are ~T0 while their
    # difference is of the order of the strains.
    T_diff = material.hoop_minus_meridional(e_s, e_phi)
    T_phi = T_s + T_diff
    sin_h, cos_h = sincos(0.5 * alpha)
    sin_a = 2.0 * sin_h * cos_h
    cos_a = 1.0 - 2.0 * sin_h**2
    # lam_s cos(alpha) - lam_phi, written so that no O(1) terms cancel.
    d_lam_phi = (e_s - e_phi - 2.0 * lam_s * sin_h**2) / R
    d_z = lam_s * sin_a
    pressure = P0 - G * z
    d_alpha = -lam_s * (pressure + T_phi * sin_a / r) / T_s
    d_lam_s = (lam_s * cos_a * T_diff / r - dTs_dlam_phi * d_lam_phi) / dTs_dlam_s
    d_V = 2.0 * jnp.pi * r * z * lam_s * cos_a
    return d_lam_s, d_lam_phi, d_alpha, d_z, d_V


def rhs_u(
    u: Scalar,
    y_scaled: Array,
    P0: Scalar,
    R0: Scalar,
    G: Scalar,
    scales: Array,
    beta: float,
    material: AbstractMaterial,
) -> Array:
    """`d(y/scales)/du`: the vector field integrated by the solver (the state on the
    leading axis of `y_scaled`, `scales` broadcasting with it)."""
    g, dg = mesh_map(u, beta)
    R = R0 + (1.0 - R0) * g
    dR_du = (1.0 - R0) * dg
    y = [y_scaled[i] * scales[i] for i in range(5)]
    dy = rhs_R(R, y, P0, G, material)
    return jnp.stack([dy[i] * (dR_du / scales[i]) for i in range(5)])
