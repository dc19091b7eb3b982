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

import jax.numpy as jnp

from ._custom_types import Array, Scalar
from ._material import AbstractMaterial


def mesh_map(u: Array, beta: float) -> tuple[Array, Array]:
    """`g(u)` and `g'(u)` for the node-clustering map (dimensionless)."""
    two_pi = 2.0 * jnp.pi
    return u - beta * jnp.sin(two_pi * u) / two_pi, 1.0 - beta * jnp.cos(two_pi * u)


def rhs_R(
    R: Scalar,
    y: Array,
    P0: Scalar,
    G: Scalar,
    material: AbstractMaterial,
) -> Array:
    """`dy/dR` for the physical (unscaled) state `y = (e_s, e_phi, alpha, z, V)`.

    **Arguments:**

    - `R`: material radius / `Re`.
    - `y`: `(lam_s - 1, lam_phi - 1, alpha [rad], z / Re, V / Re^3)`.
    - `P0`: pressure constant / (`C / Re`); the liquid pushes with `p = P0 - G z`.
    - `G`: gravity number `rho g Re^2 / C`.
    - `material`: the strain-energy law.

    **Returns:** `dy/dR`, shape (5,).
    """
    e_s, e_phi, alpha, z, _ = y
    lam_s = 1.0 + e_s
    lam_phi = 1.0 + e_phi
    r = R * lam_phi
    T_s, dTs_dlam_s, dTs_dlam_phi = material.tension_s_derivatives_from_strains(e_s, e_phi)
    _, T_phi = material.tensions_from_strains(e_s, e_phi)
    sin_a = jnp.sin(alpha)
    cos_a = jnp.cos(alpha)
    # lam_s cos(alpha) - lam_phi, written so that no O(1) terms cancel.
    d_lam_phi = (e_s - e_phi - 2.0 * lam_s * jnp.sin(0.5 * alpha) ** 2) / R
    d_z = lam_s * sin_a
    pressure = P0 - G * z
    d_alpha = -lam_s * (pressure + T_phi * sin_a / r) / T_s
    d_lam_s = (lam_s * cos_a * (T_phi - T_s) / r - dTs_dlam_phi * d_lam_phi) / dTs_dlam_s
    d_V = 2.0 * jnp.pi * r * z * lam_s * cos_a
    return jnp.stack([d_lam_s, d_lam_phi, d_alpha, d_z, d_V])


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
    """`d(y/scales)/du`: the vector field integrated by diffrax."""
    g, dg = mesh_map(u, beta)
    R = R0 + (1.0 - R0) * g
    dR_du = (1.0 - R0) * dg
    return rhs_R(R, y_scaled * scales, P0, G, material) * dR_du / scales
