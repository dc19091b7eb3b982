"""Inverse problem: fit Young's modulus to a measured force-depth curve.

Data flow:

1. The data are checked in NumPy (`check_data`) before anything is traced.
2. Cold start from the scaling law (docs/model.md): without gravity `F` is exactly
   proportional to `E h0`, so one solve at a reference modulus with `rho g = 0`
   gives `E_guess = E_ref * argmin_s |F_data - s F_ref|` in closed form. With
   `rho g = 0` and no depth offset this *is* the least-squares optimum and no further
   solve is needed; with gravity it is a guess within a factor of a few.
3. Otherwise (gravity, or a depth offset) an optimistix Levenberg-Marquardt fit of
   `log E` (and optionally the offset) in one jitted program. With gravity the start
   point comes from a gravity-free reference at `_GUESS_POINTS` depths (padded to the
   data's bucket, so that it runs the fit's program) and its
   derivative in `G`: to first order `F = E A + B` with `B` independent of `E`, a
   linear least-squares guess (measured 0.7 % from the optimum on the paper's case).
   The roots of every point at the start point, each from the cold start, are the
   *anchor*: every later evaluation solves all points as one batch by the core's
   driver, each started from the root of the anchor's point nearest in depth, moved
   along its tangent `dx/d(delta, G, prestretch)` where that point is near (a Newton
   solve or two; a fitted depth offset shifts every point towards its neighbour's
   depth), cold elsewhere; a warm-started point keeps its anchor's scales, and the
   cold-start guess is computed only when a point needs it. Within a Levenberg-Marquardt
   run the anchor is the last accepted point's roots (`LastAccepted`). The Jacobian
   `dF/dtheta` is the implicit derivative at each root, through the factors of the last
   Newton step's Jacobian (`_core.root_with_factors`, ~3e-6 relative), never from
   unrolled iterations. The
   point where the fit stops is re-verified with `solve`'s dense checks. The number
   of shooting segments is chosen once from concrete values and re-checked after
   convergence (a softer fitted modulus may need more). The reference and the anchor
   are computed by the LM program itself with no parameter free (one evaluation, from
   an anchor marked failed: `cold_anchor`), and which parameters are fitted, the
   contact law, the tolerance and the pre-stretch are data: a fit compiles one large
   program per mesh, shared by every fit, profile and sequence on that mesh and number
   of points, under every contact law.
4. Noise model and loss (`_reweighted`): with relative or mixed noise, or the Huber
   loss, the fit is repeated with weights from the model's forces at the last estimate
   (and Huber's weights of the standardized residuals), each refit started from the
   last one's roots, until no parameter moves by more than 1 % of its standard error;
   a reweighting that does not settle is a failure.
5. Uncertainty: `cov = s^2 (J^T W J)^-1` at the optimum (`s^2` the weighted residual
   variance, or 1 with `absolute_sigma=True`; Huber's M-estimate covariance for the
   robust loss), the 95 % interval from the Student t quantile on `n - p` degrees of
   freedom, taken on `log E` (so it stays positive). On request the profile-likelihood
   interval (fits with `E` held, through the same compiled program: which parameters
   are free is data) or a bootstrap percentile interval (replicates in one `vmap`-ed
   program). docs/fitting.md has the statistics.

Force data identify only `E h0` (docs/model.md): `fit` needs `h0`; `fit_stiffness` fits
the membrane stiffness `E h0` (N/m) when `h0` is unknown; a joint `E`+`h0` fit is
refused with that explanation.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
import os
import warnings
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import _core, _programs, _validate
from ._curves import CURVES, CurveOutput, curve_batch, curve_check, make_config, segments_for
from ._solution import RESULTS

__all__ = [
    "FitResult",
    "FitBatch",
    "IdentifiabilityError",
    "fit",
    "fit_stiffness",
    "fit_contacts",
    "compare_contacts",
    "fit_batch",
    "plot_fit",
    "check_data",
    "t_quantile_975",
]

# Student t 0.975 quantiles for 1..30 degrees of freedom (from scipy.stats.t.ppf).
_T975 = (
    12.7062047362, 4.3026527297, 3.1824463053, 2.7764451052, 2.5705818356,
    2.4469118511, 2.3646242516, 2.3060041352, 2.2621571628, 2.2281388520,
    2.2009851601, 2.1788128297, 2.1603686565, 2.1447866879, 2.1314495456,
    2.1199052992, 2.1098155778, 2.1009220402, 2.0930240544, 2.0859634473,
    2.0796138447, 2.0738730679, 2.0686576104, 2.0638985616, 2.0595385528,
    2.0555294386, 2.0518305165, 2.0484071418, 2.0452296421, 2.0422724563,
)  # fmt: skip
_Z975 = 1.959963984540054

# The reference modulus of the scaling-law cold start (any value works: F ~ E there).
_E_REF = 1e6
# Padded lengths of the depth vector: one compiled program serves every curve of up to
# that many points (padded lanes get weight 0).
_BUCKETS = (24, 32, 48, 64, 96, 192, 384, 768)

# How far (|log G / G_a|, relative depth) an evaluation may be from its anchor and
# still start from the anchor's tangent; the fit re-anchors when it moves further.
_NEAR_LOG_G = 0.2
_NEAR_DEPTH = 0.1
_NEAR_PRESTRETCH = 0.2  # relative change of `prestretch - 1`
# Levenberg-Marquardt steps per anchor: a fit that has not converged by then
# re-anchors where it got to.
_STEPS_PER_ANCHOR = 8

# Depths of the gravity-free reference solve that gives a gravity fit its start point.
_GUESS_POINTS = 4

HUBER_DELTA = 1.345  # 95 % efficiency at the normal distribution
TUKEY_C = 4.685  # Tukey's bisquare, 95 % efficiency at the normal distribution
LOSSES = ("linear", "huber", "tukey")

# Noise models of the force (`fit(noise=...)`): sigma_i = s (absolute), s F_i
# (relative) or sqrt(s_abs^2 + (s_rel F_i)^2) (mixed), F_i the *model's* force at the
# current estimate (weights from the data's noisy forces would bias the fit), the
# scales estimated from the residuals.
NOISE_MODELS = ("absolute", "relative", "mixed")
DEFAULT_NOISE = "mixed"
# A relative or mixed noise's model force is floored at this fraction of the largest
# (a point the model puts at zero force would get an infinite weight).
_RELATIVE_FLOOR = 1e-6
# The reweighting (noise weights from the model, robust weights) has converged when no
# parameter moved by more than this many standard errors in the last refit (or by
# more than 10 `tol` where the standard errors are tiny: data without noise).
_REWEIGHT_TOL = 1e-2
# A robust fit lists as outliers the points it gave less than this fraction of their
# weight (Huber: standardized residuals beyond 2 huber_delta robust standard deviations).
OUTLIER_WEIGHT = 0.5
# Methods of the 95 % interval of E (`fit(interval=...)`).
INTERVALS = ("wald", "profile", "bootstrap")
# Diagnostics: with MEMBRANE_JAX_FIT_VERBOSE set (at import), every Levenberg-Marquardt
# step and every model evaluation (warm batch or sequence, Newton evaluations) is printed.
_VERBOSE = bool(os.environ.get("MEMBRANE_JAX_FIT_VERBOSE"))


class IdentifiabilityError(ValueError):
    """A fit that the data cannot determine (e.g. `E` and `h0` together)."""


# A joint fit of E and the pre-stretch is refused when the estimates correlate more
# than this: along the valley the data then fix only one combination (at shallow depth
# the force is linear in depth and fixes only the tension T0 = C (1 - prestretch^-6)).
MAX_CORRELATION = 0.999
PRESTRETCH_NOT_IDENTIFIED = (
    "E and the pre-stretch cannot be separated by these data: their estimates are "
    f"correlated beyond {MAX_CORRELATION} (at small depth the force is linear in depth and "
    "fixes only the tension T0 = E h0 (1 - prestretch^-6) / 3; deeper points, where the "
    "membrane stiffens, are needed). Give the pre-stretch (prestretch=) to fit E alone, or "
    "add deeper data."
)

JOINT_E_H0_MESSAGE = (
    "E and h0 cannot be fitted together: the force depends on them only through the "
    "membrane stiffness E*h0 (F = C Re f(a/Re, d/Re, G) with C = E h0/3 and "
    "G = rho g Re^2/C, docs/model.md), so every pair with the same product fits the data "
    "equally well. Give h0 (measured separately) to fit E, or call fit_stiffness(...) "
    "(CLI: omit --h0) to fit the stiffness E*h0 in N/m."
)


def t_quantile_975(dof: float) -> float:
    """The 0.975 quantile of Student's t distribution (two-sided 95 %).

    A table for 1..30 degrees of freedom, a fourth-order Cornish-Fisher expansion
    beyond (error below 1e-7 there); NaN for `dof < 1`.
    """
    if not dof >= 1:
        return math.nan
    if dof <= 30 and float(dof).is_integer():
        return _T975[int(dof) - 1]
    if dof < 30:
        lo, hi = int(math.floor(dof)), int(math.ceil(dof))
        w = dof - lo
        return (1 - w) * _T975[lo - 1] + w * _T975[hi - 1]
    z, v = _Z975, float(dof)
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
    return z + g1 / v + g2 / v**2 + g3 / v**3 + g4 / v**4


# --------------------------------------------------------------------------- results


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The result of fitting one force-depth curve (SI units).

    **Fields:**

    - `E`, `E_stderr`, `E_ci95`: Young's modulus (Pa), its standard error and 95 %
      interval `(lo, hi)` (t quantile on `log E`; NaN where undefined). NaN for
      `fit_stiffness`, which does not know `h0`.
    - `stiffness`, `stiffness_stderr`, `stiffness_ci95`: the membrane stiffness `E h0`
      (N/m), what the data determine by themselves.
    - `depth_offset`, `depth_offset_stderr`: the fitted offset `delta` (m) with model
      depth = data depth + delta (0 and NaN when not fitted).
    - `rms`: root mean square of the force residuals (N, unweighted, over points
      with nonzero weight); `weighted_rms` that of the weighted residuals.
    - `n_points`, `n_params`, `dof`: data points used, parameters, `n - p`.
    - `iterations`: Levenberg-Marquardt steps (0 for the closed-form case), summed over
      refits and robust reweightings.
    - `success`, `message`: whether the fit converged to a verified solution; why not.
    - `contact`, `h0`, `a`, `Re`, `rho`, `g`, `wrinkling`: the model the fit used.
    - `loss`: "linear", "huber" or "tukey"; `weights`: the final per-point weights of the
      weighted least squares (1/N^2: the noise model's times the robust ones times the
      user's); `covariance`: of `(log E, [delta], [log(prestretch - 1)])`.
    - `depth`, `force`, `fitted_force`, `residuals`: the data, the model at the
      optimum, and `force - fitted_force` (N).
    - `n_segments`: shooting segments used by the solver.
    - `prestretch`, `prestretch_stderr`, `prestretch_ci95`: the membrane's equibiaxial
      pre-stretch (-): the given value (stderr NaN), or the fitted one with its standard
      error and 95 % interval (t quantile on `log(prestretch - 1)`).
    - `correlation`: the correlation of the estimates of `log E` and the pre-stretch
      (NaN unless fitted); `condition`: the condition number of `J^T W J` in the
      dimensionless parameters `(log E, [delta / max depth], [log(prestretch - 1)])`.
    - `noise`: the noise model ("absolute", "relative", "mixed", or "sigma" when the
      standard deviations were given); `noise_abs` (N) and `noise_rel` (-): its
      estimated scales, sigma_i = `noise_abs`, `noise_rel * F_i` or
      `sqrt(noise_abs^2 + (noise_rel F_i)^2)` with `F_i` the fitted force (NaN where
      the model has no such part).
    - `outliers`: indices (0-based, in the order of the data) of the points a robust
      loss gave less than `OUTLIER_WEIGHT` of their weight; `robust_weights`: each
      point's share of its weight under the robust loss (None without one).
    - `offset_correlation`: the correlation of the estimates of `log E` and the depth
      offset (NaN without an offset).
    - `interval`: the method of `E_ci95` and `stiffness_ci95` ("wald", "profile",
      "bootstrap"); `intervals`: method -> 95 % interval of `E` (Pa; of `E h0` in
      N/m for `fit_stiffness`) for every method computed; `n_bootstrap`: bootstrap
      replicates that converged.
    - `log_likelihood`: the Gaussian log-likelihood of the data under the noise model
      at its maximum-likelihood scale (with `absolute_sigma`, at the given sigma);
      `aic`, `bic`: Akaike's and the Bayesian information criteria, counting the
      noise scales as parameters (compare contact laws with `compare_contacts`).
    """

    E: float
    E_stderr: float
    E_ci95: tuple[float, float]
    stiffness: float
    stiffness_stderr: float
    stiffness_ci95: tuple[float, float]
    depth_offset: float
    depth_offset_stderr: float
    rms: float
    weighted_rms: float
    n_points: int
    n_params: int
    dof: int
    iterations: int
    success: bool
    message: str
    contact: str
    h0: float | None
    a: float
    Re: float
    rho: float
    g: float
    loss: str
    weights: np.ndarray
    covariance: np.ndarray
    depth: np.ndarray
    force: np.ndarray
    fitted_force: np.ndarray
    residuals: np.ndarray
    n_segments: int
    prestretch: float = 1.0
    prestretch_stderr: float = math.nan
    prestretch_ci95: tuple[float, float] = (math.nan, math.nan)
    correlation: float = math.nan
    condition: float = math.nan
    noise: str = "absolute"
    noise_abs: float = math.nan
    noise_rel: float = math.nan
    outliers: tuple[int, ...] = ()
    offset_correlation: float = math.nan
    interval: str = "wald"
    intervals: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    wrinkling: str = "taut"
    log_likelihood: float = math.nan
    aic: float = math.nan
    bic: float = math.nan
    n_bootstrap: int = 0
    robust_weights: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: E, E_stderr, E_ci95, rms, n_points, success, message, ..."""

        def f(x):
            x = float(x)
            return x if math.isfinite(x) else None

        return {
            "E": f(self.E),
            "E_stderr": f(self.E_stderr),
            "E_ci95": [f(v) for v in self.E_ci95],
            "stiffness": f(self.stiffness),
            "stiffness_stderr": f(self.stiffness_stderr),
            "stiffness_ci95": [f(v) for v in self.stiffness_ci95],
            "depth_offset": f(self.depth_offset),
            "depth_offset_stderr": f(self.depth_offset_stderr),
            "rms": f(self.rms),
            "weighted_rms": f(self.weighted_rms),
            "n_points": int(self.n_points),
            "dof": int(self.dof),
            "iterations": int(self.iterations),
            "success": bool(self.success),
            "message": self.message,
            "contact": self.contact,
            "wrinkling": self.wrinkling,
            "loss": self.loss,
            "h0": None if self.h0 is None else f(self.h0),
            "a": f(self.a),
            "Re": f(self.Re),
            "rho": f(self.rho),
            "g": f(self.g),
            "prestretch": f(self.prestretch),
            "prestretch_stderr": f(self.prestretch_stderr),
            "prestretch_ci95": [f(v) for v in self.prestretch_ci95],
            "correlation": f(self.correlation),
            "condition": f(self.condition),
            "noise": self.noise,
            "noise_abs": f(self.noise_abs),
            "noise_rel": f(self.noise_rel),
            "outliers": [int(i) for i in self.outliers],
            "offset_correlation": f(self.offset_correlation),
            "interval": self.interval,
            "intervals": {k: [f(v) for v in ci] for k, ci in self.intervals.items()},
            "log_likelihood": f(self.log_likelihood),
            "aic": f(self.aic),
            "bic": f(self.bic),
            "n_bootstrap": int(self.n_bootstrap),
        }

    def summary(self) -> str:
        """A readable multi-line report."""

        def n(x, unit=""):
            return f"{x:.6g} {unit}".rstrip() if math.isfinite(x) else "n/a"

        law = "" if self.wrinkling == "taut" else f", wrinkling = {self.wrinkling}"
        lines = [f"fit: contact = {self.contact}{law}, loss = {self.loss}, noise = {self.noise}, n = {self.n_points}"]
        how = f"95 % {self.interval}"
        if self.h0 is not None:
            lo, hi = self.E_ci95
            lines.append(f"  E          = {n(self.E, 'Pa')}  +- {n(self.E_stderr)}  ({how}: {n(lo)} .. {n(hi)})")
        lo, hi = self.stiffness_ci95
        lines.append(
            f"  E*h0       = {n(self.stiffness, 'N/m')}  +- {n(self.stiffness_stderr)}  ({how}: {n(lo)} .. {n(hi)})"
        )
        if math.isfinite(self.depth_offset_stderr):
            lines.append(f"  depth off. = {n(self.depth_offset, 'm')}  +- {n(self.depth_offset_stderr)}"
                         f"  (correlation with E {self.offset_correlation:+.3f})")
        scales = [f"absolute {n(self.noise_abs, 'N')}" if math.isfinite(self.noise_abs) else "",
                  f"relative {100 * self.noise_rel:.3g} %" if math.isfinite(self.noise_rel) else ""]
        if any(scales):
            lines.append("  noise      = " + ", ".join(x for x in scales if x))
        if self.outliers:
            lines.append(f"  outliers   = points {', '.join(str(i) for i in self.outliers)} (0-based; "
                         f"given less than {OUTLIER_WEIGHT:g} of their weight)")
        if math.isfinite(self.prestretch_stderr):
            lo, hi = self.prestretch_ci95
            lines.append(f"  prestretch = {n(self.prestretch)}  +- {n(self.prestretch_stderr)}  (95 %: {n(lo)} .. "
                         f"{n(hi)}; correlation with E {self.correlation:+.3f})")
        elif self.prestretch != 1.0:
            lines.append(f"  prestretch = {n(self.prestretch)} (given)")
        lines.append(f"  rms        = {n(self.rms, 'N')}   (dof {self.dof}, {self.iterations} LM steps)")
        lines.append(f"  success: {'yes' if self.success else 'NO'}  {self.message}".rstrip())
        return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class FitBatch:
    """Fits of many curves: arrays over curves plus the individual `FitResult`s."""

    E: np.ndarray
    E_stderr: np.ndarray
    E_ci95: np.ndarray
    rms: np.ndarray
    success: np.ndarray
    message: list[str]
    results: list[FitResult]

    def __len__(self) -> int:
        return len(self.results)


# --------------------------------------------------------------------------- data


def check_data(depth: Any, force: Any, sigma: Any = None, weights: Any = None, *, n_params: int = 1,
               allow_zero_depth: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check a force-depth curve; return `(depth, force, w)` with `w = 1/sigma^2 * weights`.

    `n_params` is the number of fitted parameters (2 with a depth offset), and
    `allow_zero_depth` admits depth 0 (a depth-offset fit). Only the points with
    nonzero weight count in the checks over the whole curve.

    **Raises:** `ValueError` with a readable message on: shapes that differ or are not
    1-D, non-numeric or non-finite values, non-positive depths (negative ones with
    `allow_zero_depth`), fewer points or fewer distinct depths than parameters (a
    depth offset needs two depths), sigmas <= 0 or so extreme that `1/sigma^2` is not
    a positive finite number, negative weights, forces all zero or all <= 0 or more
    than half <= 0, forces outside 1e-100 .. 1e100 N (surely not newtons), a force
    that is the same at different depths, and a force that does not increase with
    depth (Spearman rank correlation <= 0: the model's force grows with depth).
    """

    def arr(name, v):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", np.exceptions.ComplexWarning)
                x = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError, np.exceptions.ComplexWarning) as e:
            raise ValueError(f"{name} must be numbers; got {v!r} ({e})") from None
        if x.ndim == 0:
            x = x.reshape(1)
        if x.ndim != 1:
            raise ValueError(f"{name} must be one-dimensional; got shape {x.shape}")
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{name} has a non-finite value {x[i]!r} at point {i}; remove it")
        return x

    d, F = arr("depth", depth), arr("force", force)
    if d.shape != F.shape:
        raise ValueError(f"depth and force differ in length: {d.size} and {F.size}")
    if d.size < n_params:
        raise ValueError(
            f"{d.size} data point(s) for {n_params} parameter(s): at least {n_params} needed"
        )
    neg = (d < 0) if allow_zero_depth else (d <= 0)
    if neg.any():
        i = int(np.flatnonzero(neg)[0])
        rule = ">= 0" if allow_zero_depth else "> 0"
        raise ValueError(f"depth must be {rule} m (the punch pushes down); point {i} has {d[i]!r}")
    if (d > 0.05).any():
        warnings.warn("depth above 50 mm looks like millimetres; depth is in metres", stacklevel=3)
    w = np.ones_like(d)
    if sigma is not None:
        s = arr("sigma", _broadcast_scalar(sigma, d.shape))
        if s.shape != d.shape:
            raise ValueError(f"sigma has {s.size} values for {d.size} points")
        if (s <= 0).any():
            i = int(np.flatnonzero(s <= 0)[0])
            raise ValueError(f"sigma must be > 0 N; point {i} has {s[i]!r}")
        with np.errstate(over="ignore", under="ignore", divide="ignore"):
            w = w / s**2
        bad = ~(np.isfinite(w) & (w > 0))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"sigma at point {i} ({s[i]!r} N) is too extreme: 1/sigma^2 is not a "
                "positive finite number; give sigma in N"
            )
    if weights is not None:
        u = arr("weights", _broadcast_scalar(weights, d.shape))
        if u.shape != d.shape:
            raise ValueError(f"weights has {u.size} values for {d.size} points")
        if (u < 0).any():
            i = int(np.flatnonzero(u < 0)[0])
            raise ValueError(f"weights must be >= 0; point {i} has {u[i]!r}")
        w = w * u
    if np.count_nonzero(w > 0) < n_params:
        raise ValueError(f"fewer points with nonzero weight than parameters ({n_params})")
    used = w > 0
    if np.all(F[used] == 0):
        raise ValueError(
            "the force is zero at every point: the data carry no stiffness information"
        )
    if np.all(F[used] <= 0):
        raise ValueError(
            "every force is <= 0: the model force is positive (N, the punch pushes the "
            "membrane down); check the sign convention of the data"
        )
    n_depths = np.unique(d[used]).size
    if n_depths < n_params:
        raise ValueError(
            f"{n_depths} distinct depth(s) for {n_params} parameters: a fit with a depth "
            f"offset needs at least {n_params} different depths (E and the offset cannot "
            "be told apart at one depth)"
        )
    n_pos = int(np.count_nonzero(F[used] > 0))
    if 2 * n_pos < np.count_nonzero(used):
        raise ValueError(
            f"{np.count_nonzero(used) - n_pos} of {np.count_nonzero(used)} forces are <= 0: "
            "the model force is positive (N, the punch pushes the membrane down); check "
            "the sign convention and the zero of the force"
        )
    fmax = float(np.max(np.abs(F[used])))
    if not 1e-100 <= fmax <= 1e100:
        raise ValueError(
            f"the largest force is {fmax!r} N: outside 1e-100 .. 1e100 N this cannot be a "
            "measured force in newtons (wrong units?)"
        )
    with np.errstate(over="ignore", under="ignore"):
        total = float(np.sum(w * F**2))
    if not (math.isfinite(total) and total > 0):
        raise ValueError(
            "the weighted forces sum(F^2/sigma^2) are not a positive finite number: "
            "sigma and force are too far apart in scale (both must be in N)"
        )
    if np.ptp(F[used]) == 0 and np.ptp(d[used]) > 0:
        raise ValueError(
            "the force is the same at every depth: a membrane's force grows with depth, so "
            "these data cannot be fitted (is the force column right?)"
        )
    if n_depths >= 2:
        rho_s = _spearman(d[used], F[used])
        if not rho_s > 0:
            raise ValueError(
                f"the force does not increase with depth (Spearman rank correlation "
                f"{rho_s:.3g}): the model's force grows monotonically with depth, so "
                "these data cannot be fitted (are the columns swapped, or the depth "
                "sign reversed?)"
            )
    return d, F, w


def _broadcast_scalar(v: Any, shape: tuple[int, ...]) -> Any:
    """A scalar sigma or weight repeated for every point; anything else as it is."""
    return np.broadcast_to(np.asarray(v, dtype=object), shape) if np.ndim(v) == 0 else v


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of `x`, ties sharing their average rank."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(x.size)
    ranks[order] = np.arange(1, x.size + 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return (sums / counts)[inverse]


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation of `x` and `y` (NaN if either is constant)."""
    rx, ry = _ranks(x), _ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(np.sum(rx**2)) * float(np.sum(ry**2)))
    return float(np.sum(rx * ry)) / den if den > 0 else math.nan


def _bucket(n: int) -> int:
    for b in _BUCKETS:
        if n <= b:
            return b
    return int(math.ceil(n / _BUCKETS[-1]) * _BUCKETS[-1])


def _pad(x: np.ndarray, n: int, fill: float) -> np.ndarray:
    return np.concatenate([x, np.full(n - x.size, fill)])


# --------------------------------------------------------------------------- core


def _all(flag, axis_name):
    """`flag`, or whether it holds on every lane of the named `vmap` axis."""
    return ~_core.any_lane(~flag, axis_name)


def _model(logE, theta, anchor, depth, h0, a, Re, rho, g, dscale, lp0, *, cfg, theta_a=None, outer_axis=None):
    """Forces (N) at `theta = (log(E/E_a), delta/dscale, log((lp - 1)/(lp0 - 1)))` and
    their Jacobian (n, 3), every point's Newton solve warm-started by its tangent from
    the root of the anchor's successful point nearest in depth (cold where that point
    is far, or none succeeded: `cold_anchor`).
    `lp0`: the pre-stretch (the start of a fitted one). A component the fit does not
    fit is held at 0 (`_free`): the depth offset is then 0 and the pre-stretch `lp0`,
    so every fit is the same program whichever parameters it fits. At
    `theta == theta_a`, the anchor's own point, its values are returned as they are.

    **Returns:** `(F, J, (CurveOutput, delta, G, prestretch))`; the last is the anchor
    of a later evaluation (unverified: `curve_check` verifies it).

    `outer_axis`: the name of a `vmap` over curves this runs under; the branches
    (anchor values, warm batch or sequence) are then taken for all curves together."""
    out_a, delta_a, G_a, lp_a = anchor
    E = jnp.exp(logE + theta[0])
    lp = 1.0 + (lp0 - 1.0) * jnp.exp(theta[2])
    C = E * h0 / 3.0
    G = rho * g * Re**2 / C
    d = depth + theta[1] * dscale
    delta = d / Re
    ones = jnp.ones_like(delta)

    def evaluate(_):
        # Every point starts from a root of the anchor moved along its tangent: that of
        # the anchor's point nearest in depth, where it is near (in log G and depth: a
        # fitted depth offset moves every point towards a neighbour's anchor depth);
        # elsewhere from the cold start (one program either way: the start is data).
        log_G = jnp.log(jnp.maximum(G, 1e-300) / jnp.maximum(G_a, 1e-300))
        near_G = (jnp.abs(log_G) <= _NEAR_LOG_G) | ((G == 0.0) & (G_a == 0.0))
        near_lp = jnp.abs(lp - lp_a) <= _NEAR_PRESTRETCH * (lp_a - 1.0)
        ok_a = out_a.result == RESULTS.successful
        gap = jnp.where(ok_a[None, :], jnp.abs(delta[:, None] - delta_a[None, :]), jnp.inf)
        j = jnp.argmin(gap, axis=1)
        near = near_G & near_lp & (jnp.min(gap, axis=1) <= _NEAR_DEPTH * delta_a[j])
        dp = jnp.stack([delta - delta_a[j], jnp.broadcast_to(G - G_a, delta.shape),
                        jnp.broadcast_to(lp - lp_a, delta.shape)], axis=-1)
        x_w = out_a.x[j] + jnp.einsum("nmk,nk->nm", out_a.dx[j], dp)
        warm = (x_w, jax.tree_util.tree_map(lambda v: v[j], out_a.scales), near)
        return curve_batch(cfg, False, a / Re * ones, delta, G * ones, warm, outer_axis=outer_axis,
                           prestretch=lp * ones)

    if theta_a is None:
        out = evaluate(None)
    else:
        at_anchor = _all(jnp.all(theta == theta_a), outer_axis)
        out = jax.lax.cond(at_anchor, lambda _: out_a, evaluate, None)
    scale = C * Re
    F = scale * out.F
    # F = C Re f(delta, G) with C ~ E, G ~ 1/E: dF/dlog E = F - C Re G df/dG.
    J = jnp.stack([F - scale * G * out.dF[:, 1], scale * out.dF[:, 0] * dscale / Re,
                   scale * out.dF[:, 2] * (lp - 1.0)], axis=-1)
    return F, J, (out, delta, G, lp)


def _free(depth_offset: bool, fit_prestretch: bool) -> np.ndarray:
    """Which components of `theta` a fit fits (1) or holds at 0: `log E` always, the
    depth offset and the pre-stretch on request."""
    return np.array([1.0, float(bool(depth_offset)), float(bool(fit_prestretch))])


def _columns(depth_offset: bool, fit_prestretch: bool) -> list[int]:
    """The columns of the model's Jacobian that a fit's parameters are (the free ones)."""
    return [int(i) for i in np.flatnonzero(_free(depth_offset, fit_prestretch))]


def cold_anchor(n: int, n_unknowns: int):
    """An anchor that starts every point of the LM program's first evaluation cold (its
    roots marked failed), with the structure, shapes and dtypes of a real one: the
    cold-start sequences of the fit run through the LM program (with no parameter
    free), so a fit compiles one large program, not that and a sequence program."""
    z = np.zeros
    out = CurveOutput(F=z(n), dF=z((n, 3)), x=z((n, n_unknowns)), dx=z((n, n_unknowns, 3)),
                      scales=(np.ones((n, 5)), np.ones(n)),
                      result=np.full(n, RESULTS.no_convergence, np.int64), evals=z(n, np.int32))
    return out, z(n), np.float64(0.0), np.float64(1.0)


class LastAccepted(eqx.Module):
    """The `args` of a `_LevenbergMarquardt` solve whose function wants the aux of the
    last accepted point (`aux`) and whether no step has been taken yet (`first`)."""

    aux: Any
    first: Any


class _LevenbergMarquardt(optx.LevenbergMarquardt):
    """optimistix's Levenberg-Marquardt with MINPACK's `xtol` stop added: it also
    terminates when the next trial step (the trust-region radius) is below the
    tolerance on `theta`. optimistix tests convergence only on accepted steps; at the
    noise floor of the forward solves (~1e-11 relative) the predicted reduction of a
    tiny step is below the loss's noise, trial steps are rejected without end, and
    the fit ran to `max_steps` (measured: 21 evaluations where 5 had converged).

    The step is measured from the last accepted point, which `fn` returns as the last
    element of its aux (the solver state's aux is that point's): optimistix passes
    `terminate` the point *before* the last step, and measured from there the test
    came one evaluation late (a fit of 4-5 evaluations took one more).

    With `args` a `LastAccepted`, `step` hands `fn` the state's aux, the last accepted
    point's: the fit's evaluations after the first start from its roots (`_lm_core`)."""

    def step(self, fn, y, args, options, state, tags):
        if isinstance(args, LastAccepted):
            # `fn` sees the last accepted point's aux and whether no step has been
            # taken yet (before the first step the aux is optimistix's zeros).
            args = LastAccepted(state.aux, state.first_step)
        return super().step(fn, y, args, options, state, tags)

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        accepted = {"theta": state.aux[-1]}
        trial = jax.tree_util.tree_map(
            lambda t, v: jnp.abs(t - v) / (self.atol + self.rtol * jnp.abs(v)), state.y_eval, accepted
        )
        small = self.norm(trial) < 1.0
        return done | ((state.num_steps > 0) & small), result


def _lm_core(theta0, theta_a, free, logE, anchor, depth, force, sw, h0, a, Re, rho, g, dscale, lp0, tol,
             verify, *, cfg, max_steps, outer_axis=None):
    """Levenberg-Marquardt on `theta = (log(E/E_a), delta/dscale, lp)` (`_model`) from
    `theta0`; one XLA program. `theta_a` is the anchor's point (where its first
    evaluation is free; elsewhere every point starts from the anchor's tangent; NaN: no
    point is the anchor's). `free` (3,) is 1 for a fitted component and 0 for one held
    at its start (the offset or pre-stretch of a fit that does not fit them; `E` in a
    profile; everything in a cold-start sequence): as data, as are the tolerance `tol`
    on `theta` and `verify` (whether the final point gets `solve`'s checks, or keeps
    the unverified codes: an anchor is checked by the evaluations that use it), so
    every such fit is the same program."""

    def fn(y, last: LastAccepted):
        theta = y["theta"]
        # The anchor: the given one at the first step, then the roots of the last
        # accepted point (`last`, from `_LevenbergMarquardt.step`), so that the later,
        # shorter steps start close to their roots. Measured on the device curve's
        # robust offset fit: its 6-step Levenberg-Marquardt run 320 -> 170 ms.
        _, _, previous, theta_last = last.aux
        anc = jax.tree_util.tree_map(lambda given, kept: jnp.where(last.first, given, kept), anchor, previous)
        th_a = jnp.where(last.first, theta_a, theta_last)
        # Value F, derivative J (implicit differentiation inside `curve_batch`): the
        # linear map Levenberg-Marquardt builds is the plain matrix J (zero in the held
        # components), and the roots come back as aux (the anchor of the next call,
        # the point to verify).
        F, J, aux = _model(logE, jax.lax.stop_gradient(theta), anc, depth, h0, a, Re, rho, g, dscale, lp0,
                           cfg=cfg, theta_a=th_a, outer_axis=outer_axis)
        F_lin = F + (J * free) @ (theta - jax.lax.stop_gradient(theta))
        return sw * (F_lin - force), (F, J, aux, jax.lax.stop_gradient(theta))

    solver = _LevenbergMarquardt(rtol=tol, atol=tol, verbose=_VERBOSE)
    # `args`: the structure of what `step` passes (the first step uses `anchor` itself).
    n = depth.shape[0]
    theta0 = jnp.asarray(theta0, jnp.float64)
    args = LastAccepted((jnp.zeros(n), jnp.zeros((n, 3)), anchor, theta0), jnp.array(True))
    out = optx.least_squares(fn, solver, {"theta": theta0}, args, has_aux=True, max_steps=max_steps, throw=False)
    # The aux of the returned point is the solver state's: optimistix's `out.aux` is
    # that of the accepted point before it (its `step` returns the previous aux), so
    # the forces, Jacobian and anchor would lag one accepted step behind `E`.
    F, J, (curve, delta, G, lp), _ = out.state.aux
    def check():
        codes = curve_check(cfg, a / Re * jnp.ones_like(delta), delta, G * jnp.ones_like(delta), curve,
                            lp * jnp.ones_like(delta))
        return codes.astype(curve.result.dtype)

    codes = jax.lax.cond(verify, check, lambda: curve.result)
    curve = eqx.tree_at(lambda c: c.result, curve, codes)
    return (out.value["theta"], F, J, (curve, delta, G, lp), out.result == optx.RESULTS.successful,
            out.stats["num_steps"])


_STATIC = ("max_steps",)
# Kept between processes as an exported program (`_programs`).
_lm_program = _programs.persistent(jax.jit(_lm_core, static_argnames=_STATIC), static_argnames=_STATIC)


def _lm_program_batch_traced(theta0, theta_a, free, logE, anchor, depth, force, sw, h0, a, Re, rho, g, dscale, lp0,
                             tol, verify, *, cfg, max_steps):
    """`_lm_program` for many curves at once (leading axis of every argument but
    `free, a, Re, rho, g, lp0, tol, verify`): a `vmap` over curves whose solver branches are
    taken for all curves together; each curve converges (or not) on its own."""
    core = functools.partial(_lm_core, cfg=cfg, max_steps=max_steps, outer_axis=CURVES)
    axes = (0, 0, None, 0, 0, 0, 0, 0, 0, None, None, None, None, 0, None, None, None)
    return jax.vmap(core, in_axes=axes, axis_name=CURVES)(theta0, theta_a, free, logE, anchor, depth, force, sw,
                                                          h0, a, Re, rho, g, dscale, lp0, tol, verify)


_lm_program_batch = _programs.persistent(jax.jit(_lm_program_batch_traced, static_argnames=_STATIC),
                                        static_argnames=_STATIC)


def _curve_config(contact: str, n_segments: int, rtol: float, wrinkling: str = "taut"):
    return make_config(contact, int(n_segments), rtol, wrinkling)


def _sequential_curve(cfg, d, E, h0, a, Re, rho, g, *, verify=True, lp=1.0):
    """The roots of every point (`d`, m) at modulus `E` (Pa) and pre-stretch `lp`, each
    from the cold start (with `verify`, checked as `solve` checks its roots): the anchor
    `(CurveOutput, delta, G, prestretch)` of the warm-started evaluations. Run by the LM
    program with no parameter free (its first evaluation, from a `cold_anchor`), so
    that it is the program the fit runs next."""
    n = np.size(d)
    nan = np.full(3, np.nan)
    _, _, _, anchor, _, _ = _lm_program(
        np.zeros(3), nan, np.zeros(3), np.float64(math.log(E)), cold_anchor(n, cfg.mesh.n_unknowns),
        np.asarray(d, np.float64), np.zeros(n), np.ones(n), np.float64(h0), np.float64(a), np.float64(Re),
        np.float64(rho), np.float64(g), np.float64(np.max(d)), np.float64(lp), np.float64(1e-8),
        np.bool_(verify), cfg=cfg, max_steps=_STEPS_PER_ANCHOR)
    return anchor


def _sequences(cfg, d, E, h0, a, Re, rho, g, verify):
    """`_sequential_curve` of many curves at once (`d` (K, m), `E`, `h0` (K,)), by the
    vectorized LM program."""
    k, n = np.shape(d)
    rows = lambda v: np.broadcast_to(np.asarray(v, np.float64), (k, *np.shape(v)))  # noqa: E731
    nan = np.full((k, 3), np.nan)
    _, _, _, anchor, _, _ = _lm_program_batch(
        np.zeros((k, 3)), nan, np.zeros(3), np.log(np.asarray(E, np.float64)),
        jax.tree_util.tree_map(rows, cold_anchor(n, cfg.mesh.n_unknowns)), np.asarray(d, np.float64),
        np.zeros((k, n)), np.ones((k, n)), np.asarray(h0, np.float64), np.float64(a), np.float64(Re),
        np.float64(rho), np.float64(g), np.max(d, axis=1).astype(np.float64), np.float64(1.0), np.float64(1e-8),
        np.bool_(verify), cfg=cfg, max_steps=_STEPS_PER_ANCHOR)
    return anchor


def _failure_text(codes: np.ndarray, depth: np.ndarray) -> str:
    bad = np.flatnonzero(codes != RESULTS.successful)
    i = int(bad[0])
    return (
        f"the forward solve failed at {bad.size} point(s), first at depth {depth[i]:.6g} m: "
        f"{RESULTS.message(codes[i])}"
    )


# The fit climbs the segment ladder (doubling) while points fail, up to here. `solve`'s
# ladder goes on to 8192 for the thinnest layers (1-5 um depths on soft membranes),
# where one compiled rung costs minutes; a fit whose points fail for another reason (a
# fold) would pay that for nothing.
_FIT_TOP_SEGMENTS = 2048


def _segments(a, Re, depth, h0, E, rho, g, contact, lp=1.0) -> int:
    C = E * h0 / 3.0
    G = rho * g * Re**2 / C
    n = depth.size
    T0 = 1.0 - float(lp) ** -6  # the flat neo-Hookean membrane's tension / C
    seg = segments_for(np.full(n, a / Re), depth / Re, np.full(n, G), contact, T0)
    return int(np.max(seg))


def _start_guess(out_ref, pick, used, w, F, d, h0, Re, rho, g, *, gravity, closed_form):
    """The start point from the gravity-free reference at `E_REF` on the depths
    `d[pick]`: `{"fail": reason}`, `{"E": E, "F": F_fit}` (the exact closed form, when
    `closed_form`: without gravity F is proportional to E) or `{"E": E}` (a start guess;
    with gravity corrected to first order in G)."""
    k = pick.size
    codes = np.asarray(out_ref.result)[:k]
    if np.any(codes[used[pick]] != RESULTS.successful):
        return dict(fail=_failure_text(np.where(used[pick], codes, 0), d[pick]))
    Fr = _E_REF * h0 / 3.0 * Re * np.asarray(out_ref.F)[:k]
    wk, Fk = w[pick], F[pick]
    scale = float(np.sum(wk * Fk * Fr) / np.sum(wk * Fr**2))
    if not scale > 0:
        return dict(fail="the data do not increase the force with depth as the model does "
                    "(least-squares stiffness <= 0)")
    E_guess = _E_REF * scale
    if closed_form:
        # Exact: F(E) = F_ref E / E_ref, J = dF/dlog E = F.
        return dict(E=E_guess, F=Fr * scale)
    model = Fr * scale
    if gravity:
        # First order in gravity: F = C Re (f + G df/dG) = E A + B, with
        # A = h0 Re f / 3 and B = rho g Re^3 df/dG independent of E.
        A = Fr / _E_REF
        B = rho * g * Re**3 * np.asarray(out_ref.dF)[:k, 1]
        E_lin = float(np.sum(wk * (Fk - B) * A) / np.sum(wk * A**2))
        if math.isfinite(E_lin) and E_lin > 0.1 * E_guess:
            E_guess = E_lin
            model = E_lin * A + B
    return dict(E=E_guess, misfit=float(np.sum(wk * (Fk - model) ** 2)))


# Start values of a fitted pre-stretch: the one whose gravity-free reference curve
# (with its best modulus) fits the data best starts Levenberg-Marquardt.
_PRESTRETCH_STARTS = (1.002, 1.01, 1.03, 1.1, 1.3)


def _one_fit(d, F, w, *, h0, contact, a, Re, rho, g, depth_offset, E0, absolute_sigma,
             max_steps, solve_rtol, tol, ref=None, prestretch=1.0, fit_prestretch=False, warm=None,
             wrinkling="taut"):
    """A weighted least-squares fit (no robust loss); returns a dict of raw results.

    `prestretch`: the membrane's pre-stretch, or with `fit_prestretch` the start of the
    fitted one (None: the best of `_PRESTRETCH_STARTS`). `warm`: the `"warm"` entry of
    an earlier fit of the same depths (its point and roots), where this fit starts
    (a reweighted refit: no cold-start sequence)."""
    n = d.size
    # Sorted by depth and padded to the bucket (`_sorted_setup`), as the LM program takes them.
    order, d_pad, F_pad, sw_pad = _sorted_setup(d, F, w)
    inverse = np.argsort(order)
    d, F, w = d[order], F[order], w[order]
    nb = d_pad.size
    cols = _columns(depth_offset, fit_prestretch)
    free = _free(depth_offset, fit_prestretch)
    used = w > 0
    gravity = rho * g > 0

    def unsorted(raw):
        for key in ("F", "J"):
            if key in raw:
                raw[key] = raw[key][inverse]
        return raw

    anchor = None
    anchor_seg = 0
    refresh = False
    lp_cur = 1.0 if prestretch is None else float(prestretch)
    delta = 0.0
    if warm is not None:
        E_guess, delta, lp_cur = warm["E"], warm["delta"], warm["lp"]
        anchor, anchor_seg = warm["anchor"], warm["seg"]
    elif E0 is None:
        seg_ref = _segments(a, Re, d_pad, h0, _E_REF, 0.0, 0.0, contact)
        if ref is None:
            if gravity:
                # The reference only gives the start point: a few depths suffice.
                idx = np.flatnonzero(used)
                pick = idx[np.unique(np.round(np.linspace(0, idx.size - 1, min(idx.size, _GUESS_POINTS))).astype(int))]
            else:
                pick = np.arange(n)
            # Padded to the bucket, as the anchor's sequence is: where their meshes agree
            # they are one program (one compilation fewer, ~25 s on 2 cores, for
            # ~0.6 ms per padded lane).
            d_ref = _pad(d[pick], nb, float(np.max(d[pick])))
            starts = _PRESTRETCH_STARTS if (fit_prestretch and prestretch is None) else (lp_cur,)
            refs = {}
            for lp_try in starts:
                out_ref, _, _, _ = _sequential_curve(_curve_config(contact, seg_ref, solve_rtol, wrinkling), d_ref, _E_REF,
                                                     h0, a, Re, 0.0, 0.0, verify=not gravity, lp=lp_try)
                refs[lp_try] = (pick, jax.device_get(out_ref))
        else:
            refs = {lp_cur: ref}
        closed = not gravity and not depth_offset and not fit_prestretch
        best = None
        for lp_try, ref_try in refs.items():
            st_try = _start_guess(ref_try[1], ref_try[0], used, w, F, d, h0, Re, rho, g, gravity=gravity,
                                  closed_form=closed)
            if best is None or ("fail" not in st_try and ("fail" in best[1] or st_try["misfit"] < best[1]["misfit"])):
                best = (lp_try, st_try, ref_try)
        lp_cur, st, ref = best
        pick, out_ref = ref
        if "fail" in st:
            return st
        E_guess = st["E"]
        if closed:
            Ff = st["F"]
            return unsorted(dict(E=E_guess, delta=0.0, F=Ff, J=Ff[:, None], iterations=0, converged=True,
                                 ref=ref, n_segments=seg_ref, lp=lp_cur,
                                 note="closed form: F is proportional to E*h0 without gravity"))
        if gravity:
            # The gravity-free reference is no anchor with gravity (its tangent in G
            # misses the small depths): a cold-start sequence at E_guess follows.
            refresh = True
        else:
            anchor = (jax.tree_util.tree_map(jnp.asarray, out_ref), jnp.asarray(d_pad / Re), jnp.asarray(0.0),
                      jnp.asarray(lp_cur))
            anchor_seg = seg_ref
    else:
        E_guess = float(E0)

    dscale = float(np.max(d))
    iterations = 0
    E_cur = E_guess
    seg = _segments(a, Re, d, h0, E_cur, rho, g, contact, lp_cur)
    args = (jnp.asarray(d_pad), h0, a, Re, rho, g, dscale)
    budget = max_steps
    for _ in range(math.ceil(max_steps / _STEPS_PER_ANCHOR) + 3):
        cfg = _curve_config(contact, seg, solve_rtol, wrinkling)
        logE = jnp.asarray(math.log(E_cur))
        if anchor is None or anchor_seg != seg or refresh:
            # A cold-start sequence at the start point (the LM program verifies
            # whatever point it ends on).
            anchor = _sequential_curve(cfg, d_pad + delta, E_cur, h0, a, Re, rho, g, verify=False, lp=lp_cur)
            anchor_seg = seg
        refresh = False
        # As NumPy arrays: an anchor from the LM program (a later round) and one from a
        # sequence differ in weak types, which recompiled the LM program (~60 s, seen
        # once in 100 fits).
        anchor = jax.tree_util.tree_map(np.asarray, anchor)
        theta0 = np.array([0.0, delta / dscale, 0.0])
        theta, Fm, J, new_anchor, conv, steps = _lm_program(
            theta0, theta0, free, logE, anchor, args[0], jnp.asarray(F_pad), jnp.asarray(sw_pad), *args[1:],
            np.float64(lp_cur), np.float64(tol), np.bool_(True), cfg=cfg, max_steps=min(_STEPS_PER_ANCHOR, max_steps))
        iterations += int(steps)
        budget -= int(steps)
        theta = np.asarray(theta)
        E_new = E_cur * math.exp(float(theta[0]))
        delta_new = float(theta[1]) * dscale
        lp_new = 1.0 + (lp_cur - 1.0) * math.exp(float(theta[2]))
        codes = np.asarray(new_anchor[0].result)[:n]
        ok_lanes = bool(np.all(codes[used] == RESULTS.successful))
        finite = np.all(np.isfinite(theta))
        if finite and not lp_new <= _validate.MAX_PRESTRETCH:
            return dict(fail=f"the fitted pre-stretch left the model's range (prestretch = {lp_new:.4g} > "
                        f"{_validate.MAX_PRESTRETCH:g})", iterations=iterations)
        need = _segments(a, Re, d + delta_new, h0, E_new, rho, g, contact, lp_new) if finite and E_new > 0 else seg
        if ok_lanes and bool(conv) and need <= seg:
            J = np.asarray(J)[:n][:, cols]
            return unsorted(dict(E=E_new, delta=delta_new, F=np.asarray(Fm)[:n], J=J, iterations=iterations,
                                 converged=True, n_segments=seg, note="", ref=ref, lp=lp_new,
                                 warm=dict(anchor=new_anchor, seg=seg, E=E_new, delta=delta_new, lp=lp_new)))
        if fit_prestretch and ok_lanes and not bool(conv) and not _separable(np.asarray(J)[:n][:, cols], w):
            # Wandering along a valley that the data do not close: stop here.
            return unsorted(dict(fail=PRESTRETCH_NOT_IDENTIFIED, iterations=iterations, E=math.nan,
                                 J=np.asarray(J)[:n][:, cols]))
        if finite and ok_lanes:
            E_cur, delta, lp_cur = E_new, delta_new, lp_new
            anchor = new_anchor
        if need > seg or not ok_lanes:
            if seg >= _FIT_TOP_SEGMENTS and need <= seg:
                break
            seg = max(need, min(2 * seg, _FIT_TOP_SEGMENTS))
        elif not bool(conv) and (budget <= 0 or not (finite and ok_lanes)):
            break  # LM stalled with a valid model: report it
        # else: not converged within _STEPS_PER_ANCHOR steps; go on from the new anchor.
    if not ok_lanes:
        return dict(fail=_failure_text(np.where(used, codes, 0), d + delta_new), iterations=iterations)
    return unsorted(dict(fail=f"Levenberg-Marquardt did not converge in {max_steps} steps",
                         iterations=iterations, E=E_new, delta=delta_new, lp=lp_new, J=np.asarray(J)[:n][:, cols]))


def _separable(J: np.ndarray, w: np.ndarray) -> bool:
    """Whether the estimates of `log E` (first column of `J`) and the pre-stretch (last)
    correlate at most `MAX_CORRELATION` under the weights `w`."""
    with np.errstate(all="ignore"):
        try:
            cov = np.linalg.inv(J.T @ (w[:, None] * J))
            corr = cov[0, -1] / math.sqrt(cov[0, 0] * cov[-1, -1])
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError):
            return False
    return bool(abs(corr) <= MAX_CORRELATION)


def _finish(raw, d, F, w, w_user, *, h0, h0_known, contact, a, Re, rho, g, depth_offset, loss,
            absolute_sigma, iterations_extra=0, robust_note="", prestretch=1.0, fit_prestretch=False,
            noise="absolute", info=None):
    """The `FitResult` of a raw fit. `w`: the final weights (noise times robust times
    the user's); `info`: the reweighting's `w_noise` (weights without the robust
    factors), `q` (a mixed noise's `s_abs^2 / s_rel^2`, N^2) and, for a robust fit,
    `z` (standardized residuals), `s` (their robust scale), `k` (the loss's threshold)
    and `psi` ("huber" or "tukey")."""
    info = info or {}
    w_noise = info.get("w_noise", w)
    n = int(np.count_nonzero(w_noise > 0))
    p = 1 + bool(depth_offset) + bool(fit_prestretch)
    dof = n - p
    nan = math.nan
    lp_given = nan if fit_prestretch else (1.0 if prestretch is None else float(prestretch))
    if "fail" in raw and fit_prestretch and "J" in raw and not _separable(raw["J"], w):
        # A joint fit that wandered along a valley: say so when that is why.
        raw = dict(raw, fail=PRESTRETCH_NOT_IDENTIFIED, E=nan)
    if "fail" in raw:
        E = raw.get("E", nan)
        return FitResult(
            prestretch=lp_given,
            E=E if h0_known else nan, E_stderr=nan, E_ci95=(nan, nan), stiffness=E * h0,
            stiffness_stderr=nan, stiffness_ci95=(nan, nan), depth_offset=raw.get("delta", nan),
            depth_offset_stderr=nan, rms=nan, weighted_rms=nan, n_points=n, n_params=p, dof=dof,
            iterations=raw.get("iterations", 0) + iterations_extra, success=False, message=raw["fail"],
            contact=contact, h0=h0 if h0_known else None, a=a, Re=Re, rho=rho, g=g, loss=loss,
            weights=w, covariance=np.full((p, p), nan), depth=d, force=F,
            fitted_force=np.full_like(F, nan), residuals=np.full_like(F, nan), n_segments=0, noise=noise)
    E, delta, Ff, J = raw["E"], raw["delta"], raw["F"], raw["J"]
    r = F - Ff
    used = w_noise > 0
    rms = float(np.sqrt(np.mean(r[used] ** 2)))
    wrss = float(np.sum(w * r**2))
    # J columns: dF/dlog E and dF/d(delta/dscale) -> convert the second to dF/d delta.
    Jp = J.copy()
    if depth_offset:
        Jp[:, 1] = J[:, 1] / float(np.max(d))
    A = Jp.T @ (w[:, None] * Jp)
    message = raw.get("note", "")
    determined = True
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), nan)
        determined = False
        message = "singular Jacobian: the parameters are not determined by these data"
    order = np.argsort(d[used], kind="stable")
    drops = int(np.count_nonzero(np.diff(F[used][order]) < 0))
    if drops:
        message = (message + "; " if message else "") + (
            f"warning: the force decreases with depth at {drops} of {max(n - 1, 1)} steps "
            "(non-monotone data; the model's force always increases with depth)")
    robust = "z" in info
    if absolute_sigma:
        s2 = 1.0
    elif robust and dof > 0 and determined:
        # Huber's covariance of an M-estimate (his correction K for p/n; psi Huber's
        # or Tukey's):
        # K^2 s^2 [sum psi^2 / (n - p)] / [mean psi']^2 (J^T W_noise J)^-1.
        u = info["z"][used] / info["s"]
        k_h = info["k"]
        if info["psi"] == "huber":
            psi, dpsi = np.clip(u, -k_h, k_h), (np.abs(u) <= k_h).astype(float)
        else:
            v = u / k_h
            inside = np.abs(v) < 1.0
            psi = np.where(inside, u * (1 - v**2) ** 2, 0.0)
            dpsi = np.where(inside, (1 - v**2) * (1 - 5 * v**2), 0.0)
        m = max(float(np.mean(dpsi)), 1.0 / n)
        K = 1.0 + p / n * float(np.var(dpsi)) / m**2
        s2 = K**2 * info["s"] ** 2 * float(np.sum(psi**2)) / dof / m**2
        try:
            cov = np.linalg.inv(Jp.T @ (w_noise[:, None] * Jp))
        except np.linalg.LinAlgError:
            cov, determined = np.full((p, p), nan), False
    else:
        s2 = wrss / dof if dof > 0 else nan
    cov = cov * s2
    if not (absolute_sigma or robust) and dof > 0 and determined:
        # The noise model may be wrong, or its scales (a mixed noise's two) fitted to
        # the same residuals: where the HC3 sandwich (heteroscedasticity-consistent,
        # leverage-corrected) gives the larger variance of log E, it is used.
        with np.errstate(all="ignore"):
            Ainv = np.linalg.inv(A)
            lev = np.clip(w * np.einsum("ij,jk,ik->i", Jp, Ainv, Jp), 0.0, 0.999)
            score = (w * r / (1.0 - lev))[:, None] * Jp
            hc3 = Ainv @ (score.T @ score) @ Ainv
        if np.all(np.isfinite(hc3)) and hc3[0, 0] > cov[0, 0]:
            cov = hc3
    if dof <= 0 and not absolute_sigma:
        message = (message + "; " if message else "") + (
            "as many parameters as points: no residual degrees of freedom, standard errors undefined")
    se_log = math.sqrt(cov[0, 0]) if cov[0, 0] >= 0 else nan
    t = t_quantile_975(dof) if not absolute_sigma else _Z975
    ci_log = (math.exp(-t * se_log), math.exp(t * se_log)) if math.isfinite(se_log) else (nan, nan)
    S = E * h0
    lp = float(raw.get("lp", lp_given))
    condition = float(np.linalg.cond(J.T @ (w[:, None] * J))) if determined else math.inf
    lp_fields = dict(prestretch=lp, condition=condition)
    if fit_prestretch:
        k = p - 1
        se_u = math.sqrt(cov[k, k]) if cov[k, k] >= 0 else nan
        corr = cov[0, k] / math.sqrt(cov[0, 0] * cov[k, k]) if determined and cov[0, 0] > 0 and cov[k, k] > 0 else nan
        if not (abs(corr) <= MAX_CORRELATION) or not math.isfinite(se_u):
            return FitResult(
                E=nan, E_stderr=nan, E_ci95=(nan, nan), stiffness=nan, stiffness_stderr=nan,
                stiffness_ci95=(nan, nan), depth_offset=nan, depth_offset_stderr=nan, rms=nan, weighted_rms=nan,
                n_points=n, n_params=p, dof=dof, iterations=int(raw["iterations"]) + iterations_extra,
                success=False, message=PRESTRETCH_NOT_IDENTIFIED, contact=contact, h0=h0 if h0_known else None,
                a=a, Re=Re, rho=rho, g=g, loss=loss, weights=w, covariance=np.full((p, p), nan), depth=d,
                force=F, fitted_force=np.full_like(F, nan), residuals=np.full_like(F, nan),
                n_segments=int(raw["n_segments"]), prestretch=nan, condition=condition)
        lp_fields.update(prestretch_stderr=(lp - 1.0) * se_u, correlation=corr,
                         prestretch_ci95=(1.0 + (lp - 1.0) * math.exp(-t * se_u), 1.0 + (lp - 1.0) * math.exp(t * se_u)))
    if robust_note:
        message = (message + "; " if message else "") + robust_note
    # The noise scales: sigma_i^2 = scale^2 v_i with v_i = 1 (absolute), F_i^2
    # (relative) or q + F_i^2 (mixed); the robust scale for a robust fit.
    scale = info["s"] if robust else math.sqrt(s2) if (math.isfinite(s2) and not absolute_sigma) else nan
    noise_fields = dict(noise=noise, noise_abs=nan, noise_rel=nan)
    if noise == "absolute":
        noise_fields["noise_abs"] = scale
    elif noise == "relative":
        noise_fields["noise_rel"] = scale
    elif noise == "mixed":
        noise_fields.update(noise_rel=scale, noise_abs=scale * math.sqrt(info.get("q", 0.0)))
    if robust:
        weight_share = np.ones_like(F)
        np.divide(w, w_noise, out=weight_share, where=w_noise > 0)
        noise_fields["outliers"] = tuple(int(i) for i in np.flatnonzero(used & (weight_share < OUTLIER_WEIGHT)))
        noise_fields["robust_weights"] = weight_share
    if depth_offset and determined and cov[0, 0] > 0 and cov[1, 1] > 0:
        noise_fields["offset_correlation"] = float(cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1]))
    # Gaussian log-likelihood with sigma_i^2 = scale^2 / w_noise_i (the scale at its
    # maximum-likelihood value unless absolute), and the information criteria; the
    # noise scale(s) count as parameters.
    un = w_noise > 0
    wr2 = float(np.sum(w_noise[un] * r[un] ** 2))
    log_w = float(np.sum(np.log(w_noise[un])))
    if absolute_sigma:
        loglik = -0.5 * (n * math.log(2 * math.pi) - log_w + wr2)
        k_par = p
    else:
        loglik = -0.5 * (n * math.log(2 * math.pi * max(wr2 / n, 1e-300)) - log_w + n)
        k_par = p + (2 if noise == "mixed" else 1)
    noise_fields.update(log_likelihood=loglik, aic=2 * k_par - 2 * loglik, bic=k_par * math.log(n) - 2 * loglik,
                        intervals={"wald": (E * ci_log[0], E * ci_log[1]) if h0_known else
                                   (S * ci_log[0], S * ci_log[1])})
    return FitResult(
        **lp_fields, **noise_fields,
        E=E if h0_known else nan,
        E_stderr=E * se_log if h0_known else nan,
        E_ci95=(E * ci_log[0], E * ci_log[1]) if h0_known else (nan, nan),
        stiffness=S, stiffness_stderr=S * se_log, stiffness_ci95=(S * ci_log[0], S * ci_log[1]),
        depth_offset=delta if depth_offset else 0.0,
        depth_offset_stderr=math.sqrt(cov[1, 1]) if depth_offset and cov[1, 1] >= 0 else nan,
        rms=rms, weighted_rms=math.sqrt(wrss / n), n_points=n, n_params=p, dof=dof,
        iterations=int(raw["iterations"]) + iterations_extra, success=determined,
        message=message or "converged", contact=contact, h0=h0 if h0_known else None, a=a, Re=Re,
        rho=rho, g=g, loss=loss, weights=w,
        covariance=cov, depth=d, force=F, fitted_force=Ff, residuals=r, n_segments=int(raw["n_segments"]))


def _mad(z: np.ndarray) -> float:
    """The normal-consistent median absolute deviation of `z` (about its median)."""
    return 1.4826 * float(np.median(np.abs(z - np.median(z))))


def _noise_shape(noise: str, Fm: np.ndarray, q: float) -> np.ndarray:
    """The variance shape `v_i` (`sigma_i^2 = scale^2 v_i`) at the model forces `Fm` (N)."""
    if noise in ("absolute", "sigma"):
        return np.ones_like(Fm)
    F2 = np.maximum(Fm**2, (_RELATIVE_FLOOR * float(np.max(np.abs(Fm)))) ** 2)
    return F2 if noise == "relative" else q + F2


def _mixed_ratio(r: np.ndarray, Fm: np.ndarray, c: np.ndarray) -> float:
    """Maximum-likelihood `q = s_abs^2 / s_rel^2` (N^2) of the mixed noise
    `sigma_i^2 = b (q + F_i^2)` from residuals `r`, model forces `Fm` and case weights
    `c` (the user's times the robust ones), with `b` profiled out: a grid over `log q`
    from far below the smallest `F^2` (relative noise) to far above the largest
    (absolute), refined by golden section."""
    use = c > 0
    r, c = r[use], c[use]
    F2 = np.maximum(Fm[use] ** 2, (_RELATIVE_FLOOR * float(np.max(np.abs(Fm)))) ** 2)

    def nll(lq):
        v = math.exp(lq) + F2
        b = max(float(np.sum(c * r**2 / v) / np.sum(c)), 1e-300)
        return float(np.sum(c * np.log(b * v)))

    lo, hi = math.log(float(np.min(F2)) * 1e-6), math.log(float(np.max(F2)) * 1e4)
    grid = np.linspace(lo, hi, 41)
    k = int(np.argmin([nll(x) for x in grid]))
    x0, x1 = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    phi = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(30):
        a_, b_ = x1 - phi * (x1 - x0), x0 + phi * (x1 - x0)
        if nll(a_) < nll(b_):
            x1 = b_
        else:
            x0 = a_
    return math.exp(0.5 * (x0 + x1))


def _reweighted(d, F, w_base, *, noise, loss, huber_delta, max_reweight, E0, kw):
    """The fit under a noise model and a loss: a weighted least-squares fit, then
    refits with the weights `w_base / v(F_model)` (noise) times Huber's `min(1, k s/|z|)`
    (robust, `z` the standardized residuals, `s` their MAD scale) until the weights at
    the fitted point would move no parameter by more than `_REWEIGHT_TOL` standard
    errors. Between refits the weights are iterated to their fixed point on the model
    linearised at the last fit (its Jacobian; no solves), so that one refit usually
    lands there; each refit starts from the last one's point and roots.

    **Returns:** `(raw, w, info, note)`: the raw fit, its final weights, the `info` of
    `_finish`, and a note on the reweighting (`raw` has `fail` when it did not converge)."""
    info = dict(w_noise=w_base)
    if noise in ("relative", "mixed"):
        # The first fit weighs by the data's forces (floored at 1 % of the largest):
        # near the answer, so that the refits (weights from the model) are short.
        F_start = np.maximum(np.abs(F), 0.01 * float(np.max(np.abs(F))))
        raw = _one_fit(d, F, w_base / F_start**2, E0=E0, **kw)
        if "fail" in raw:
            raw = _one_fit(d, F, w_base, E0=E0, **kw)  # noisy shallow points: start unweighted
    else:
        raw = _one_fit(d, F, w_base, E0=E0, **kw)
    if "fail" in raw or (noise in ("absolute", "sigma") and loss == "linear"):
        return raw, w_base, info, ""
    used = w_base > 0
    u = np.ones_like(F)
    steps = int(raw["iterations"])

    stage = {"loss": "huber" if loss in ("huber", "tukey") else "linear", "s": None}

    def weights(Fm, u):
        """The weights at the model forces `Fm`: `(w, u, info)`."""
        r = F - Fm
        q_ = _mixed_ratio(r, Fm, w_base * u) if noise == "mixed" else 0.0
        w_noise = w_base / _noise_shape(noise, Fm, q_)
        info = dict(w_noise=w_noise, q=q_)
        if stage["loss"] != "linear":
            z = np.sqrt(w_noise) * r
            s = _mad(z[used]) if stage["s"] is None else stage["s"]
            if s > 0:
                if stage["loss"] == "huber":
                    u = np.minimum(1.0, huber_delta * s / np.maximum(np.abs(z), 1e-300))
                    info.update(z=z, s=s, k=huber_delta, psi="huber")
                else:
                    v = z / (TUKEY_C * s)
                    u = np.where(np.abs(v) < 1.0, (1.0 - v**2) ** 2, 0.0)
                    info.update(z=z, s=s, k=TUKEY_C, psi="tukey")
        return w_noise * u, u, info

    def limit(J, w, r):
        """How far a parameter may move and still count as settled."""
        dof = max(int(np.count_nonzero(w > 0)) - J.shape[1], 1)
        with np.errstate(all="ignore"):
            try:
                var = np.diag(np.linalg.inv(J.T @ (w[:, None] * J))) * float(np.sum(w * r**2)) / dof
            except np.linalg.LinAlgError:
                var = np.zeros(J.shape[1])
        se = np.sqrt(np.where(np.isfinite(var) & (var > 0), var, 0.0))
        return np.maximum(_REWEIGHT_TOL * se, 10.0 * kw["tol"])

    def linear_step(raw, u):
        """The reweighting's fixed point for the model linearised at `raw`'s point (no
        solves): `(step in theta, w, u, info)`."""
        J, Fm = raw["J"], raw["F"]
        step = np.zeros(J.shape[1])
        for _ in range(200):
            w, u, info = weights(Fm + J @ step, u)
            sw = np.sqrt(w)
            new = np.linalg.lstsq(sw[:, None] * J, sw * (F - Fm), rcond=None)[0]
            moved = np.abs(new - step)
            step = new
            if np.all(moved <= 1e-3 * limit(J, w, F - Fm - J @ step)):
                break
        return step, w, u, info

    what = " and ".join(x for x in (f"{noise} noise" if noise not in ("absolute", "sigma") else "",
                                    {"huber": "Huber loss", "tukey": "Tukey bisquare loss"}.get(loss, "")) if x)
    refits = 0
    while True:
        # Settled when the weights at this point, reweighted to their fixed point on
        # the linearised model, would move no parameter (a refit would stay put).
        step, w, u, info = linear_step(raw, u)
        if np.all(np.abs(step) <= limit(raw["J"], w, F - raw["F"])):
            if loss == "tukey" and stage["loss"] == "huber":
                # The redescending stage starts from the Huber estimate, with its
                # robust scale held (a redescending loss from the least-squares start
                # can lock onto the outliers).
                stage.update(loss="tukey", s=info.get("s"))
                if stage["s"] is None:
                    break
                continue
            break
        if refits == max_reweight:
            return (dict(fail=f"the reweighting ({what}) did not converge in {max_reweight} refits: the weights "
                         "still move the estimate (a curve the noise model or the model does not describe)",
                         iterations=steps, E=raw["E"], delta=raw["delta"], lp=raw.get("lp")), w, info, "")
        refits += 1
        kw_it = dict(kw, prestretch=raw.get("lp", kw["prestretch"]))
        if "warm" in raw:
            new = _one_fit(d, F, w, E0=None, warm=raw["warm"], **kw_it)
        else:
            new = _one_fit(d, F, w, E0=None, ref=raw.get("ref"), **kw_it)
        steps += int(new.get("iterations", 0))
        if "fail" in new:
            new["iterations"] = steps
            if noise == "relative":
                new["fail"] += ("; under relative noise the points where the model's force is smallest weigh "
                                "the most: with a noise floor (noisy shallow points) use noise='mixed'")
            return new, w, info, ""
        raw = new
    raw["iterations"] = steps
    w, _, info = weights(raw["F"], u)
    return raw, w, info, f"{what}: reweighting converged in {refits} refit(s)"


def _sorted_setup(d, F, w):
    """The points sorted by depth and padded to their bucket, as the LM program takes
    them: `(order, d_pad, F_pad, sw_pad)`. The residual weights `sw` make
    `sqrt(w) F / fscale ~ 1`, times 10: Levenberg-Marquardt's initial damping, 1, is
    then small against `J^T J ~ 100 n`, and its first step nearly a Gauss-Newton step."""
    n = d.size
    order = np.argsort(d, kind="stable")
    nb = _bucket(n)
    ds, Fs, ws = d[order], F[order], w[order]
    fscale = float(np.sqrt(np.mean(ws * Fs**2)))
    return (order, _pad(ds, nb, float(np.max(ds))), _pad(Fs, nb, 0.0),
            _pad(10.0 * np.sqrt(ws) / fscale, nb, 0.0))


def _held_fit(d, F, w, warm, E_held, *, h0, contact, a, Re, rho, g, depth_offset, fit_prestretch, solve_rtol,
              tol, max_steps, wrinkling="taut"):
    """The fit with `E` held at `E_held` (the other parameters free), started from the
    point and roots `warm`: `(ok, F_model, warm)`, one run of the LM program."""
    order, d_pad, F_pad, sw_pad = _sorted_setup(d, F, w)
    n = d.size
    dscale = float(np.max(d))
    theta0 = np.array([0.0, warm["delta"] / dscale, 0.0])
    theta_a = np.array([math.log(warm["E"] / E_held), warm["delta"] / dscale, 0.0])
    free = _free(depth_offset, fit_prestretch) * np.array([0.0, 1.0, 1.0])
    lp_a = float(warm["lp"])
    theta, Fm, _, new_anchor, conv, _ = _lm_program(
        theta0, theta_a, free, np.float64(math.log(E_held)), jax.tree_util.tree_map(np.asarray, warm["anchor"]),
        jnp.asarray(d_pad), jnp.asarray(F_pad), jnp.asarray(sw_pad), h0, a, Re, rho, g, dscale, np.float64(lp_a),
        np.float64(tol), np.bool_(True), cfg=_curve_config(contact, warm["seg"], solve_rtol, wrinkling),
        max_steps=max_steps)
    theta = np.asarray(theta)
    codes = np.asarray(new_anchor[0].result)[:n]
    ok = bool(conv) and bool(np.all(codes[w[order] > 0] == RESULTS.successful)) and bool(np.all(np.isfinite(theta)))
    delta = float(theta[1]) * dscale
    lp = 1.0 + (lp_a - 1.0) * math.exp(float(theta[2]))
    Fu = np.empty(n)
    Fu[order] = np.asarray(Fm)[:n]
    return ok, Fu, dict(anchor=new_anchor, seg=warm["seg"], E=E_held, delta=delta, lp=lp)


def _profile_interval(res: FitResult, raw: dict, w: np.ndarray, kw: dict) -> tuple[tuple[float, float], str]:
    """The 95 % profile-likelihood interval of `log E`: where the weighted residual sum of
    squares, minimised over the other parameters at fixed `E`, has risen by `t^2 c`
    (`t` the quantile of the Wald interval, `c` the Wald covariance's scale, so that for
    a linear model both intervals agree). Each bound by the secant method on the signed
    root `sqrt(Delta RSS / c)`, which is linear in `log E` for a linear model.

    **Returns:** `((lo, hi)` as factors on `E`, a note (empty, or why a bound is NaN))."""
    d, F = res.depth, res.force
    rss_min = float(np.sum(w * res.residuals**2))
    J = raw["J"].copy()
    try:
        inv00 = float(np.linalg.inv(J.T @ (w[:, None] * J))[0, 0])
    except np.linalg.LinAlgError:
        return (math.nan, math.nan), "profile: singular Jacobian"
    var00 = float(res.covariance[0, 0])
    c = var00 / inv00
    t = _Z975 if kw["absolute_sigma"] else t_quantile_975(res.dof)
    se = math.sqrt(var00)
    if not (math.isfinite(c) and c > 0 and math.isfinite(t)):
        return (math.nan, math.nan), "profile: no residual degrees of freedom"
    held = {k: kw[k] for k in ("h0", "contact", "a", "Re", "rho", "g", "depth_offset", "fit_prestretch",
                               "solve_rtol", "tol", "wrinkling")}
    psi_hat = math.log(raw["E"])
    bounds = []
    for sgn in (-1.0, 1.0):
        tau0, r0, tau1 = 0.0, 0.0, t * se
        warm = raw["warm"]
        ok_side = False
        for _ in range(10):
            ok, Fm, warm_new = _held_fit(d, F, w, warm, math.exp(psi_hat + sgn * tau1), max_steps=_STEPS_PER_ANCHOR,
                                         **held)
            if not ok:
                break
            warm = warm_new
            r1 = math.sqrt(max(float(np.sum(w * (F - Fm) ** 2)) - rss_min, 0.0) / c)
            if abs(r1 - t) <= 2e-4 * t:
                ok_side = True
                break
            slope = (r1 - r0) / (tau1 - tau0)
            tau_next = tau1 + (t - r1) / slope if slope > 0 else 2.0 * tau1
            tau0, r0, tau1 = tau1, r1, min(max(tau_next, 0.25 * tau1), 4.0 * tau1)
        bounds.append(math.exp(sgn * tau1) if ok_side else math.nan)
    note = "" if all(map(math.isfinite, bounds)) else "profile: a bound could not be found (a held fit failed)"
    return (bounds[0], bounds[1]), note


# Bootstrap replicates per compiled batch (the last is padded with copies).
_BOOT_CHUNK = 32


def _bootstrap_interval(res: FitResult, raw: dict, w: np.ndarray, info: dict, kw: dict, n_boot: int,
                        seed: int) -> tuple[tuple[float, float], int, str]:
    """The 95 % bootstrap percentile interval of `log E`: `n_boot` curves made from the
    fitted forces plus standardized, leverage-corrected residuals (outliers left out)
    drawn with replacement and scaled by each point's noise, each refitted with the
    fit's final weights; all replicates of a chunk in one `vmap`-ed program, from the
    fit's point and roots. A robust fit's replicates keep its final (robust) weights
    and draw from its non-outlier residuals rescaled to its robust scale.

    **Returns:** `((lo, hi)` as factors on `E`, replicates used, a note)."""
    d, F, Fm = res.depth, res.force, res.fitted_force
    n = d.size
    w_noise = info.get("w_noise", w)
    used = w > 0
    J = raw["J"]
    try:
        Ainv = np.linalg.inv(J.T @ (w[:, None] * J))
    except np.linalg.LinAlgError:
        return (math.nan, math.nan), 0, "bootstrap: singular Jacobian"
    lev = np.clip(w * np.einsum("ij,jk,ik->i", J, Ainv, J), 0.0, 0.99)
    e = np.sqrt(w_noise) * (F - Fm) / np.sqrt(1.0 - lev)
    pool_mask = used & (w_noise > 0)
    if res.outliers:
        pool_mask[list(res.outliers)] = False
    pool = e[pool_mask] - np.mean(e[pool_mask])
    if "s" in info:
        # A robust fit: the pool (outliers left out) is rescaled to the robust scale of
        # the noise, which leaving the outliers out would otherwise shrink.
        pool = pool * (info["s"] / max(float(np.sqrt(np.mean(pool**2))), 1e-300))
    rng = np.random.default_rng(seed)
    draws = rng.choice(pool, size=(n_boot, n), replace=True)
    with np.errstate(divide="ignore"):
        sd = np.where(w_noise > 0, 1.0 / np.sqrt(np.where(w_noise > 0, w_noise, 1.0)), 0.0)
    F_star = Fm[None, :] + draws * sd[None, :]
    F_star[:, ~used] = F[~used]
    order, d_pad, _, sw_pad = _sorted_setup(d, F, w)
    nb = d_pad.size
    warm = raw["warm"]
    anchor = jax.tree_util.tree_map(np.asarray, warm["anchor"])
    dscale = float(np.max(d))
    depth_offset, fit_prestretch = kw["depth_offset"], kw["fit_prestretch"]
    th = [0.0, warm["delta"] / dscale, 0.0]
    m = _BOOT_CHUNK
    tile = lambda v: jnp.asarray(np.broadcast_to(np.asarray(v), (m, *np.shape(v))))  # noqa: E731
    anchor_b = jax.tree_util.tree_map(tile, anchor)
    cfg = _curve_config(kw["contact"], warm["seg"], kw["solve_rtol"], kw["wrinkling"])
    logE = []
    for k in range(0, n_boot, m):
        rows = F_star[k:k + m]
        rows = np.concatenate([rows, np.repeat(rows[-1:], m - rows.shape[0], axis=0)])
        F_pad = np.stack([_pad(row[order], nb, 0.0) for row in rows])
        theta, _, _, new_anchor, conv, _ = _lm_program_batch(
            tile(th), tile(th), _free(depth_offset, fit_prestretch), tile(math.log(warm["E"])), anchor_b,
            tile(d_pad), jnp.asarray(F_pad), tile(sw_pad), tile(kw["h0"]), kw["a"], kw["Re"], kw["rho"], kw["g"],
            tile(dscale), np.float64(warm["lp"]), np.float64(kw["tol"]), np.bool_(True), cfg=cfg,
            max_steps=2 * _STEPS_PER_ANCHOR)
        theta, conv = np.asarray(theta), np.asarray(conv)
        codes = np.asarray(new_anchor[0].result)[:, :n]
        ok = conv & np.all((codes == RESULTS.successful) | ~used[order][None, :], axis=1)
        take = min(m, n_boot - k)
        logE.extend(float(theta[i, 0]) for i in range(take) if ok[i] and np.isfinite(theta[i, 0]))
    n_ok = len(logE)
    if n_ok < 0.9 * n_boot:
        return (math.nan, math.nan), n_ok, (f"bootstrap: only {n_ok} of {n_boot} replicates converged; "
                                            "no interval")
    lo, hi = np.quantile(np.asarray(logE), [0.025, 0.975])
    note = "" if n_ok == n_boot else f"bootstrap: {n_boot - n_ok} of {n_boot} replicates did not converge (left out)"
    return (math.exp(float(lo)), math.exp(float(hi))), n_ok, note


def _fit_impl(depth, force, *, h0, h0_known, contact, a, Re, rho, g, sigma, weights, absolute_sigma,
              depth_offset, loss, huber_delta, E0, max_steps, solve_rtol, tol, max_reweight,
              prestretch=1.0, fit_prestretch=False, noise=None, interval="wald", bootstrap=200, seed=0,
              wrinkling="taut"):
    contact = _validate.check_contact(contact)
    wrinkling = _validate.check_wrinkling(wrinkling)
    p = 1 + bool(depth_offset) + bool(fit_prestretch)
    d, F, w = check_data(depth, force, sigma, weights, n_params=p, allow_zero_depth=depth_offset)
    if fit_prestretch and prestretch is not None and not float(prestretch) > 1.0:
        prestretch = None  # no start value given: the best of the start values
    checked = _validate.check_parameters(E=_E_REF, h0=h0, depth=float(np.max(d)), contact=contact,
                                         a=a, Re=Re, rho=rho, g=g,
                                         prestretch=1.0 if prestretch is None else prestretch)
    if prestretch is not None:
        prestretch = float(checked["prestretch"])
    h0, a, Re, rho, g = (float(checked[k]) for k in ("h0", "a", "Re", "rho", "g"))
    if E0 is not None and not (np.isfinite(E0) and E0 > 0):
        raise ValueError(f"E0 must be finite and > 0 Pa; got {E0!r}")
    if loss not in LOSSES:
        raise ValueError(f"loss must be 'linear', 'huber' or 'tukey'; got {loss!r}")
    noise = _check_noise(noise, sigma)
    if interval not in INTERVALS:
        raise ValueError(f"interval must be one of {', '.join(INTERVALS)}; got {interval!r}")
    if interval == "bootstrap" and not (isinstance(bootstrap, (int, np.integer)) and 20 <= bootstrap <= 100_000):
        raise ValueError(f"bootstrap must be an integer number of replicates, 20 to 100000; got {bootstrap!r}")
    if not (isinstance(max_reweight, (int, np.integer)) and max_reweight >= 0):
        raise ValueError(f"max_reweight must be an integer >= 0; got {max_reweight!r}")
    kw = dict(h0=h0, contact=contact, a=a, Re=Re, rho=rho, g=g, depth_offset=depth_offset,
              absolute_sigma=absolute_sigma, max_steps=max_steps, solve_rtol=solve_rtol, tol=tol,
              prestretch=prestretch, fit_prestretch=bool(fit_prestretch), wrinkling=wrinkling)
    fin = dict(h0=h0, h0_known=h0_known, contact=contact, a=a, Re=Re, rho=rho, g=g,
               depth_offset=depth_offset, loss=loss, absolute_sigma=absolute_sigma,
               prestretch=prestretch, fit_prestretch=bool(fit_prestretch), noise=noise)
    raw, w_fit, info, note = _reweighted(d, F, w, noise=noise, loss=loss, huber_delta=huber_delta,
                                         max_reweight=max_reweight, E0=E0, kw=kw)
    res = _finish(raw, d, F, w_fit, w, robust_note=note, info=info, **fin)
    res = dataclasses.replace(res, wrinkling=wrinkling)
    if not res.success or interval == "wald":
        return res
    if "warm" not in raw:
        # A closed-form fit (no gravity, no offset): the roots of its reference are
        # the anchor of the held fits and the replicates.
        raw = dict(raw, warm=_closed_form_warm(raw, d, F, w_fit, kw))
    if interval == "profile":
        factors, why = _profile_interval(res, raw, w_fit, kw)
        extra = {}
    else:
        factors, n_ok, why = _bootstrap_interval(res, raw, w_fit, info, kw, int(bootstrap), int(seed))
        extra = dict(n_bootstrap=n_ok)
    E_ci = (res.E * factors[0], res.E * factors[1]) if h0_known else (math.nan, math.nan)
    S_ci = (res.stiffness * factors[0], res.stiffness * factors[1])
    message = res.message + ("; " + why if why else "")
    return dataclasses.replace(res, E_ci95=E_ci, stiffness_ci95=S_ci, interval=interval, message=message,
                               intervals={**res.intervals, interval: E_ci if h0_known else S_ci}, **extra)


def _closed_form_warm(raw: dict, d, F, w, kw) -> dict:
    """The `warm` point of a closed-form fit: a cold-start sequence at its modulus."""
    order, d_pad, _, _ = _sorted_setup(d, F, w)
    seg = int(raw["n_segments"])
    cfg = _curve_config(kw["contact"], seg, kw["solve_rtol"], kw["wrinkling"])
    lp = float(raw.get("lp", 1.0) or 1.0)
    anchor = _sequential_curve(cfg, d_pad, raw["E"], kw["h0"], kw["a"], kw["Re"], kw["rho"], kw["g"],
                               verify=False, lp=lp)
    return dict(anchor=jax.device_get(anchor), seg=seg, E=raw["E"], delta=0.0, lp=lp)


def _check_noise(noise: Any, sigma: Any) -> str:
    """The noise model: `noise`, or `DEFAULT_NOISE` for None; `"sigma"` when a `sigma`
    is given (it overrides)."""
    if noise is not None and noise not in NOISE_MODELS:
        raise ValueError(f"noise must be one of {', '.join(NOISE_MODELS)} (or None: {DEFAULT_NOISE}); "
                         f"got {noise!r}")
    if sigma is not None:
        return "sigma"
    return DEFAULT_NOISE if noise is None else noise


def fit(
    depth: Any,
    force: Any,
    h0: Any = None,
    contact: str = "stick",
    a: float = 5.5e-3,
    Re: float = 0.05,
    rho: float = 1000.0,
    g: float = 9.81,
    *,
    sigma: Any = None,
    weights: Any = None,
    absolute_sigma: bool = False,
    depth_offset: bool = False,
    loss: str = "linear",
    huber_delta: float = HUBER_DELTA,
    E0: float | None = None,
    fit_h0: bool = False,
    max_steps: int = 64,
    solve_rtol: float = 1e-10,
    tol: float = 1e-8,
    max_reweight: int = 20,
    prestretch: float | None = 1.0,
    fit_prestretch: bool = False,
    noise: str | None = None,
    interval: str = "wald",
    bootstrap: int = 200,
    seed: int = 0,
    wrinkling: str = "taut",
) -> FitResult:
    """Fit Young's modulus `E` to a force-depth curve (weighted least squares in `log E`).

    **Arguments:**

    - `depth`, `force`: the data (m, N), 1-D of equal length, depth > 0.
    - `h0`: membrane thickness (m), required: force data identify only `E*h0` (use
      `fit_stiffness` when `h0` is unknown).
    - `contact`: "stick", "slip" or "rounded" (see `fit_contacts` for both laws).
    - `a`, `Re`, `rho`, `g`: as in `solve`; `rho = 0` or `g = 0` switches gravity off.
    - `noise`: the noise model of the force, "relative" (standard deviation
      proportional to the model's force: load-cell and gain errors; the default, None),
      "absolute" (constant) or "mixed" (`sqrt(s_abs^2 + (s_rel F)^2)`, a floor plus a
      relative part). The scales are estimated from the residuals (reported as
      `noise_abs` in N and `noise_rel`); the weights come from the model's forces at
      the estimate, by reweighting until no parameter moves.
    - `sigma`: per-point standard deviations of the force (N); it overrides `noise`
      (reported as noise "sigma"). `weights`: per-point weights (multiply the noise
      model's). A zero weight drops a point.
    - `absolute_sigma`: take `sigma` as absolute (covariance `(J^T W J)^-1`, normal
      quantile) instead of relative (scaled by the residual variance, t quantile).
    - `depth_offset`: also fit `delta` with model depth = depth + delta (unknown
      contact point); depths >= 0 are then allowed.
    - `loss`: "linear" (least squares), "huber" (robust, by iterative reweighting,
      threshold `huber_delta` robust standard deviations of the standardized
      residuals, with every noise model) or "tukey" (Tukey's bisquare, redescending:
      gross outliers get weight 0; started from the Huber fit, whose robust scale it
      keeps). A reweighting that has not converged after
      `max_reweight` refits is a failure. Points given less than `OUTLIER_WEIGHT` of
      their weight are listed in `outliers`.
    - `interval`: the method of the 95 % interval of `E`: "wald" (t quantile on
      `log E`, the default), "profile" (profile likelihood: the other parameters
      refitted at each trial `E`; follows a curved `E`-offset valley) or "bootstrap"
      (`bootstrap` residual-bootstrap replicates, vectorized, drawn with `seed`).
      `intervals` holds every interval computed.
    - `E0`: start Levenberg-Marquardt from this modulus; default (None) is the
      scaling-law cold start, which is the exact answer without gravity.
    - `fit_h0`: asking for `h0` too raises `IdentifiabilityError` (see its message).
    - `prestretch`: the membrane's equibiaxial pre-stretch (-, 1 to 3; 1: none), held
      fixed; with `fit_prestretch` the start value of the fitted one (None or 1: the
      best of a few start values).
    - `fit_prestretch`: fit the pre-stretch together with `E` (parameter
      `log(prestretch - 1)`). The fit reports their correlation and the condition of
      `J^T W J`, and fails with a clear message (no numbers) when the estimates are
      correlated beyond `MAX_CORRELATION` (data that fix only the tension, e.g. only
      shallow points).
    - `max_steps`, `tol`: Levenberg-Marquardt limits (tolerance on `log E`, i.e. the
      relative change of `E`; the default 1e-8 sits above the ~1e-9 noise of the
      forward forces, which no smaller step can resolve); `solve_rtol`: accuracy of
      the forward solves.
    - `wrinkling`: the membrane law of the model, "taut" (default) or "relaxed"
      (tension-field membrane, as in `solve`); a soft membrane on liquid wrinkles, and
      a modulus fitted with the taut law is then biased (docs/fitting.md).

    **Returns:** a `FitResult`; `success` is False (with `message`) when the fit failed.

    **Raises:** `ValueError` on bad data or parameters, `IdentifiabilityError` for a
    joint `E`+`h0` fit or a missing `h0`.
    """
    if fit_h0:
        raise IdentifiabilityError(JOINT_E_H0_MESSAGE)
    if h0 is None:
        raise IdentifiabilityError("h0 is required to fit E. " + JOINT_E_H0_MESSAGE)
    return _fit_impl(depth, force, h0=h0, h0_known=True, contact=contact, a=a, Re=Re, rho=rho, g=g,
                     sigma=sigma, weights=weights, absolute_sigma=absolute_sigma,
                     depth_offset=depth_offset, loss=loss, huber_delta=huber_delta, E0=E0,
                     max_steps=max_steps, solve_rtol=solve_rtol, tol=tol, max_reweight=max_reweight,
                     prestretch=prestretch, fit_prestretch=fit_prestretch, noise=noise, interval=interval,
                     bootstrap=bootstrap, seed=seed, wrinkling=wrinkling)


# A thickness used only to carry the stiffness through the solver (the nondimensional
# problem depends on E h0 alone, so any value gives the same fit of E*h0).
_H0_CARRIER = 1e-3


def fit_stiffness(
    depth: Any,
    force: Any,
    contact: str = "stick",
    a: float = 5.5e-3,
    Re: float = 0.05,
    rho: float = 1000.0,
    g: float = 9.81,
    *,
    S0: float | None = None,
    **kwargs: Any,
) -> FitResult:
    """Fit the membrane stiffness `S = E*h0` (N/m) when `h0` is unknown.

    Same options as `fit` (`S0` is the starting stiffness). The result's `stiffness*`
    fields hold the answer; its `E*` fields are NaN and `h0` is None.
    """
    E0 = None if S0 is None else float(S0) / _H0_CARRIER
    return _fit_impl(depth, force, h0=_H0_CARRIER, h0_known=False, contact=contact, a=a, Re=Re,
                     rho=rho, g=g, E0=E0, **_fit_defaults(kwargs))


def _fit_defaults(kwargs: dict[str, Any]) -> dict[str, Any]:
    out = dict(sigma=None, weights=None, absolute_sigma=False, depth_offset=False, loss="linear",
               huber_delta=HUBER_DELTA, max_steps=64, solve_rtol=1e-10, tol=1e-8, max_reweight=20,
               prestretch=1.0, fit_prestretch=False, noise=None, interval="wald", bootstrap=200, seed=0,
               wrinkling="taut")
    unknown = set(kwargs) - set(out)
    if unknown:
        raise TypeError(f"unexpected keyword argument(s): {', '.join(sorted(unknown))}")
    out.update(kwargs)
    return out


def fit_contacts(
    depth: Any,
    force: Any,
    h0: Any = None,
    contacts: Sequence[str] = ("stick", "slip"),
    **kwargs: Any,
) -> dict[str, FitResult]:
    """Fit the same curve with several contact laws (default stick and slip).

    The paper brackets a real, poorly controlled contact by stick and slip: compare the
    moduli and residuals side by side (`format_contacts`). `h0=None` fits the
    stiffness `E*h0` instead. Other keyword arguments go to `fit`.
    """
    out = {}
    for c in contacts:
        if h0 is None:
            out[c] = fit_stiffness(depth, force, contact=c, **kwargs)
        else:
            out[c] = fit(depth, force, h0, contact=c, **kwargs)
    return out


# Akaike differences (Burnham & Anderson): below 2 the data cannot tell two models
# apart; beyond 10 the worse one has essentially no support.
AIC_INDISTINCT = 2.0
AIC_DECISIVE = 10.0


def compare_contacts(results: dict[str, FitResult]) -> dict[str, Any]:
    """Which contact law the data support: the Akaike information criterion of each
    successful fit (same data, same noise model), their differences from the best, and
    a verdict.

    **Returns:** `{"best": contact or None, "delta_aic": {contact: AIC - min AIC},
    "verdict": text}`; the verdict says the data cannot tell the laws apart when the
    difference is below `AIC_INDISTINCT` (2), prefer one weakly below `AIC_DECISIVE`
    (10), and clearly beyond.
    """
    ok = {c: r for c, r in results.items() if r.success and math.isfinite(r.aic)}
    if len(ok) < 2:
        return dict(best=None, delta_aic={}, verdict="fewer than two successful fits: no comparison")
    best = min(ok, key=lambda c: ok[c].aic)
    delta = {c: ok[c].aic - ok[best].aic for c in ok}
    gap = min(v for c, v in delta.items() if c != best)
    if gap < AIC_INDISTINCT:
        verdict = (f"the data cannot tell the contact laws apart (AIC differs by {gap:.2g} < "
                   f"{AIC_INDISTINCT:g}); report both")
    elif gap < AIC_DECISIVE:
        verdict = f"{best} is preferred, weakly (AIC lower by {gap:.3g}; decisive beyond {AIC_DECISIVE:g})"
    else:
        verdict = f"{best} is clearly preferred (AIC lower by {gap:.3g} > {AIC_DECISIVE:g})"
    return dict(best=best, delta_aic=delta, verdict=verdict)


def format_contacts(results: dict[str, FitResult]) -> str:
    """A side-by-side table of fits under different contact laws, with their
    log-likelihoods and AIC, and the verdict of `compare_contacts`."""
    known = all(r.h0 is not None for r in results.values())
    name, unit = ("E", "Pa") if known else ("E*h0", "N/m")
    head = (f"{'contact':<8} {name + ' [' + unit + ']':>14} {'stderr':>11} {'95 % interval':>25} {'rms [N]':>11} "
            f"{'log L':>10} {'AIC':>10} {'dAIC':>7}  ok")
    lines = [head]
    cmp = compare_contacts(results)
    for c, r in results.items():
        v, se, ci = (r.E, r.E_stderr, r.E_ci95) if known else (r.stiffness, r.stiffness_stderr, r.stiffness_ci95)
        dA = cmp["delta_aic"].get(c, math.nan)
        lines.append(f"{c:<8} {v:>14.6g} {se:>11.3g} {ci[0]:>12.6g}..{ci[1]:<12.6g} {r.rms:>11.3g} "
                     f"{r.log_likelihood:>10.2f} {r.aic:>10.2f} {dA:>7.2f}  {'yes' if r.success else 'NO: ' + r.message}")
    lines.append(f"contact law: {cmp['verdict']}")
    return "\n".join(lines)


# Curves per compiled batch of `fit_batch` (the last chunk is padded with copies): the
# curves of a chunk run in lockstep, so a larger chunk waits longer for its slowest.
_CURVE_CHUNK = 8


def _bad_input_result(e: Exception, contact: str, h0: float | None, loss: str) -> FitResult:
    nan = math.nan
    return FitResult(E=nan, E_stderr=nan, E_ci95=(nan, nan), stiffness=nan, stiffness_stderr=nan,
                     stiffness_ci95=(nan, nan), depth_offset=nan, depth_offset_stderr=nan,
                     rms=nan, weighted_rms=nan, n_points=0, n_params=0, dof=0, iterations=0,
                     success=False, message=f"bad input: {e}", contact=contact, h0=h0, a=math.nan,
                     Re=math.nan, rho=math.nan, g=math.nan, loss=loss, weights=np.zeros(0),
                     covariance=np.zeros((0, 0)), depth=np.zeros(0), force=np.zeros(0),
                     fitted_force=np.zeros(0), residuals=np.zeros(0), n_segments=0)


def _chunks(idx: list[int]):
    """`idx` in chunks of `_CURVE_CHUNK`, each padded with its last entry."""
    for k in range(0, len(idx), _CURVE_CHUNK):
        part = idx[k:k + _CURVE_CHUNK]
        yield part, part + [part[-1]] * (_CURVE_CHUNK - len(part))


def _group(keys: dict[int, Any]) -> dict[Any, list[int]]:
    out: dict[Any, list[int]] = {}
    for i, k in keys.items():
        out.setdefault(k, []).append(i)
    return out


def _fit_many(curves: dict[int, dict], *, contact, a, Re, rho, g, depth_offset, max_steps, solve_rtol, tol):
    """`_one_fit` for many curves at once: the reference sequences, the anchor
    sequences and one round of Levenberg-Marquardt each run as one program over a
    chunk of curves (`vmap`). `curves[i]` holds the checked `d, F, w` and `h0`.

    **Returns:** `{i: raw}` as `_one_fit`; `raw` is None for a curve that did not
    converge in that round (the caller fits it alone), with `E_hint` set when it got
    a valid point to start from."""
    gravity = rho * g > 0
    cols = _columns(depth_offset, False)
    prep = {}
    for i, c in curves.items():
        d, F, w = c["d"], c["F"], c["w"]
        order = np.argsort(d, kind="stable")
        d, F, w = d[order], F[order], w[order]
        n = d.size
        nb = _bucket(n)
        fscale = float(np.sqrt(np.mean(w * F**2)))
        used = w > 0
        if gravity:
            idx = np.flatnonzero(used)
            pick = idx[np.unique(np.round(np.linspace(0, idx.size - 1, min(idx.size, _GUESS_POINTS))).astype(int))]
            # Padded to the bucket: the anchor sequences' and LM's program (`_sequences`).
            d_ref = _pad(d[pick], nb, float(np.max(d[pick])))
        else:
            pick = np.arange(n)
            d_ref = _pad(d, nb, float(np.max(d)))
        prep[i] = dict(d=d, F=F, w=w, n=n, nb=nb, used=used, inverse=np.argsort(order), h0=c["h0"],
                       sw=_pad(10.0 * np.sqrt(w) / fscale, nb, 0.0), d_pad=_pad(d, nb, float(np.max(d))),
                       F_pad=_pad(F, nb, 0.0), pick=pick, d_ref=d_ref, dscale=float(np.max(d)))

    def unsorted(i, raw):
        inv = prep[i]["inverse"]
        for key in ("F", "J"):
            if key in raw:
                raw[key] = raw[key][inv]
        return raw

    def take(tree, k):
        return jax.tree_util.tree_map(lambda v: v[k], tree)

    raws: dict[int, Any] = {}
    # 1. The gravity-free reference at E_REF (all depths, or a few for the guess).
    ref_out = {}
    keys = {i: (q["d_ref"].size, _segments(a, Re, q["d_pad"], q["h0"], _E_REF, 0.0, 0.0, contact))
            for i, q in prep.items()}
    for (L, seg_ref), idx in _group(keys).items():
        cfg = _curve_config(contact, seg_ref, solve_rtol)
        for part, padded in _chunks(idx):
            d_ref = np.stack([prep[i]["d_ref"] for i in padded])
            h0 = np.array([prep[i]["h0"] for i in padded])
            out = jax.device_get(_sequences(cfg, d_ref, np.full(len(padded), _E_REF), h0, a, Re, 0.0, 0.0,
                                            verify=not gravity)[0])
            delta = d_ref / Re
            for k, i in enumerate(part):
                ref_out[i] = (take(out, k), seg_ref, delta[k])
    # 2. The start point of each curve (closed form without gravity or offset).
    start = {}
    for i, q in prep.items():
        out_ref, seg_ref, delta_ref = ref_out[i]
        pick, used, w, F, d, h0 = q["pick"], q["used"], q["w"], q["F"], q["d"], q["h0"]
        closed = not gravity and not depth_offset
        st = _start_guess(out_ref, pick, used, w, F, d, h0, Re, rho, g, gravity=gravity, closed_form=closed)
        if "fail" in st:
            raws[i] = st
            continue
        E_guess = st["E"]
        if closed:
            Ff = st["F"]
            raws[i] = unsorted(i, dict(E=E_guess, delta=0.0, F=Ff, J=Ff[:, None], iterations=0, converged=True,
                                       n_segments=seg_ref,
                                       note="closed form: F is proportional to E*h0 without gravity"))
            continue
        anchor = None if gravity else (out_ref, delta_ref, np.float64(0.0), np.float64(1.0))
        seg = _segments(a, Re, d, h0, E_guess, rho, g, contact)
        if anchor is not None and seg != seg_ref:
            anchor = None
        start[i] = (E_guess, seg, anchor)
    # 3. Anchor sequences and one round of Levenberg-Marquardt, by chunks of curves.
    keys = {i: (prep[i]["nb"], start[i][1], start[i][2] is None) for i in start}
    for (nb, seg, need_anchor), idx in _group(keys).items():
        cfg = _curve_config(contact, seg, solve_rtol)
        for part, padded in _chunks(idx):
            E = np.array([start[i][0] for i in padded])
            h0 = np.array([prep[i]["h0"] for i in padded])
            d_pad = np.stack([prep[i]["d_pad"] for i in padded])
            if need_anchor:
                anchor = _sequences(cfg, d_pad, E, h0, a, Re, rho, g, verify=False)
            else:
                anchors = [start[i][2] for i in padded]
                anchor = jax.tree_util.tree_map(lambda *v: np.stack([np.asarray(x) for x in v]), *anchors)
            anchor = jax.tree_util.tree_map(np.asarray, anchor)
            theta0 = np.zeros((len(padded), 3))
            theta, Fm, J, new_anchor, conv, steps = _lm_program_batch(
                theta0, theta0, _free(depth_offset, False), np.log(E), anchor, jnp.asarray(d_pad),
                jnp.asarray(np.stack([prep[i]["F_pad"] for i in padded])),
                jnp.asarray(np.stack([prep[i]["sw"] for i in padded])), jnp.asarray(h0), a, Re, rho, g,
                np.asarray([prep[i]["dscale"] for i in padded]), np.float64(1.0), np.float64(tol), np.bool_(True),
                cfg=cfg, max_steps=min(_STEPS_PER_ANCHOR, max_steps))
            theta, Fm, J, conv, steps = (np.asarray(v) for v in (theta, Fm, J, conv, steps))
            codes_all = np.asarray(new_anchor[0].result)
            for k, i in enumerate(part):
                q = prep[i]
                n = q["n"]
                E_new = float(E[k] * math.exp(float(theta[k, 0])))
                delta_new = float(theta[k, 1]) * q["dscale"]
                ok_lanes = bool(np.all(codes_all[k, :n][q["used"]] == RESULTS.successful))
                finite = bool(np.all(np.isfinite(theta[k]))) and E_new > 0
                need = _segments(a, Re, q["d"] + delta_new, q["h0"], E_new, rho, g, contact) if finite else seg
                if ok_lanes and bool(conv[k]) and need <= seg:
                    raws[i] = unsorted(i, dict(E=E_new, delta=delta_new, F=Fm[k, :n], J=J[k, :n][:, cols],
                                               iterations=int(steps[k]), converged=True, n_segments=seg, note=""))
                else:
                    raws[i] = None if not (finite and ok_lanes) else dict(hint=(E_new, delta_new))
    return raws


def fit_batch(
    depths: Sequence[Any],
    forces: Sequence[Any],
    h0: Any = None,
    contact: str = "stick",
    *,
    sigmas: Sequence[Any] | None = None,
    vectorize: bool | None = None,
    devices: Any = None,
    **kwargs: Any,
) -> FitBatch:
    """Fit many curves (e.g. one per patient), each with its own success flag.

    `depths`, `forces` (and `sigmas`): sequences of 1-D arrays (ragged allowed) or 2-D
    arrays, one row per curve. `h0` is a scalar or one value per curve (None: fit the
    stiffness `E*h0` of each, as `fit_stiffness`). Other keyword arguments go to `fit`.

    With `vectorize`, curves are fitted in chunks of `_CURVE_CHUNK` (8) as
    one `vmap`-ed program each (reference solves, anchor sequences and a round of
    Levenberg-Marquardt over all curves of a chunk at once; the last chunk is padded
    with copies); a curve that does not converge within that round is then fitted
    alone, from where it got to. Robust (`loss="huber"`) fits, fits with a given `E0`
    (or `S0`) and a batch of one are fitted one by one, as with `vectorize=False`. The
    two agree to the fit's tolerance `tol`. `vectorize=None` (default) vectorizes
    only when JAX runs on an accelerator: on a CPU the lanes of a chunk cost as much as
    separate fits and the chunk runs in lockstep with its slowest curve (measured on 2
    cores, 100 gravity curves: 0.45 s per curve vectorized, 0.35 s one by one). A
    curve with bad data gets `success=False` and the error as its message instead of
    stopping the batch.

    `devices` (as in `solve`: by default every local accelerator): on accelerators, curves
    fitted one by one are shared out over the devices, one thread per device fitting
    its curves there (`jax.default_device`); `1` fits them all on one device. Host
    (CPU) devices are not run at once (see `solve`); the results do not depend on it.
    """
    if vectorize is None:
        vectorize = jax.default_backend() != "cpu"
    m = len(depths)
    if len(forces) != m:
        raise ValueError(f"{m} depth curves but {len(forces)} force curves")
    if sigmas is not None and len(sigmas) != m:
        raise ValueError(f"{m} depth curves but {len(sigmas)} sigma curves")
    known = h0 is not None
    h0s = np.broadcast_to(np.asarray(h0, dtype=object), (m,)) if known else [None] * m
    geometry = dict(a=kwargs.pop("a", 5.5e-3), Re=kwargs.pop("Re", 0.05), rho=kwargs.pop("rho", 1000.0),
                    g=kwargs.pop("g", 9.81))
    E0 = kwargs.pop("E0", None)
    if not known and kwargs.get("S0") is not None:
        E0 = float(kwargs.pop("S0")) / _H0_CARRIER
    kwargs.pop("S0", None)
    fit_h0 = kwargs.pop("fit_h0", False)
    opts = _fit_defaults(kwargs)
    results: list[FitResult | None] = [None] * m
    prepared: dict[int, dict] = {}
    p = 2 if opts["depth_offset"] else 1
    for i in range(m):
        h0_i = float(h0s[i]) if known else _H0_CARRIER
        sigma = None if sigmas is None else sigmas[i]
        try:
            if fit_h0:
                raise IdentifiabilityError(JOINT_E_H0_MESSAGE)
            if opts["loss"] not in LOSSES:
                raise ValueError(f"loss must be 'linear', 'huber' or 'tukey'; got {opts['loss']!r}")
            if E0 is not None and not (np.isfinite(E0) and E0 > 0):
                raise ValueError(f"E0 must be finite and > 0 Pa; got {E0!r}")
            c = _validate.check_contact(contact)
            d, F, w = check_data(depths[i], forces[i], sigma, opts["weights"], n_params=p,
                                 allow_zero_depth=opts["depth_offset"])
            chk = _validate.check_parameters(E=_E_REF, h0=h0_i, depth=float(np.max(d)), contact=c, **geometry)
        except ValueError as e:
            results[i] = _bad_input_result(e, contact, float(h0s[i]) if known else None, opts["loss"])
            continue
        prepared[i] = dict(d=d, F=F, w=w, h0=float(chk["h0"]), sigma=sigma)

    def alone(i, E_start=None):
        q = prepared[i]
        kw = dict(opts, sigma=q["sigma"])
        try:
            return _fit_impl(depths[i], forces[i], h0=q["h0"], h0_known=known, contact=contact, E0=E_start,
                             **geometry, **kw)
        except ValueError as e:
            return _bad_input_result(e, contact, q["h0"] if known else None, opts["loss"])

    vector = (vectorize and opts["loss"] == "linear" and E0 is None and len(prepared) > 1
              and opts["prestretch"] == 1.0 and not opts["fit_prestretch"] and opts["interval"] == "wald"
              and opts["wrinkling"] == "taut"
              and (sigmas is not None or _check_noise(opts["noise"], None) == "absolute"))
    if vector:
        g_ = {k: float(_validate.check_parameters(E=_E_REF, h0=1e-3, depth=1e-3, contact=contact,
                                                   **geometry)[k]) for k in ("a", "Re", "rho", "g")}
        raws = _fit_many(prepared, contact=_validate.check_contact(contact), **g_,
                         depth_offset=opts["depth_offset"], max_steps=opts["max_steps"],
                         solve_rtol=opts["solve_rtol"], tol=opts["tol"])
        fin = dict(h0_known=known, contact=_validate.check_contact(contact), **g_,
                   depth_offset=opts["depth_offset"], loss="linear", absolute_sigma=opts["absolute_sigma"])
        for i, raw in raws.items():
            q = prepared[i]
            if raw is None or "hint" in raw:
                E_start = None if raw is None else raw["hint"][0]
                results[i] = alone(i, E_start)
            else:
                results[i] = _finish(raw, q["d"], q["F"], q["w"], q["w"], h0=q["h0"],
                                     noise="absolute" if q["sigma"] is None else "sigma", **fin)
    left = [i for i in prepared if results[i] is None]
    from ._batch import local_devices

    spread = local_devices(devices)
    if len(spread) > 1 and len(left) > 1 and spread[0].platform != "cpu":
        from concurrent.futures import ThreadPoolExecutor

        def share(k):
            with jax.default_device(spread[k]):
                return {i: alone(i, E0) for i in left[k :: len(spread)]}

        with ThreadPoolExecutor(len(spread)) as pool:
            for part in pool.map(share, range(len(spread))):
                for i, r in part.items():
                    results[i] = r
    for i in left:
        if results[i] is None:
            results[i] = alone(i, E0)
    return FitBatch(
        E=np.array([r.E for r in results]),
        E_stderr=np.array([r.E_stderr for r in results]),
        E_ci95=np.array([r.E_ci95 for r in results]),
        rms=np.array([r.rms for r in results]),
        success=np.array([r.success for r in results]),
        message=[r.message for r in results],
        results=results,
    )


# --------------------------------------------------------------------------- plot


def plot_fit(results: FitResult | dict[str, FitResult], path: str | os.PathLike[str], title: str | None = None) -> None:
    """Plot the data against the fitted curve(s) and the residuals; write a PNG atomically.

    `results` is one `FitResult` or a mapping contact -> `FitResult` (`fit_contacts`).
    Needs matplotlib (the `plot` extra): `ImportError` with instructions otherwise.
    """
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError(
            "plotting needs matplotlib: pip install 'membrane_jax[plot]' (or pip install matplotlib)"
        ) from None
    from ._cli import write_bytes_atomic

    if isinstance(results, FitResult):
        results = {results.contact: results}
    fig = Figure(figsize=(6.4, 6.0))
    ax, axr = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    first = next(iter(results.values()))
    ax.plot(first.depth * 1e3, first.force, "o", ms=4, color="k", label="data")
    for c, r in results.items():
        order = np.argsort(r.depth)
        if r.success:
            if r.h0 is not None:
                lab = f"{c}: E = {r.E:.4g} Pa"
            else:
                lab = f"{c}: E*h0 = {r.stiffness:.4g} N/m"
            ax.plot(r.depth[order] * 1e3, r.fitted_force[order], "-", label=lab)
            axr.plot(r.depth[order] * 1e3, r.residuals[order], ".-", label=c)
            if r.outliers:
                k = list(r.outliers)
                ax.plot(r.depth[k] * 1e3, r.force[k], "x", ms=9, mew=2, color="tab:red",
                        label=f"{c}: outliers ({len(k)}, down-weighted)")
        else:
            ax.plot([], [], " ", label=f"{c}: fit failed")
    axr.axhline(0.0, color="0.5", lw=0.8)
    ax.set_ylabel("force [N]")
    axr.set_ylabel("residual [N]")
    axr.set_xlabel("depth [mm]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or "membrane-jax fit")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    write_bytes_atomic(path, buf.getvalue())
