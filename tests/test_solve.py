"""Forward solver: cross-check against SciPy solve_bvp, exact identities, batching,
profiles and failure reasons.

Default run: one batched solve per contact law (`helpers.default_batch`, 16 lanes)
plus one scalar program for stick; the SciPy reference for the default
cases is computed in a spawned worker while JAX compiles. The full grid is `slow`.
"""

from __future__ import annotations

import json
import math
import os

import jax
import membrane_jax
import numpy as np
import pytest
from membrane_jax import RESULTS

import helpers as h

FOLD_CODES = (RESULTS.edge_folded, RESULTS.no_convergence_steep)

# Cases where the solver and the reference are known to disagree (or ours fails where
# the reference succeeds): {(contact, label): reason}. Filled from measurements.
KNOWN_DISAGREEMENTS: dict[tuple[str, str], str] = {}


def _params(contact, cases, ids=True):
    out = []
    for c in cases:
        key = (contact, h.label(c))
        marks = ()
        if key in KNOWN_DISAGREEMENTS:
            marks = pytest.mark.xfail(strict=True, reason=KNOWN_DISAGREEMENTS[key])
        out.append(pytest.param(contact, c, marks=marks, id=f"{contact}-{h.label(c)}"))
    return out


MEASURED: dict = {}


@pytest.fixture(scope="module", autouse=True)
def refs():
    """Reference values for DEFAULT_CASES x CONTACTS (computed in a worker process)."""
    pool = h.ReferencePool((contact, c) for contact in h.CONTACTS for c in h.DEFAULT_CASES)
    yield pool
    pool.close()
    path = os.environ.get("MEMBRANE_REFERENCE_REPORT")
    if path and MEASURED:
        with open(path, "w") as f:
            json.dump({" ".join(k): v for k, v in MEASURED.items()}, f, indent=1)


def _lane(sol, i):
    return {f: np.asarray(getattr(sol, f))[i] for f in h.SOLVE_FIELDS}


# --------------------------------------------------------------------------- set-up
# --------------------------------------------------------------------------- reference
def _record(contact, c, ours, ref):
    """Keep the measured disagreement (written out if MEMBRANE_REFERENCE_REPORT is set)."""
    if ours["success"] and ref["success"]:
        MEASURED[(contact, h.label(c))] = {
            f: float(h.rel(ours[f], ref[f])) for f in ("force", "pressure", "R0")
        }


def _check_against_reference(ours, ref, contact, c):
    _record(contact, c, ours, ref)
    assert ref["success"], f"reference failed for {contact} {h.label(c)}: {ref}"
    assert ours["success"], (
        f"membrane_jax failed for {contact} {h.label(c)} where the reference succeeds: "
        f"{RESULTS.message(ours['result'])}"
    )
    # Every edge output that success=True vouches for, against the independent solver.
    pairs = {"force": "force", "force_membrane": "force_membrane",
             "force_pressure": "force_pressure", "pressure": "pressure", "R0": "R0",
             "edge_angle": "alpha0", "lam_s0": "lam_s0", "lam_phi0": "lam_phi0"}
    for field, ref_field in pairs.items():
        err = h.rel(ours[field], ref[ref_field])
        assert err < h.REL_TOL_REFERENCE, (
            f"{field}: ours {ours[field]!r} vs reference {ref[ref_field]!r} (rel {err:.2e})"
        )


@pytest.mark.parametrize(
    "contact,c", [p for contact in h.CONTACTS for p in _params(contact, h.DEFAULT_CASES)]
)
def test_reference_default(contact, c, refs):
    i = h.DEFAULT_CASES.index(c)
    ours = _lane(h.default_batch(contact), i)
    _check_against_reference(ours, refs.get(contact, c), contact, c)


_GRID_CACHE: dict = {}


def _grid_solution(contact):
    if contact not in _GRID_CACHE:
        x = h.arrays(h.FULL_GRID)
        sol = membrane_jax.solve(x["E"], x["h0"], x["depth"], contact, x["a"], x["Re"],
                                 x["rho"], x["g"], throw=False)  # default n_segments
        _GRID_CACHE[contact] = jax.tree_util.tree_map(np.asarray, sol)
    return _GRID_CACHE[contact]


@pytest.mark.slow
@pytest.mark.parametrize(
    "contact,c", [p for contact in h.CONTACTS for p in _params(contact, h.FULL_GRID)]
)
def test_reference_full_grid(contact, c):
    """Full grid E x depth x {gravity, none, non-default a/Re/h0}, default n_segments."""
    ours = _lane(_grid_solution(contact), h.FULL_GRID.index(c))
    _check_against_reference(ours, h.reference_case(contact, c), contact, c)


# --------------------------------------------------------------------------- identities
@pytest.mark.parametrize("contact", h.CONTACTS)
def test_success_and_nan_masking(contact):
    sol = h.default_batch(contact)
    ok = sol.success
    assert np.all(ok[: h.I_FOLD]), sol.message[: h.I_FOLD]
    assert np.all(sol.result[ok] == RESULTS.successful)
    assert np.all(sol.message[ok] == "")
    for f in ("force", "force_membrane", "force_pressure", "pressure", "R0", "edge_angle"):
        v = getattr(sol, f)
        assert np.all(np.isfinite(v[ok])), f
        assert np.all(np.isnan(v[~ok])), f
    assert np.all(sol.force[ok] > 0)


@pytest.mark.parametrize("contact", h.CONTACTS)
def test_first_integral(contact):
    sol = h.default_batch(contact)
    ok = sol.success
    assert np.all(sol.first_integral_error[ok] < 1e-8), sol.first_integral_error


@pytest.mark.parametrize("contact", h.CONTACTS)
def test_force_split(contact):
    sol = h.default_batch(contact)
    ok = sol.success
    total = sol.force_membrane[ok] + sol.force_pressure[ok]
    np.testing.assert_allclose(total, sol.force[ok], rtol=1e-13, atol=0)


@pytest.mark.parametrize("contact", h.CONTACTS)
def test_edge_radius_and_stretch(contact):
    sol = h.default_batch(contact)
    ok = sol.success
    a = h.arrays(h.BATCH_CASES)["a"][ok]
    R0 = sol.R0[ok]
    if contact == "stick":
        np.testing.assert_allclose(R0, a, rtol=1e-14, atol=0)
        np.testing.assert_allclose(sol.lam_phi0[ok], 1.0, rtol=1e-12, atol=0)
    else:
        assert np.all(R0 >= 0.5 * a) and np.all(R0 < a), R0 / a
        # lam_phi(R0+) = a / R0 (the punch face's radius a is reached at R0)
        np.testing.assert_allclose(sol.lam_phi0[ok], a / R0, rtol=1e-12, atol=0)
    if contact == "rounded":
        # continuous meridional tension over the rounded edge: lam_s = lam_phi at R0+
        np.testing.assert_allclose(sol.lam_s0[ok], sol.lam_phi0[ok], rtol=1e-9, atol=0)


@pytest.mark.parametrize("contact", h.CONTACTS)
def test_scaling_without_gravity(contact):
    """rho g = 0: F is exactly proportional to E h0."""
    sol = h.default_batch(contact)
    i, c2 = h.SCALING_NOGRAVITY
    c1 = h.DEFAULT_CASES[i]
    ratio = sol.force[h.I_SCALE_NOG] / sol.force[i]
    expected = (c2["E"] * c2["h0"]) / (c1["E"] * c1["h0"])
    assert abs(ratio / expected - 1.0) < 1e-10, (ratio, expected)
    # P0 scales with C / Re as well; R0 and the stretches do not change
    assert h.rel(sol.pressure[h.I_SCALE_NOG] / sol.pressure[i], expected) < 1e-10
    assert h.rel(sol.R0[h.I_SCALE_NOG], sol.R0[i]) < 1e-10


@pytest.mark.parametrize("contact", h.CONTACTS)
def test_scaling_with_gravity(contact):
    """With gravity F depends on E and h0 only through C = E h0 / 3 (and G)."""
    sol = h.default_batch(contact)
    i, c2 = h.SCALING_GRAVITY
    c1 = h.DEFAULT_CASES[i]
    assert c2["E"] * c2["h0"] == c1["E"] * c1["h0"]
    for f in ("force", "pressure", "R0", "edge_angle"):
        a, b = getattr(sol, f)[h.I_SCALE_G], getattr(sol, f)[i]
        assert h.rel(a, b) < 1e-10, (f, a, b)


def test_gravity_changes_force():
    """Sanity: gravity matters for a soft membrane (E = 0.1 MPa), so the G path is live."""
    sol = h.default_batch("stick")
    # DEFAULT_CASES[3] (E=1e5, d=2 mm, gravity) vs the no-gravity law F = F(1e6, no g)/10
    F_g = sol.force[3]
    F_nog = sol.force[5] / 10.0  # E=1e6, d=2 mm, rho=0 -> E=1e5 by exact scaling
    assert F_g > 1.01 * F_nog


# --------------------------------------------------------------------------- batching
def test_vmap_matches_loop():
    """Batch lanes (stick) equal a Python loop of scalar solves, the failing lane too.

    The batch carries profiles and the scalar solves do not, so this also shows that the
    force-only path gives the same force as the profile solve. A batch shares the
    decision to evaluate a Jacobian (a lane gets a fresh one whenever any lane asks),
    so its lanes take other Newton paths than the scalar solves and stop at other
    points inside the Newton / ODE tolerance (rtol 1e-10): outputs agree to 1e-9
    relative (measured: at most 3.5e-11), not bitwise. The dense diagnostics (sampled
    minimum hoop tension; the first-integral residual, itself ~1e-10) to 1e-9 relative /
    1e-9 absolute.
    """
    assert h.BATCH_PROFILES["stick"]
    sol = h.default_batch("stick")
    diagnostics = {"min_hoop_tension": (1e-9, 0.0), "first_integral_error": (0.0, 1e-9)}
    bad = []
    for i, c in enumerate(h.BATCH_CASES):
        single = h.single_solve("stick", c)
        assert single.force.shape == () and single.profiles is None
        one = {f: np.asarray(getattr(single, f)) for f in h.SOLVE_FIELDS}
        lane = _lane(sol, i)
        for f in h.SOLVE_FIELDS:
            rtol, atol = diagnostics.get(f, (1e-9, 0.0))
            x, y = float(one[f]), float(lane[f])
            same = (np.isnan(x) and np.isnan(y)) or abs(x - y) <= atol + rtol * abs(y)
            if not same:
                bad.append(f"lane {i} ({h.label(c)}) {f}: single {x!r} vs batch {y!r}")
    assert not bad, "\n".join(bad)
    assert not sol.success[h.I_FOLD] and np.all(sol.success[: h.I_FOLD])


def test_rtol_reuses_the_compiled_program_and_takes_effect(refs):
    """The tolerances are traced leaves of the config (not static): a solve at another
    `rtol` runs the program already compiled for this shape (no new entry in the
    core batch's cache; the tolerance is passed as an array),
    and the new tolerance is used there: the result is not the one at the default rtol
    bit for bit, and it is within the new rtol (relative) of the SciPy reference, as the
    docstring of `solve` states."""
    from membrane_jax import _batch

    c = h.DEFAULT_CASES[0]
    tight = h.single_solve("stick", c)
    n_programs = _batch.cold_batch._cache_size()
    loose = h.single_solve("stick", c, rtol=np.float64(1e-6))
    assert _batch.cold_batch._cache_size() == n_programs
    assert bool(tight.success) and bool(loose.success)
    assert float(loose.force) != float(tight.force)
    ref = refs.get("stick", c)
    assert ref["success"]
    for ours in (tight, loose):
        assert h.rel(float(ours.force), ref["force"]) < 1e-6


def test_broadcast_shape():
    """Inputs broadcast: a (2, 1) E against (1, 8) depths gives (2, 8) outputs (16 lanes,
    the width of the default stick program, so nothing new is compiled)."""
    E = np.array([[1e6], [1e8]])
    depth = np.array([[0.5e-3, 1e-3, 2e-3, 4e-3, 6e-3, 8e-3, 10e-3, 12e-3]])
    sol = membrane_jax.solve(E, 1e-3, depth, profiles=h.BATCH_PROFILES["stick"], throw=False,
                             n_segments=h.SEGMENTS)
    assert sol.force.shape == (2, 8)
    assert sol.success.shape == (2, 8) and np.all(np.asarray(sol.success))
    assert sol.message.shape == (2, 8)
    assert sol.profiles.z.shape[:2] == (2, 8)
    # the paper's case sits at [0, 4]; it equals lane 0 of the default batch to the
    # solver tolerance (another batch takes another Newton path: see test_vmap_matches_loop)
    assert h.rel(sol.force[0, 4], h.default_batch("stick").force[0]) < 1e-9
    # deeper is harder, stiffer is harder
    F = np.asarray(sol.force)
    assert np.all(np.diff(F, axis=1) > 0) and np.all(F[1] > F[0])


# --------------------------------------------------------------------------- profiles
def _profile_rows(contact):
    sol = h.default_batch(contact)
    assert sol.profiles is not None
    x = h.arrays(h.BATCH_CASES)
    for i in np.nonzero(sol.success)[0]:
        p = {k: np.asarray(getattr(sol.profiles, k))[i] for k in
             ("R", "r", "z", "lam_s", "lam_phi", "T_s", "T_phi", "alpha")}
        yield i, {k: x[k][i] for k in h.KEYS}, sol, p


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_profiles_boundary_values(contact):
    n_rows = 0
    for i, c, sol, p in _profile_rows(contact):
        n_rows += 1
        d, Re, a = c["depth"], c["Re"], c["a"]
        assert np.all(np.isfinite(p["R"])) and np.all(np.diff(p["R"]) >= 0)
        assert p["R"][0] == 0.0
        assert abs(p["R"][-1] - Re) <= 1e-12 * Re
        assert abs(p["z"][-1]) <= 1e-8 * d, p["z"][-1]
        assert abs(p["lam_phi"][-1] - 1.0) <= 1e-8
        assert abs(p["r"][-1] - Re) <= 1e-8 * Re
        # the point R = R0 (edge of the punch): z = -d, r = a
        R0 = sol.R0[i]
        j = int(np.argmin(np.abs(p["R"] - R0)))
        assert abs(p["R"][j] - R0) <= 1e-12 * Re
        assert abs(p["z"][j] + d) <= 1e-8 * d, (p["z"][j], -d)
        assert abs(p["r"][j] - a) <= 1e-10 * a
        assert abs(p["lam_s"][j] - sol.lam_s0[i]) <= 1e-10
        # T_s at the edge is the reported edge tension
        assert h.rel(p["T_s"][j], sol.edge_tension[i]) < 1e-10
        assert np.all(np.abs(p["alpha"]) < 0.5 * math.pi)
    assert n_rows >= len(h.DEFAULT_CASES)


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_profiles_under_punch(contact):
    for i, c, sol, p in _profile_rows(contact):
        R0, d = sol.R0[i], c["depth"]
        under = p["R"] < R0 * (1 - 1e-12)
        assert under.sum() >= 2
        np.testing.assert_allclose(p["z"][under], -d, rtol=1e-8, atol=0)
        np.testing.assert_array_equal(p["alpha"][under], 0.0)
        if contact == "stick":
            np.testing.assert_array_equal(p["lam_s"][under], 1.0)
            np.testing.assert_array_equal(p["lam_phi"][under], 1.0)
            np.testing.assert_array_equal(p["T_s"][under], 0.0)
            np.testing.assert_array_equal(p["T_phi"][under], 0.0)
        else:
            lam = c["a"] / R0
            C = c["E"] * c["h0"] / 3.0
            T = C * (1.0 - (R0 / c["a"]) ** 6)
            # R0 / a carries the strain only to ~1e-16 absolute: at 1 um depth
            # (strain ~1e-10) this formula is good to ~1e-15 C, not to 1e-10 relative.
            T_atol = 1e-14 * C
            np.testing.assert_allclose(p["lam_s"][under], lam, rtol=1e-12, atol=0)
            np.testing.assert_allclose(p["lam_phi"][under], lam, rtol=1e-12, atol=0)
            np.testing.assert_allclose(p["T_s"][under], T, rtol=1e-10, atol=T_atol)
            np.testing.assert_allclose(p["T_phi"][under], T, rtol=1e-10, atol=T_atol)
            np.testing.assert_allclose(p["r"][under], lam * p["R"][under], rtol=1e-12, atol=0)


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_profiles_min_hoop_tension(contact):
    """The reported minimum hoop tension is, up to sampling, the profile's minimum.

    `min_hoop_tension` is sampled on 9 points per shooting segment (144 here), the profile
    on ~256: measured differences are ~3e-4 relative, so the bound is a sampling one.
    """
    for i, _, sol, p in _profile_rows(contact):
        over = p["R"] >= sol.R0[i]
        m = np.min(p["T_phi"][over])
        scale = np.max(np.abs(p["T_phi"][over]))
        assert abs(sol.min_hoop_tension[i] - m) <= 2e-3 * scale, (i, sol.min_hoop_tension[i], m)
        assert sol.wrinkled[i] == (sol.min_hoop_tension[i] < 0)


# --------------------------------------------------------------------------- failures
@pytest.mark.parametrize("contact", ["stick", "slip", "rounded"])
def test_fold_lane_fails_with_reason(contact):
    """E = 300 Pa, h0 = 1 mm, d = 10 mm: the membrane folds over the punch. Reported as
    a fold by every edge law (the loading path reaches pi/2 at the edge on the way)."""
    lane = _lane(h.default_batch(contact), h.I_FOLD)
    assert not lane["success"]
    assert np.isnan(lane["force"]) and np.isnan(lane["pressure"])
    assert int(lane["result"]) == RESULTS.edge_folded, RESULTS.message(lane["result"])
    assert not lane["success"]
    assert np.isnan(lane["force"]) and np.isnan(lane["pressure"])
    msg = h.default_batch(contact).message[h.I_FOLD]
    assert "pi/2" in msg and "fold" in msg


def test_throw_raises_solver_error():
    with pytest.raises(membrane_jax.SolverError, match=r"1 of 1 case\(s\) failed") as info:
        h.single_solve("stick", h.FOLD_CASE, throw=True)
    # the message carries the per-case reason
    assert "case 0: " in str(info.value)
    reasons = [RESULTS.message(k) for k in range(1, len(RESULTS.messages))]
    assert any(r in str(info.value) for r in reasons)


def test_throw_is_default():
    with pytest.raises(membrane_jax.SolverError):
        c = h.FOLD_CASE
        membrane_jax.solve(c["E"], c["h0"], c["depth"], "stick", n_segments=h.SEGMENTS)


@pytest.mark.slow
@pytest.mark.parametrize("contact", h.CONTACTS)
def test_fold_default_segments(contact):
    """The fold is also reported with the default segment choice (32 here)."""
    sol = h.single_solve(contact, h.FOLD_CASE, n_segments=None)
    assert int(sol.result) in FOLD_CODES
    assert np.isnan(sol.force) and not bool(sol.success)


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(E=-1.0), "E"),
        (dict(h0=0.0), "h0"),
        (dict(depth=float("nan")), "depth"),
        (dict(depth=-1e-3), "depth"),
        (dict(a=0.05), "a"),
        (dict(a=0.06), "a"),
        (dict(rho=-1.0), "rho"),
        (dict(contact="glue"), "contact"),
        (dict(E=np.array([1e6, np.inf])), "E"),
    ],
)
def test_invalid_input(kwargs, name):
    args = dict(E=1e6, h0=1e-3, depth=6e-3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"\b{name}\b") as info:
        membrane_jax.solve(**args)
    assert str(info.value).startswith(name), str(info.value)


# --------------------------------------------------------------------------- small punch
def test_small_punch_segment_rule():
    """Small punches get more segments (the first segment must not be much longer than
    the punch radius); the default geometry keeps the ladder's first rung."""
    from membrane_jax._solve import SEGMENT_LADDER, segments_for

    a = np.array([0.02, 0.03, 0.05, 0.11, 0.3])
    zero = np.zeros_like(a)
    for contact in ("stick", "slip", "rounded"):
        seg = segments_for(a, zero + 0.1, zero, contact)
        assert np.all(np.diff(seg) <= 0) and seg[0] >= 64
        assert seg[-1] == SEGMENT_LADDER[0]


def test_the_too_thin_limit_is_stated_as_the_ladder_sets_it():
    """The limit `boundary_layer_too_thin` states (its message, the README) is the one
    the mesh choice applies: the finest first mesh's decay number, and segments_for
    gives 0 just beyond it and that mesh just below it."""
    from membrane_jax import _batch
    from membrane_jax._guess import decay_number

    limit = f"{_batch.MAX_DECAY_NUMBER:.0f}"
    message = RESULTS.message(RESULTS.boundary_layer_too_thin)
    assert f"> {limit}, beyond {_batch.MAX_FIRST_SEGMENTS} shooting" in message
    with open(os.path.join(os.path.dirname(__file__), "..", "README.md"), encoding="utf-8") as f:
        readme = f.read()
    assert f"k (Re - a)/Re > {limit}`" in readme
    # Around the limit (a/Re = 0.02, d/Re = 1e-4): bisect G for the decay number.
    a, delta = np.array([0.02]), np.array([1e-4])
    lo, hi = 1e-2, 1e8
    for _ in range(80):
        mid = math.sqrt(lo * hi)
        k = float(decay_number(a, delta, np.array([mid])).reshape(-1)[0])
        lo, hi = (mid, hi) if k < _batch.MAX_DECAY_NUMBER else (lo, mid)
    below = _batch.segments_for(a, delta, np.array([lo * 0.999]))
    beyond = _batch.segments_for(a, delta, np.array([hi * 1.001]))
    assert below[0] == _batch.MAX_FIRST_SEGMENTS and beyond[0] == 0


@pytest.mark.slow
def test_small_punch_stick_matches_reference():
    """a/Re = 0.02 (1 mm punch on Re = 50 mm), stick, with and without gravity: the
    cases that failed before the small-punch rule, against SciPy solve_bvp."""
    cases = [h.case(1e8, 3.8e-3, a=1e-3), h.case(1e6, 0.74e-3, a=1e-3, rho=0.0)]
    x = h.arrays(cases)
    sol = membrane_jax.solve(x["E"], x["h0"], x["depth"], "stick", x["a"], x["Re"], x["rho"],
                             x["g"], throw=False)
    for i, c in enumerate(cases):
        ref = h.reference_case("stick", c)
        assert bool(np.asarray(sol.success)[i]), membrane_jax.RESULTS.message(np.asarray(sol.result)[i])
        assert ref["success"]
        assert h.rel(np.asarray(sol.force)[i], ref["force"]) < h.REL_TOL_REFERENCE
        assert h.rel(np.asarray(sol.pressure)[i], ref["pressure"]) < h.REL_TOL_REFERENCE


def test_batches_run_in_chunks_of_the_few_compiled_widths():
    """Every batch size is cut into chunks of the batched programs' widths only (so that
    few programs are compiled), covering each lane once, with fewer than 16 lanes of padding."""
    from membrane_jax import _programs

    for n in list(range(0, 140)) + [1764, 10_000]:
        plan = list(_programs.chunk_plan(n))
        bounds = [0] + [stop for _, stop, _ in plan]
        assert [start for start, _, _ in plan] == bounds[:-1] and bounds[-1] == n
        assert all(w in _programs.WIDTHS and 0 < stop - start <= w for start, stop, w in plan)
        assert sum(w for _, _, w in plan) <= n + 15, n  # at most one chunk's padding
