"""The relaxed (tension-field) membrane, `wrinkling="relaxed"` (docs/model.md,
"Wrinkling"): the law itself, and the forward solve against checks that do not come
from this solver.

- The law: the closed neo-Hookean form of the wrinkled tension against the generic
  natural-width root; tensions continuous across the switch; no compression.
- The specification's case (E = 1 kPa, h0 = 1 mm, depth 1 mm, stick, water): the
  relaxed force 3.8 % below the taut one and the wrinkled zone R = 5.7-29 mm, as an
  independent reference found them.
- Exact properties: where the taut solution has `T_phi >= 0` everywhere the relaxed one
  is the same, bit for bit; `r T_s` is constant along a wrinkled zone (tangential
  equilibrium with `T_phi = 0`); the first integral; `min_hoop_tension >= 0`.
- The derivative with respect to `E` against central differences.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import membrane_jax as mj
import numpy as np
import pytest
from membrane_jax._material import AbstractMaterial, MooneyRivlin, NeoHookean, Prestretched, Relaxed

from helpers import BATCH

A, RE, H0 = 5.5e-3, 0.05, 1e-3

# (E, depth, rho, prestretch): the specification's case first, then cases whose taut
# solution is everywhere in hoop tension (no gravity; a stiff membrane), then a soft
# pre-stretched one.
STICK = [(1e3, 1e-3, 1000.0, 1.0), (3e4, 3e-3, 0.0, 1.0), (1e6, 6e-3, 1000.0, 1.0), (1e5, 3e-3, 0.0, 1.0),
         (1e3, 1e-3, 1000.0, 1.002)]
I_SPEC, I_TAUT = 0, (1, 2, 3)


def _batch(cases):
    cases = cases + [cases[-1]] * (BATCH - len(cases))
    E, d, rho, lp = (np.array(v) for v in zip(*cases, strict=True))
    return dict(E=E, h0=H0, depth=d, a=A, Re=RE, rho=rho, g=9.81, prestretch=lp)


def _np(sol, n):
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[:n], sol)


@pytest.fixture(scope="module")
def stick():
    x = _batch(STICK)
    taut = mj.solve(**x, contact="stick", throw=False)
    relaxed = mj.solve(**x, contact="stick", wrinkling="relaxed", profiles=True, throw=False)
    return _np(taut, len(STICK)), _np(relaxed, len(STICK))


# ------------------------------------------------------------------------- the law


def test_wrinkled_tension_closed_form_matches_the_natural_width_root():
    # The generic root forms `1 + e` (accurate to ~1e-16/e); the closed form keeps every
    # digit of a small strain: `T_w = 3 e - 1.5 e^2 + O(e^3)`.
    e = jnp.array([1e-3, 0.05, 0.3, 1.2])
    for law in (NeoHookean(), Prestretched(NeoHookean(), 1.07)):
        T, dT = law.natural_tension_from_strain(e)
        T_root, dT_root = AbstractMaterial.natural_tension_from_strain(law, e)
        np.testing.assert_allclose(T, T_root, rtol=1e-12)
        np.testing.assert_allclose(dT, dT_root, rtol=1e-12)
    ls = 1.0 + np.asarray(e)
    np.testing.assert_allclose(NeoHookean().natural_tension_from_strain(e)[0], ls**1.5 - ls**-1.5, rtol=1e-13)
    tiny = 1e-9
    np.testing.assert_allclose(NeoHookean().natural_tension_from_strain(jnp.array(tiny))[0],
                               3 * tiny - 1.5 * tiny**2, rtol=1e-15)


def test_relaxed_law_is_continuous_and_never_compressive():
    for base in (NeoHookean(), MooneyRivlin(0.3), Prestretched(NeoHookean(), 1.05)):
        law = Relaxed(base)
        e_s = jnp.array([0.01, 0.2, 0.6])
        # The natural hoop strain: the taut T_phi vanishes there.
        e_n = mj._material.natural_hoop_stretch(base, 1.0 + e_s) - 1.0
        np.testing.assert_allclose(base.tensions_from_strains(e_s, e_n)[1], 0.0, atol=1e-12)
        for side in (-1e-7, 1e-7):
            T_s, T_phi = law.tensions_from_strains(e_s, e_n + side)
            T_taut = base.tensions_from_strains(e_s, e_n)[0]
            np.testing.assert_allclose(T_s, T_taut, rtol=1e-5)
            np.testing.assert_allclose(T_phi, 0.0, atol=1e-5)
        grid_s, grid_p = jnp.meshgrid(jnp.linspace(0.0, 0.5, 11), jnp.linspace(-0.4, 0.3, 15))
        _, T_phi = law.tensions_from_strains(grid_s, grid_p)
        assert float(jnp.min(T_phi)) >= 0.0
        # The relaxed energy: the base law's where taut, uniaxial tension's where wrinkled
        # (independent of the hoop stretch there), continuous across the switch.
        ls, ln = 1.2, float(mj._material.natural_hoop_stretch(base, jnp.asarray(1.2)))
        W_taut = float(base.strain_energy(ls, 1.1))
        np.testing.assert_allclose(float(law.strain_energy(ls, 1.1)), W_taut, rtol=1e-14)
        wrinkled = [float(law.strain_energy(ls, ln - dp)) for dp in (1e-9, 0.05, 0.2)]
        np.testing.assert_allclose(wrinkled, float(base.strain_energy(ls, ln)), rtol=1e-12)


# ------------------------------------------------------------------------- solves


def test_specification_case_force_and_zone(stick):
    """The issue's independent reference: relaxed force 3.8 % below the taut one,
    wrinkled zone R ~ 5.7-29 mm of the 50 mm membrane (figures as quoted, rounded)."""
    taut, relaxed = stick
    assert taut.success[I_SPEC] and relaxed.success[I_SPEC]
    assert taut.min_hoop_tension[I_SPEC] < 0.0 and taut.wrinkled[I_SPEC]
    change = relaxed.force[I_SPEC] / taut.force[I_SPEC] - 1.0
    assert -0.0385 < change < -0.0375
    assert relaxed.n_wrinkled_zones[I_SPEC] == 1 and relaxed.wrinkled[I_SPEC]
    start, end = relaxed.wrinkled_zones[I_SPEC, 0]
    assert abs(start - 5.7e-3) < 0.05e-3 and abs(end - 29e-3) < 0.5e-3
    assert np.all(np.isnan(relaxed.wrinkled_zones[I_SPEC, 1:]))


def test_relaxed_equals_taut_bit_for_bit_where_nothing_is_compressed(stick):
    taut, relaxed = stick
    for i in I_TAUT:
        assert taut.success[i] and taut.min_hoop_tension[i] >= 0.0
        for name in ("force", "force_membrane", "pressure", "R0", "edge_angle", "edge_tension",
                     "min_hoop_tension", "first_integral_error"):
            assert getattr(relaxed, name)[i] == getattr(taut, name)[i], name
        assert relaxed.n_wrinkled_zones[i] == 0 and not relaxed.wrinkled[i]


def test_relaxed_solutions_are_tension_field_solutions(stick):
    """`min_hoop_tension >= 0`, the first integral to the taut solutions' tolerance, and
    `r T_s` constant inside each wrinkled zone, where `T_phi = 0`."""
    taut, relaxed = stick
    assert np.all(relaxed.success)
    assert np.all(relaxed.min_hoop_tension >= 0.0)
    assert np.all(relaxed.first_integral_error < 1e-8)
    p = relaxed.profiles
    for i in np.flatnonzero(relaxed.n_wrinkled_zones):
        R, rT = p.R[i], p.r[i] * p.T_s[i]
        for start, end in relaxed.wrinkled_zones[i][: relaxed.n_wrinkled_zones[i]]:
            inside = (R > start + 1e-4) & (R < end - 1e-4)
            assert inside.sum() > 5
            np.testing.assert_allclose(rT[inside], np.median(rT[inside]), rtol=1e-8)
            assert np.all(p.T_phi[i][inside] == 0.0) and np.all(p.wrinkle[i][inside] > 0.0)
        outside = (R < relaxed.wrinkled_zones[i, 0, 0] - 1e-4) & np.isfinite(R)
        assert np.all(p.wrinkle[i][outside] == 0.0)
    assert relaxed.force[-1] < taut.force[-1]  # the soft pre-stretched case wrinkles too


@pytest.fixture(scope="module")
def other_laws():
    """Slip and rounded edges on the specification's case, taut and relaxed."""
    x = _batch(STICK[:1])
    return {contact: tuple(_np(mj.solve(**x, contact=contact, wrinkling=w, throw=False), 1) for w in ("taut", "relaxed"))
            for contact in ("slip", "rounded")}


def test_relaxed_other_contact_laws(other_laws):
    """Each wrinkles, loses force against its taut solution, and meets the checks."""
    for taut, relaxed in other_laws.values():
        assert relaxed.success[0] and taut.min_hoop_tension[0] < 0.0
        assert relaxed.n_wrinkled_zones[0] >= 1 and relaxed.min_hoop_tension[0] >= 0.0
        assert 0.9 * taut.force[0] < relaxed.force[0] < taut.force[0]
        assert relaxed.first_integral_error[0] < 1e-8


def test_relaxed_matches_solve_bvp(stick, other_laws):
    """Against SciPy `solve_bvp` with the relaxed law built in (tests/reference_scipy.py:
    collocation on the domain split at the switch points, tol 1e-8, whose own error is
    ~3e-13 on these cases): force and the switch radii."""
    from reference_scipy import reference_solve

    E, d, rho, lp = STICK[I_SPEC]
    solved = {"stick": stick[1], **{c: relaxed for c, (_, relaxed) in other_laws.items()}}
    for contact, sol in solved.items():
        i = I_SPEC if contact == "stick" else 0
        ref = reference_solve(E, H0, d, contact, a=A, Re=RE, rho=rho, tol=1e-8, prestretch=lp, wrinkling="relaxed")
        assert ref["success"], contact
        np.testing.assert_allclose(sol.force[i], ref["force"], rtol=1e-9, err_msg=contact)
        zone = sol.wrinkled_zones[i, 0]
        np.testing.assert_allclose(zone, np.sort(ref["switch_R"])[:2], rtol=1e-7, err_msg=contact)


def test_relaxed_gradient_matches_central_differences():
    """`jax.grad` of the relaxed force with respect to `E` (the implicit derivative at
    the root), on a batch of the module's cases that share one mesh (the specification's
    case and the pre-stretched one: the fixture's compiled programs, and one program for
    the derivative)."""
    x = _batch([STICK[I_SPEC], STICK[-1]])
    E = x.pop("E")

    def force(E):
        return mj.solve(E=E, **x, contact="stick", wrinkling="relaxed").force

    grad = np.asarray(jax.grad(lambda E: force(E)[I_SPEC])(jnp.asarray(E)))
    h = 1e-4 * E[I_SPEC]
    up, down = (np.asarray(force(E + s * h * (np.arange(E.size) == I_SPEC)))[I_SPEC] for s in (1.0, -1.0))
    np.testing.assert_allclose(grad[I_SPEC], (up - down) / (2 * h), rtol=1e-6)
    assert np.all(grad[np.arange(E.size) != I_SPEC] == 0.0)


def test_bad_wrinkling_is_rejected():
    with pytest.raises(ValueError, match="wrinkling"):
        mj.solve(1e6, 1e-3, 1e-3, wrinkling="wrinkly")


def test_wrinkling_figure_is_drawn(tmp_path):
    """The map of `membrane-jax figures` from given numbers (the solves are the tests'
    above): a PNG, and a clear error when its data are missing."""
    from membrane_jax import _plot

    E, depth = np.logspace(3, 7, 3), np.logspace(-4, -2, 4)
    diff = np.outer(1.0 / E, depth) * 1e4
    diff[0, 0] = np.nan
    data = _plot.PaperData(E_values=E, depths=depth, force_depths=depth, params=dict(_plot.PAPER), contacts={},
                           solve_seconds={})
    with pytest.raises(ValueError, match="wrinkling"):
        _plot.make_figures(data, str(tmp_path), ["wrinkling"])
    data.wrinkling = dict(E=E, depth=depth, diff=diff, compressive=diff > 1e-3, zones=(diff > 1e-3).astype(int),
                          contact="stick", seconds=0.0)
    (path,) = _plot.make_figures(data, str(tmp_path), ["wrinkling"])
    with open(path, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_sweep_and_fit_with_the_relaxed_law():
    """`sweep` passes the law to `solve` (same numbers); `fit(wrinkling="relaxed")`
    recovers the modulus of a relaxed curve that the taut law misreads."""
    d = np.linspace(0.5e-3, 5e-3, 10)
    sol = mj.solve(2e3, H0, d, "stick", wrinkling="relaxed")
    assert np.all(np.asarray(sol.n_wrinkled_zones) > 0)
    study = mj.sweep(E=2e3, h0=H0, depth=d, wrinkling="relaxed")
    np.testing.assert_array_equal(study.force, np.asarray(sol.force))
    F = np.asarray(sol.force)
    relaxed = mj.fit(d, F, H0, wrinkling="relaxed", noise="absolute")
    assert relaxed.success and relaxed.wrinkling == "relaxed"
    np.testing.assert_allclose(relaxed.E, 2e3, rtol=1e-6)
    taut = mj.fit(d, F, H0, noise="relative")
    assert taut.success and abs(taut.E / 2e3 - 1.0) > 0.05


@pytest.mark.slow
def test_relaxed_under_jit_matches_the_concrete_call():
    """Traced inputs run the relaxed law on one mesh directly (no taut pass first)."""
    kw = dict(h0=H0, depth=1e-3, contact="stick", wrinkling="relaxed", n_segments=64, throw=False)
    concrete = mj.solve(E=1e3, **kw)
    traced = jax.jit(lambda E: mj.solve(E=E, **kw).force)(1e3)
    assert bool(concrete.success)
    np.testing.assert_allclose(float(traced), float(concrete.force), rtol=1e-10)
