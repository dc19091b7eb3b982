"""Materials: closed-form neo-Hookean tensions equal autodiff of the strain energy,
Mooney-Rivlin / Gent limits, and the small-strain (plane-stress, nu = 1/2) law."""

from __future__ import annotations

from fractions import Fraction

import jax
import jax.numpy as jnp
import membrane_jax
import numpy as np
import pytest
from membrane_jax import AbstractMaterial, Gent, MooneyRivlin, NeoHookean

STRETCHES = [(1.0, 1.0), (1.2, 0.9), (0.95, 1.3), (2.0, 1.5), (1.0 + 1e-6, 1.0 - 3e-7),
             (3.0, 0.6), (1.05, 1.05)]


class AutodiffNeoHookean(AbstractMaterial):
    """Neo-Hookean through the generic autodiff path (only `strain_energy` defined)."""

    def strain_energy(self, lam_s, lam_phi):
        return NeoHookean().strain_energy(lam_s, lam_phi)


def _closed_form(ls, lp):
    """docs/model.md: T_s = C (ls/lp - 1/(ls lp)^3), T_phi = C (lp/ls - 1/(ls lp)^3)."""
    inv = 1.0 / (ls * lp) ** 3
    return ls / lp - inv, lp / ls - inv


@pytest.mark.parametrize("ls,lp", STRETCHES)
def test_neohookean_closed_form_equals_autodiff(ls, lp):
    ls, lp = jnp.float64(ls), jnp.float64(lp)
    auto = AutodiffNeoHookean()
    nh = NeoHookean()
    T_auto = auto.tensions(ls, lp)
    # AbstractMaterial.tensions via super() on the closed-form class itself
    T_super = super(NeoHookean, nh).tensions(ls, lp)
    T_nh = nh.tensions(ls, lp)
    T_doc = _closed_form(ls, lp)
    for a, b, c, d in zip(T_nh, T_auto, T_super, T_doc, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(a, c, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(a, d, rtol=1e-13, atol=1e-15)
    D_nh = nh.tension_s_derivatives(ls, lp)
    D_auto = auto.tension_s_derivatives(ls, lp)
    D_doc = (
        _closed_form(ls, lp)[0],
        1.0 / lp + 3.0 / (ls**4 * lp**3),
        -ls / lp**2 + 3.0 / (ls**3 * lp**4),
    )
    for a, b, c in zip(D_nh, D_auto, D_doc, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(a, c, rtol=1e-12, atol=1e-14)
    # the ODE Jacobian differentiates the closed forms again: second derivatives agree
    for k in range(2):
        for arg in range(2):
            g_nh = jax.grad(lambda x, y, k=k: nh.tensions(x, y)[k], argnums=arg)(ls, lp)
            g_auto = jax.grad(lambda x, y, k=k: auto.tensions(x, y)[k], argnums=arg)(ls, lp)
            np.testing.assert_allclose(g_nh, g_auto, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("ls,lp", STRETCHES)
def test_mooney_rivlin_and_gent_limits(ls, lp):
    ls, lp = jnp.float64(ls), jnp.float64(lp)
    ref = NeoHookean().tensions(ls, lp)
    for mat, rtol in ((MooneyRivlin(beta=0.0), 1e-13), (Gent(Jm=1e8), 1e-6)):
        got = mat.tensions(ls, lp)
        scale = max(abs(float(ref[0])), abs(float(ref[1])), 1e-12)
        for a, b in zip(got, ref, strict=True):
            assert abs(float(a) - float(b)) <= rtol * scale + 1e-15, (type(mat).__name__, a, b)


@pytest.mark.parametrize("mat", [NeoHookean(), MooneyRivlin(beta=0.3), Gent(Jm=50.0)],
                         ids=lambda m: type(m).__name__)
def test_small_strain_plane_stress(mat):
    """Small strain: T/(E h0) = (e_s + e_phi/2) * 4/3, i.e. T_s/C = 4 e_s + 2 e_phi
    (plane stress, Young's modulus E, Poisson ratio 1/2), for every material."""
    for e_s, e_phi in [(1e-6, 0.0), (0.0, 1e-6), (2e-6, -1e-6), (-1e-6, 3e-6)]:
        T_s, T_phi = mat.tensions(jnp.float64(1.0 + e_s), jnp.float64(1.0 + e_phi))
        np.testing.assert_allclose(T_s, 4 * e_s + 2 * e_phi, rtol=1e-4, atol=1e-10)
        np.testing.assert_allclose(T_phi, 4 * e_phi + 2 * e_s, rtol=1e-4, atol=1e-10)
    T0 = mat.tensions(jnp.float64(1.0), jnp.float64(1.0))
    assert abs(float(T0[0])) < 1e-15 and abs(float(T0[1])) < 1e-15


@pytest.mark.slow
def test_material_is_used_by_solve():
    """A subclass with only `strain_energy` runs through solve (autodiff tensions)
    and matches the closed-form neo-Hookean force (compiles one more program: slow)."""
    args = (1e6, 1e-3, 6e-3, "stick")
    base = membrane_jax.solve(*args, throw=False)
    other = membrane_jax.solve(*args, throw=False, material=AutodiffNeoHookean())
    assert bool(other.success)
    np.testing.assert_allclose(other.force, base.force, rtol=1e-10)


def _exact_neohookean(e_s, e_phi):
    """Neo-Hookean tensions at the strains, in exact rational arithmetic (as floats)."""
    ls, lp = 1 + Fraction(e_s), 1 + Fraction(e_phi)
    inv = 1 / (ls * lp) ** 3
    return float(ls / lp - inv), float(lp / ls - inv)


STRAINS = [(1e-10, 0.0), (0.0, -3e-10), (2.5e-12, -1.25e-12), (-1e-9, 3e-9),
           (7e-7, 1e-7), (1e-13, 1e-13), (0.2, -0.1), (1.0, 0.5), (-0.4, 0.3)]


@pytest.mark.parametrize("e_s,e_phi", STRAINS)
def test_neohookean_tensions_from_strains_full_precision(e_s, e_phi):
    """At strains down to 1e-13 the strain form is accurate to a relative 1e-14 of the
    exact value, or of the strains where the tension itself cancels to second order
    (`T_phi = 4 e_phi + 2 e_s + O(e^2)`, zero at first order for e_s = -2 e_phi).
    `tensions(1 + e_s, 1 + e_phi)` errs by ~1e-16 absolute, i.e. 1e-6 relative at 1e-10."""
    nh = NeoHookean()
    got = nh.tensions_from_strains(jnp.float64(e_s), jnp.float64(e_phi))
    want = _exact_neohookean(e_s, e_phi)
    atol = 1e-14 * (abs(e_s) + abs(e_phi))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(float(g), w, rtol=1e-14, atol=atol)
    T_s, d_s, d_phi = nh.tension_s_derivatives_from_strains(jnp.float64(e_s), jnp.float64(e_phi))
    np.testing.assert_allclose(float(T_s), want[0], rtol=1e-14, atol=atol)
    _, d_s_ref, d_phi_ref = nh.tension_s_derivatives(jnp.float64(1 + e_s), jnp.float64(1 + e_phi))
    np.testing.assert_allclose([d_s, d_phi], [d_s_ref, d_phi_ref], rtol=1e-12)


def test_stretch_form_loses_digits_at_small_strain():
    """The reason for the strain form: from `lam = 1 + 1e-10` the tension is off by
    more than 1e-8 relative (so the check above can fail)."""
    e_s, e_phi = 1e-10, 0.0
    T_s, _ = NeoHookean().tensions(jnp.float64(1 + e_s), jnp.float64(1 + e_phi))
    want, _ = _exact_neohookean(e_s, e_phi)
    assert abs(float(T_s) / want - 1) > 1e-8


@pytest.mark.parametrize("mat", [MooneyRivlin(beta=0.3), Gent(Jm=50.0)],
                         ids=lambda m: type(m).__name__)
def test_generic_tensions_from_strains(mat):
    """The generic strain form is the stretch form at `1 + e` (and its derivatives)."""
    e_s, e_phi = jnp.float64(0.03), jnp.float64(-0.01)
    np.testing.assert_allclose(mat.tensions_from_strains(e_s, e_phi),
                               mat.tensions(1 + e_s, 1 + e_phi), rtol=1e-15)
    np.testing.assert_allclose(mat.tension_s_derivatives_from_strains(e_s, e_phi),
                               mat.tension_s_derivatives(1 + e_s, 1 + e_phi), rtol=1e-15)
