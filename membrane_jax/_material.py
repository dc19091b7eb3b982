"""Hyperelastic membrane materials: strain energy and line tensions.

All quantities here are nondimensional: the strain energy is per unit reference
volume divided by the shear modulus `mu = E/3`, and line tensions are divided by
`C = mu * h0 = E h0 / 3` (docs/model.md, "Constitutive law"). Tensions and their
derivatives come from the strain energy by JAX autodiff, so a new material is one
small class with a `strain_energy` method.

The solver calls the tensions with the strains `e = lam - 1` (`tensions_from_strains`),
not the stretches: at an indentation depth `d` the strains are `~(d/Re)^2`, so at
`d/Re = 2e-5` they are ~1e-10, and a tension formed from `lam = 1 + e` keeps only about
six of its digits. `NeoHookean` evaluates its tensions from the strains with no
cancellation; the generic (autodiff) path rounds `1 + e` and is accurate to a relative
`~1e-16 / |e|`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Scalar

# Nodes and weights of the 3-point Gauss-Legendre rule on [0, 1].
_GAUSS_LEGENDRE_3 = (
    (0.5 - 0.5 * 0.6**0.5, 5.0 / 18.0),
    (0.5, 8.0 / 18.0),
    (0.5 + 0.5 * 0.6**0.5, 5.0 / 18.0),
)


class AbstractMaterial(eqx.Module):
    """An incompressible hyperelastic membrane material.

    Subclasses implement `strain_energy(lam_s, lam_phi)`: the strain energy per unit
    reference volume divided by the small-strain shear modulus `mu = E/3` (so that
    every material has small-strain Young's modulus `E`), as a function of the
    meridional and hoop principal stretches (dimensionless).
    """

    @abc.abstractmethod
    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        """Strain energy `W/mu` (dimensionless) at stretches `lam_s`, `lam_phi`."""

    def tensions(self, lam_s: Scalar, lam_phi: Scalar) -> tuple[Scalar, Scalar]:
        """Line tensions `(T_s, T_phi)` divided by `C = E h0 / 3`.

        `T_s = h0 W_s / lam_phi`, `T_phi = h0 W_phi / lam_s` (force per deformed
        length), with `W_s`, `W_phi` the partial derivatives of the strain energy.
        Elementwise on arrays (the solver integrates every segment at once).
        """
        W_s, W_phi = jnp.vectorize(jax.grad(self.strain_energy, argnums=(0, 1)))(lam_s, lam_phi)
        return W_s / lam_phi, W_phi / lam_s

    def tension_s_derivatives(
        self, lam_s: Scalar, lam_phi: Scalar
    ) -> tuple[Scalar, Scalar, Scalar]:
        """`T_s`, `dT_s/dlam_s`, `dT_s/dlam_phi` (all divided by `C`)."""

        def T_s(ls, lp):
            return self.tensions(ls, lp)[0]

        value = T_s(lam_s, lam_phi)
        d_s, d_phi = jnp.vectorize(jax.grad(T_s, argnums=(0, 1)))(lam_s, lam_phi)
        return value, d_s, d_phi

    def tensions_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar]:
        """`tensions` at the strains `e_s = lam_s - 1`, `e_phi = lam_phi - 1`.

        Generic version: `tensions(1 + e_s, 1 + e_phi)`, accurate to a relative
        `~1e-16 / |e|` at small strain. Override with a cancellation-free form where
        strains below ~1e-8 matter (`NeoHookean` does).
        """
        return self.tensions(1.0 + e_s, 1.0 + e_phi)

    def tension_s_derivatives_from_strains(
        self, e_s: Scalar, e_phi: Scalar
    ) -> tuple[Scalar, Scalar, Scalar]:
        """`tension_s_derivatives` at the strains `e = lam - 1` (derivatives are still
        with respect to the stretches)."""
        return self.tension_s_derivatives(1.0 + e_s, 1.0 + e_phi)

    def tension_s_change(self, e_s: Scalar, e_phi: Scalar, de_s: Scalar, de_phi: Scalar) -> Scalar:
        """`T_s(e_s + de_s, e_phi + de_phi) - T_s(e_s, e_phi)` (/ C), the strain changes
        given on their own so that none of their digits is lost where both tensions are
        large and close (a pre-stretched membrane at small depth). Generic version: for
        changes below `1e-3` the gradient integrated along the change (3-point
        Gauss-Legendre: error `~|de|^6`), otherwise the difference of the two tensions
        (whose cancellation, `~1e-16 T_s / |T1 - T2|`, is then harmless); `NeoHookean`
        has a closed form."""
        T1, _ = self.tensions_from_strains(e_s + de_s, e_phi + de_phi)
        T2, _ = self.tensions_from_strains(e_s, e_phi)
        integral = 0.0
        for t, weight in _GAUSS_LEGENDRE_3:
            _, d_s, d_phi = self.tension_s_derivatives_from_strains(e_s + t * de_s, e_phi + t * de_phi)
            integral = integral + weight * (d_s * de_s + d_phi * de_phi)
        small = jnp.abs(de_s) + jnp.abs(de_phi) < 1e-3
        return jnp.where(small, integral, T1 - T2)

    def hoop_minus_meridional(self, e_s: Scalar, e_phi: Scalar) -> Scalar:
        """`T_phi - T_s` (/ C) at the strains (`T_phi(s, p) = T_s(p, s)` for an isotropic
        law): `tension_s_change` from `(e_s, e_phi)` to `(e_phi, e_s)`."""
        d = e_phi - e_s
        return self.tension_s_change(e_s, e_phi, d, -d)

    def natural_tension_from_strain(self, e_s: Scalar) -> tuple[Scalar, Scalar]:
        """The wrinkled (tension-field) meridional tension and its derivative,
        `(T_w, dT_w/dlam_s)` (/ C), at the meridional strain `e_s = lam_s - 1`: `T_s` at
        the natural hoop stretch `lam_n(lam_s)`, where `T_phi(lam_s, lam_n) = 0`
        (docs/model.md, "Wrinkling"). Generic version: `lam_n` by 8 Newton steps from
        `lam_s^(-1/2)` (the neo-Hookean root), differentiated through them."""

        def natural(ls):
            return self.tensions(ls, natural_hoop_stretch(self, ls))[0]

        return jnp.vectorize(jax.value_and_grad(natural))(1.0 + e_s)


class NeoHookean(AbstractMaterial):
    """Incompressible neo-Hookean material (the paper's eq. 3; the default).

    `W/mu = (lam_s^2 + lam_phi^2 + 1/(lam_s^2 lam_phi^2) - 3) / 2`.
    """

    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        return 0.5 * (lam_s**2 + lam_phi**2 + 1.0 / (lam_s**2 * lam_phi**2) - 3.0)

    # Closed forms of what autodiff gives from `strain_energy` (tested equal): the
    # vector field's Jacobian differentiates these again, and the shorter expressions
    # compile to far fewer kernels.
    def tensions(self, lam_s: Scalar, lam_phi: Scalar) -> tuple[Scalar, Scalar]:
        inv = 1.0 / (lam_s * lam_phi) ** 3
        return lam_s / lam_phi - inv, lam_phi / lam_s - inv

    def tension_s_derivatives(
        self, lam_s: Scalar, lam_phi: Scalar
    ) -> tuple[Scalar, Scalar, Scalar]:
        inv = 1.0 / (lam_s * lam_phi) ** 3
        return (
            lam_s / lam_phi - inv,
            1.0 / lam_phi + 3.0 * inv / lam_s,
            -lam_s / lam_phi**2 + 3.0 * inv / lam_phi,
        )

    # From the strains with no cancellation: `T_s = (lam_s^4 lam_phi^2 - 1) / (lam_s
    # lam_phi)^3`, and `lam^2 - 1 = e (2 + e)`, `lam^4 - 1 = (lam^2 - 1)(lam^2 + 1)`,
    # `(1 + p)(1 + q) - 1 = p + q + p q` carry every digit of a small strain.
    def tensions_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar]:
        s2 = e_s * (2.0 + e_s)
        p2 = e_phi * (2.0 + e_phi)
        s4 = s2 * (2.0 + s2)
        p4 = p2 * (2.0 + p2)
        inv = 1.0 / ((1.0 + e_s) * (1.0 + e_phi)) ** 3
        return (s4 + p2 + s4 * p2) * inv, (p4 + s2 + p4 * s2) * inv

    def tension_s_derivatives_from_strains(
        self, e_s: Scalar, e_phi: Scalar
    ) -> tuple[Scalar, Scalar, Scalar]:
        T_s, _ = self.tensions_from_strains(e_s, e_phi)
        _, d_s, d_phi = self.tension_s_derivatives(1.0 + e_s, 1.0 + e_phi)
        return T_s, d_s, d_phi

    # `T_s = s/p - 1/m^3`, `m = s p`: from (s, p) to (s + ds, p + dp) the first term
    # changes by `(ds p - s dp) / (p (p + dp))` and the second by
    # `-dm (m1^2 + m1 m + m^2) / (m1 m)^3`, `dm = ds p + s dp + ds dp`: no cancellation.
    def tension_s_change(self, e_s: Scalar, e_phi: Scalar, de_s: Scalar, de_phi: Scalar) -> Scalar:
        s, p = 1.0 + e_s, 1.0 + e_phi
        p1 = p + de_phi
        m = s * p
        dm = de_s * p + s * de_phi + de_s * de_phi
        m1 = m + dm
        return (de_s * p - s * de_phi) / (p * p1) + dm * (m1 * m1 + m1 * m + m * m) / (m1 * m) ** 3


    # Uniaxial tension: `lam_n = lam_s^(-1/2)`, `T_w = lam_s^(3/2) - lam_s^(-3/2)
    # = (lam_s^3 - 1) / lam_s^(3/2)`, `lam_s^3 - 1 = e (3 + 3 e + e^2)` (no cancellation).
    def natural_tension_from_strain(self, e_s: Scalar) -> tuple[Scalar, Scalar]:
        ls = 1.0 + e_s
        root = jnp.sqrt(ls)
        cube = e_s * (3.0 + e_s * (3.0 + e_s))
        return cube / (ls * root), 1.5 * (root + 1.0 / (ls * ls * root))


class MooneyRivlin(AbstractMaterial):
    """Incompressible Mooney–Rivlin material.

    `W/mu = (1 - beta)/2 (I1 - 3) + beta/2 (I2 - 3)`, with `I1`, `I2` the invariants
    of the incompressible membrane deformation; `beta = 0` is neo-Hookean.

    **Arguments:**

    - `beta`: the share of the second invariant, dimensionless, in [0, 1].
    """

    beta: float = 0.0

    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        lam_t2 = 1.0 / (lam_s**2 * lam_phi**2)
        I1 = lam_s**2 + lam_phi**2 + lam_t2
        I2 = 1.0 / lam_s**2 + 1.0 / lam_phi**2 + lam_s**2 * lam_phi**2
        return 0.5 * (1.0 - self.beta) * (I1 - 3.0) + 0.5 * self.beta * (I2 - 3.0)


class Gent(AbstractMaterial):
    """Incompressible Gent material (strain stiffening with limiting chain extension).

    `W/mu = -Jm/2 log(1 - (I1 - 3)/Jm)`; `Jm -> inf` is neo-Hookean.

    **Arguments:**

    - `Jm`: the limit of `I1 - 3`, dimensionless, > 0.
    """

    Jm: float = 50.0

    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        I1 = lam_s**2 + lam_phi**2 + 1.0 / (lam_s**2 * lam_phi**2)
        return -0.5 * self.Jm * jnp.log1p(-(I1 - 3.0) / self.Jm)


class Prestretched(AbstractMaterial):
    """A material pre-stretched equibiaxially by `prestretch` before indentation
    (docs/model.md, "Pre-stretch"): stretches are measured from the pre-stretched flat
    state, and the strain energy sees the total stretches `prestretch * lam`.

    The tensions (per deformed length, / C with `C = E h0 / 3` of the stress-free
    membrane) are the base law's at the total stretches; their derivatives with respect
    to `lam` carry the factor `prestretch`. The total strain is formed as
    `(prestretch - 1) + prestretch * e`, so that `prestretch = 1` gives the base law's
    values bit for bit.

    **Arguments:**

    - `base`: the stress-free material's law.
    - `prestretch`: the equibiaxial pre-stretch (dimensionless, >= 1; may be traced).
    """

    base: AbstractMaterial
    prestretch: Scalar

    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        # Per unit pre-stretched area (thickness h0 / prestretch^2), / (mu h0).
        L = self.prestretch
        return self.base.strain_energy(L * lam_s, L * lam_phi) / L**2

    def tensions(self, lam_s: Scalar, lam_phi: Scalar) -> tuple[Scalar, Scalar]:
        L = self.prestretch
        return self.base.tensions(L * lam_s, L * lam_phi)

    def tension_s_derivatives(self, lam_s: Scalar, lam_phi: Scalar) -> tuple[Scalar, Scalar, Scalar]:
        L = self.prestretch
        T, d_s, d_phi = self.base.tension_s_derivatives(L * lam_s, L * lam_phi)
        return T, L * d_s, L * d_phi

    def _total(self, e: Scalar) -> Scalar:
        return (self.prestretch - 1.0) + self.prestretch * e

    def tensions_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar]:
        return self.base.tensions_from_strains(self._total(e_s), self._total(e_phi))

    def tension_s_derivatives_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar, Scalar]:
        L = self.prestretch
        T, d_s, d_phi = self.base.tension_s_derivatives_from_strains(self._total(e_s), self._total(e_phi))
        return T, L * d_s, L * d_phi

    # The total strains' changes are `prestretch` times the strains' (exactly), so the
    # base law's cancellation-free difference sees every digit of them.
    def tension_s_change(self, e_s: Scalar, e_phi: Scalar, de_s: Scalar, de_phi: Scalar) -> Scalar:
        L = self.prestretch
        return self.base.tension_s_change(self._total(e_s), self._total(e_phi), L * de_s, L * de_phi)

    def natural_tension_from_strain(self, e_s: Scalar) -> tuple[Scalar, Scalar]:
        T, d = self.base.natural_tension_from_strain(self._total(e_s))
        return T, self.prestretch * d


class Switched(AbstractMaterial):
    """The taut law of `base` where `wrinkled` is False and its wrinkled (tension-field)
    law where True (docs/model.md, "Wrinkling"): `T_phi = 0`, `T_s = T_w(lam_s)`
    independent of `lam_phi`. `wrinkled` is data, elementwise, and held fixed along an
    integration step, so that each step integrates a smooth law (the switch points are
    located between steps, `_core.switching_step`).

    **Arguments:**

    - `base`: the (pre-stretched) material's taut law.
    - `wrinkled`: boolean array broadcasting with the strains.
    """

    base: AbstractMaterial
    wrinkled: Scalar

    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        # Wrinkled: the energy of uniaxial tension, at the natural hoop stretch.
        natural = self.base.strain_energy(lam_s, natural_hoop_stretch(self.base, lam_s))
        return jnp.where(self.wrinkled, natural, self.base.strain_energy(lam_s, lam_phi))

    def tensions(self, lam_s: Scalar, lam_phi: Scalar) -> tuple[Scalar, Scalar]:
        return self.tensions_from_strains(lam_s - 1.0, lam_phi - 1.0)

    def tensions_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar]:
        T_s, T_phi = self.base.tensions_from_strains(e_s, e_phi)
        T_w, _ = self.base.natural_tension_from_strain(e_s)
        return jnp.where(self.wrinkled, T_w, T_s), jnp.where(self.wrinkled, 0.0, T_phi)

    def tension_s_derivatives_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar, Scalar]:
        T_s, d_s, d_phi = self.base.tension_s_derivatives_from_strains(e_s, e_phi)
        T_w, d_w = self.base.natural_tension_from_strain(e_s)
        w = self.wrinkled
        return jnp.where(w, T_w, T_s), jnp.where(w, d_w, d_s), jnp.where(w, 0.0, d_phi)

    def tension_s_change(self, e_s: Scalar, e_phi: Scalar, de_s: Scalar, de_phi: Scalar) -> Scalar:
        T1, _ = self.base.natural_tension_from_strain(e_s + de_s)
        T2, _ = self.base.natural_tension_from_strain(e_s)
        return jnp.where(self.wrinkled, T1 - T2, self.base.tension_s_change(e_s, e_phi, de_s, de_phi))

    def hoop_minus_meridional(self, e_s: Scalar, e_phi: Scalar) -> Scalar:
        T_w, _ = self.base.natural_tension_from_strain(e_s)
        return jnp.where(self.wrinkled, -T_w, self.base.hoop_minus_meridional(e_s, e_phi))


class Relaxed(AbstractMaterial):
    """Pipkin's relaxed law of `base` (docs/model.md, "Wrinkling"): wrinkled where the
    taut hoop tension would be compressive (`T_phi(lam_s, lam_phi) < 0`), taut
    elsewhere. Pointwise evaluations (boundary rows, outputs, checks); the integrator
    holds the law fixed along each step (`Switched`). The tensions are continuous
    across the switch, their derivatives are not.

    **Arguments:**

    - `base`: the (pre-stretched) material's taut law.
    """

    base: AbstractMaterial

    def wrinkled(self, e_s: Scalar, e_phi: Scalar) -> Scalar:
        """Where the law is the wrinkled one (the taut hoop tension is negative)."""
        return self.base.tensions_from_strains(e_s, e_phi)[1] < 0.0

    def _law(self, e_s, e_phi) -> Switched:
        return Switched(self.base, self.wrinkled(e_s, e_phi))

    def strain_energy(self, lam_s: Scalar, lam_phi: Scalar) -> Scalar:
        return self._law(lam_s - 1.0, lam_phi - 1.0).strain_energy(lam_s, lam_phi)

    def tensions(self, lam_s: Scalar, lam_phi: Scalar) -> tuple[Scalar, Scalar]:
        return self.tensions_from_strains(lam_s - 1.0, lam_phi - 1.0)

    def tensions_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar]:
        return self._law(e_s, e_phi).tensions_from_strains(e_s, e_phi)

    def tension_s_derivatives_from_strains(self, e_s: Scalar, e_phi: Scalar) -> tuple[Scalar, Scalar, Scalar]:
        return self._law(e_s, e_phi).tension_s_derivatives_from_strains(e_s, e_phi)

    def hoop_minus_meridional(self, e_s: Scalar, e_phi: Scalar) -> Scalar:
        return self._law(e_s, e_phi).hoop_minus_meridional(e_s, e_phi)

    def tension_s_change(self, e_s: Scalar, e_phi: Scalar, de_s: Scalar, de_phi: Scalar) -> Scalar:
        # Both ends taut: the base law's cancellation-free difference; otherwise the
        # difference of the two relaxed tensions.
        w0 = self.wrinkled(e_s, e_phi)
        w1 = self.wrinkled(e_s + de_s, e_phi + de_phi)
        T1, _ = self.tensions_from_strains(e_s + de_s, e_phi + de_phi)
        T0, _ = self.tensions_from_strains(e_s, e_phi)
        return jnp.where(w0 | w1, T1 - T0, self.base.tension_s_change(e_s, e_phi, de_s, de_phi))

    def natural_tension_from_strain(self, e_s: Scalar) -> tuple[Scalar, Scalar]:
        return self.base.natural_tension_from_strain(e_s)


def natural_hoop_stretch(material: AbstractMaterial, lam_s: Scalar) -> Scalar:
    """The natural hoop stretch `lam_n` of `material` under the meridional stretch
    `lam_s` (the hoop stretch of uniaxial tension, where the taut `T_phi` vanishes;
    `lam_s^(-1/2)` for the neo-Hookean law), by 8 Newton steps. Elementwise."""

    def one(ls):
        def T_phi(lp):
            return material.tensions(ls, lp)[1]

        lp = ls**-0.5
        for _ in range(8):
            lp = lp - T_phi(lp) / jax.grad(T_phi)(lp)
        return lp

    return jnp.vectorize(one)(lam_s)


def prestretched(material: AbstractMaterial, prestretch) -> AbstractMaterial:
    """`material` pre-stretched by `prestretch` (see `Prestretched`)."""
    return Prestretched(material, prestretch)
