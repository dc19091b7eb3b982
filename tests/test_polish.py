"""Converged lanes that fail the first-integral check get two full Newton steps more
before the verdict is final (`membrane_jax._solve._polish`).

The stability map's case (stick, 2048 segments) takes about a minute, so the fast tests
make the failure by perturbing a converged root (the premise, a failed check, is
asserted); the slow test runs the map's case against SciPy `solve_bvp`.
"""

import equinox as eqx
import jax
import membrane_jax as mj
import numpy as np
import pytest
from membrane_jax._shooting import check_state
from membrane_jax._solution import RESULTS
from membrane_jax._solve import _params, _polish, _solve_chunked, make_config

# The lanes of `solve(np.array([1e6, 2e6]), 1e-3, 6e-3)` (as in tests/test_ladder.py:
# the same compiled program).
Re, a, E, h0, d = 0.05, 5.5e-3, np.array([1e6, 2e6]), 1e-3, 6e-3
C = E * h0 / 3.0
LANES = (np.full(2, a / Re), np.full(2, d / Re), 1000.0 * 9.81 * Re**2 / C)
CFG = make_config("stick", 16)
POLISH_TOL = 1e-9


def _with_lane(out, j, **fields):
    for name, value in fields.items():
        v = np.array(getattr(out, name))
        v[j] = value
        out = eqx.tree_at(lambda o, n=name: getattr(o, n), out, v)
    return out


def _first_integral(out, j):
    scales = jax.tree_util.tree_map(lambda v: v[j], out.scales)
    params = _params(CFG, *(v[j] for v in LANES))
    check = jax.jit(check_state, static_argnums=0)  # eager diffrax would take minutes
    return float(check(CFG, out.x[j], params, scales).first_integral_error)


def test_a_perturbed_root_fails_the_check_and_is_polished_back():
    out = _solve_chunked(CFG, POLISH_TOL, 0, False, False, *LANES)
    assert np.all(out.result == RESULTS.successful)
    # Lane 0: node states moved by 1e-6 of their scales (well within what Newton
    # contracts in two steps), and reported as the verification failure it now is.
    rng = np.random.default_rng(0)
    x = np.array(out.x)
    x[0, CFG.n_head:-1] += 1e-6 * rng.standard_normal(x.shape[1] - CFG.n_head - 1)
    bad = _with_lane(out, 0, x=x[0])
    assert _first_integral(bad, 0) > 1e-6  # the premise: the check fails there
    bad = _with_lane(bad, 0, result=RESULTS.verification_failed, F=np.nan)
    fixed = _polish(CFG, POLISH_TOL, 0, LANES, bad)
    assert fixed.result[0] == RESULTS.successful
    assert fixed.first_integral_error[0] < 1e-6
    assert fixed.F[0] == pytest.approx(out.F[0], rel=1e-12)
    assert fixed.P0[0] == pytest.approx(out.P0[0], rel=1e-10)
    assert fixed.iterations[0] == out.iterations[0] + 2  # the two steps are counted
    # The other lane is untouched.
    for name in ("F", "P0", "result", "iterations", "first_integral_error"):
        assert getattr(fixed, name)[1] == getattr(out, name)[1], name


def test_a_lane_the_steps_cannot_mend_stays_failed_with_nothing_half_written():
    out = _solve_chunked(CFG, POLISH_TOL, 0, False, False, *LANES)
    x = np.array(out.x)
    x[1, CFG.n_head:-1] = 0.0  # nowhere near the root: two steps cannot get there
    bad = _with_lane(out, 1, x=x[1], result=RESULTS.verification_failed, F=np.nan, P0=np.nan,
                     first_integral_error=0.5)
    fixed = _polish(CFG, POLISH_TOL, 0, LANES, bad)
    assert fixed.result[1] == RESULTS.verification_failed
    assert np.isnan(fixed.F[1]) and np.isnan(fixed.P0[1])
    assert fixed.first_integral_error[1] == 0.5  # the first attempt's figure stands
    assert fixed.iterations[1] == out.iterations[1] + 2
    np.testing.assert_array_equal(fixed.x[1], x[1])


@pytest.mark.slow
def test_the_maps_first_integral_failure_succeeds_after_the_polish():
    """Stick, E 10 kPa, h0 0.1 mm, depth 5.21001 um (the map's CSV), a/Re 0.02, gravity,
    2048 segments: converged with a first integral of 6.4e-6 (session 23,
    `verification_failed`); with the two steps it succeeds (measured 1.9e-8) and
    agrees with `solve_bvp`. Reference: tests/reference_scipy.py at tol 1e-9 from 4001
    nodes (185 s; benchmarks/results/verification_k1430_session23.txt), run once
    rather than here."""
    ref_force, ref_pressure = 1.857687659649214e-07, 2.365581536884336e-05
    sol = mj.solve(1e4, 1e-4, 5.21001e-6, "stick", a=1e-3, Re=0.05, throw=False)
    assert bool(sol.success), RESULTS.message(int(sol.result))
    assert float(sol.first_integral_error) < 1e-6
    assert float(sol.force) == pytest.approx(ref_force, rel=1e-9)
    assert float(sol.pressure) == pytest.approx(ref_pressure, rel=1e-8)
