"""Inverse problem: fitting E to force-depth data (membrane_jax._fit and `fit` CLI).

Cost: every distinct solve configuration compiles an XLA program (tens of seconds on a
loaded 2-core machine). The default run therefore uses only gravity-free data
(`rho = 0`), where the scaling law makes the fit exact in closed form after one
reference solve, with 24 depths (the fit's padding bucket) and the same 16-segment
program for data and fit. Everything that runs the Levenberg-Marquardt program
(gravity, depth offset, cold starts off by 10x) is marked slow.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from membrane_jax import _cli
from membrane_jax._fit import (
    IdentifiabilityError,
    check_data,
    fit,
    fit_batch,
    fit_contacts,
    fit_stiffness,
    plot_fit,
    t_quantile_975,
)

H0 = 1e-3
DEPTH = np.linspace(0.5e-3, 6e-3, 24)


def forward(E, contact="stick", rho=0.0, depth=DEPTH, n_segments=None):
    import membrane_jax as mj

    kw = {} if n_segments is None else {"n_segments": n_segments}
    return np.asarray(mj.solve(E, H0, depth, contact, rho=rho, **kw).force)


@pytest.fixture(scope="module")
def curves():
    """Noise-free gravity-free curves at E = 1 MPa (F is proportional to E)."""
    return {c: forward(1e6, c) for c in ("stick", "slip")}


# --------------------------------------------------------------------------- pure


def test_t_quantile_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for dof in [1, 2, 5, 10, 29, 30, 31, 40, 100, 1000]:
        assert t_quantile_975(dof) == pytest.approx(stats.t.ppf(0.975, dof), rel=2e-7)
    assert math.isnan(t_quantile_975(0))


def test_joint_E_h0_refused():
    with pytest.raises(IdentifiabilityError, match="E\\*h0"):
        fit(DEPTH, np.ones_like(DEPTH), H0, fit_h0=True)
    with pytest.raises(IdentifiabilityError, match="fit_stiffness"):
        fit(DEPTH, np.ones_like(DEPTH), None)


@pytest.mark.parametrize(
    "depth, force, fragment",
    [
        ([1e-3], [0.1, 0.2], "differ in length"),
        ([1e-3, np.nan], [0.1, 0.2], "non-finite"),
        ([1e-3, 2e-3], [0.1, np.nan], "non-finite"),
        ([-1e-3, 2e-3], [0.1, 0.2], "depth must be > 0"),
        ([0.0, 2e-3], [0.1, 0.2], "depth must be > 0"),
        ([1e-3, 2e-3], [0.0, 0.0], "zero at every point"),
        ([1e-3, 2e-3], [-0.1, -0.2], "<= 0"),
        ([1e-3, 2e-3], [0.3, 0.3], "same at every depth"),
        ([], [], "at least 1"),
        (["a", 1e-3], [0.1, 0.2], "must be numbers"),
    ],
)
def test_bad_data_refused(depth, force, fragment):
    with pytest.raises(ValueError, match=fragment):
        fit(depth, force, H0)


def test_fewer_points_than_parameters():
    with pytest.raises(ValueError, match="parameter"):
        check_data([1e-3], [0.1], n_params=2)
    with pytest.raises(ValueError, match="sigma must be > 0"):
        check_data([1e-3, 2e-3], [0.1, 0.2], sigma=[0.1, 0.0])


# --------------------------------------------------------------------------- gravity-free


@pytest.mark.parametrize("contact", ["stick", "slip"])
@pytest.mark.parametrize("E", [1e4, 1e5, 1e6, 1e7])
def test_noise_free_recovery_no_gravity(curves, contact, E):
    F = curves[contact] * (E / 1e6)
    r = fit(DEPTH, F, H0, contact, rho=0.0)
    assert r.success, r.message
    assert r.E == pytest.approx(E, rel=1e-6)
    assert r.stiffness == pytest.approx(E * H0, rel=1e-6)
    assert r.rms < 1e-8 * np.max(F)
    assert r.E_ci95[0] <= r.E <= r.E_ci95[1]


def test_single_point_fits_without_stderr(curves):
    r = fit(DEPTH[-1:], curves["stick"][-1:], H0, rho=0.0)
    assert r.success
    assert r.E == pytest.approx(1e6, rel=1e-6)
    assert math.isnan(r.E_stderr) and "degrees of freedom" in r.message


def test_stiffness_without_h0(curves):
    r = fit_stiffness(DEPTH, curves["stick"] * 2.0, rho=0.0)
    assert r.success and r.h0 is None and math.isnan(r.E)
    assert r.stiffness == pytest.approx(2e6 * H0, rel=1e-6)


def test_both_contacts_side_by_side(curves):
    res = fit_contacts(DEPTH, curves["slip"], H0, rho=0.0)
    assert set(res) == {"stick", "slip"}
    assert res["slip"].E == pytest.approx(1e6, rel=1e-6)
    # stick is stiffer: the same force needs a smaller modulus, with a worse fit
    assert res["stick"].E < res["slip"].E and res["stick"].rms > res["slip"].rms


def _coverage(curve, seeds, noise=0.02, E=1e6, **kw):
    hits, errs = 0, []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        F = curve * (1 + noise * rng.standard_normal(curve.size))
        # 2 % relative noise: per-point sigma proportional to the force (relative
        # sigmas; the overall scale comes from the residual variance)
        r = fit(DEPTH, F, H0, sigma=curve, **kw)
        assert r.success, r.message
        hits += r.E_ci95[0] <= E <= r.E_ci95[1]
        errs.append((r.E - E) / r.E_stderr)
    return hits / len(seeds), np.asarray(errs)


def test_interval_coverage_no_gravity_20_seeds(curves):
    rate, z = _coverage(curves["stick"], range(20), rho=0.0)
    # 20 trials at p = 0.95: P(fewer than 16 hits) ~ 1.6 %
    assert rate >= 0.8
    assert 0.5 < np.std(z) < 1.6


@pytest.mark.slow
def test_interval_coverage_no_gravity_400_seeds(curves):
    rate, z = _coverage(curves["stick"], range(400), rho=0.0)
    assert 0.92 <= rate <= 0.98
    assert np.std(z) == pytest.approx(1.0, abs=0.1)


def test_huber_resists_outliers(curves):
    rng = np.random.default_rng(1)
    F = curves["stick"] * (1 + 0.01 * rng.standard_normal(DEPTH.size))
    F[[3, 11, 17]] *= [3.0, 0.3, 2.0]
    plain = fit(DEPTH, F, H0, rho=0.0)
    robust = fit(DEPTH, F, H0, rho=0.0, loss="huber")
    assert robust.success, robust.message
    assert abs(robust.E / 1e6 - 1) < 0.02
    assert abs(plain.E / 1e6 - 1) > 3 * abs(robust.E / 1e6 - 1)
    assert robust.robust_weights[11] < 0.2 and robust.robust_weights[0] > 0.99


def test_sigma_and_zero_weight(curves):
    F = curves["stick"].copy()
    F[5] *= 5.0
    w = np.ones_like(F)
    w[5] = 0.0
    r = fit(DEPTH, F, H0, rho=0.0, weights=w)
    assert r.E == pytest.approx(1e6, rel=1e-6) and r.n_points == DEPTH.size - 1
    r = fit(DEPTH, curves["stick"], H0, rho=0.0, sigma=0.01 * curves["stick"], absolute_sigma=True)
    assert r.E_stderr > 0


# Slow: 126 s measured in a 2-worker run, most of it compilation.
@pytest.mark.slow
def test_batch_each_with_own_success(curves):
    rng = np.random.default_rng(11)
    noisy = curves["stick"] * (1 + 0.02 * rng.standard_normal(DEPTH.size))
    forces = [curves["stick"] * s for s in (0.5, 1.0, 2.0)] + [np.zeros(DEPTH.size), noisy]
    b = fit_batch([DEPTH] * 5, forces, H0, rho=0.0, vectorize=True)
    assert list(b.success) == [True, True, True, False, True]
    assert np.allclose(b.E[:3], [5e5, 1e6, 2e6], rtol=1e-6)
    assert "zero at every point" in b.message[3]
    # The vmap-ed batch and the one-by-one loop give the same fits (the
    # standard errors compared on the noisy curve: on noise-free data they measure
    # only the forward solves' ~1e-11 noise).
    loop = fit_batch([DEPTH] * 5, forces, H0, rho=0.0, vectorize=False)
    assert list(loop.success) == list(b.success)
    ok = b.success
    np.testing.assert_allclose(b.E[ok], loop.E[ok], rtol=1e-12)
    np.testing.assert_allclose(b.E_stderr[4], loop.E_stderr[4], rtol=1e-8)
    np.testing.assert_allclose(b.E_ci95[4], loop.E_ci95[4], rtol=1e-8)


def test_plot_written(curves, tmp_path):
    pytest.importorskip("matplotlib")
    res = fit_contacts(DEPTH, curves["stick"], H0, rho=0.0)
    out = tmp_path / "fit.png"
    plot_fit(res, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- CLI


def _csv(tmp_path, depth, force, sigma=None, name="curve.csv"):
    lines = ["depth,force" + (",sigma" if sigma is not None else "")]
    for i, (d, f) in enumerate(zip(depth, force, strict=True)):
        tail = f",{float(sigma[i])!r}" if sigma is not None else ""
        lines.append(f"{float(d)!r},{float(f)!r}" + tail)
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_json(curves, tmp_path, capsys):
    path = _csv(tmp_path, DEPTH, curves["stick"] * 3.0)
    png = tmp_path / "p.png"
    code = _cli.main(["fit", str(path), "--h0", "1e-3", "--rho", "0", "--json", "--plot", str(png)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    out = json.loads(captured.out)
    assert {"E", "E_stderr", "E_ci95", "rms", "n_points", "success", "message"} <= set(out)
    assert out["E"] == pytest.approx(3e6, rel=1e-6) and out["n_points"] == DEPTH.size
    assert out["success"] is True and len(out["E_ci95"]) == 2
    assert png.exists()


def test_cli_report_both_contacts(curves, tmp_path, capsys):
    path = _csv(tmp_path, DEPTH, curves["slip"])
    code = _cli.main(["fit", str(path), "--h0", "1e-3", "--rho", "0", "--contact", "both"])
    text = capsys.readouterr().out
    assert code == 0 and "stick" in text and "slip" in text and "E " in text


def test_cli_without_h0_fits_stiffness(curves, tmp_path, capsys):
    path = _csv(tmp_path, DEPTH, curves["stick"])
    code = _cli.main(["fit", str(path), "--rho", "0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["E"] is None
    assert out["stiffness"] == pytest.approx(1e3, rel=1e-6)


@pytest.mark.parametrize(
    "text, fragment",
    [
        (
            "depth,force\n0.001,0.1\n0.002,abc\n",
            "row 2 (line 3), column 'force': 'abc' is not a number",
        ),
        ("depth,force\n-0.001,0.1\n0.002,0.2\n", "depth must be > 0"),
        ("depth,force\n0.001,0\n0.002,0\n", "zero at every point"),
        ("depth\n0.001\n", "no 'force' column"),
        ("depth,force\n", "no data rows"),
        ("", "empty file"),
        ("depth,force,sigma\n0.001,0.1,0\n0.002,0.2,1\n", "sigma must be > 0"),
    ],
)
def test_cli_bad_data_exit_2(tmp_path, capsys, text, fragment):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    code = _cli.main(["fit", str(path), "--h0", "1e-3"])
    err = capsys.readouterr().err
    assert code == 2 and fragment in err


def test_cli_offset_needs_two_points(tmp_path, capsys):
    path = tmp_path / "one.csv"
    path.write_text("depth,force\n0.001,0.1\n")
    assert _cli.main(["fit", str(path), "--h0", "1e-3", "--offset"]) == 2
    assert "parameter" in capsys.readouterr().err


# --------------------------------------------------------------------------- slow (LM)


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["stick", "slip"])
@pytest.mark.parametrize("E", [1e4, 1e5, 1e6, 1e7])
def test_noise_free_recovery_with_gravity(contact, E):
    F = forward(E, contact, rho=1000.0, n_segments=None)
    r = fit(DEPTH, F, H0, contact, rho=1000.0)
    assert r.success, r.message
    assert r.E == pytest.approx(E, rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("factor", [10.0, 0.1])
def test_cold_start_off_by_10x(factor):
    F = forward(1e6, rho=1000.0)
    r = fit(DEPTH, F, H0, rho=1000.0, E0=1e6 * factor)
    assert r.success, r.message
    assert r.E == pytest.approx(1e6, rel=1e-6)


@pytest.mark.slow
def test_depth_offset_recovered():
    delta = 2e-4
    F = forward(1e6, rho=0.0)
    r = fit(DEPTH - delta, F, H0, rho=0.0, depth_offset=True)
    assert r.success, r.message
    assert r.E == pytest.approx(1e6, rel=1e-5)
    assert r.depth_offset == pytest.approx(delta, rel=1e-4)


@pytest.mark.slow
def test_interval_coverage_with_gravity():
    curve = forward(1e6, rho=1000.0)
    rate, _ = _coverage(curve, range(60), rho=1000.0)
    assert rate >= 0.85
