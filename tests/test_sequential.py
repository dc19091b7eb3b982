"""`solve(..., sequential=True)`: warm-started sequences agree with cold-started batches.

Each case of a sequence starts its Newton solve from its neighbour's solution; where that
fails (a very different neighbour, a failed one), the cold start follows. So results must
not depend on the order or on the neighbours, only the work does.
"""

from __future__ import annotations

import membrane_jax
import numpy as np
import pytest
from membrane_jax._shooting import _WARM_EVALS

import helpers as h


def _sequential(contact, cases, order):
    x = h.arrays([cases[i] for i in order])
    sol = membrane_jax.solve(x["E"], x["h0"], x["depth"], contact, x["a"], x["Re"], x["rho"],
                             x["g"], throw=False, n_segments=h.SEGMENTS, sequential=True)
    inverse = np.argsort(order)
    return {f: np.asarray(getattr(sol, f))[inverse] for f in ("force", "pressure", "R0", "result",
                                                              "success", "iterations")}


@pytest.mark.parametrize("contact", ["stick", pytest.param("slip", marks=pytest.mark.slow)])
def test_sequence_of_unrelated_cases_matches_batch(contact):
    """The default batch's 13 unrelated cases (E 300 Pa to 1e8 Pa, two geometries, a
    folding lane) in a shuffled order: warm starts mostly fail and the cold start takes
    over; every lane has the batch's result code and, where successful, its numbers.
    The cold start after a failed warm start is the lazy path (its guesses computed
    only then): a successful lane that took more evaluations than the warm attempt's
    budget went through it."""
    cases = h.BATCH_CASES
    order = np.random.default_rng(1).permutation(len(cases))
    seq = _sequential(contact, cases, order)
    ref = h.default_batch(contact)
    np.testing.assert_array_equal(seq["result"], np.asarray(ref.result))
    ok = np.asarray(ref.success)
    assert ok.sum() >= len(cases) - 1
    # `solve` runs the sequence in (a/Re, depth, G) order (`np.lexsort`); lanes up
    # to its first success are cold starts of their own, every later one a warm step.
    # A warm step that succeeded past the warm budget went through the fallback.
    x = h.arrays(cases)
    G = x["rho"] * x["g"] * x["Re"] ** 2 / (x["E"] * x["h0"] / 3.0)
    run = np.lexsort((G, x["depth"] / x["Re"], x["a"] / x["Re"]))
    warm_step = np.zeros(len(cases), bool)
    warm_step[run[np.argmax(ok[run]) + 1:]] = True
    assert np.any(warm_step & ok & (seq["iterations"] > _WARM_EVALS)), (seq["iterations"], run)
    for f in ("force", "pressure", "R0"):
        assert np.max(h.rel(seq[f][ok], np.asarray(getattr(ref, f))[ok])) < 1e-9, f
    assert np.all(np.isnan(seq["force"][~ok]))


def test_depth_curve_is_cheaper_and_equal():
    """A force-depth curve (stick, gravity, 16 depths given in reverse order): the same
    forces as the cold-started batch to 1e-9, in fewer residual evaluations (measured
    71 against 107 since the refined cold-start guess of session 8; before it the cold
    batch took ~2.5x as many and the sequence under half of them)."""
    depths = np.linspace(0.5e-3, 8e-3, h.BATCH)
    cases = [h.case(1e6, d) for d in depths]
    order = np.arange(len(cases))[::-1]
    seq = _sequential("stick", cases, order)
    ref = h.batch_solve("stick", cases)
    assert np.all(seq["success"]) and np.all(np.asarray(ref.success))
    assert np.max(h.rel(seq["force"], np.asarray(ref.force))) < 1e-9
    assert np.max(h.rel(seq["pressure"], np.asarray(ref.pressure))) < 1e-9
    assert seq["iterations"].sum() < 0.8 * np.asarray(ref.iterations).sum(), (
        seq["iterations"], np.asarray(ref.iterations))
