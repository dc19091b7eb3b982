"""Degenerate data for the fit (issue 6, item 5): a clear error or a flagged result.

Every degenerate curve must end in a `ValueError` that names the problem, or in a
result with `success=False` and a reason; never in `success=True` with a meaningless
modulus. Degenerate inputs are refused by `check_data` (and the parameter checks)
before anything is solved or traced: the `no_solve` fixture makes any solve fail the
test, which also keeps these tests cheap.

Counts:

- `test_degenerate_data_refused`: 50 degenerate inputs through `fit`, 44 of them also
  through `fit_stiffness` (the other 6 concern `h0` or `E0`): 94 calls, each a
  `ValueError` naming the problem, none reaching the solver.
- `test_degenerate_batch_flags_each_curve`: the 44 curves (each with an all-zero
  companion curve) through `fit_batch`: 88 results with `success=False` and the
  reason, no exception.
- `test_check_data_accepts_what_it_should`: 7 awkward but legitimate curves (noise,
  outliers, a negative force, zero depth with an offset, one depth, extreme scales)
  still accepted by `check_data`.
- `test_cli_degenerate_exit_2`: 18 degenerate CSV files / options for `membrane-jax
  fit`: exit 2 with the reason, no traceback, no solve.
- `test_degenerate_but_determined` (gravity-free closed form, the compiled program
  shared with tests/test_fit.py): 7 degenerate-looking curves that do determine E (one
  point, one depth repeated, every depth twice, noisy non-monotone, one weighted point,
  slightly negative forces at small depth, tiny sigma): each a success with the true
  modulus, the undefined standard error flagged in the message where `dof = 0`.
- slow (deselected by default): two points with a depth offset (`dof = 0`, the LM
  program) and a depth too small for the solver (flagged `success=False`).

Total in the default run: 94 + 88 + 7 + 18 + 7 = 214 cases.
"""

from __future__ import annotations

import contextlib
import io
import math
import warnings

import numpy as np
import pytest
from membrane_jax import _cli, _fit
from membrane_jax._fit import IdentifiabilityError, check_data, fit, fit_batch, fit_stiffness

H0 = 1e-3
DEPTH = np.linspace(0.5e-3, 6e-3, 24)
D3 = np.array([1e-3, 2e-3, 3e-3])
F3 = np.array([0.05, 0.2, 0.45])


@pytest.fixture
def no_solve(monkeypatch):
    """Any forward solve or LM program run fails the test: validation must come first."""

    def forbidden(*args, **kwargs):
        raise AssertionError("the solver was called on degenerate data")

    for name in ("curve_batch", "_sequential_curve", "_lm_program", "_sequences", "_lm_program_batch"):
        monkeypatch.setattr(_fit, name, forbidden)


def case(name, fragment, depth=D3, force=F3, h0_only=False, **kwargs):
    return pytest.param(depth, force, kwargs, fragment, h0_only, id=name)


NAN, INF = math.nan, math.inf
DEGENERATE = [
    # size and shape
    case("no points", "at least 1", [], []),
    case("mismatched lengths", "differ in length", D3, F3[:2]),
    case("sigma length", "sigma has 2 values for 3 points", sigma=[0.1, 0.1]),
    case("weights length", "weights has 4 values for 3 points", weights=[1, 1, 1, 1]),
    case("2-D depth", "one-dimensional", D3[None, :], F3[None, :]),
    case("ragged nested list", "must be numbers", [[1e-3], [2e-3, 3e-3]], F3),
    case("strings", "must be numbers", ["1e-3", "x", "3e-3"], F3),
    case("complex force", "must be numbers", D3, F3 + 1j),
    case("None force", "non-finite", D3, None),
    # too few points / depths for the parameters
    case("one point, depth offset", "at least 2 needed", [1e-3], [0.1], depth_offset=True),
    case("two points at one depth, depth offset", "distinct depth", [2e-3, 2e-3], [0.1, 0.12],
         depth_offset=True),
    case("four points at one depth, depth offset", "distinct depth", [2e-3] * 4,
         [0.1, 0.12, 0.11, 0.1], depth_offset=True),
    case("one weighted point, depth offset", "fewer points with nonzero weight", D3, F3,
         weights=[1, 0, 0], depth_offset=True),
    case("all weights zero", "fewer points with nonzero weight", weights=[0, 0, 0]),
    # non-finite values
    case("NaN depth", "depth has a non-finite value", [1e-3, NAN, 3e-3], F3),
    case("inf depth", "depth has a non-finite value", [1e-3, INF, 3e-3], F3),
    case("NaN force", "force has a non-finite value", D3, [0.05, NAN, 0.45]),
    case("-inf force", "force has a non-finite value", D3, [0.05, -INF, 0.45]),
    case("NaN sigma", "sigma has a non-finite value", sigma=[0.1, NAN, 0.1]),
    case("inf sigma", "sigma has a non-finite value", sigma=INF),
    case("NaN weight", "weights has a non-finite value", weights=[1, NAN, 1]),
    # depths
    case("negative depth", "depth must be > 0", [-1e-3, 2e-3, 3e-3], F3),
    case("zero depth", "depth must be > 0", [0.0, 2e-3, 3e-3], F3),
    case("negative depth, depth offset", "depth must be >= 0", [-1e-3, 2e-3, 3e-3], F3,
         depth_offset=True),
    case("depth in mm", "depth must be <= Re", [1.0, 2.0, 3.0], F3),
    case("depth beyond Re", "depth must be <= Re", [1e-3, 2e-3, 0.06], F3),
    # forces
    case("all-zero force", "zero at every point", D3, [0.0, 0.0, 0.0]),
    case("constant force", "same at every depth", D3, [0.2, 0.2, 0.2]),
    case("all negative (sign convention)", "every force is <= 0", D3, -F3),
    case("mostly negative", "3 of 4 forces are <= 0", [1e-3, 2e-3, 3e-3, 4e-3],
         [-0.2, -0.1, 0.0, 0.3]),
    case("decreasing force", "does not increase with depth", D3, F3[::-1]),
    case("non-monotone, no upward trend", "does not increase with depth",
         [1e-3, 2e-3, 3e-3, 4e-3, 5e-3], [0.4, 0.1, 0.3, 0.2, 0.15]),
    case("force 1e150 N", "outside 1e-100 .. 1e100 N", D3, F3 * 1e150),
    case("force 1e-150 N", "outside 1e-100 .. 1e100 N", D3, F3 * 1e-150),
    # sigma and weights
    case("zero sigma", "sigma must be > 0", sigma=[0.1, 0.0, 0.1]),
    case("negative sigma", "sigma must be > 0", sigma=-0.1),
    case("sigma 1e-200 (1/sigma^2 overflows)", "too extreme", sigma=1e-200),
    case("sigma 1e200 (1/sigma^2 underflows)", "too extreme", sigma=1e200),
    case("sigma far below force scale", "sum(F^2/sigma^2)", D3, F3 * 1e90, sigma=1e-120),
    case("negative weight", "weights must be >= 0", weights=[1, -1, 1]),
    # model parameters and options
    case("unknown contact", "contact must be one of", contact="glued"),
    case("a >= Re", "a must be < Re", a=0.05),
    case("negative rho", "rho must be finite and >= 0", rho=-1.0),
    case("unknown loss", "loss must be 'linear', 'huber' or 'tukey'", loss="cauchy"),
    # options that concern h0 or E (only `fit`)
    case("h0 zero", "h0 must be finite and > 0", h0_only=True, h0=0.0),
    case("h0 NaN", "h0 must be finite and > 0", h0_only=True, h0=NAN),
    case("E and h0 together", "E and h0 cannot be fitted together", h0_only=True, fit_h0=True),
    case("h0 missing", "h0 is required", h0_only=True, h0=None),
    case("E0 negative", "E0 must be finite and > 0", h0_only=True, E0=-1.0),
    case("E0 NaN", "E0 must be finite and > 0", h0_only=True, E0=NAN),
]
BOTH = [p for p in DEGENERATE if not p.values[4]]
assert (len(DEGENERATE), len(BOTH)) == (50, 44)


def call_fit(function, depth, force, kwargs):
    kwargs = dict(kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. "looks like millimetres"
        if function is fit:
            h0 = kwargs.pop("h0", H0)
            return fit(depth, force, h0, **kwargs)
        return fit_stiffness(depth, force, **kwargs)


@pytest.mark.parametrize("function", [fit, fit_stiffness], ids=["fit", "fit_stiffness"])
@pytest.mark.parametrize("depth, force, kwargs, fragment, h0_only", DEGENERATE)
def test_degenerate_data_refused(no_solve, function, depth, force, kwargs, fragment, h0_only):
    if h0_only and function is fit_stiffness:
        pytest.skip("concerns h0, which fit_stiffness does not take")
    with pytest.raises(ValueError) as info:
        call_fit(function, depth, force, kwargs)
    assert fragment in str(info.value), str(info.value)
    if "fit_h0" in kwargs or kwargs.get("h0", H0) is None:
        assert isinstance(info.value, IdentifiabilityError)


def test_degenerate_batch_flags_each_curve(no_solve):
    """`fit_batch` turns each refused curve into `success=False` with the reason."""
    for p in BOTH:
        depth, force, kwargs, fragment, _ = p.values
        kwargs = dict(kwargs)
        sigma = kwargs.pop("sigma", None)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            b = fit_batch([depth, D3], [force, F3 * 0], H0,
                          sigmas=None if sigma is None else [sigma, 1.0], **kwargs)
        assert len(b) == 2 and not b.success.any() and np.isnan(b.E).all(), p.id
        assert b.message[0].startswith("bad input: ") and fragment in b.message[0], (
            p.id, b.message[0])
        assert b.message[1].startswith("bad input: ")


def test_check_data_accepts_what_it_should():
    """The new checks do not refuse real data: noise, outliers, zero depth with offset."""
    rng = np.random.default_rng(0)
    force = 1e-2 * (DEPTH / 1e-3) ** 2
    noisy = force * (1 + 0.3 * rng.standard_normal(DEPTH.size))
    noisy[[2, 9]] = [5.0, -0.01]  # two outliers, one negative
    d, F, w = check_data(DEPTH, noisy)
    assert np.all(w == 1) and d.size == 24
    check_data(np.r_[0.0, DEPTH], np.r_[-1e-4, force], n_params=2, allow_zero_depth=True)
    check_data([3e-3, 3e-3, 3e-3], [0.1, 0.12, 0.11])  # one depth, no offset: determined
    check_data([1e-3, 2e-3], [-0.1, 0.2])  # half the forces positive
    check_data(D3, F3 * 1e100)
    check_data(D3, F3 * 1e-99)
    check_data(D3, F3, sigma=1e-150)


# --------------------------------------------------------------------------- CLI

CLI_CASES = [
    ("one point, --offset", "depth,force\n0.001,0.1\n", ["--offset"], "at least 2 needed"),
    ("one depth, --offset", "depth,force\n0.002,0.1\n0.002,0.12\n", ["--offset"],
     "distinct depth"),
    ("constant force", "depth,force\n0.001,0.2\n0.002,0.2\n0.003,0.2\n", [],
     "same at every depth"),
    ("all-zero force", "depth,force\n0.001,0\n0.002,0\n", [], "zero at every point"),
    ("all negative", "depth,force\n0.001,-0.1\n0.002,-0.2\n", [], "every force is <= 0"),
    ("mostly negative", "depth,force\n0.001,-0.1\n0.002,-0.05\n0.003,0.3\n", [],
     "2 of 3 forces are <= 0"),
    ("decreasing", "depth,force\n0.001,0.3\n0.002,0.2\n0.003,0.1\n", [], "does not increase"),
    ("NaN force", "depth,force\n0.001,0.1\n0.002,nan\n", [],
     "row 2 (line 3), column 'force': 'nan' is not a finite number"),
    ("inf sigma", "depth,force,sigma\n0.001,0.1,inf\n", [],
     "row 1 (line 2), column 'sigma': 'inf' is not a finite number"),
    ("zero sigma", "depth,force,sigma\n0.001,0.1,0.01\n0.002,0.2,0\n", [],
     "row 2 (line 3), column 'sigma': sigma must be > 0"),
    ("negative depth", "depth,force\n0.001,0.1\n-0.002,0.2\n", ["--offset"],
     "row 2 (line 3), column 'depth': depth must be >= 0"),
    ("zero depth without --offset", "depth,force\n0,0.1\n0.002,0.2\n", [],
     "allowed only with --offset"),
    ("depth in mm", "depth,force\n1,0.1\n2,0.2\n", [], "depth must be <= Re"),
    ("force 1e150 N", "depth,force\n0.001,1e150\n0.002,2e150\n", [], "outside 1e-100"),
    ("h0 zero", "depth,force\n0.001,0.1\n0.002,0.4\n", ["--h0", "0"], "h0 must be finite"),
    ("h0 NaN", "depth,force\n0.001,0.1\n0.002,0.4\n", ["--h0", "nan"], "h0 must be finite"),
    ("a >= Re", "depth,force\n0.001,0.1\n0.002,0.4\n", ["--a", "0.06"], "a must be < Re"),
    ("negative rho", "depth,force\n0.001,0.1\n0.002,0.4\n", ["--rho", "-1"], "rho must be"),
]


@pytest.mark.parametrize("name, text, options, fragment", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_degenerate_exit_2(no_solve, tmp_path, name, text, options, fragment):
    path = tmp_path / "curve.csv"
    path.write_text(text)
    argv = ["fit", str(path)] + (["--h0", "1e-3"] if "--h0" not in options else []) + options
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = _cli.main(argv)
    assert code == 2, (code, out.getvalue(), err.getvalue())
    assert "membrane-jax fit: error: " in err.getvalue() and fragment in err.getvalue(), (
        err.getvalue())
    assert "Traceback" not in err.getvalue()


# --------------------------------------------------------------------------- solved


@pytest.fixture(scope="module")
def curve():
    """Noise-free gravity-free stick curve at E = 1 MPa (as in tests/test_fit.py)."""
    import membrane_jax as mj

    return np.asarray(mj.solve(1e6, H0, DEPTH, "stick", rho=0.0).force)


def _noisy_non_monotone(curve):
    rng = np.random.default_rng(3)
    F = curve * (1 + 0.05 * rng.standard_normal(curve.size))
    F[[20, 21]] = F[[21, 20]]  # two readings swapped
    F[10] *= 1.5  # and an outlier
    assert np.sum(np.diff(F) < 0) >= 2  # locally non-monotone, increasing overall
    return DEPTH, F, {}


def _slightly_negative(curve):
    F = curve - 0.005 * curve.max()
    assert F[0] < 0 and F[1] < 0
    return DEPTH, F, {}


DETERMINED = {
    "one point": (lambda c: (DEPTH[-1:], c[-1:], {}), 1e-9, True),
    "one depth repeated": (lambda c: (np.full(4, DEPTH[12]), c[12] * np.array(
        [0.99, 1.01, 1.0, 1.0]), {}), 1e-3, False),
    "every depth twice": (lambda c: (np.repeat(DEPTH[::2], 2), np.repeat(c[::2], 2), {}), 1e-9,
                          False),
    "noisy, locally non-monotone": (_noisy_non_monotone, 0.1, False),
    "one weighted point": (lambda c: (DEPTH, c * np.where(np.arange(24) == 7, 1.0, 3.0),
                                      {"weights": (np.arange(24) == 7).astype(float)}), 1e-9, True),
    "slightly negative forces at small depth": (_slightly_negative, 0.05, False),
    "tiny sigma": (lambda c: (DEPTH, c, {"sigma": 1e-12 * c}), 1e-9, False),
}


@pytest.mark.parametrize("name", list(DETERMINED))
def test_degenerate_but_determined(curve, name):
    make, rel, no_dof = DETERMINED[name]
    depth, force, kwargs = make(curve)
    r = fit(depth, force, H0, rho=0.0, **kwargs)
    assert r.success, r.message
    assert r.E == pytest.approx(1e6, rel=rel)
    if no_dof:
        assert r.dof == 0 and math.isnan(r.E_stderr) and "degrees of freedom" in r.message
        assert all(math.isnan(x) for x in r.E_ci95)
    else:
        assert r.dof > 0 and math.isfinite(r.E_stderr) and 0 <= r.E_stderr < 0.1 * r.E


@pytest.mark.slow
def test_two_points_with_offset_no_dof(curve):
    r = fit(DEPTH[[6, 18]] - 1e-4, curve[[6, 18]], H0, rho=0.0, depth_offset=True)
    assert r.dof == 0
    if r.success:
        assert r.E == pytest.approx(1e6, rel=1e-4) and math.isnan(r.E_stderr)
        assert "degrees of freedom" in r.message
    else:
        assert r.message and math.isnan(r.rms)


@pytest.mark.slow
def test_depth_too_small_for_the_solver_is_flagged():
    r = fit([1e-9], [0.1], H0, rho=0.0)
    assert not r.success and "forward solve failed" in r.message
    assert math.isnan(r.rms)


def test_non_monotone_curve_is_flagged():
    """A V-shaped curve (overall increasing, so it is fitted) carries a warning that
    names the decreasing steps; a monotone curve carries none (rho = 0: closed form)."""
    depth = np.linspace(1e-3, 8e-3, 8)
    clean = fit(depth, 0.05 * depth / 1e-3, h0=1e-3, contact="stick", rho=0.0)
    assert clean.success and "non-monotone" not in clean.message
    force = 0.05 * depth / 1e-3
    force[2] = force[0] * 0.5  # a dip: one decreasing step (index 1 -> 2)
    res = fit(depth, force, h0=1e-3, contact="stick", rho=0.0)
    assert "non-monotone" in res.message and "1 of 7 steps" in res.message
