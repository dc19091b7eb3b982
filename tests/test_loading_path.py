"""Last attempts along the loading path (`membrane_jax._solve._loading_paths`): a case
that did not converge next to the fold is solved at increasing depth, from a fraction
of its own, up to the target; a fold on the way is the verdict.

The bookkeeping is tested with a fake path; the path itself on a map case (stick, E
10 kPa, h0 0.1 mm, depth 20 mm, a/Re 0.5, gravity, 16 segments: `no_convergence_steep`
in session 32's map, where the same column folds at 3.8 mm) and on an ordinary case,
where it must reach the target and agree with the plain solve.
"""

import equinox as eqx
import membrane_jax as mj
import numpy as np
import pytest
from membrane_jax import _solve
from membrane_jax._solution import RESULTS

import helpers as h


class _Scales(eqx.Module):
    state: np.ndarray  # (lanes, 5); column 2: the guess's largest slope angle (rad)


def _outputs(results, iterations, lane_ids, angles=None):
    n = len(results)
    z = np.zeros(n)
    state = np.ones((n, 5))
    state[:, 2] = 1.4 if angles is None else angles
    return _solve._LaneOutput(F=np.full(n, np.nan), Fm=z, Fp=z, P0=z, R0=z, alpha0=z, T_s0=z, lam_s0=z,
                              lam_phi0=z, min_T_phi=z, first_integral_error=z,
                              result=np.asarray(results, np.int32), iterations=np.asarray(iterations),
                              profile=None, x=z, scales=_Scales(state)), np.asarray(lane_ids)


def _gather(outputs, n, field):
    """What `solve`'s `gather` makes of `outputs`: later groups override earlier ones."""
    full = np.full(n, np.nan)
    for idx, out, _ in outputs:
        full[idx] = getattr(out, field)
    return full


def test_bookkeeping_of_loading_paths(monkeypatch):
    """Which lanes take the path (`no_convergence_steep` at any segment count,
    `no_convergence` below 256 and with a steep guess only; successes and verification
    failures never), at
    which segment count (the more of the lane's and `segments_for` at the first start
    depth, or the caller's fixed count), what is kept (successes and folds) and how the
    evaluations add up (every attempt, kept or not)."""
    nc, steep, ok, vf, fold = (RESULTS.no_convergence, RESULTS.no_convergence_steep, RESULTS.successful,
                               RESULTS.verification_failed, RESULTS.edge_folded)
    calls = []

    def fake_segments_for(a, delta, G, contact):
        return np.where(a > 0.3, 64, 16)  # lane id in G; the wide punch needs 64 here

    def fake_path(cfg, polish_tol, n_profile, a, delta, G):
        ids = np.asarray(G).astype(int)
        calls.append((cfg.n_segments, sorted(set(ids.tolist()))))
        verdict = {0: fold, 1: nc, 5: ok}
        out, _ = _outputs([verdict[i] for i in ids], [7] * len(ids), ids)
        return eqx.tree_at(lambda o: o.F, out, np.where(ids == 5, 5.0, np.nan))

    monkeypatch.setattr(_solve, "segments_for", fake_segments_for)
    monkeypatch.setattr(_solve, "_loading_path_batch", fake_path)
    a = np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    G = np.arange(7.0)
    # Lane 6: not converged, but its guess is not steep (0.8 rad < _PATH_MIN_ANGLE).
    first, idx0 = _outputs([steep, nc, ok, vf, nc], [100, 200, 10, 20, 30], [0, 1, 2, 3, 6],
                           angles=[1.4, 1.4, 1.4, 1.4, 0.8])
    second, idx1 = _outputs([nc, steep], [300, 400], [4, 5])
    outputs = [(idx0, first, mj._solve.make_config("stick", 16)), (idx1, second, mj._solve.make_config("stick", 256))]

    got = _solve._loading_paths(lambda N: mj._solve.make_config("stick", N), 0.0, 0, list(outputs), a, a, G, None)
    assert calls == [(16, [1]), (64, [0]), (256, [5])]
    assert _gather(got, 7, "result").tolist() == [fold, nc, ok, vf, nc, ok, nc]
    assert _gather(got, 7, "iterations").tolist() == [107, 207, 10, 20, 300, 407, 30]
    F = _gather(got, 7, "F")
    assert F[5] == 5.0 and np.all(np.isnan(F[:5])) and np.isnan(F[6])
    # The segment count the kept lanes were solved with rides along.
    assert {int(i): cfg.n_segments for idx, _, cfg in got[2:] for i in idx} == {0: 64, 5: 256}

    calls.clear()
    _solve._loading_paths(lambda N: mj._solve.make_config("stick", N), 0.0, 0, list(outputs), a, a, G, 32)
    assert sorted(calls) == [(32, [0, 1, 5])]


# The map case (session 32's `stability_map.csv`): 16 segments is what `solve` picks.
_MAP_CASE = dict(E=1e4, h0=1e-4, a=0.025, Re=0.05)


def _map_solve(depth, **kw):
    c = _MAP_CASE
    return mj.solve(c["E"], c["h0"], depth, "stick", c["a"], c["Re"], throw=False, n_segments=16, **kw)


def test_map_case_next_to_the_fold_ends_folded(monkeypatch):
    """20 mm: the cold start and its second attempts end `no_convergence_steep` (the
    map's outcome); with the loading path, `edge_folded`. 3.84 mm, the map's next
    depth up the same column: the plain cold start itself converges to a folded state
    (the fold the path meets on the way is there without it)."""
    folded = _map_solve(0.02)
    assert int(folded.result) == RESULTS.edge_folded, folded.message
    assert np.isnan(folded.force) and not bool(folded.success)
    assert "fold" in str(folded.message)

    monkeypatch.setattr(_solve, "_loading_paths", lambda *args: args[3])
    plain = _map_solve(0.02)
    assert int(plain.result) == RESULTS.no_convergence_steep
    assert int(folded.iterations) > int(plain.iterations)  # the path's evaluations count
    shallower = _map_solve(0.00383877)
    assert int(shallower.result) == RESULTS.edge_folded


def _nondimensional(c):
    """`C = E h0 / 3` (N/m) and the one-lane arrays `(a/Re, d/Re, G)` of a case of `helpers`."""
    C = c["E"] * c["h0"] / 3.0
    return C, tuple(np.array([v]) for v in (c["a"] / c["Re"], c["depth"] / c["Re"], c["rho"] * c["g"] * c["Re"] ** 2 / C))


def test_loading_path_reaches_an_ordinary_target():
    """On a case the cold start solves (the paper's, 16 segments), the path walks from
    an eighth of the depth to the target without folding, and its target state is the
    plain solve's: force and pressure to 1e-9."""
    c = h.case(1e6, 6e-3)
    plain = h.single_solve("stick", c)
    C, (a, delta, G) = _nondimensional(c)
    out = _solve._loading_path_batch(mj._solve.make_config("stick", 16), 1e-9, 0, a, delta, G)
    assert int(out.result[0]) == RESULTS.successful
    assert float(out.F[0]) * C * c["Re"] == pytest.approx(float(plain.force), rel=1e-9)
    assert float(out.P0[0]) * C / c["Re"] == pytest.approx(float(plain.pressure), rel=1e-9)
    # A cold start and 12 steps of 2^(1/4) (more if a step was retried).
    assert int(out.iterations[0]) > int(plain.iterations)


def test_failed_cold_starts_of_the_path_are_capped():
    """The suite's fold case (E 300 Pa, 10 mm, stick, 16 segments): the path's cold
    starts at 1/8 and 1/4 of the depth do not converge and stop at
    `_PATH_START_EVALS` evaluations each (139 and 125 uncapped, measured); the one at
    1/2 converges to a folded state, well inside the cap."""
    c = h.FOLD_CASE
    C, (a, delta, G) = _nondimensional(c)
    tr = _solve._loading_path_traces(mj._solve.make_config("stick", 16), a, delta, G)
    depth = np.asarray(tr["trace_depth"][0]) / delta[0]
    conv, fold, evals = (np.asarray(tr[k][0]) for k in ("trace_conv", "trace_folded", "trace_evals"))
    assert depth[:3] == pytest.approx([1 / 8, 1 / 4, 1 / 2])
    assert conv[:3].tolist() == [False, False, True] and bool(fold[2])
    assert evals[:2].tolist() == [_solve._PATH_START_EVALS] * 2 and evals[2] < _solve._PATH_START_EVALS
    assert int(np.count_nonzero(evals)) == 3 and bool(tr["folded"][0]) and not bool(tr["reached"][0])


def _fake_walk(monkeypatch, warm_ok, cold_ok, folds):
    """`_loading_path_walk` on one lane (target depth 1) with a stand-in Newton solve:
    at depth `d`, a warm step converges where `warm_ok(d)`, a cold start where
    `cold_ok(d)`, and a converged state folds where `folds(d)`. Returns the final state
    and the solves as (depth, warm, converged, folded)."""
    import jax
    import jax.numpy as jnp

    class _Check:
        def __init__(self, d):
            self.max_alpha = jnp.where(folds(d), 2.0, 1.0)

    def fake_continuation(cfg, p, axis, warm, points, eval_cap):
        conv = jnp.where(warm.use, warm_ok(p.delta), cold_ok(p.delta))
        return warm.x + p.delta, conv, jnp.where(warm.use, 3, 10), None, jnp.zeros(())

    monkeypatch.setattr(_solve, "continuation_solve", fake_continuation)
    monkeypatch.setattr(_solve, "check_state", lambda cfg, x, p, scales: _Check(p.delta))
    monkeypatch.setattr(_solve, "cold_start_scales", lambda cfg, p: jnp.zeros(()))
    cfg = mj._solve.make_config("stick", 16)
    walk = jax.vmap(lambda d: _solve._loading_path_walk(cfg, _solve._params(cfg, 0.02, d, 0.0)),
                    axis_name=_solve._LANES)
    c = jax.device_get(walk(np.array([1.0])))
    n = int(c["solves"][0])
    depth, conv, fold, evals = (np.asarray(c[k][0][:n]) for k in
                                ("trace_depth", "trace_conv", "trace_folded", "trace_evals"))
    return c, [(float(d), bool(e == 3), bool(v), bool(f)) for d, e, v, f in zip(depth, evals, conv, fold)]


def test_a_path_whose_steps_fail_starts_again_deeper(monkeypatch):
    """Session 37's map case (stick, E 1 kPa, h0 0.548 mm, 20 mm, a/Re 0.02, gravity):
    the path's warm steps failed between 0.22 and 0.27 of the depth, where cold starts
    converge, and the membrane has folded by 0.42. After `_PATH_RETRIES` failed tries
    the path starts again, cold, at 1/4 of the depth and meets the fold."""
    c, solves = _fake_walk(monkeypatch, warm_ok=lambda d: (d < 0.22) | (d > 0.27),
                           cold_ok=lambda d: d <= 0.3, folds=lambda d: d >= 0.4)
    depths = [round(d, 3) for d, *_ in solves]
    assert depths[:5] == pytest.approx([0.125, 0.149, 0.177, 0.210, 0.25], abs=1e-3)
    failed = [s for s in solves if not s[2]]
    assert len(failed) == _solve._PATH_RETRIES + 1 and all(w for _, w, _, _ in failed)
    k = solves.index(failed[-1]) + 1
    assert solves[k] == (0.25, False, True, False)  # the restart: cold, at 1/4
    assert all(w and v for _, w, v, _ in solves[k + 1 :])
    assert solves[-1][3] and solves[-1][0] >= 0.4 and int(c["restarts"][0]) == 1
    assert bool(c["folded"][0]) and not bool(c["reached"][0])


def test_a_restarted_path_that_does_not_fold_reaches_its_target(monkeypatch):
    """The same stalled steps on a membrane that never folds: after the restart at 1/4
    the warm steps walk on to the target itself, and the path ends `reached` (its state
    then goes through `_finish_lane`'s checks like any path's), not folded."""
    c, solves = _fake_walk(monkeypatch, warm_ok=lambda d: (d < 0.22) | (d > 0.27),
                           cold_ok=lambda d: d <= 0.3, folds=lambda d: d > 1.0)
    k = [i for i, (_, w, v, _) in enumerate(solves) if not w and v][-1]
    assert solves[k][0] == pytest.approx(0.25) and int(c["restarts"][0]) == 1
    assert all(w and v and not f for _, w, v, f in solves[k + 1 :])
    assert solves[-1][0] == pytest.approx(1.0)
    assert bool(c["reached"][0]) and not bool(c["folded"][0])


def test_a_path_starts_again_only_at_untried_deeper_starts(monkeypatch):
    """Warm steps that always fail: the path starts again at 1/4, then 1/2 of the
    depth, and stops there (no deeper start is left); a restart whose cold start fails
    ends the path at once (it does not go on to shallower starts); starts that failed
    as the path's first cold starts are not tried again."""
    c, solves = _fake_walk(monkeypatch, warm_ok=lambda d: d < 0.0, cold_ok=lambda d: d > 0.0,
                           folds=lambda d: d > 1.0)
    colds = [round(d, 3) for d, w, v, _ in solves if not w]
    assert colds == [0.125, 0.25, 0.5] and int(c["restarts"][0]) == 2
    assert bool(c["done"][0]) and not bool(c["folded"][0]) and not bool(c["reached"][0])
    c, solves = _fake_walk(monkeypatch, warm_ok=lambda d: d < 0.0, cold_ok=lambda d: d < 0.2,
                           folds=lambda d: d > 1.0)
    assert [(round(d, 3), w, v) for d, w, v, _ in solves][-1] == (0.25, False, False)
    assert int(c["restarts"][0]) == 1 and bool(c["done"][0])
    # A path that started at 1/16 (its cold starts at 1/8, 1/4 and 1/2 failed) does not
    # try them again.
    c, solves = _fake_walk(monkeypatch, warm_ok=lambda d: d < 0.0, cold_ok=lambda d: d < 0.1,
                           folds=lambda d: d > 1.0)
    assert [round(d, 4) for d, w, v, _ in solves if not w] == [0.125, 0.25, 0.5, 0.0625]
    assert int(c["restarts"][0]) == 0 and bool(c["done"][0])


@pytest.mark.slow
def test_session_37_map_case_restarts_and_ends_folded():
    """The session-37 map's one numerical failure, at the grid's exact values (stick, E 1
    kPa, h0 sqrt(0.1 mm x 3 mm), 20 mm, a/Re 0.02, gravity; ~90 s): before the path's
    restart it ended `no_convergence_steep` (its path stalled at 4.4-5 mm); now
    `edge_folded`. Cold starts alone say the membrane is unfolded at 7 mm (edge angle 1.55
    rad) and folded at 8 mm, so the 20-mm case is past the fold."""
    kw = dict(E=1e3, h0=float(np.sqrt(1e-4 * 3e-3)), a=1e-3, Re=0.05, rho=1000.0, g=9.81)
    sol = mj.solve(depth=np.array([0.007, 0.008, 0.02]), contact="stick", throw=False,
                   **{k: np.full(3, v) for k, v in kw.items()})
    assert np.asarray(sol.result).tolist() == [RESULTS.successful, RESULTS.edge_folded, RESULTS.edge_folded]
    assert 1.5 < float(sol.edge_angle[0]) < 0.5 * np.pi
