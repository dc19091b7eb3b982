"""The fit's Levenberg-Marquardt stop (membrane_jax._fit._LevenbergMarquardt) on a toy
least-squares problem with a nonzero residual (linear convergence, as a noisy fit has):
no forward solves, the reference optimum from plain Gauss-Newton in NumPy."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import optimistix as optx
from membrane_jax import _fit

TOL = 1e-8
X = np.array([0.5, 1.0, 1.5, 2.0, 2.5])
# exp(0.3 x) with 5 % misfit: the residual at the optimum is far from zero.
Y = np.exp(0.3 * X) * np.array([1.05, 0.95, 1.04, 0.97, 1.02])


def _lm(max_steps):
    def fn(y, _):
        theta = y["theta"]
        r = jnp.exp(theta[0] * X) - Y
        # The fit's convention: the point evaluated is the last element of the aux.
        return r, (r, theta)

    solver = _fit._LevenbergMarquardt(rtol=TOL, atol=TOL)
    return optx.least_squares(fn, solver, {"theta": jnp.zeros(1)}, has_aux=True, max_steps=max_steps,
                              throw=False)


def _trial(out):
    """The next trial step from the returned point, in units of the tolerance."""
    v = np.asarray(out.value["theta"])
    return float(np.max(np.abs(np.asarray(out.state.y_eval["theta"]) - v) / (TOL + TOL * np.abs(v))))


def _optimum():
    theta = 0.0
    for _ in range(200):
        e = np.exp(theta * X)
        J = X * e
        theta -= float(J @ (e - Y) / (J @ J))
    return theta


def test_stop_comes_at_the_first_point_whose_next_step_is_below_tolerance():
    out = _lm(64)
    assert out.result == optx.RESULTS.successful
    n = int(out.stats["num_steps"])
    assert _trial(out) < 1.0
    # One step earlier the next step was not yet below the tolerance: the stop did not
    # come late (measured from the point before the last step, as optimistix passes it
    # to `terminate`, it came one evaluation late).
    before = _lm(n - 1)
    assert before.result != optx.RESULTS.successful  # stopped by max_steps
    assert _trial(before) >= 1.0
    # And stopping there is converged to the tolerance.
    theta = float(out.value["theta"][0])
    opt = _optimum()
    assert abs(theta - opt) < 2 * TOL * (1 + abs(opt))
    # The returned aux is the returned point's (the solver state's aux).
    np.testing.assert_array_equal(np.asarray(out.state.aux[-1]), np.asarray(out.value["theta"]))
