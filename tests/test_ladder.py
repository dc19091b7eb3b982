"""Third attempts: a case that converged but failed verification, or a thin layer that did
not converge, is solved again with the next segment count of the ladder
(`membrane_jax._solve._climb_ladder`).

A verification failure cannot be produced on demand in a cheap case, so the first
attempt's outcome is overwritten for one lane (the solve itself is the real one). The
slow test runs the case of the stability map that needs it.
"""

import equinox as eqx
import jax
import membrane_jax as mj
import numpy as np
import pytest
from membrane_jax._solution import RESULTS

_FLOATS = ("F", "Fm", "Fp", "P0", "R0", "alpha0", "T_s0", "lam_s0", "lam_phi0", "min_T_phi")


def _fail_lane(out, code):
    """`out` with lane 0 reported as `code` and its numbers masked (as `_finish_lane` does)."""
    for name in _FLOATS + ("result",):
        v = np.array(getattr(out, name))
        v[0] = code if name == "result" else np.nan
        out = eqx.tree_at(lambda o, n=name: getattr(o, n), out, v)
    return out


def _patched(monkeypatch, overwrite):
    """Patch `_solve_chunked` so that lane 0 of a batch at `N` segments gets outcome
    `overwrite[N]`; returns the list of segment counts solved."""
    real = mj._solve._solve_chunked
    calls = []

    def fake(cfg, *args):
        out = real(cfg, *args)
        calls.append(cfg.n_segments)
        if cfg.n_segments in overwrite:
            out = _fail_lane(out, overwrite[cfg.n_segments])
        return out

    monkeypatch.setattr(mj._solve, "_solve_chunked", fake)
    return calls, real


E = np.array([1e6, 2e6])


def test_a_verification_failure_is_solved_again_one_rung_up(monkeypatch):
    first = mj.solve(E, 1e-3, 6e-3, throw=False)  # unpatched: 16 segments, both succeed
    assert np.all(np.asarray(first.success))
    calls, _ = _patched(monkeypatch, {16: RESULTS.verification_failed})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False)
    assert calls == [16, 32]
    direct = mj.solve(E[0], 1e-3, 6e-3, n_segments=32)  # the rung the retry used
    assert np.all(np.asarray(sol.success))
    assert np.asarray(sol.force)[0] == pytest.approx(float(direct.force), rel=1e-13)
    assert np.asarray(sol.pressure)[0] == pytest.approx(float(direct.pressure), rel=1e-13)
    # The untouched lane is the first attempt's.
    assert np.asarray(sol.force)[1] == np.asarray(first.force)[1]
    # Evaluations of both attempts are counted.
    assert int(np.asarray(sol.iterations)[0]) == int(np.asarray(first.iterations)[0]) + int(direct.iterations)
    assert int(np.asarray(sol.iterations)[1]) == int(np.asarray(first.iterations)[1])


def test_a_retry_that_fails_otherwise_leaves_the_verification_failure(monkeypatch):
    first = mj.solve(E, 1e-3, 6e-3, throw=False)
    direct = mj.solve(E[0], 1e-3, 6e-3, n_segments=32)
    calls, _ = _patched(monkeypatch, {16: RESULTS.verification_failed, 32: RESULTS.no_convergence})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False)
    assert calls == [16, 32]  # no_convergence at 32: no further rung
    assert int(np.asarray(sol.result)[0]) == RESULTS.verification_failed
    assert not bool(np.asarray(sol.success)[0]) and np.isnan(np.asarray(sol.force)[0])
    assert int(np.asarray(sol.iterations)[0]) == int(np.asarray(first.iterations)[0]) + int(direct.iterations)
    assert bool(np.asarray(sol.success)[1])


def test_no_climb_when_the_segment_count_is_given(monkeypatch):
    calls, _ = _patched(monkeypatch, {16: RESULTS.verification_failed})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False, n_segments=16)
    assert calls == [16]
    assert int(np.asarray(sol.result)[0]) == RESULTS.verification_failed


def test_a_thin_layer_that_does_not_converge_climbs_one_rung(monkeypatch):
    # `no_convergence` climbs from `_CLIMB_NO_CONVERGENCE_FROM` segments on (256: thin
    # layers); lowered here so that the cheap case exercises it.
    monkeypatch.setattr(mj._solve, "_CLIMB_NO_CONVERGENCE_FROM", 16)
    first = mj.solve(E, 1e-3, 6e-3, throw=False)
    direct = mj.solve(E[0], 1e-3, 6e-3, n_segments=32)
    calls, _ = _patched(monkeypatch, {16: RESULTS.no_convergence})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False)
    assert calls == [16, 32]
    assert np.all(np.asarray(sol.success))
    assert np.asarray(sol.force)[0] == pytest.approx(float(direct.force), rel=1e-13)
    assert np.asarray(sol.force)[1] == np.asarray(first.force)[1]
    assert int(np.asarray(sol.iterations)[0]) == int(np.asarray(first.iterations)[0]) + int(direct.iterations)


def test_no_convergence_climbs_once_and_only_in_thin_layers(monkeypatch):
    # The loading path, the attempt after the climb, would solve the overwritten lanes
    # (they are the paper's case): switched off here (tested in test_loading_path.py).
    monkeypatch.setattr(mj._solve, "_loading_paths", lambda *args: args[3])
    first = mj.solve(E, 1e-3, 6e-3, throw=False)
    direct = mj.solve(E[0], 1e-3, 6e-3, n_segments=32)
    # Below the threshold (16 segments, the default threshold 256): no climb.
    calls, real = _patched(monkeypatch, {16: RESULTS.no_convergence})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False)
    assert calls == [16]
    assert int(np.asarray(sol.result)[0]) == RESULTS.no_convergence
    # From the threshold: one rung only, and a second `no_convergence` is kept.
    monkeypatch.setattr(mj._solve, "_solve_chunked", real)
    monkeypatch.setattr(mj._solve, "_CLIMB_NO_CONVERGENCE_FROM", 16)
    calls, _ = _patched(monkeypatch, {16: RESULTS.no_convergence, 32: RESULTS.no_convergence})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False)
    assert calls == [16, 32]
    assert int(np.asarray(sol.result)[0]) == RESULTS.no_convergence
    assert not bool(np.asarray(sol.success)[0]) and np.isnan(np.asarray(sol.force)[0])
    assert int(np.asarray(sol.iterations)[0]) == int(np.asarray(first.iterations)[0]) + int(direct.iterations)
    assert bool(np.asarray(sol.success)[1])
    # `no_convergence_steep` (the sign of a fold) never climbs.
    monkeypatch.setattr(mj._solve, "_solve_chunked", real)
    calls, _ = _patched(monkeypatch, {16: RESULTS.no_convergence_steep})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False)
    assert calls == [16]
    assert int(np.asarray(sol.result)[0]) == RESULTS.no_convergence_steep


def test_no_convergence_at_the_pickers_top_climbs_to_the_extra_rung(monkeypatch):
    """`segments_for` picks at most 8192 segments; a lane that does not converge there
    is solved again at 16384 (`CLIMB_LADDER`'s extra rung), and no further. The solves
    at 8192 and 16384 are stood in for by a real 16-segment output (the rule, not the
    numerics, is tested here; the slow test below solves the map's case)."""
    from membrane_jax._solve import CLIMB_LADDER, SEGMENT_LADDER, make_config

    assert SEGMENT_LADDER[-1] == 8192 and CLIMB_LADDER == SEGMENT_LADDER + (16384,)
    # The nondimensional lanes of `mj.solve(E, 1e-3, 6e-3)` (the default a and Re).
    Re, C = 0.05, E * 1e-3 / 3.0
    a, delta, G = np.full(2, 5.5e-3 / Re), np.full(2, 6e-3 / Re), 1000 * 9.81 * Re**2 / C
    real = mj._solve._solve_chunked(make_config("stick", 16), 1e-9, 0, False, False, a, delta, G)
    assert np.all(np.asarray(real.result) == RESULTS.successful)
    first = _fail_lane(real, RESULTS.no_convergence)
    calls = []

    def stand_in(out):
        def fake(cfg, *args):  # as many lanes as asked for (args[-1]: their G)
            calls.append(cfg.n_segments)
            return jax.tree_util.tree_map(lambda v: np.asarray(v)[: len(args[-1])], out)

        return fake

    monkeypatch.setattr(mj._solve, "_solve_chunked", stand_in(real))
    outputs = mj._solve._climb_ladder(lambda N: make_config("stick", N), 1e-9, 0,
                                      [(np.arange(2), first, make_config("stick", 8192))], a, delta, G)
    assert calls == [16384]
    (idx, out, cfg), = outputs[1:]
    assert cfg.n_segments == 16384 and idx.tolist() == [0]
    assert int(np.asarray(out.result)[0]) == RESULTS.successful
    # Both attempts' evaluations are counted.
    assert int(np.asarray(out.iterations)[0]) == 2 * int(np.asarray(real.iterations)[0])

    # A lane that fails at 16384 too keeps its first outcome: the top, no further rung.
    calls.clear()
    monkeypatch.setattr(mj._solve, "_solve_chunked", stand_in(first))
    outputs = mj._solve._climb_ladder(lambda N: make_config("stick", N), 1e-9, 0,
                                      [(np.arange(2), first, make_config("stick", 8192))], a, delta, G)
    assert calls == [16384] and len(outputs) == 1
    assert int(np.asarray(outputs[0][1].result)[0]) == RESULTS.no_convergence


@pytest.mark.slow
def test_the_maps_thin_stick_case_converges_one_rung_up():
    """The stability map's one numerical failure inside the solver's limit until session
    25 (stick, E 10 kPa, h0 3 mm, depth 1 um, a/Re 0.02, gravity, k = 1392):
    `no_convergence` at 2048 segments (95 evaluations), then solved one rung up (4096),
    and it agrees with SciPy `solve_bvp` (session 24: tol 1e-9 met, F = 3.58242e-8 N)."""
    from tests.reference_scipy import reference_solve

    Re = 0.05
    a, E_, h0, d = 0.02 * Re, 1e4, 3e-3, 1e-6
    G = 1000 * 9.81 * Re**2 / (E_ * h0 / 3)
    assert int(mj._solve.segments_for(np.array([0.02]), np.array([d / Re]), np.array([G]), "stick")[0]) == 2048
    sol = mj.solve(E_, h0, d, "stick", a=a, Re=Re, throw=False)
    assert bool(sol.success), RESULTS.message(int(sol.result))
    ref = reference_solve(E_, h0, d, "stick", a, Re, 1000.0, 9.81, tol=1e-9, n_nodes=4001)
    assert ref["success"]
    assert float(sol.force) == pytest.approx(ref["force"], rel=1e-8)
    assert float(sol.pressure) == pytest.approx(ref["pressure"], rel=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_the_maps_thinnest_layer_converges_at_the_extra_rung(contact):
    """The stability map's last two numerical failures (session 25-29: stick and slip, E
    1 kPa, h0 0.1 mm, depth 1 um, a/Re 0.02, gravity, k = 5985): `no_convergence` at
    8192 segments, solved at 16384 by the climb (session 30), and they agree with SciPy
    `solve_bvp` (session 25: tol 1e-8 met; F = 3.15689e-8 N stick, 3.15017e-8 N slip).
    Slow: measured (session 30, this 2-core machine, with compilation) 463 s (stick)
    and 805 s (slip) for the two attempts, plus 4-5 min for the reference."""
    from tests.reference_scipy import reference_solve

    Re = 0.05
    a, E_, h0, d = 0.02 * Re, 1e3, 1e-4, 1e-6
    G = 1000 * 9.81 * Re**2 / (E_ * h0 / 3)
    assert int(mj._solve.segments_for(np.array([0.02]), np.array([d / Re]), np.array([G]), contact)[0]) == 8192
    sol = mj.solve(E_, h0, d, contact, a=a, Re=Re, throw=False)
    assert bool(sol.success), RESULTS.message(int(sol.result))
    ref = reference_solve(E_, h0, d, contact, a, Re, 1000.0, 9.81, tol=1e-8, n_nodes=4001)
    assert ref["success"]
    assert float(sol.force) == pytest.approx(ref["force"], rel=1e-7)
    assert float(sol.pressure) == pytest.approx(ref["pressure"], rel=1e-7)


@pytest.mark.slow
def test_the_maps_verification_failure_succeeds_one_rung_up():
    """Session 19's one `verification_failed` case of the stability map (slip, E 1 kPa,
    h0 0.1 mm, depth 0.141 mm, a/Re 0.02, gravity; 512 segments by `segments_for`)
    succeeds, and agrees with SciPy `solve_bvp`. Session 20 measured it succeed with
    the climb (1024 segments, 132 evaluations); session 24 measured it succeed at 512
    segments directly (61 evaluations, first integral 2.1e-7, no climb, no polish), so
    this test no longer exercises the climb (the fast tests above do, on real
    solves with overwritten outcomes); it keeps the case's cross-check."""
    from tests.reference_scipy import reference_solve

    Re = 0.05
    a, E_, h0, d = 0.02 * Re, 1e3, 1e-4, 1.41421e-4  # as in the map's CSV
    seg = mj._solve.segments_for(np.array([0.02]), np.array([d / Re]),
                                 np.array([1000 * 9.81 * Re**2 / (E_ * h0 / 3)]), "slip")
    assert int(seg[0]) == 512
    sol = mj.solve(E_, h0, d, "slip", a=a, Re=Re, throw=False)
    assert bool(sol.success), RESULTS.message(int(sol.result))
    # solve_bvp's default (tol 1e-10, 401 nodes) does not converge here; as for the
    # thinnest box layer (tests/test_march.py): 1e-9 from 2001 nodes.
    ref = reference_solve(E_, h0, d, "slip", a, Re, 1000.0, 9.81, tol=1e-9, n_nodes=2001)
    assert ref["success"]
    assert float(sol.force) == pytest.approx(ref["force"], rel=1e-8)
    assert float(sol.pressure) == pytest.approx(ref["pressure"], rel=1e-8)


@pytest.mark.slow
def test_the_retried_lane_brings_its_profiles(monkeypatch):
    direct = mj.solve(E[0], 1e-3, 6e-3, n_segments=32, profiles=True, n_profile_points=64)
    first = mj.solve(E[1], 1e-3, 6e-3, n_segments=16, profiles=True, n_profile_points=64)
    calls, _ = _patched(monkeypatch, {16: RESULTS.verification_failed})
    sol = mj.solve(E, 1e-3, 6e-3, throw=False, profiles=True, n_profile_points=64)
    assert calls == [16, 32]
    for name in ("R", "r", "z", "T_s"):
        got = np.asarray(getattr(sol.profiles, name))
        want0 = np.asarray(getattr(direct.profiles, name))
        want1 = np.asarray(getattr(first.profiles, name))
        np.testing.assert_allclose(got[0, : want0.size], want0.ravel(), rtol=0, atol=1e-10 * np.abs(want0).max())
        np.testing.assert_allclose(got[1, : want1.size], want1.ravel(), rtol=0, atol=1e-10 * np.abs(want1).max())
        assert np.all(np.isnan(got[1, want1.size:]))  # the narrower lane is padded with NaN
