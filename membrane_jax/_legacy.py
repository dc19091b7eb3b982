"""The public forward solver: SI parameters in, `Solution` out.

Data flow: SI parameters -> nondimensional `Params` (a/Re, d/Re, G) -> cold-start
multiple shooting (`continuation_solve`, not differentiated) -> when the caller
differentiates (traced inputs), an optimistix Newton polish from the converged point
(implicit differentiation of the root, so `jax.grad` and `jax.jacfwd` of the force
never unroll iterations) -> dense checks -> SI outputs. Concrete calls skip the polish:
it would only repeat a converged Newton step, and it costs compile time.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import _validate
from ._guess import decay_number
from ._material import AbstractMaterial, NeoHookean
from ._shooting import (
    _WARM_EVALS,
    Params,
    ShootingConfig,
    Warm,
    _any,
    check_state,
    cold_start_points,
    cold_start_scales,
    continuation_solve,
    dense_states,
    factor_solve,
    forces,
    residual,
    residual_and_factors,
    root_sensitivities,
    scale_vector,
    segment_max_steps,
    two_phase_solve,
    unpack,
)
from ._solution import RESULTS, Profiles, Solution

SEGMENT_LADDER = (16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192)
# One rung more for third attempts only (`_climb_ladder`; `segments_for` never picks
# it, so the cases attempted stay those up to `MAX_DECAY_NUMBER`). Why: the ladder's
# rung comes from the guess's uniform tension, but in the thinnest layers at a small
# punch the tension falls off away from the punch like the in-plane (Lame) field,
# (a/R)^2, so far from the punch the decay rate k is ~15x the guess's and a segment
# there spans many decay lengths. Measured (session 30; stick, E 1 kPa, h0 0.1 mm,
# depth 1 um, a/Re 0.02, gravity, k (Re - a) / Re = 5985): at 8192 segments the
# Newton iterate's far field (R ~ 0.5 Re) has T_s ~ 8e-8 C, k ~ 1e5 and k h ~ 19 per
# segment, and every full step overflows there (the correction puts alpha ~ 5e-6 where
# it is 1e-10); at 16384 the same start converges in 5 evaluations.
CLIMB_LADDER = SEGMENT_LADDER + (16384,)
# Segments per unit of k (Re - a), k = sqrt(rho g / T) the inverse boundary-layer
# width of the guess: measured, 16 segments fail beyond k (Re - a) ~ 15.
_SEGMENTS_PER_DECAY = 1.3
# Small punches (stick and rounded edges): the first segment must not be much longer
# than the punch radius, where the profile varies like log R. Measured (issue 5 map):
# 16 segments fail at a/Re = 0.03-0.05, 32 at 0.02-0.03 and 64 in some cases at 0.02
# (128 succeed); 16 succeed at 0.1. So a/Re = 0.02 gets 128, 0.03 64, 0.05 32, 0.08 16.
_SEGMENTS_PER_INVERSE_RADIUS = 1.35


class SolverError(RuntimeError):
    """Raised by `solve(..., throw=True)` when some case did not succeed."""


def _is_concrete(*values: Any) -> bool:
    return not any(isinstance(v, jax.core.Tracer) for v in values)


# The vmap axis of a batch: lanes share the decision to evaluate a Jacobian.
_LANES = "lanes"

# Beyond this many boundary-layer widths in Re - a, cases are not attempted: the
# segment ladder's top (8192 / _SEGMENTS_PER_DECAY = 6302). Above 128 segments the Newton
# steps use the block march (`_shooting.uses_march`), not a dense LU. Measured
# (E = 3 kPa, depth 0.1 mm, gravity, stick): k = 131-550 converge with 256-1024
# segments (7-66 evaluations). k = 727 (h0 0.2 mm, a 5.5 mm, Re 110 mm) did not
# converge (133 evaluations) until session 18, when the Newton tangents followed the
# layer (`_shooting.jacobian_substeps_needed`) and the unrefined guess took the
# tension's strains in thin layers (`_shooting.guess_nodes`): at 1024 segments stick,
# slip and rounded converge in 53, 62 and 51 evaluations, stick and slip 1e-13 and
# 2e-14 from solve_bvp in the force (the limit was 600 before). Session 20 added 2048
# segments (the limit was 787): k = 801 and 1536 converge at 2048 in 18-23 evaluations
# (stick and slip), stick at k = 1536 within 2e-16 of solve_bvp in the force. Session
# 25 added 4096 (the limit was 1575): of the stability map's 24 cases with k = 1680-3077
# (stick and slip), 23 converge at 4096 in 11-99 evaluations (1.4-72 s each once
# compiled); stick at k = 2544 (h0 3 mm, depth 1 um, a/Re 0.02) does not (it does at
# 8192, through `_climb_ladder`); with 8192, 8 of the 10 with k = 3359-5985 converge
# (22-96 evaluations), stick and slip at k = 5985 do not (`solve_bvp` does, tol 1e-8);
# since session 30 they do, one rung up at 16384 (`CLIMB_LADDER`).
MAX_DECAY_NUMBER = SEGMENT_LADDER[-1] / _SEGMENTS_PER_DECAY


def segments_for(a: np.ndarray, delta: np.ndarray, G: np.ndarray, contact: str = "stick") -> np.ndarray:
    """Number of shooting segments per case, from the ladder (nondimensional inputs).

    Two needs, the larger wins: the boundary-layer width (all contact laws) and, for
    the stick and rounded edges, the punch radius. 0 marks a case whose boundary
    layer is too thin to attempt (see `RESULTS`).
    """
    a = np.asarray(a, dtype=np.float64)
    k = decay_number(a, delta, G).reshape(np.shape(a))
    thin = np.isfinite(k) & (k > MAX_DECAY_NUMBER)
    need = _SEGMENTS_PER_DECAY * np.where(np.isfinite(k), k, 0.0)
    if contact != "slip":
        need = np.maximum(need, _SEGMENTS_PER_INVERSE_RADIUS * (1.0 - a) / a)
    ladder = np.asarray(SEGMENT_LADDER)
    index = np.searchsorted(ladder, need)
    seg = ladder[np.minimum(index, len(ladder) - 1)]
    return np.where(thin, 0, seg)


class _LaneOutput(eqx.Module):
    F: Any
    Fm: Any
    Fp: Any
    P0: Any
    R0: Any
    alpha0: Any
    T_s0: Any
    lam_s0: Any
    lam_phi0: Any
    min_T_phi: Any
    first_integral_error: Any
    result: Any
    iterations: Any
    profile: Any
    # The scaled unknowns of the root (unmasked) and their scales, for `_polish_batch`
    # (None in hand-made outputs of tests).
    x: Any = None
    scales: Any = None


def _params(cfg: ShootingConfig, a, delta, G) -> Params:
    theta = 1.0 if cfg.contact == "stick" else 0.0
    return Params(a, delta, G, jnp.asarray(theta))


def make_config(contact: str, n_segments: int, rtol: float = 1e-10, solver: str = "dopri8",
                material: AbstractMaterial = NeoHookean()) -> ShootingConfig:
    """The `ShootingConfig` that `solve` uses for these settings. Its tolerances are
    Python floats whatever type `rtol` has: they are traced (weakly typed) in the
    compiled programs, and a NumPy scalar there (strongly typed) would compile the same
    program again."""
    rtol = float(rtol)
    return ShootingConfig(
        contact=contact,
        n_segments=n_segments,
        solver=solver,
        rtol=rtol,
        atol=rtol * 1e-2,
        max_steps=segment_max_steps(n_segments),
        newton_tol=max(rtol * 10.0, 1e-10),
        material=material,
    )


def _solve_lane(cfg: ShootingConfig, polish_tol: float, n_profile: int, differentiable: bool, eval_cap, a, delta, G):
    params = _params(cfg, a, delta, G)
    x_cold, converged, iterations, _, scales = two_phase_solve(
        cfg, jax.lax.stop_gradient(params), axis_name=_LANES, eval_cap=eval_cap
    )
    return _finish_lane(cfg, polish_tol, n_profile, differentiable, params, x_cold, converged, iterations, scales)


def _extrapolated_warm(x1, x0, d1, d0, have, delta) -> Warm:
    """The warm start at depth `delta` from the last two solutions `x1` (at `d1`) and
    `x0` (at `d0`) of `have` so far: linear extrapolation in depth (its weight clipped
    to [-3, 3]; none with fewer than two), unused with none."""
    slope = (have >= 2) & (d1 != d0)
    w = jnp.clip(jnp.where(slope, (delta - d1) / jnp.where(slope, d1 - d0, 1.0), 0.0), -3.0, 3.0)
    return Warm(x=x1 + w * (x1 - x0), use=have >= 1)


def _solve_sequence(cfg: ShootingConfig, a, delta, G, axis_name: str | None = None):
    """Cold-start unknowns of the lanes, solved one after another (`lax.scan`): each
    Newton solve starts from the last solution, extrapolated linearly in depth from
    the last two (in scaled unknowns); where that fails, the cold start follows.

    `axis_name`: the sequence is one lane of a `vmap` of that name (many curves, one
    sequence each); its branches are then taken for all lanes together (a real
    branch, not a select that would run both)."""
    m = cfg.n_unknowns

    def step(carry, lane):
        x1, x0, d1, d0, have = carry
        params = jax.lax.stop_gradient(_params(cfg, *lane))
        warm = _extrapolated_warm(x1, x0, d1, d0, have, params.delta)
        # Warm starts go straight to the accurate problem (measured: the coarse phase
        # made a 20-point gravity fit 2x slower here); the first, cold, solve takes
        # the two phases (in a batch of sequences: when any lane needs a cold start,
        # all take the two phases, the warm ones warm-started in both).
        cold = _any(have < 1, axis_name)

        def warm_solve():
            # The cold start's guesses only if the warm start fails (`continuation_solve`).
            points = (cold_start_scales(cfg, params), None, None)
            return continuation_solve(cfg, params, axis_name, warm, points=points)

        x, conv, evals, _, scales = jax.lax.cond(
            cold,
            lambda: two_phase_solve(cfg, params, axis_name, None if axis_name is None else warm),
            warm_solve,
        )
        new = (x, x1, params.delta, d1, have + 1)
        carry = jax.tree_util.tree_map(lambda n, o: jnp.where(conv, n, o), new, carry)
        return carry, (x, conv, evals, scales)

    init = (jnp.zeros(m), jnp.zeros(m), jnp.array(0.0), jnp.array(0.0), jnp.array(0))
    _, out = jax.lax.scan(step, init, (a, delta, G))
    return out


# Full Newton steps (fresh Jacobian each) given to a converged lane whose first-integral
# check failed, before that verdict is final (`_polish`, in `_solve_chunked`). Why: the
# Newton loop stops when its correction is below `newton_tol` (scaled by the unknowns'
# fixed magnitudes), possibly after a simplified step (old factors) that leaves continuity
# jumps of that size at the nodes. Where the force is carried by the liquid's weight
# over a flat part whose deflection is far below its scale (`d`), a jump `dz` enters
# the first integral as `pi G r^2 dz`: measured, stick, E 10 kPa, h0 0.1 mm, depth
# 5.21 um, a/Re 0.02, 2048 segments: converged with z jumps of 9e-10 (scaled), first
# integral 6.4e-6 (> 1e-6), force 6.9e-12 from `solve_bvp`; one full step more: jumps
# 1.1e-12, first integral 5.2e-8; two: 1.9e-8.
_POLISH_STEPS = 2


def _verified(cfg: ShootingConfig, checks):
    """The first integral holds to about the integration accuracy on a true root (an
    O(1) miss on a wrong one): 1e-6, or 100 rtol for loose tolerances."""
    return checks.finite & (checks.first_integral_error < jnp.maximum(1e-6, 100.0 * cfg.rtol))


@functools.partial(jax.jit, static_argnums=(2,))
def _polish_batch(cfg: ShootingConfig, polish_tol: float, n_profile: int, a, delta, G, x, scales):
    """Lanes that converged but failed the first-integral check (`x`, `scales`: their
    roots), given `_POLISH_STEPS` full Newton steps and checked again; the
    `iterations` of the output count those steps only."""

    def lane(a, delta, G, x, scales):
        params = _params(cfg, a, delta, G)
        args = (cfg, params, scales)
        for _ in range(_POLISH_STEPS):
            r, factors = residual_and_factors(cfg, x, args)
            x = x - factor_solve(cfg, factors, r)
        return _finish_lane(cfg, polish_tol, n_profile, False, params, x, jnp.array(True),
                            jnp.array(_POLISH_STEPS), scales)

    return jax.vmap(lane)(a, delta, G, x, scales)


def _polish(cfg, polish_tol, n_profile, lanes, out: _LaneOutput) -> _LaneOutput:
    """The lanes of a concrete batch (`out`, NumPy) that failed verification, polished
    by `_polish_batch`; a lane takes the new outcome when it is a success or a fold."""
    idx = np.nonzero(out.result == RESULTS.verification_failed)[0]
    if not idx.size:
        return out
    size = _padded_size(idx.size)
    sub = [_pad(v[idx], size, np) for v in (*lanes, out.x)]
    scales = jax.tree_util.tree_map(lambda v: _pad(v[idx], size, np), out.scales)
    again = jax.device_get(_polish_batch(cfg, polish_tol, n_profile, *sub, scales))
    keep = np.isin(again.result[: idx.size], (RESULTS.successful, RESULTS.edge_folded))
    return _merge(out, idx, again, keep)


def _finish_lane(cfg, polish_tol, n_profile, differentiable, params, x_cold, converged, iterations, scales):
    """Polish (when differentiated), check and convert one lane's cold-start root."""
    x_cold = jax.lax.stop_gradient(x_cold)

    if differentiable:
        # An optimistix Newton polish from the converged point: its ImplicitAdjoint
        # gives the derivatives of the root (no unrolled iterations); it also
        # re-verifies convergence. Only traced when the caller differentiates.
        def fn(x, p):
            return residual(x, (cfg, p, scales))

        root = optx.root_find(
            fn,
            optx.Newton(rtol=polish_tol, atol=polish_tol),
            x_cold,
            args=params,
            max_steps=8,
            throw=False,
        )
        x = root.value
        polished = root.result == optx.RESULTS.successful
    else:
        x = x_cold
        polished = jnp.array(True)
    checks = check_state(cfg, jax.lax.stop_gradient(x), jax.lax.stop_gradient(params), scales)
    edge, _ = unpack(cfg, x, params, scales)
    F, Fm, Fp = forces(cfg, edge, params)
    T_s0, _ = cfg.material.tensions_from_strains(edge.e_s, edge.e_phi)

    folded = checks.max_alpha >= 0.5 * jnp.pi
    verified = _verified(cfg, checks) & polished
    steep = jnp.abs(edge.alpha) > 1.3
    result = jnp.where(
        ~converged,
        jnp.where(steep, RESULTS.no_convergence_steep, RESULTS.no_convergence),
        jnp.where(folded, RESULTS.edge_folded, jnp.where(verified, RESULTS.successful, RESULTS.verification_failed)),
    )
    ok = result == RESULTS.successful
    nan = jnp.nan

    def mask(v):
        return jnp.where(ok, v, nan)

    profile = None
    if n_profile:
        per_segment = max(2, math.ceil(n_profile / cfg.n_segments) + 1)
        R, y, _ = dense_states(cfg, x, params, scales, per_segment)
        profile = jax.tree_util.tree_map(mask, (R, y, edge.R0, edge.e_phi))
    return _LaneOutput(
        F=mask(F),
        Fm=mask(Fm),
        Fp=mask(Fp),
        P0=mask(edge.P0),
        R0=mask(edge.R0),
        alpha0=mask(edge.alpha),
        T_s0=mask(T_s0),
        lam_s0=mask(1.0 + edge.e_s),
        lam_phi0=mask(1.0 + edge.e_phi),
        min_T_phi=mask(checks.min_T_phi),
        first_integral_error=jnp.where(checks.finite, checks.first_integral_error, nan),
        result=result,
        iterations=iterations,
        profile=profile,
        x=x,
        scales=scales,
    )


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _solve_batch(cfg: ShootingConfig, polish_tol: float, n_profile: int, differentiable: bool,
                 sequential: bool, a, delta, G, eval_cap=None):
    """The lanes `(a, delta, G)` solved as one `vmap`-ed batch (or, with
    `sequential`, one warm-started sequence). `eval_cap` (traced int, batches only):
    each lane's cap on residual evaluations, see `STRAGGLER_CAP`."""
    if not sequential:
        lane = functools.partial(_solve_lane, cfg, polish_tol, n_profile, differentiable, eval_cap)
        return jax.vmap(lane, axis_name=_LANES)(a, delta, G)
    x, conv, evals, scales = _solve_sequence(cfg, *jax.lax.stop_gradient((a, delta, G)))

    def finish(a, delta, G, x, conv, evals, scales):
        params = _params(cfg, a, delta, G)
        return _finish_lane(cfg, polish_tol, n_profile, differentiable, params, x, conv, evals, scales)

    return jax.vmap(finish)(a, delta, G, x, conv, evals, scales)


def _slip_lane_via_stick(cfg: ShootingConfig, polish_tol: float, n_profile: int, a, delta, G):
    """One slip lane solved from the stick solution of the same case: the stick cold
    start (`two_phase_solve` with the stick edge law, same segments), its root read
    as a slip start (`R0 = a`, the hoop strain at the edge 0, every node and `P0` as
    they are), then the slip solve warm-started there. Where the membrane hardly
    slides (thin gravity boundary layers at small depth) this converges in a few
    evaluations where slip's own cold start does not (measured: E = 3 kPa, depth
    0.1 mm, h0 0.49 mm, a/Re 0.165, 128 segments: stick 8 evaluations, then slip 6;
    slip's own cold start failed after 224). Lanes whose stick solve fails are
    reported as not converged without a slip attempt."""
    cfg_st = dataclasses.replace(cfg, contact="stick")
    params = _params(cfg, a, delta, G)
    params_st = jax.lax.stop_gradient(_params(cfg_st, a, delta, G))
    x_st, conv_st, evals_st, _, scales_st = two_phase_solve(cfg_st, params_st, axis_name=_LANES)
    phys = x_st * scale_vector(cfg_st, scales_st)
    points = cold_start_points(cfg, jax.lax.stop_gradient(params))
    phys = jnp.concatenate([phys[: cfg_st.n_head], jnp.zeros(1), phys[cfg_st.n_head :]])
    x0 = phys / scale_vector(cfg, points[0])
    # No slip attempt (cap 0) where stick failed: it would repeat slip's own cold start.
    cap = jnp.where(conv_st, _NO_CAP, 0)
    x, converged, evals, _, scales = two_phase_solve(
        cfg, jax.lax.stop_gradient(params), _LANES, Warm(x=x0, use=conv_st), eval_cap=cap, points=points
    )
    return _finish_lane(cfg, polish_tol, n_profile, False, params, x, converged & conv_st, evals + evals_st,
                        scales)


@functools.partial(jax.jit, static_argnums=(2,))
def _slip_batch_via_stick(cfg: ShootingConfig, polish_tol: float, n_profile: int, a, delta, G):
    """`_slip_lane_via_stick` over a batch (the fallback of slip lanes that failed)."""
    lane = functools.partial(_slip_lane_via_stick, cfg, polish_tol, n_profile)
    return jax.vmap(lane, axis_name=_LANES)(a, delta, G)


# The loading path (`_loading_path_lane`): where its cold start is tried (fractions
# of the target depth, in this order), the depth ratio of its steps, how often a failed
# step is retried with half the (logarithmic) step, and its length in solves.
_PATH_STARTS = (1 / 8, 1 / 4, 1 / 2, 1 / 16, 1 / 32)
_PATH_RATIO = 2.0 ** 0.25
_PATH_RETRIES = 2
_PATH_MAX_SOLVES = 48
# A path whose step fails `_PATH_RETRIES` times starts again, cold, at the next of the
# first three `_PATH_STARTS` (1/8, 1/4, 1/2) deeper than the failed step and not tried
# yet (so at most twice; a restart whose cold start fails ends the path). Measured
# (session 37's map: stick, E 1 kPa, h0 0.548 mm, 20 mm, a/Re 0.02, gravity, 128
# segments): the path from
# 2.5 mm converged up to 4.2 mm, then its warm steps failed at 4.4-5 mm, where cold
# starts converge in 56-139 evaluations; cold starts at 6-7 mm converge in 7 and the
# membrane has folded by 8 mm, so the case ended `no_convergence_steep` instead of
# `edge_folded`; with the restart it starts again at 5 mm and folds at 8.4 mm.
# Evaluations of one warm-started step: the warm start's own `_WARM_EVALS`, then the
# cold start's continuation with what is left. Measured (stick, E 1 kPa, h0 0.1 mm,
# a/Re 0.02, gravity, 128 segments, steps of 1.16 from 0.56 mm): 20-27 evaluations
# per step up to 1.2 mm, 5-9 beyond; with 12, such a path stopped at its first step.
_PATH_STEP_EVALS = 3 * _WARM_EVALS
# Evaluations of one cold start of the path (at a fraction of the target depth; a cold
# start that fails gives way to the next fraction). Measured on the stability map's 14
# cases next to the fold and the tests' fold case: the cold starts that converged took
# 6-31 evaluations, the ones that failed 89-139 (all of them failed at 64 too, so the
# cap changes no path's course, only its cost: the tests' fold case, stick, 16
# segments, 292 evaluations on its path without it, 156 with it).
_PATH_START_EVALS = 64
# A lane that ends plain `no_convergence` takes the path only where its guess is this
# steep (the largest slope angle of the small-slope guess, rad: its `Scales`): a fold
# needs steep slopes, and elsewhere (under-resolved layers) the path's cold starts
# would only repeat the failure five times. Measured: 1.32-1.49 rad on the map's 4 such
# cases and the tests' fold case, which fold on the path; 0.6-0.8 on ordinary cases
# (the paper's, thin layers at 0.1 mm), 0.98 at 0.44 mm in a column that folds at 0.42.
_PATH_MIN_ANGLE = 1.0


def _loading_path_walk(cfg: ShootingConfig, params: Params):
    """The walk of `_loading_path_lane` (one lane of a `vmap` named `_LANES`): its
    final state (a dict: `reached`, `folded`, `x_end`, `scales_end`, `evals`, ...) and
    its trace, per solve (`_PATH_MAX_SOLVES` slots, unused ones 0): depth, converged,
    folded, residual evaluations."""
    m = cfg.n_unknowns
    starts = jnp.asarray(_PATH_STARTS)
    log_ratio = float(np.log(_PATH_RATIO))

    def cond(c):
        return _any(~c["done"], _LANES)

    def body(c):
        have = c["have"]
        # Depth of this solve: a start candidate until one converged, then one step.
        d_start = params.delta * starts[jnp.minimum(c["start_fails"], len(_PATH_STARTS) - 1)]
        d_step = jnp.minimum(c["d1"] * jnp.exp(c["log_step"]), params.delta)
        d = jnp.where(have >= 1, d_step, d_start)
        p = Params(params.a, d, params.G, params.theta)
        warm = _extrapolated_warm(c["x1"], c["x0"], c["d1"], c["d0"], have, d)
        cap = jnp.where(c["done"], 0, jnp.where(have >= 1, _PATH_STEP_EVALS, _PATH_START_EVALS))
        points = (cold_start_scales(cfg, p), None, None)
        x, conv, evals, _, scales = continuation_solve(cfg, p, _LANES, warm, points=points, eval_cap=cap)
        active = ~c["done"]
        conv = conv & active
        folded = conv & (check_state(cfg, x, p, scales).max_alpha >= 0.5 * jnp.pi)
        at_target = conv & (d >= params.delta)
        start_fail = active & ~conv & (have < 1)
        start_fails = c["start_fails"] + start_fail
        step_fail = active & ~conv & (have >= 1)
        retries = c["retries"] + step_fail
        # Steps exhausted: start again, cold, at the next deeper of the first three starts
        # (those before the path's own start failed as cold starts: not tried again).
        exhausted = step_fail & (retries > _PATH_RETRIES)
        deeper = (starts[:3] * params.delta > d) & (jnp.arange(3) > c["start_fails"])
        restart = exhausted & jnp.any(deeper)
        done = (
            c["done"] | folded | at_target | (start_fails >= len(_PATH_STARTS)) | (exhausted & ~restart)
            | (start_fail & (c["restarts"] > 0)) | (c["solves"] + 1 >= _PATH_MAX_SOLVES)
        )
        k = c["solves"]

        def pick(new, old):
            return jnp.where(conv, new, old)

        def record(name, v):
            return c[name].at[k].set(jnp.where(active, v, c[name][k]))

        return dict(
            x1=pick(x, c["x1"]), x0=pick(c["x1"], c["x0"]), d1=pick(d, c["d1"]), d0=pick(c["d1"], c["d0"]),
            have=jnp.where(restart, 0, have + conv),
            start_fails=jnp.where(restart, jnp.argmax(deeper), start_fails),
            retries=jnp.where(restart, 0, retries), restarts=c["restarts"] + restart,
            log_step=jnp.where(restart, log_ratio, jnp.where(step_fail, 0.5 * c["log_step"], c["log_step"])),
            x_end=jnp.where(at_target, x, c["x_end"]),
            scales_end=jax.tree_util.tree_map(lambda n, o: jnp.where(at_target, n, o), scales, c["scales_end"]),
            reached=c["reached"] | at_target, folded=c["folded"] | folded, done=done,
            solves=k + active, evals=c["evals"] + jnp.where(active, evals, 0),
            trace_depth=record("trace_depth", d), trace_conv=record("trace_conv", conv),
            trace_folded=record("trace_folded", folded), trace_evals=record("trace_evals", evals),
        )

    zero = jnp.zeros(m)
    slots = _PATH_MAX_SOLVES + 1  # one spare slot: inactive lanes write there
    init = dict(
        x1=zero, x0=zero, d1=jnp.array(0.0), d0=jnp.array(0.0), have=jnp.array(0), start_fails=jnp.array(0),
        retries=jnp.array(0), restarts=jnp.array(0), log_step=jnp.array(log_ratio), x_end=zero, scales_end=cold_start_scales(cfg, params),
        reached=jnp.array(False), folded=jnp.array(False), done=jnp.array(False), solves=jnp.array(0),
        evals=jnp.array(0), trace_depth=jnp.zeros(slots), trace_conv=jnp.zeros(slots, bool),
        trace_folded=jnp.zeros(slots, bool), trace_evals=jnp.zeros(slots, int),
    )
    return jax.lax.while_loop(cond, body, init)


def _loading_path_lane(cfg: ShootingConfig, polish_tol: float, n_profile: int, a, delta, G):
    """One lane that did not converge next to the fold, solved along its loading
    path: the same membrane, punch and liquid at increasing depth, from a fraction of
    the target depth (`_PATH_STARTS`, cold starts of at most `_PATH_START_EVALS`
    evaluations, tried in turn until one converges)
    up to the target in steps of `_PATH_RATIO`, each Newton solve warm-started from the
    last two solutions (extrapolated in depth, as in `_solve_sequence`) with
    `_PATH_STEP_EVALS` evaluations (a failed step is tried again with half the step,
    at most `_PATH_RETRIES` times; then the path starts again, cold, at the next deeper
    of 1/8, 1/4 and 1/2 of the target not tried yet, so at most twice). The path stops at
    the first converged state that folds (largest `|alpha| >= pi/2`, as in
    `_finish_lane`), or at the target.

    Outcome: the target's own converged state when the path reaches it (checked and
    classified by `_finish_lane`: success, fold, verification failure); `edge_folded`
    when the path folds at a shallower depth (the membrane has folded over the punch
    on the way in: in every column of the stability map with a fold, no deeper case
    succeeds, and a folded branch, followed in depth, ends in a limit point where
    `alpha` passes pi and no state exists beyond; measured, stick, E 1 kPa, h0 0.1 mm,
    a/Re 0.5, gravity: folds at 0.42 mm, branch ends near 2.2 mm); otherwise not
    converged, as before. Measured on the stability map's 14 failures next to the fold
    (session 32; soft deep gravity cases): all 14 end `edge_folded`
    (`benchmarks/fold_paths.py`, `benchmarks/results/fold_paths.md`). Concrete inputs
    only (`_loading_paths`, called by `solve`)."""
    params = jax.lax.stop_gradient(_params(cfg, a, delta, G))
    c = _loading_path_walk(cfg, params)
    # The target's state where the path reached it; elsewhere the lane is reported as
    # not converged (its state is only checked, never returned), or as folded.
    out = _finish_lane(cfg, polish_tol, n_profile, False, params, c["x_end"], c["reached"], c["evals"],
                       c["scales_end"])
    result = jnp.where(c["folded"] & ~c["reached"], RESULTS.edge_folded, out.result)
    return eqx.tree_at(lambda o: o.result, out, result)


@functools.partial(jax.jit, static_argnums=(2,))
def _loading_path_batch(cfg: ShootingConfig, polish_tol: float, n_profile: int, a, delta, G):
    """`_loading_path_lane` over a batch (the last attempt of lanes next to the fold)."""
    lane = functools.partial(_loading_path_lane, cfg, polish_tol, n_profile)
    return jax.vmap(lane, axis_name=_LANES)(a, delta, G)


@jax.jit
def _loading_path_traces(cfg: ShootingConfig, a, delta, G):
    """The traces of `_loading_path_walk` over a batch (diagnostics: the depths the
    path solved at, which converged, which folded, their evaluations)."""

    def lane(a, delta, G):
        c = _loading_path_walk(cfg, jax.lax.stop_gradient(_params(cfg, a, delta, G)))
        return {k: c[k] for k in ("trace_depth", "trace_conv", "trace_folded", "trace_evals", "reached", "folded")}

    return jax.vmap(lane, axis_name=_LANES)(a, delta, G)


class CurveOutput(eqx.Module):
    """One force-depth point of `curve_batch` (nondimensional; see `Params`).

    `F`: force / (C Re); `dF`: its total derivative with respect to `(delta, G)`;
    `x`: the scaled unknowns of the root, `dx`: their derivatives (m, 2), `scales`
    and `factors` (of the Jacobian at the root, `factor_solve`): together the warm start
    of a nearby point; `result`: a `RESULTS` code; `evals`: residual evaluations.
    `F`, `dF`, `x`, `dx` are NaN where the point failed.
    """

    F: Any
    dF: Any
    x: Any
    dx: Any
    scales: Any
    factors: Any
    result: Any
    evals: Any


def _curve_point(cfg, verify, params, x, converged, evals, scales):
    x = jax.lax.stop_gradient(x)
    # Fixed-step sensitivities: dF within 1e-8 of the exact (adaptive variational)
    # ones, measured, at a quarter of the cost.
    dx, factors = root_sensitivities(cfg, x, params, scales, exact=False)

    def force_of(v, p):
        prm = Params(params.a, p[0], p[1], params.theta)
        edge, _ = unpack(cfg, v, prm, scales)
        return forces(cfg, edge, prm)[0]

    p0 = jnp.stack([params.delta, params.G])
    F, (F_x, F_p) = jax.value_and_grad(force_of, argnums=(0, 1))(x, p0)
    dF = F_x @ dx + F_p
    finite = jnp.isfinite(F) & jnp.all(jnp.isfinite(dF)) & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(dx))
    if verify:
        # The same checks and classification as `solve` (dense first-integral check).
        result = _finish_lane(cfg, 0.0, 0, False, params, x, converged, evals, scales).result
        result = jnp.where((result == RESULTS.successful) & ~finite, RESULTS.verification_failed, result)
    else:
        result = jnp.where(converged & finite, RESULTS.successful, RESULTS.no_convergence)
    ok = result == RESULTS.successful

    def mask(v):
        return jnp.where(ok, v, jnp.nan)

    return CurveOutput(F=mask(F), dF=mask(dF), x=mask(x), dx=mask(dx), scales=scales, factors=factors,
                       result=result, evals=evals)


# The axis of a `vmap` over many curves (`fit_batch`): `curve_batch` called with
# `outer_axis=CURVES` inside it takes its solver branches for all curves together.
CURVES = "curves"


@functools.partial(jax.jit, static_argnums=(1, 2), static_argnames=("outer_axis",))
def curve_batch(cfg: ShootingConfig, verify: bool, sequential: bool, a, delta, G, warm=None,
                outer_axis: str | None = None):
    """Points of force-depth curves with their derivatives (the fit's model).

    Lanes `(a, delta, G)` (nondimensional, 1-D). With `sequential`, the cold-start
    sequence of `solve(..., sequential=True)` (lanes sorted by depth). Otherwise a
    batch in which lane i's Newton solve starts from `warm` (a `Warm` batch whose
    `scales` are also those of the solve: with the same scales, the `factors` of a
    nearby root serve the first Newton steps, so a good warm start costs
    one or two residual evaluations and no Jacobian), falling back to the cold start.
    Derivatives come from `root_sensitivities` (implicit differentiation, no unrolled
    iterations). With `verify`, each point gets `solve`'s dense checks and result
    codes; without, only convergence and finiteness are checked (for intermediate
    evaluations whose last one is verified).

    `warm`: `(x, scales, factors, use)`, batched. `outer_axis`: the name of a `vmap`
    this call runs under (one curve per lane of it, e.g. `CURVES`): the Newton solves'
    Jacobian branches are then decided across it too, so that they stay real branches.
    """
    if sequential:
        x, conv, evals, scales = _solve_sequence(cfg, a, delta, G, outer_axis)

        def finish(a, delta, G, x, conv, evals, scales):
            return _curve_point(cfg, verify, _params(cfg, a, delta, G), x, conv, evals, scales)

        return jax.vmap(finish)(a, delta, G, x, conv, evals, scales)

    def lane(a, delta, G, x_w, scales_w, factors, use):
        params = _params(cfg, a, delta, G)
        use = use & jnp.all(jnp.isfinite(x_w))
        # The warm start's scales (its factors belong to them); the cold-start
        # fallback's guesses are packed in them, computed only if a lane falls back.
        points = (scales_w, None, None)
        axes = _LANES if outer_axis is None else (outer_axis, _LANES)
        x, conv, evals, _, _ = continuation_solve(cfg, params, axes, Warm(x_w, use, factors), points=points)
        return _curve_point(cfg, verify, params, x, conv, evals, scales_w)

    return jax.vmap(lane, axis_name=_LANES)(a, delta, G, *warm)


def curve_check(cfg: ShootingConfig, a, delta, G, out: CurveOutput):
    """`solve`'s dense checks and result codes for the roots of an unverified
    `curve_batch` evaluation (to be called inside a jitted program)."""

    def one(a, delta, G, x, result, evals, scales):
        params = _params(cfg, a, delta, G)
        converged = result == RESULTS.successful
        x = jnp.where(converged, x, 0.0)
        return _finish_lane(cfg, 0.0, 0, False, params, x, converged, evals, scales).result

    return jax.vmap(one)(a, delta, G, out.x, out.result, out.evals, out.scales)


# Lanes per compiled batch: larger batches are solved in chunks of this size (a batch
# runs in lockstep, so the slowest lane sets the pace of its chunk; measured here, the
# cost per case is flat from 32 to 128 lanes and doubles at 400). Smaller batches are
# padded to the next power of two, so that few batch shapes are ever compiled.
CHUNK = 128

# Stragglers. In a batch of 64 segments or more (`_CAP_MIN_SEGMENTS`, where one
# evaluation costs 10-100x that at 16 segments), a lane's cold start (both phases
# together) may take at most `STRAGGLER_CAP` residual evaluations (the full budget is
# `ShootingConfig.max_continuation_steps * 2 * newton_max_iter + _WARM_EVALS`, 252
# with the defaults); the lanes stopped by that cap are then re-solved, from the cold start and
# with the full budget, in a batch of their own (a few lanes: each evaluation costs
# a fraction of the full batch's). A lane that finished below the cap never saw it,
# and a capped one is solved again in full, so the cap changes no outcome (slip lanes
# first try the start from stick, see `_rescue`, which can only add successes).
# Below 64 segments a lockstep batch costs little and the second attempt's programs
# would cost more to compile than they save (measured, 16 segments, 179 slip lanes:
# 8 s warm in lockstep).
STRAGGLER_CAP = 64
_CAP_MIN_SEGMENTS = 64
# "No cap" as a value, not `None`: capped and uncapped batches run the same compiled
# program (`eval_cap` is traced; `None` would compile a second one).
_NO_CAP = np.int32(2**30)


def _padded_size(n: int) -> int:
    return min(CHUNK, 1 << max(0, math.ceil(math.log2(max(n, 1)))))


def _pad(v, size: int, xp):
    """`v` (lanes first) padded to `size` lanes by repeating its last lane."""
    if v.shape[0] == size:
        return v
    return xp.concatenate([v, xp.repeat(v[-1:], size - v.shape[0], axis=0)])


def _solve_chunked(cfg, polish_tol, n_profile, differentiable, sequential, a, delta, G):
    """`_solve_batch` over chunks of at most `CHUNK` lanes (padding repeats the last
    lane; padded lanes are dropped), concatenated; concrete batches re-solve their
    stragglers apart (see `STRAGGLER_CAP`)."""
    n = a.shape[0]
    xp = np if isinstance(a, np.ndarray) else jnp
    # A sequence gains nothing from a power of two: pad it to a multiple of 8 only.
    size = min(CHUNK, 8 * math.ceil(n / 8)) if sequential else _padded_size(n)
    capped = xp is np and not sequential and size > 1 and cfg.n_segments >= _CAP_MIN_SEGMENTS
    cap = np.int32(STRAGGLER_CAP) if capped else _NO_CAP
    parts = []
    for start in range(0, n, size):
        stop = min(start + size, n)
        lanes = [_pad(v[start:stop], size, xp) for v in (a, delta, G)]
        out = _solve_batch(cfg, polish_tol, n_profile, differentiable, sequential, *lanes,
                           eval_cap=None if sequential else cap)
        if xp is np:
            out = jax.device_get(out)  # one transfer; the rest is NumPy
        out = jax.tree_util.tree_map(lambda leaf, m=stop - start: leaf[:m], out)
        if xp is np and not sequential:
            out = _rescue(cfg, polish_tol, n_profile, [v[:stop - start] for v in lanes], out, capped)
        if xp is np:
            out = _polish(cfg, polish_tol, n_profile, [v[:stop - start] for v in lanes], out)
        parts.append(out)
    if len(parts) == 1:
        return parts[0]
    return jax.tree_util.tree_map(lambda *leaves: xp.concatenate(leaves), *parts)


_UNCONVERGED = (RESULTS.no_convergence, RESULTS.no_convergence_steep)


def _merge(out: _LaneOutput, idx: np.ndarray, again: _LaneOutput, take: np.ndarray) -> _LaneOutput:
    """`out` (NumPy) with lanes `idx[take]` replaced by `again[take]` (lanes of
    `again` in the order of `idx`), the residual evaluations of both attempts added."""
    rows = idx[take]

    def merge(old, new):
        merged = np.array(old)
        merged[rows] = new[: idx.size][take]
        return merged

    merged = jax.tree_util.tree_map(merge, out, again)
    iterations = np.array(out.iterations)
    iterations[idx] += again.iterations[: idx.size]
    return eqx.tree_at(lambda o: o.iterations, merged, iterations)


def _rescue(cfg, polish_tol, n_profile, lanes, out: _LaneOutput, capped: bool) -> _LaneOutput:
    """Second attempts at the lanes of a concrete batch (`out`, NumPy) that did not
    converge:

    1. slip only, lanes with `no_convergence`: from the stick solution of the same
       case (`_slip_lane_via_stick`); its outcome is kept wherever that solve
       converged (success, or a fold);
    2. with the straggler cap (`STRAGGLER_CAP`): the lanes that the cap may have
       stopped and that are still not converged are solved again, from the cold start
       with the full budget, apart (a lane that failed in its own right at the cap is
       solved again all the same);
    3. slip only: lanes that step 2 left with `no_convergence` and that step 1 did not
       try (they had stopped at the cap near the fold, `no_convergence_steep`) get the
       start from stick after all.
    """
    first_evals = np.array(out.iterations)
    tried = np.zeros(first_evals.shape, bool)

    def via_stick(out):
        # Not the lanes stopped near the fold (`no_convergence_steep`): stick folds
        # there first.
        idx = np.nonzero((out.result == RESULTS.no_convergence) & ~tried)[0]
        if not idx.size:
            return out
        tried[idx] = True
        sub = [_pad(v[idx], _padded_size(idx.size), np) for v in lanes]
        again = jax.device_get(_slip_batch_via_stick(cfg, polish_tol, n_profile, *sub))
        return _merge(out, idx, again, ~np.isin(again.result[: idx.size], _UNCONVERGED))

    if cfg.contact == "slip":
        out = via_stick(out)
    if capped:
        idx = np.nonzero(np.isin(out.result, _UNCONVERGED) & (first_evals >= STRAGGLER_CAP))[0]
        if idx.size:
            size = _padded_size(idx.size)
            sub = [_pad(v[idx], size, np) for v in lanes]
            again = jax.device_get(_solve_batch(cfg, polish_tol, n_profile, False, False, *sub, eval_cap=_NO_CAP))
            out = _merge(out, idx, again, np.ones(idx.size, bool))
            if cfg.contact == "slip":
                out = via_stick(out)
    return out


# Thin layers whose Newton solve does not converge climb one rung too (`_climb_ladder`),
# from this many segments on (the block march's counts, set by the boundary layer).
# Measured (session 25, stability map, stick, E 10 kPa, h0 3 mm, depth 1 um, a/Re 0.02,
# gravity, k = 1392): `no_convergence` at 2048 segments (95 evaluations), successful at
# 4096 (47 evaluations; force 3.5824217e-8 N, `solve_bvp` 3.58242e-8 N at tol 1e-9);
# at E 1 kPa (k = 2544) `no_convergence` at 4096 (192), successful at 8192 (76).
_CLIMB_NO_CONVERGENCE_FROM = 256


def _climb_ladder(make_cfg, polish_tol, n_profile, outputs, a, delta, G):
    """Third attempts (concrete inputs, segment counts from `segments_for`): a lane
    whose Newton solve converged but failed verification (`verification_failed`: the
    first integral or the final check missed) is solved again from the cold start with
    the next segment count of `CLIMB_LADDER` (`SEGMENT_LADDER` and 16384), and one rung
    further up while that attempt also fails verification, up to its top. A lane at
    `_CLIMB_NO_CONVERGENCE_FROM` segments or more whose solve did not converge
    (`no_convergence`; not `no_convergence_steep`, the sign of a fold) is solved
    again one rung up in the same way (and climbs further only if that attempt fails
    verification). A new outcome is kept when it is a success or a fold; otherwise
    the lane keeps its first outcome. Evaluations of all attempts are added up.
    Returns `outputs` with one group `(idx, out, cfg)` appended per rung that kept a
    lane; a later group overrides an earlier one where their lanes overlap (see
    `solve`'s `gather`)."""
    top = CLIMB_LADDER[-1]
    rungs = np.asarray(CLIMB_LADDER)
    evals, last, home = {}, {}, {}  # per failed lane: evaluations, last segment count, group
    for g, (idx, out, cfg) in enumerate(outputs):
        codes, its = np.asarray(out.result), np.asarray(out.iterations)
        climbs = codes == RESULTS.verification_failed
        if cfg.n_segments >= _CLIMB_NO_CONVERGENCE_FROM:
            climbs |= codes == RESULTS.no_convergence
        for j in np.nonzero(climbs)[0]:
            evals[int(idx[j])], home[int(idx[j])] = int(its[j]), (g, j)
            if cfg.n_segments < top:
                last[int(idx[j])] = cfg.n_segments
    while last:
        lanes = np.fromiter(last, int)
        up = rungs[np.searchsorted(rungs, [last[i] for i in lanes], side="right")]
        last = {}
        for N in np.unique(up):
            idx = lanes[up == N]
            cfg = make_cfg(int(N))
            again = _solve_chunked(cfg, polish_tol, n_profile, False, False, a[idx], delta[idx], G[idx])
            codes = np.asarray(again.result)
            for i, e, c in zip(idx.tolist(), np.asarray(again.iterations).tolist(), codes.tolist()):
                evals[i] += int(e)
                if c == RESULTS.verification_failed and N < top:
                    last[i] = int(N)
            keep = np.isin(codes, (RESULTS.successful, RESULTS.edge_folded))
            if keep.any():
                kept = jax.tree_util.tree_map(lambda v: np.asarray(v)[keep], again)
                total = np.array([evals[i] for i in idx[keep].tolist()])
                outputs.append((idx[keep], eqx.tree_at(lambda o: o.iterations, kept, total), cfg))
                for i in idx[keep].tolist():
                    home.pop(i)
    # Lanes still failed: their first group's entry counts every attempt.
    for i, (g, j) in home.items():
        idx, out, cfg = outputs[g]
        iterations = np.array(out.iterations)
        iterations[j] = evals[i]
        outputs[g] = (idx, eqx.tree_at(lambda o: o.iterations, out, iterations), cfg)
    return outputs


def loading_path_segments(a, delta, G, contact: str, own) -> np.ndarray:
    """Segments of the loading path of lanes `(a, delta, G)` (nondimensional) whose
    own solve used `own`: the more of those and `segments_for` at the path's first
    start depth (shallower layers are thinner)."""
    return np.maximum(own, segments_for(a, delta * _PATH_STARTS[0], G, contact))


def _loading_paths(make_cfg, polish_tol, n_profile, outputs, a, delta, G, fixed_segments):
    """Last attempts (concrete inputs, after `_climb_ladder`): every lane whose final
    outcome is `no_convergence_steep` (near the fold), or `no_convergence` below
    `_CLIMB_NO_CONVERGENCE_FROM` segments (above, a thin layer, which climbs instead)
    where the guess is steep (`_PATH_MIN_ANGLE`), is solved along its loading path
    (`_loading_path_lane`), with `fixed_segments` segments when the caller fixed
    them, else with the more of the lane's count and
    `segments_for` at the path's first start depth (the shallower the depth, the
    thinner the boundary layer). A success or a fold is kept (one group appended per
    segment count, as in `_climb_ladder`); a lane still failed keeps its outcome, and
    the path's evaluations are added to its `iterations` either way."""
    n = a.shape[0]
    result = np.full(n, -1)
    angle = np.full(n, np.inf)  # the guess's largest slope angle (rad), where known
    where = np.zeros((n, 2), int)  # group and position of each lane's final outcome
    for g, (idx, out, _) in enumerate(outputs):
        result[idx] = np.asarray(out.result)
        if out.scales is not None:
            angle[idx] = np.asarray(out.scales.state)[:, 2]
        where[idx] = np.stack([np.full(idx.size, g), np.arange(idx.size)], axis=1)
    segments = np.array([cfg.n_segments for _, _, cfg in outputs] or [0])[where[:, 0]]
    todo = (result == RESULTS.no_convergence_steep) | (
        (result == RESULTS.no_convergence) & (segments < _CLIMB_NO_CONVERGENCE_FROM) & (angle >= _PATH_MIN_ANGLE)
    )
    lanes = np.nonzero(todo)[0]
    if not lanes.size:
        return outputs
    if fixed_segments is None:
        path_segments = loading_path_segments(a[lanes], delta[lanes], G[lanes], outputs[0][2].contact,
                                              segments[lanes])
    else:
        path_segments = np.full(lanes.size, fixed_segments)
    for N in np.unique(path_segments):
        group = lanes[path_segments == N]
        cfg = make_cfg(int(N))
        for first in range(0, group.size, CHUNK):
            idx = group[first:first + CHUNK]
            sub = [_pad(v[idx], _padded_size(idx.size), np) for v in (a, delta, G)]
            again = jax.device_get(_loading_path_batch(cfg, polish_tol, n_profile, *sub))
            again = jax.tree_util.tree_map(lambda v, m=idx.size: np.asarray(v)[:m], again)
            before = np.array([int(np.asarray(outputs[g][1].iterations)[j]) for g, j in where[idx]])
            total = before + np.asarray(again.iterations)
            keep = np.isin(again.result, (RESULTS.successful, RESULTS.edge_folded))
            if keep.any():
                kept = jax.tree_util.tree_map(lambda v: v[keep], again)
                outputs.append((idx[keep], eqx.tree_at(lambda o: o.iterations, kept, total[keep]), cfg))
            for i, t in zip(idx[~keep].tolist(), total[~keep].tolist()):
                g, j = where[i]
                gidx, out, gcfg = outputs[g]
                iterations = np.array(out.iterations)
                iterations[j] = t
                outputs[g] = (gidx, eqx.tree_at(lambda o: o.iterations, out, iterations), gcfg)
    return outputs


def _profiles_si(cfg, out: _LaneOutput, a, Re, C, n_under: int = 16) -> Profiles:
    """Profiles in SI on `0 <= R <= Re`, the flat part under the punch prepended."""
    R_nd, y, R0, e_phi0 = out.profile
    lam_s, lam_phi = 1.0 + y[..., 0], 1.0 + y[..., 1]
    T_s, T_phi = jax.vmap(jax.vmap(cfg.material.tensions_from_strains))(y[..., 0], y[..., 1])
    t = jnp.linspace(0.0, 1.0, n_under, endpoint=False)
    R_under = R0[:, None] * t[None, :]
    e_under = jnp.broadcast_to(e_phi0[:, None], R_under.shape)
    T_under, _ = jax.vmap(jax.vmap(cfg.material.tensions_from_strains))(e_under, e_under)
    lam_under = 1.0 + e_under
    z_under = y[:, :1, 3] * jnp.ones_like(R_under)

    def cat(under, over):
        return jnp.concatenate([under, over], axis=1)

    Re_ = Re[:, None]
    C_ = C[:, None]
    return Profiles(
        R=cat(R_under, R_nd) * Re_,
        r=cat(R_under * lam_under, R_nd * lam_phi) * Re_,
        z=cat(z_under, y[..., 3]) * Re_,
        lam_s=cat(lam_under, lam_s),
        lam_phi=cat(lam_under, lam_phi),
        T_s=cat(T_under, T_s) * C_,
        T_phi=cat(T_under, T_phi) * C_,
        alpha=cat(jnp.zeros_like(R_under), y[..., 2]),
    )


def solve(
    E: Any,
    h0: Any,
    depth: Any,
    contact: str = "stick",
    a: Any = 5.5e-3,
    Re: Any = 0.05,
    rho: Any = 1000.0,
    g: Any = 9.81,
    *,
    profiles: bool = False,
    n_profile_points: int = 256,
    throw: bool = True,
    n_segments: int | None = None,
    rtol: float = 1e-10,
    solver: str = "dopri8",
    material: AbstractMaterial = NeoHookean(),
    sequential: bool = False,
) -> Solution:
    """Solve the indentation of a membrane on an incompressible liquid.

    Array-valued parameters broadcast together and are solved as one `vmap`-ed batch
    in which every case succeeds or fails on its own. Cases that do not converge get
    second attempts (concrete inputs only): slip cases from the stick solution of the
    same case, and in batches of 64 shooting segments or more, where a case stops
    after 64 residual evaluations so as not to hold up the others, from the cold
    start again with the full budget, apart (see `STRAGGLER_CAP`). A case that
    converged but failed verification (`verification_failed`) first gets two full
    Newton steps more and the checks again (`_polish`, concrete inputs), and if it
    still fails is solved again with the next segment count of `SEGMENT_LADDER`, rung
    by rung while it keeps failing verification (up to 16384, a rung kept for these
    third attempts); so is a case at 256 segments or more
    (a thin gravity layer) that did not converge, one rung up (only when `n_segments`
    is not given; see `_climb_ladder`). Last, a case that still did not converge
    next to the fold (`no_convergence_steep`, or `no_convergence` below 256 segments)
    is solved along its loading path, at increasing depth up to its own, and a fold on
    the way is reported as `edge_folded` (concrete inputs; see `_loading_path_lane`).
    Every attempt's residual evaluations count in `iterations`. `jax.grad` /
    `jax.jacfwd` of the outputs with respect to any numeric parameter work (implicit differentiation
    of the shooting root); under such a transform the inputs are not validated.

    **Arguments:**

    - `E`: Young's modulus of the membrane (Pa), > 0.
    - `h0`: membrane thickness (m), > 0.
    - `depth`: indentation depth `d` of the punch (m), > 0 (the paper's `z0 = -d`).
    - `contact`: "stick" (no slip, eq. 5), "slip" (frictionless flat face, A4) or
      "rounded" (frictionless rounded edge, continuous meridional tension).
    - `a`: punch radius (m), 0 < a < Re.
    - `Re`: clamped outer radius of the membrane (m).
    - `rho`: liquid density (kg/m^3), >= 0; `rho = 0` switches gravity off.
    - `g`: gravitational acceleration (m/s^2), >= 0.
    - `profiles`: also return `Solution.profiles` (costs one dense pass more).
    - `n_profile_points`: approximate number of profile points on `R0 <= R <= Re`.
    - `throw`: raise `SolverError` if any case fails (use False for batches).
    - `n_segments`: shooting segments; default chosen per case from the expected
      boundary-layer width (16 to 8192; cases beyond 8192 are reported, not tried;
      a third attempt may take 16384).
    - `rtol`: relative tolerance of the ODE integration (the force is accurate to
      about this, relative); the Newton tolerance follows it. A traced value in the
      compiled program: another `rtol` reuses it (no new compilation).
    - `solver`: diffrax solver: "dopri8" (default), "tsit5", "dopri5" or "kvaerno5".
    - `material`: strain-energy law, `NeoHookean()` by default.
    - `sequential`: solve the cases one after another in order of `(a/Re, depth, G)`,
      each Newton solve started from its neighbour's solution (extrapolated in depth),
      falling back to the cold start where that fails. Much faster for a force-depth
      curve (one geometry and material, many depths) than the default, where every
      case is cold-started in a parallel batch; the results agree to the tolerance.

    **Returns:** a `Solution` (SI units; see its docstring).
    """
    _validate.check_options(rtol=rtol, solver=solver, n_segments=n_segments, n_profile_points=n_profile_points)
    numeric = dict(E=E, h0=h0, depth=depth, a=a, Re=Re, rho=rho, g=g)
    concrete = _is_concrete(*numeric.values())
    if concrete:
        checked = _validate.check_parameters(contact=contact, **numeric)
        contact = checked.pop("contact")
        shape = np.shape(checked["E"])
        # Concrete inputs: the bookkeeping around the compiled solve runs in NumPy
        # (eager jax.numpy calls cost ~10 us each, a good part of a single solve).
        values = {k: np.reshape(np.asarray(v, dtype=np.float64), -1) for k, v in checked.items()}
    else:
        contact = _validate.check_contact(contact)
        arrays = jnp.broadcast_arrays(*[jnp.asarray(v, dtype=jnp.float64) for v in numeric.values()])
        shape = arrays[0].shape
        values = {k: jnp.reshape(v, -1) for k, v in zip(numeric, arrays)}

    xp = np if concrete else jnp
    E_, h0_, d_, a_, Re_, rho_, g_ = (values[k] for k in ("E", "h0", "depth", "a", "Re", "rho", "g"))
    C = E_ * h0_ / 3.0
    a_nd, delta, G = a_ / Re_, d_ / Re_, rho_ * g_ * Re_**2 / C
    n = a_nd.shape[0]

    if n_segments is not None:
        seg = np.full(n, int(n_segments))
    elif concrete:
        seg = segments_for(np.asarray(a_nd), np.asarray(delta), np.asarray(G), contact)
    else:
        seg = np.full(n, SEGMENT_LADDER[1])

    polish_tol = max(10.0 * float(rtol), 1e-9)  # traced, like the config's tolerances
    n_profile = int(n_profile_points) if profiles else 0
    outputs: list[tuple[np.ndarray, _LaneOutput, ShootingConfig]] = []
    skipped = np.nonzero(seg == 0)[0]
    for N in np.unique(seg[seg > 0]):
        cfg = make_config(contact, int(N), rtol, solver, material)
        idx = np.nonzero(seg == N)[0]
        lanes = (a_nd, delta, G) if len(idx) == n else (a_nd[idx], delta[idx], G[idx])
        if sequential:
            # Neighbours in (a, depth, G) order warm-start each other (lexsort: last key first).
            order = xp.lexsort(lanes[::-1] if concrete else jax.lax.stop_gradient(lanes[::-1]))
            lanes = tuple(v[order] for v in lanes)
        out = _solve_chunked(cfg, polish_tol, n_profile, not concrete, bool(sequential), *lanes)
        if sequential:
            inverse = xp.argsort(order)
            out = jax.tree_util.tree_map(lambda leaf, inv=inverse: leaf[inv], out)
        outputs.append((idx, out, cfg))
    if concrete and n_segments is None:
        outputs = _climb_ladder(
            lambda N: make_config(contact, N, rtol, solver, material), polish_tol, n_profile, outputs,
            a_nd, delta, G,
        )
    if concrete:
        outputs = _loading_paths(
            lambda N: make_config(contact, N, rtol, solver, material), polish_tol, n_profile, outputs,
            a_nd, delta, G, None if n_segments is None else int(n_segments),
        )

    def gather(field):
        if len(outputs) == 1 and not skipped.size:
            return getattr(outputs[0][1], field)
        if field == "result":
            full = xp.full((n,), RESULTS.boundary_layer_too_thin)
        elif field == "iterations":
            full = xp.zeros((n,), int)
        else:
            full = xp.full((n,), np.nan)
        for idx, out, _ in outputs:
            if xp is np:
                full[idx] = getattr(out, field)
            else:
                full = full.at[idx].set(getattr(out, field))
        return full

    scale_F = C * Re_
    scale_P = C / Re_
    F, Fm, Fp = gather("F") * scale_F, gather("Fm") * scale_F, gather("Fp") * scale_F
    result = gather("result")
    min_T_phi = gather("min_T_phi") * C

    def shaped(v):
        return jnp.asarray(xp.reshape(v, shape))

    profs = None
    if profiles and not outputs:
        empty = jnp.full((n, 1), jnp.nan)
        profs = Profiles(*(empty for _ in Profiles.__dataclass_fields__))
    elif profiles:
        parts = []
        for idx, out, cfg in outputs:
            parts.append((idx, _profiles_si(cfg, out, a_nd[idx], Re_[idx], C[idx])))
        if len(parts) == 1 and not skipped.size:
            profs = parts[0][1]
        else:
            # Different segment counts give different profile lengths: pad with NaN.
            width = max(p.R.shape[1] for _, p in parts)
            leaves = {}
            for name in Profiles.__dataclass_fields__:
                full = jnp.full((n, width), jnp.nan)
                for idx, p in parts:
                    v = getattr(p, name)
                    full = full.at[idx, : v.shape[1]].set(v)
                leaves[name] = full
            profs = Profiles(**leaves)
        profs = jax.tree_util.tree_map(lambda v: jnp.reshape(v, shape + v.shape[-1:]), profs)

    sol = Solution(
        force=shaped(F),
        force_membrane=shaped(Fm),
        force_pressure=shaped(Fp),
        pressure=shaped(gather("P0") * scale_P),
        R0=shaped(gather("R0") * Re_),
        edge_angle=shaped(gather("alpha0")),
        edge_tension=shaped(gather("T_s0") * C),
        lam_s0=shaped(gather("lam_s0")),
        lam_phi0=shaped(gather("lam_phi0")),
        min_hoop_tension=shaped(min_T_phi),
        wrinkled=shaped(min_T_phi < 0.0),
        first_integral_error=shaped(gather("first_integral_error")),
        success=shaped(result == RESULTS.successful),
        result=shaped(result),
        iterations=shaped(gather("iterations")),
        contact=contact,
        profiles=profs,
    )
    if throw and _is_concrete(sol.result):
        bad = np.nonzero(np.reshape(np.asarray(sol.result), -1) != RESULTS.successful)[0]
        if bad.size:
            codes = np.reshape(np.asarray(sol.result), -1)
            lines = [f"case {int(i)}: {RESULTS.message(codes[i])}" for i in bad[:10]]
            more = f" (and {bad.size - 10} more)" if bad.size > 10 else ""
            raise SolverError(
                f"{bad.size} of {codes.size} case(s) failed{more}; pass throw=False to get "
                "the per-case results:\n" + "\n".join(lines)
            )
    return sol
