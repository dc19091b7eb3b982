"""Noise models, robust fits, profile and bootstrap intervals, and the contact-law
comparison of `membrane_jax.fit`.

The default tests use gravity-free curves (`rho = 0`): the force is then exactly
proportional to `E h0` (docs/model.md), so every expected value below is computed here
in NumPy from one forward solve at the true modulus, independently of the fit's code
(weighted least squares in closed form, the profile likelihood by bisection). Fits with
gravity and a depth offset run the Levenberg-Marquardt program and are marked slow;
`benchmarks/fit_coverage.py` measures the coverage of the intervals.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from membrane_jax._fit import compare_contacts, fit, format_contacts, t_quantile_975

H0 = 1e-3
E_TRUE = 1e6
DEPTH = np.linspace(0.5e-3, 6e-3, 24)


@pytest.fixture(scope="module")
def truth():
    """Noise-free gravity-free forces at E_TRUE (stick and slip)."""
    import membrane_jax as mj

    return {c: np.asarray(mj.solve(E_TRUE, H0, DEPTH, c, rho=0.0).force) for c in ("stick", "slip")}


def _hc3(r):
    """The HC3 sandwich variance of log E of a gravity-free fit without offset
    (J = dF/dlog E = F there)."""
    w, Fm, res = r.weights, r.fitted_force, r.residuals
    A = float(np.sum(w * Fm**2))
    h = w * Fm**2 / A
    return float(np.sum((w * res * Fm / (1 - h)) ** 2)) / A**2


def noisy(F, rel=0.0, absolute=0.0, seed=0):
    rng = np.random.default_rng(seed)
    return F * (1 + rel * rng.standard_normal(F.size)) + absolute * rng.standard_normal(F.size)


# --------------------------------------------------------------------------- noise models


def test_relative_noise_is_weighted_least_squares_with_model_weights(truth):
    F0 = truth["stick"]
    F = noisy(F0, rel=0.03, seed=1)
    r = fit(DEPTH, F, H0, rho=0.0, noise="relative")
    assert r.success, r.message
    # F_model = s F0 with weights 1/(s F0)^2 at the optimum: s is the mean of F/F0
    # (weights from the model; weights from the data would give another estimate).
    s = float(np.mean(F / F0))
    assert r.E == pytest.approx(E_TRUE * s, rel=1e-9)
    rel_res = F / (s * F0) - 1
    assert r.noise_rel == pytest.approx(math.sqrt(np.sum(rel_res**2) / (F.size - 1)), rel=1e-7)
    model = r.noise_rel**2 / F.size  # var(log E) = s^2 / sum((F0/F0)^2)
    assert (r.E_stderr / r.E) ** 2 == pytest.approx(max(model, _hc3(r)), rel=1e-6)
    assert math.isnan(r.noise_abs) and r.noise == "relative"
    data_weighted = float(np.sum(F0 / F) / np.sum(F0**2 / F**2))  # weights 1/F_data^2
    assert abs(r.E / E_TRUE - data_weighted) > 1e-6


def test_absolute_noise_is_unweighted_least_squares(truth):
    F0 = truth["stick"]
    F = noisy(F0, absolute=0.02 * float(np.max(F0)), seed=2)
    r = fit(DEPTH, F, H0, rho=0.0, noise="absolute")
    assert r.success, r.message
    s = float(F @ F0 / (F0 @ F0))
    assert r.E == pytest.approx(E_TRUE * s, rel=1e-9)
    assert r.noise_abs == pytest.approx(math.sqrt(np.sum((F - s * F0) ** 2) / (F.size - 1)), rel=1e-7)


def test_default_noise_is_mixed(truth):
    F = noisy(truth["stick"], rel=0.02, seed=3)
    assert fit(DEPTH, F, H0, rho=0.0).noise == "mixed"


def test_mixed_noise_estimates_both_scales(truth):
    depth = np.linspace(0.2e-3, 6e-3, 48)
    import membrane_jax as mj

    F0 = np.asarray(mj.solve(E_TRUE, H0, depth, "stick", rho=0.0).force)
    # The two parts are equal at a tenth of the largest force.
    s_rel = 0.03
    s_abs = s_rel * 0.1 * float(np.max(F0))
    errs = []
    for seed in range(4):
        F = noisy(F0, rel=s_rel, absolute=s_abs, seed=seed)
        r = fit(depth, F, H0, rho=0.0, noise="mixed")
        assert r.success, r.message
        errs.append((r.noise_abs / s_abs, r.noise_rel / s_rel, r.E / E_TRUE - 1, r.E_stderr / r.E))
    ratios = np.array(errs)
    # Both scales found within 35 % on each of four 48-point curves, E within 3 stderr.
    assert np.all(np.abs(ratios[:, 0] - 1) < 0.35), ratios
    assert np.all(np.abs(ratios[:, 1] - 1) < 0.35), ratios
    assert np.all(np.abs(ratios[:, 2]) < 3 * ratios[:, 3]), ratios
    # A pure relative noise is found as such: the absolute part is negligible.
    r = fit(depth, noisy(F0, rel=s_rel, seed=7), H0, rho=0.0, noise="mixed")
    assert r.noise_abs < 0.2 * s_rel * float(np.min(F0)) + 1e-3 * s_abs
    assert r.noise_rel == pytest.approx(s_rel, rel=0.3)


def test_sigma_overrides_the_noise_model(truth):
    F0 = truth["stick"]
    F = noisy(F0, rel=0.02, seed=4)
    sigma = 0.02 * F0
    r = fit(DEPTH, F, H0, rho=0.0, sigma=sigma, noise="absolute")
    assert r.noise == "sigma"
    w = 1 / sigma**2
    assert r.E == pytest.approx(E_TRUE * float(np.sum(w * F * F0) / np.sum(w * F0**2)), rel=1e-9)


def test_bad_noise_interval_and_bootstrap_are_refused(truth):
    F = truth["stick"]
    with pytest.raises(ValueError, match="noise must be one of absolute, relative, mixed.*'gaussian'"):
        fit(DEPTH, F, H0, rho=0.0, noise="gaussian")
    with pytest.raises(ValueError, match="interval must be one of wald, profile, bootstrap.*'bayes'"):
        fit(DEPTH, F, H0, rho=0.0, interval="bayes")
    with pytest.raises(ValueError, match="bootstrap must be an integer.*20 to 100000.*5"):
        fit(DEPTH, F, H0, rho=0.0, interval="bootstrap", bootstrap=5)
    with pytest.raises(ValueError, match="max_reweight must be an integer >= 0"):
        fit(DEPTH, F, H0, rho=0.0, max_reweight=-1)


# --------------------------------------------------------------------------- robust


def test_robust_relative_fit_finds_the_outliers_and_converges(truth):
    F0 = truth["stick"]
    F = noisy(F0, rel=0.01, seed=5)
    bad = [6, 17]
    F[6] *= 1.4
    F[17] *= 1.5
    plain = fit(DEPTH, F, H0, rho=0.0, noise="relative")
    robust = fit(DEPTH, F, H0, rho=0.0, noise="relative", loss="huber")
    assert robust.success, robust.message
    assert "converged" in robust.message
    assert set(bad) <= set(robust.outliers) and len(robust.outliers) <= 4
    assert robust.to_dict()["outliers"] == list(robust.outliers)
    assert abs(robust.E / E_TRUE - 1) < 3 * robust.E_stderr / robust.E
    assert abs(robust.E / E_TRUE - 1) < 0.5 * abs(plain.E / E_TRUE - 1)
    # The final weights are the noise weights times Huber's: the outliers keep less
    # than half of their noise weight, most clean points all of it.
    share = robust.robust_weights
    np.testing.assert_allclose(robust.weights, share / robust.fitted_force**2 * robust.weights[0]
                               * robust.fitted_force[0]**2 / share[0], rtol=1e-9)
    assert np.all(share[bad] < 0.5) and np.all(share <= 1.0)
    assert np.median(np.delete(share, bad)) == 1.0


def test_a_reweighting_that_does_not_converge_is_a_failure(truth):
    F0 = truth["stick"]
    F = noisy(F0, rel=0.01, seed=5)
    F[6] *= 1.4
    # No refit allowed: the Huber weights of the least-squares fit still move it.
    r = fit(DEPTH, F, H0, rho=0.0, noise="relative", loss="huber", max_reweight=0)
    assert not r.success
    assert "did not converge in 0 refits" in r.message
    assert math.isnan(r.E_stderr)


# --------------------------------------------------------------------------- intervals


def _profile_bounds(F, g, t):
    """The 95 % profile interval of E for F = E g with unit weights, by bisection:
    RSS(E) - RSS_min = t^2 RSS_min / (n - 1)."""
    E_hat = float(F @ g / (g @ g))
    rss = lambda E: float(np.sum((F - E * g) ** 2))  # noqa: E731
    target = rss(E_hat) * (1 + t**2 / (F.size - 1))
    out = []
    for far in (E_hat * 0.5, E_hat * 1.5):
        lo, hi = E_hat, far
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if rss(mid) < target else (lo, mid)
        out.append(0.5 * (lo + hi))
    return E_hat, out


def test_profile_interval_matches_the_likelihood_by_bisection(truth):
    F0 = truth["stick"]
    F = noisy(F0, absolute=0.05 * float(np.max(F0)), seed=6)
    r = fit(DEPTH, F, H0, rho=0.0, noise="absolute", interval="profile")
    assert r.success, r.message
    E_hat, (lo, hi) = _profile_bounds(F, F0 / E_TRUE, t_quantile_975(F.size - 1))
    assert r.E == pytest.approx(E_hat, rel=1e-9)
    assert r.interval == "profile" and set(r.intervals) == {"wald", "profile"}
    assert r.E_ci95[0] == pytest.approx(lo, rel=1e-5)
    assert r.E_ci95[1] == pytest.approx(hi, rel=1e-5)
    # The model is linear in E, so the profile interval is the symmetric one in E, not
    # the Wald interval (symmetric in log E).
    assert r.E_ci95[0] != pytest.approx(r.intervals["wald"][0], rel=1e-4)


@pytest.mark.slow
def test_bootstrap_interval_is_reproducible_and_near_wald(truth):
    F0 = truth["stick"]
    F = noisy(F0, rel=0.03, seed=8)
    r1 = fit(DEPTH, F, H0, rho=0.0, interval="bootstrap", bootstrap=64, seed=1)
    r2 = fit(DEPTH, F, H0, rho=0.0, interval="bootstrap", bootstrap=64, seed=1)
    r3 = fit(DEPTH, F, H0, rho=0.0, interval="bootstrap", bootstrap=64, seed=2)
    assert r1.success and r1.n_bootstrap == 64
    assert r1.E_ci95 == r2.E_ci95 and r1.E_ci95 != r3.E_ci95
    lo, hi = r1.E_ci95
    wl, wh = r1.intervals["wald"]
    assert lo < r1.E < hi
    assert (hi - lo) == pytest.approx(wh - wl, rel=0.35)


# --------------------------------------------------------------------------- contact law


def test_contact_comparison_prefers_the_true_law_and_admits_ignorance(truth):
    F = noisy(truth["slip"], rel=0.0005, seed=9)
    res = {c: fit(DEPTH, F, H0, contact=c, rho=0.0, noise="relative") for c in ("stick", "slip")}
    cmp = compare_contacts(res)
    assert cmp["best"] == "slip" and "clearly preferred" in cmp["verdict"]
    assert cmp["delta_aic"]["stick"] > 10
    # Gaussian log-likelihood with the ML scale, computed here: relative noise.
    r = res["slip"]
    n = F.size
    v = r.fitted_force**2
    s2 = float(np.sum((F - r.fitted_force) ** 2 / v)) / n
    loglik = -0.5 * (n * math.log(2 * math.pi * s2) + float(np.sum(np.log(v))) + n)
    assert r.log_likelihood == pytest.approx(loglik, rel=1e-9)
    assert r.aic == pytest.approx(2 * 2 - 2 * loglik, rel=1e-9)
    assert "slip is clearly preferred" in format_contacts(res)
    # Very noisy data cannot tell them apart.
    F = noisy(truth["slip"], rel=0.6, seed=10)
    F = np.abs(F)
    res = {c: fit(DEPTH, F, H0, contact=c, rho=0.0) for c in ("stick", "slip")}
    assert "cannot tell" in compare_contacts(res)["verdict"]


# --------------------------------------------------------------------------- gravity, offset


@pytest.mark.slow
def test_robust_relative_offset_fit_with_gravity_recovers_the_truth():
    import membrane_jax as mj

    E, h0, off = 2e5, 1.1e-3, 0.35e-3
    d = np.linspace(0.5e-3, 10e-3, 25)
    F0 = np.asarray(mj.solve(E, h0, d + off, "slip").force)
    F = noisy(F0, rel=0.02, seed=1)
    F[7] *= 1.3
    F[18] *= 0.75
    r = fit(d, F, h0, contact="slip", depth_offset=True, noise="relative", loss="huber", interval="profile")
    assert r.success, r.message
    assert {7, 18} <= set(r.outliers)
    lo, hi = r.E_ci95
    assert lo < E < hi
    assert abs(r.depth_offset - off) < 3 * r.depth_offset_stderr
    assert -1 < r.offset_correlation < 1 and abs(r.offset_correlation) > 0.3


# --------------------------------------------------------------------------- CLI


def _cli(capsys, *argv):
    from membrane_jax._cli import main

    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_noise_robust_and_interval_options(truth, tmp_path, capsys):
    import json

    F = noisy(truth["stick"], rel=0.01, seed=5)
    F[6] *= 1.4
    path = tmp_path / "curve.csv"
    path.write_text("depth,force\n" + "".join(f"{float(d)!r},{float(f)!r}\n" for d, f in zip(DEPTH, F, strict=True)))
    base = ("fit", str(path), "--h0", "1e-3", "--rho", "0")
    code, out, err = _cli(capsys, *base, "--noise", "relative", "--robust", "--interval", "profile", "--json")
    assert code == 0, err
    rec = json.loads(out)
    direct = fit(DEPTH, F, H0, rho=0.0, noise="relative", loss="huber", interval="profile")
    assert rec["noise"] == "relative" and rec["interval"] == "profile"
    assert rec["E"] == pytest.approx(direct.E, rel=1e-12)
    assert rec["E_ci95"] == pytest.approx(list(direct.E_ci95), rel=1e-12)
    assert 6 in rec["outliers"] and 7 in rec["outlier_rows"]  # data row 7 is point 6
    code, out, err = _cli(capsys, *base, "--robust")
    assert code == 0 and "outliers (file rows): " in out and "noise = mixed" in out
    code, out, err = _cli(capsys, *base, "--bootstrap", "5")
    assert code == 2 and "--bootstrap must be 20 to 100000" in err
    code, out, err = _cli(capsys, *base, "--bootstrap", "50", "--interval", "wald")
    assert code == 2 and "give one of them" in err
    code, out, err = _cli(capsys, *base, "--noise", "poisson")
    assert code == 2 and "poisson" in err


def test_noise_models_robust_loss_and_profile_compile_no_program_of_their_own(truth):
    """The options are data for one compiled Levenberg-Marquardt program: after a plain
    fit with a depth offset, fits under every noise model, the Huber loss, the profile
    interval, another tolerance, the other contact laws and without the offset (the
    closed form: its reference is that program's too) compile (or load) nothing new in
    this process."""
    import jax.monitoring

    F = noisy(truth["stick"], rel=0.01, seed=12)
    F[5] *= 1.3
    base = dict(rho=0.0, depth_offset=True)
    assert fit(DEPTH, F, H0, noise="absolute", **base).success
    events = []

    def count(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        for kw in (dict(noise="relative"), dict(noise="mixed"), dict(loss="huber"),
                   dict(noise="relative", loss="huber", interval="profile"), dict(noise="absolute", tol=1e-9),
                   dict(noise="absolute", contact="slip"), dict(noise="absolute", contact="rounded"),
                   dict(noise="absolute", depth_offset=False)):
            r = fit(DEPTH, F, H0, **{**base, **kw})
            assert r.success, (kw, r.message)
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert events == []


def test_tukey_loss_rejects_gross_outliers_that_huber_still_feels(truth):
    F0 = truth["stick"]
    F = noisy(F0, rel=0.01, seed=13)
    bad = [4, 9, 20]
    F[bad] *= [1.5, 1.5, 1.5]
    huber = fit(DEPTH, F, H0, rho=0.0, noise="relative", loss="huber")
    tukey = fit(DEPTH, F, H0, rho=0.0, noise="relative", loss="tukey")
    assert tukey.success, tukey.message
    assert "Tukey bisquare loss: reweighting converged" in tukey.message
    assert set(bad) <= set(tukey.outliers)
    np.testing.assert_array_equal(tukey.robust_weights[bad], 0.0)
    # Without the outliers, relative noise: E = E_TRUE * mean(F / F0) over the rest.
    clean = np.delete(np.arange(F.size), bad)
    expected = E_TRUE * float(np.mean(F[clean] / F0[clean]))
    # Measured in standard errors: the bisquare fit sits within half of one of the
    # clean estimate, the Huber fit (the outliers keep a bounded pull) beyond one.
    se = tukey.E_stderr / tukey.E
    assert abs(tukey.E / expected - 1) < 0.5 * se
    assert abs(huber.E / expected - 1) > 1.0 * se
    assert abs(tukey.E / E_TRUE - 1) < 3 * tukey.E_stderr / tukey.E


def test_wald_variance_is_the_larger_of_model_and_hc3_sandwich(truth):
    """An unweighted fit of relative noise (the wrong noise model): the deepest points'
    scatter is larger than the model assumes; the HC3 sandwich, computed here, sets the
    standard error (and for the right model the model-based variance does)."""
    F0 = truth["stick"]
    F = noisy(F0, rel=0.05, seed=14)
    for noise in ("absolute", "relative"):
        r = fit(DEPTH, F, H0, rho=0.0, noise=noise)
        w, Fm, res = r.weights, r.fitted_force, r.residuals
        A = float(np.sum(w * Fm**2))  # J = dF/dlog E = F without gravity
        model = float(np.sum(w * res**2)) / (F.size - 1) / A
        hc3 = _hc3(r)
        assert (r.E_stderr / r.E) ** 2 == pytest.approx(max(model, hc3), rel=1e-9)
        if noise == "absolute":
            assert hc3 > 1.5 * model


def test_robust_standard_error_is_hubers_m_estimate_covariance(truth):
    """Huber's covariance K^2 s^2 [sum psi^2 / (n - p)] / mean(psi')^2 (J^T W J)^-1,
    recomputed here from the fit's residuals (J = dF/dlog E = F without gravity), and
    BIC - AIC = k (log n - 2)."""
    F0 = truth["stick"]
    F = noisy(F0, rel=0.01, seed=15)
    F[[3, 15]] *= [1.3, 0.75]
    r = fit(DEPTH, F, H0, rho=0.0, noise="relative", loss="huber")
    assert r.success, r.message
    w_noise = r.weights / r.robust_weights
    z = np.sqrt(w_noise) * r.residuals
    s = 1.4826 * float(np.median(np.abs(z - np.median(z))))
    u = z / s
    k = 1.345
    psi, dpsi = np.clip(u, -k, k), (np.abs(u) <= k).astype(float)
    n, p = F.size, 1
    m = float(np.mean(dpsi))
    K = 1 + p / n * float(np.var(dpsi)) / m**2
    var = K**2 * s**2 * float(np.sum(psi**2)) / (n - p) / m**2 / float(np.sum(w_noise * r.fitted_force**2))
    assert (r.E_stderr / r.E) ** 2 == pytest.approx(var, rel=1e-6)
    assert r.noise_rel == pytest.approx(s, rel=1e-9)
    n_par = 2  # log E and the relative scale
    assert r.bic - r.aic == pytest.approx(n_par * (math.log(n) - 2), rel=1e-9)
