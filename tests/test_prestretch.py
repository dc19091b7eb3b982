"""Pre-stretched membranes (docs/model.md, "Pre-stretch"): the forward solve against
values and theory that do not come from this solver.

- The specification's reference forces (SciPy `solve_bvp`, tol 1e-9).
- The small-depth limit: a membrane under the uniform tension `T0 = C (1 - lam^-6)` on
  the liquid, linearised, with the volume constraint, solved here in closed form.
- Exact identities: `prestretch = 1` is the unstretched solver; `dF/dE = F/E` without
  gravity; the first integral; the tension under a stuck punch.
- The derivative with respect to the pre-stretch against central differences.
"""

from __future__ import annotations

import math

import jax
import membrane_jax as mj
import numpy as np
import pytest

A, RE, H0 = 5.5e-3, 0.05, 1e-3


from helpers import BATCH, BATCH_CASES, arrays, batch_solve, default_batch  # noqa: E402

# One default-run batch of pre-stretched cases (stick, `BATCH` lanes with profiles, as
# the other stick batches, so that the compiled programs are shared):
SPEC = [  # docs/model.md, "Pre-stretch": SciPy solve_bvp at tol 1e-9, quoted to 8 digits
    (1.02, 0.5e-3, 0.09794158), (1.02, 6e-3, 2.3285182), (1.1, 0.5e-3, 0.37276929),
    (1.1, 10e-3, 10.427698), (1.0, 6e-3, 1.159684796),
]
SHALLOW = [(rho, lam, d) for rho in (0.0, 1000.0) for lam in (1.01, 1.2) for d in (20e-6, 40e-6)]
# 1 um deep (d/Re = 2e-5): the strains the indentation adds are ~1e-8 against tensions
# ~T0, whose differences must be formed without cancellation.
MICRO = [(1000.0, 1.05, 1e-6), (0.0, 1.5, 1e-6)]
FLAT = (1.05, 2e-3)
TABLE = (
    [dict(E=1e6, h0=H0, depth=d, a=A, Re=RE, rho=1000.0, g=9.81, prestretch=lam) for lam, d, _ in SPEC]
    + [dict(E=1e6, h0=H0, depth=d, a=A, Re=RE, rho=rho, g=9.81, prestretch=lam) for rho, lam, d in SHALLOW]
    + [dict(E=1e6, h0=H0, depth=FLAT[1], a=A, Re=RE, rho=1000.0, g=9.81, prestretch=FLAT[0])]
    + [dict(E=1e6, h0=H0, depth=d, a=A, Re=RE, rho=rho, g=9.81, prestretch=lam) for rho, lam, d in MICRO]
)
I_SPEC, I_SHALLOW, I_FLAT = 0, len(SPEC), len(SPEC) + len(SHALLOW)
I_MICRO = I_FLAT + 1
assert len(TABLE) <= BATCH


@pytest.fixture(scope="module")
def table():
    cases = TABLE + [TABLE[-1]] * (BATCH - len(TABLE))
    x = {k: np.array([c[k] for c in cases]) for k in cases[0]}
    sol = mj.solve(**x, contact="stick", profiles=True, throw=False)
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[: len(TABLE)], sol)


def test_the_specifications_reference_forces(table):
    got = table.force[I_SPEC : I_SPEC + len(SPEC)]
    assert np.all(table.success[I_SPEC : I_SPEC + len(SPEC)])
    np.testing.assert_allclose(got, [F for _, _, F in SPEC], rtol=6e-8)


def test_prestretch_one_is_the_unstretched_solver_bit_for_bit():
    plain = default_batch("stick")
    x = arrays(BATCH_CASES, BATCH)
    one = mj.solve(**x, contact="stick", profiles=True, throw=False, prestretch=np.ones(BATCH))
    n = len(BATCH_CASES)
    for name in ("force", "pressure", "R0", "edge_angle", "edge_tension", "min_hoop_tension", "result"):
        np.testing.assert_array_equal(np.asarray(getattr(one, name))[:n], getattr(plain, name))
    np.testing.assert_array_equal(np.asarray(one.profiles.z)[:n], plain.profiles.z)


def _linear_stiffness(lam, a, G):
    """`F/d` (/ C) of the linearised problem: a membrane under the uniform tension
    `T0 = 1 - lam^-6` (/ C) on the liquid, `T0 lap(z) - G z = -P0` on `a < r < 1`
    (lengths / Re), `z(a) = -d`, `z(1) = 0`, zero volume change
    `int_a^1 r z dr = a^2 d / 2`; `F = 2 pi a T0 z'(a) + pi a^2 (P0 + G d)` (the
    membrane's and the pressure's share at the punch)."""
    from scipy import special

    T0 = 1.0 - lam**-6
    d = 1.0
    if G == 0.0:
        # z = c0 + c1 log r + c2 r^2, P0 = -4 T0 c2.
        f = (lambda r: 1.0, lambda r: math.log(r), lambda r: r * r)
        df = (lambda r: 0.0, lambda r: 1.0 / r, lambda r: 2.0 * r)
        vol = ((1 - a**2) / 2, -0.25 - (a**2 / 2 * math.log(a) - a**2 / 4), (1 - a**4) / 4)
    else:
        k = math.sqrt(G / T0)
        f = (lambda r: 1.0, lambda r: special.k0(k * r), lambda r: special.i0(k * r))
        df = (lambda r: 0.0, lambda r: -k * special.k1(k * r), lambda r: k * special.i1(k * r))
        vol = ((1 - a**2) / 2, (a * special.k1(k * a) - special.k1(k)) / k, (special.i1(k) - a * special.i1(k * a)) / k)
    M = np.array([[fi(a) for fi in f], [fi(1.0) for fi in f], list(vol)])
    c = np.linalg.solve(M, np.array([-d, 0.0, a**2 * d / 2]))
    P0 = G * c[0] if G else -4.0 * T0 * c[2]
    slope = sum(ci * dfi(a) for ci, dfi in zip(c, df, strict=True))
    return 2 * math.pi * a * T0 * slope + math.pi * a**2 * (P0 + G * d)


def test_small_depth_limit_is_the_tensioned_membrane(table):
    # F/d -> k_lin as d -> 0, with a relative error O(d^2) (the force is odd in d: z -> -z,
    # P0 -> -P0 is a symmetry, and the tension changes by O(slope^2)).
    E = 1e6
    C = E * H0 / 3
    F = table.force[I_SHALLOW : I_SHALLOW + len(SHALLOW)]
    err = []
    for (rho, lam, d), f in zip(SHALLOW, F, strict=True):
        k_lin = _linear_stiffness(lam, A / RE, rho * 9.81 * RE**2 / C) * C  # N/m
        err.append(f / d / k_lin - 1.0)
    for i in range(0, len(SHALLOW), 2):  # pairs at 20 and 40 um
        assert abs(err[i]) < 1e-4, err
        assert 3.5 < err[i + 1] / err[i] < 4.5, err  # quadratic in depth
    # At 1 um the linear theory holds to ~(1/20)^2 of its error at 20 um.
    for k, (rho, lam, d) in enumerate(MICRO):
        assert table.success[I_MICRO + k]
        k_lin = _linear_stiffness(lam, A / RE, rho * 9.81 * RE**2 / C) * C
        assert abs(table.force[I_MICRO + k] / d / k_lin - 1.0) < 1e-6


def test_tension_of_the_flat_state_under_a_stuck_punch(table):
    lam, _ = FLAT
    C = 1e6 * H0 / 3
    p = table.profiles
    R = p.R[I_FLAT]
    under = np.isfinite(R) & (R < A * (1 - 1e-12))
    assert under.sum() > 4
    T0 = C * (1 - lam**-6)
    np.testing.assert_allclose(p.T_s[I_FLAT][under], T0, rtol=1e-14)
    np.testing.assert_allclose(p.T_phi[I_FLAT][under], T0, rtol=1e-14)
    # The clamp holds lam_phi = 1 (stretches are measured from the pre-stretched state).
    last = np.flatnonzero(np.isfinite(R))[-1]
    assert abs(float(p.lam_phi[I_FLAT][last]) - 1.0) < 1e-12
    assert np.all(table.first_integral_error[table.success] < 1e-8)


def test_derivatives_dF_dE_is_F_over_E_and_dF_dprestretch_matches_differences():
    def force(E, lam):
        return mj.solve(E=E, h0=H0, depth=4e-3, rho=0.0, prestretch=lam).force

    E, lam = 2e5, 1.1
    dE, dlam = jax.jacfwd(force, argnums=(0, 1))(E, lam)
    F = float(force(E, lam))
    assert abs(float(dE) * E / F - 1.0) < 1e-9  # no gravity: F is proportional to E
    h = 1e-5
    fd = (float(force(E, lam + h)) - float(force(E, lam - h))) / (2 * h)
    assert abs(float(dlam) / fd - 1.0) < 1e-6


def test_scaling_law_with_gravity():
    # F = C Re f(a/Re, d/Re, G, prestretch): the same C (E h0) and G give the same force,
    # and scaling every length by s (rho by 1/s^2, to keep G) scales F by s.
    def force(E, h0, depth, a, Re, rho):
        return float(mj.solve(E=E, h0=h0, depth=depth, a=a, Re=Re, rho=rho, prestretch=1.1).force)

    F = force(2e5, H0, 4e-3, A, RE, 1000.0)
    assert abs(force(4e5, H0 / 2, 4e-3, A, RE, 1000.0) / F - 1) < 1e-11
    s = 2.0
    assert abs(force(2e5, H0, s * 4e-3, s * A, s * RE, 1000.0 / s**2) / (s * F) - 1) < 1e-9


@pytest.mark.parametrize("bad", [0.99, 3.5, float("nan")])
def test_prestretch_out_of_range_is_rejected_by_name(bad):
    with pytest.raises(ValueError, match="prestretch must be finite, >= 1 and <= 3"):
        mj.solve(E=1e6, h0=H0, depth=1e-3, prestretch=bad)


def test_the_prestretch_wraps_every_material():
    from membrane_jax import Gent, MooneyRivlin, NeoHookean
    from membrane_jax._material import Prestretched

    lam = 1.3
    for base in (NeoHookean(), MooneyRivlin(beta=0.3), Gent(Jm=20.0)):
        law = Prestretched(base, lam)
        for ls, lp in ((1.0, 1.0), (1.2, 0.9), (0.95, 1.1)):
            np.testing.assert_allclose(law.tensions(ls, lp), base.tensions(lam * ls, lam * lp), rtol=1e-14)
            T, d_s, d_phi = law.tension_s_derivatives(ls, lp)
            h = 1e-6
            num = (law.tensions(ls + h, lp)[0] - law.tensions(ls - h, lp)[0]) / (2 * h)
            assert abs(float(d_s) - float(num)) < 1e-7 * max(1.0, abs(float(num)))
            # The generic route (autodiff of the energy) gives the same tensions.
            W_s, W_phi = jax.grad(law.strain_energy, argnums=(0, 1))(ls, lp)
            np.testing.assert_allclose((W_s / lp, W_phi / ls), law.tensions(ls, lp), rtol=1e-12)


@pytest.mark.slow
def test_a_prestretched_generic_material_solves():
    # A Mooney-Rivlin membrane with beta = 0 is neo-Hookean: the same forces, through
    # the autodiff tensions (one more program: slow).
    from membrane_jax import MooneyRivlin

    depth = np.array([1e-6, 6e-3])  # 1 um: the tension changes must not cancel
    a = mj.solve(E=1e6, h0=H0, depth=depth, prestretch=1.1, material=MooneyRivlin(beta=0.0))
    b = mj.solve(E=1e6, h0=H0, depth=depth, prestretch=1.1)
    np.testing.assert_allclose(np.asarray(a.force), np.asarray(b.force), rtol=1e-9)


def test_sweep_has_a_prestretch_axis_with_solves_outcomes(table):
    res = mj.sweep(E=1e6, h0=H0, depth=6e-3, prestretch=[1.0, 1.02], progress=False)
    assert res.shape == (2,) and list(res.axes) == ["prestretch"]
    np.testing.assert_allclose(res.force, table.force[[I_SPEC + 4, I_SPEC + 1]], rtol=1e-12)
    header = res.csv_text().splitlines()[0].split(",")
    assert "prestretch" in header


# --------------------------------------------------------------------------- fits

FIT_DEPTH = np.linspace(0.5e-3, 10e-3, 20)


@pytest.fixture(scope="module")
def stretched_curve():
    """A noise-free curve of a pre-stretched membrane (E = 1 MPa, 1.05, water, stick)."""
    sol = mj.solve(E=1e6, h0=H0, depth=FIT_DEPTH, prestretch=1.05)
    return np.asarray(sol.force)


@pytest.mark.slow
def test_fit_with_a_known_prestretch_recovers_E_and_ignoring_it_does_not(stretched_curve):
    r = mj.fit(FIT_DEPTH, stretched_curve, H0, prestretch=1.05)
    assert r.success and abs(r.E / 1e6 - 1) < 1e-7
    assert r.prestretch == 1.05 and r.to_dict()["prestretch"] == 1.05
    wrong = mj.fit(FIT_DEPTH, stretched_curve, H0)  # pre-stretch ignored: E far off
    assert abs(wrong.E / 1e6 - 1) > 0.5


def test_joint_fit_recovers_E_and_prestretch_and_reports_their_correlation(stretched_curve, tmp_path, capsys):
    import json

    from membrane_jax._cli import main

    r = mj.fit(FIT_DEPTH, stretched_curve, H0, fit_prestretch=True)
    assert r.success, r.message
    assert abs(r.E / 1e6 - 1) < 1e-6 and abs(r.prestretch - 1.05) < 1e-7
    assert r.n_params == 2 and -1 < r.correlation < -0.5 and r.condition > 1
    # The CLI: the same fit, JSON keys beside E's.
    path = tmp_path / "curve.csv"
    path.write_text("depth,force\n" + "".join(f"{float(d)!r},{float(f)!r}\n" for d, f in zip(FIT_DEPTH, stretched_curve)))
    assert main(["fit", str(path), "--h0", "1e-3", "--fit-prestretch", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert abs(record["prestretch"] - 1.05) < 1e-7 and abs(record["E"] / 1e6 - 1) < 1e-6
    for key in ("prestretch_stderr", "prestretch_ci95", "correlation", "condition"):
        assert key in record


def test_joint_fit_refuses_data_that_fix_only_the_tension():
    depth = np.linspace(0.05e-3, 0.3e-3, 10)  # shallow: the force is linear in depth
    F = np.asarray(mj.solve(E=1e6, h0=H0, depth=depth, prestretch=1.05).force)
    r = mj.fit(depth, F, H0, fit_prestretch=True)
    assert not r.success
    assert "cannot be separated" in r.message and "prestretch=" in r.message
    assert math.isnan(r.E) and math.isnan(r.prestretch)


# --------------------------------------------------------------------------- solve_bvp

# (contact, prestretch, depth, E, rho[, a]): every law, pre-stretches 1.001-1.5, depths
# 0.1-15 mm, soft and stiff, gravity on and off; the default run checks the first four.
# The fourth, a small punch (a/Re = 0.02) 15 mm deep under a strong pre-stretch, has an
# edge stretch of ~5 and an edge angle of 1.4 rad; its path must not start from a
# rounded-edge problem that has folded (it was once reported `edge_folded`).
REFERENCE_TABLE = [
    ("stick", 1.5, 6e-3, 1e4, 1000.0),
    ("slip", 1.05, 0.1e-3, 1e6, 0.0),
    ("rounded", 1.001, 6e-3, 1e4, 1000.0),
    ("stick", 1.5, 15e-3, 1e6, 0.0, 1e-3),
    ("stick", 1.001, 0.1e-3, 1e6, 0.0),
    ("stick", 1.001, 15e-3, 1e6, 1000.0),
    ("stick", 1.05, 0.1e-3, 1e4, 1000.0),
    ("stick", 1.05, 15e-3, 1e4, 0.0),
    ("stick", 1.5, 15e-3, 1e6, 1000.0),
    ("slip", 1.001, 6e-3, 1e6, 0.0),
    ("slip", 1.001, 15e-3, 1e4, 0.0),
    ("slip", 1.05, 15e-3, 1e6, 1000.0),
    ("slip", 1.5, 0.1e-3, 1e4, 1000.0),
    ("slip", 1.5, 15e-3, 1e4, 0.0),
    ("rounded", 1.001, 15e-3, 1e6, 1000.0),
    ("rounded", 1.05, 0.1e-3, 1e4, 1000.0),
    ("rounded", 1.05, 6e-3, 1e6, 0.0),
    ("rounded", 1.5, 0.1e-3, 1e6, 0.0),
    ("rounded", 1.5, 6e-3, 1e4, 1000.0),
]


def _reference_check(rows):
    from helpers import BATCH_PROFILES
    from reference_scipy import reference_solve

    for contact in ("stick", "slip", "rounded"):
        mine = [r for r in rows if r[0] == contact]
        if not mine:
            continue
        cases = mine + [mine[-1]] * (BATCH - len(mine))
        radius = [r[5] if len(r) > 5 else A for r in cases]
        sol = mj.solve(E=np.array([r[3] for r in cases]), h0=H0, depth=np.array([r[2] for r in cases]),
                       contact=contact, rho=np.array([r[4] for r in cases]), a=np.array(radius),
                       prestretch=np.array([r[1] for r in cases]), profiles=BATCH_PROFILES[contact],
                       throw=False)
        for k, (_, lam, d, E, rho, *_) in enumerate(mine):
            ref = reference_solve(E, H0, d, contact, radius[k], RE, rho, 9.81, tol=1e-10, prestretch=lam)
            assert ref["success"], (contact, lam, d, E, rho)
            assert bool(np.asarray(sol.success)[k]), (contact, lam, d, E, rho)
            for name in ("force", "pressure"):
                got, want = float(np.asarray(getattr(sol, name))[k]), ref[name]
                assert abs(got / want - 1) < 1e-8, (contact, lam, d, E, rho, name, got, want)
            # The edge state too (R0 moves for slip and rounded; stretches from the
            # pre-stretched state).
            for name, key in (("R0", "R0"), ("edge_angle", "alpha0"), ("lam_s0", "lam_s0"), ("lam_phi0", "lam_phi0")):
                got, want = float(np.asarray(getattr(sol, name))[k]), ref[key]
                assert abs(got - want) <= 1e-8 * max(abs(want), 1e-3), (contact, lam, d, E, rho, name, got, want)


def test_matches_solve_bvp_on_every_law():
    _reference_check(REFERENCE_TABLE[:4])


@pytest.mark.slow
def test_matches_solve_bvp_over_the_table():
    _reference_check(REFERENCE_TABLE)


def test_neohookean_tension_change_has_no_cancellation():
    from fractions import Fraction

    from membrane_jax import MooneyRivlin, NeoHookean
    from membrane_jax._material import Prestretched

    def exact_T_s(s, p):
        return s / p - 1 / (s * p) ** 3

    lam = Fraction(21, 20)
    law = Prestretched(NeoHookean(), float(lam))
    for e_s, e_phi, de_s, de_phi in ((1e-9, -2e-9, 3e-9, 1e-9), (0.0, 0.0, 1e-12, -1e-12), (0.1, -0.05, 0.02, 0.01)):
        s, p = lam * (1 + Fraction(e_s)), lam * (1 + Fraction(e_phi))
        want = exact_T_s(s + lam * Fraction(de_s), p + lam * Fraction(de_phi)) - exact_T_s(s, p)
        got = float(law.tension_s_change(e_s, e_phi, de_s, de_phi))
        assert abs(got - float(want)) <= 1e-13 * abs(float(want)), (got, float(want))
        # The generic (autodiff) route of any material: Mooney-Rivlin with beta = 0.
        generic = Prestretched(MooneyRivlin(beta=0.0), float(lam))
        got = float(generic.tension_s_change(e_s, e_phi, de_s, de_phi))
        assert abs(got - float(want)) <= 1e-11 * abs(float(want)), (got, float(want))


@pytest.mark.slow
def test_joint_fit_with_a_depth_offset_and_a_robust_loss(stretched_curve):
    # The contact point 0.2 mm off, one outlier: E, the pre-stretch and the offset recovered.
    shift = 0.2e-3
    F = stretched_curve.copy()
    F[7] *= 1.3
    r = mj.fit(FIT_DEPTH - shift, F, H0, fit_prestretch=True, depth_offset=True, loss="huber")
    assert r.success, r.message
    assert abs(r.E / 1e6 - 1) < 1e-3 and abs(r.prestretch - 1.05) < 1e-3
    assert abs(r.depth_offset - shift) < 1e-6 and r.n_params == 3
