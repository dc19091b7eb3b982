"""Multiple shooting for the nondimensional indentation problem.

Unknowns (all divided by fixed scales): the free initial values at the punch edge
(`e_s`, `alpha`, and for slip/rounded contact `e_phi = a/R0 - 1`, which fixes `R0`),
the full state at every interior node, and `P0`. Residuals: continuity at the
interior nodes, `z = 0`, `lam_phi = 1` and zero volume change at the clamp, and the
corner balance (A4) for slip. Each segment depends only on its own start state and
on `(P0, R0, G)`, so one pass of the variational equations gives the whole sparse
Jacobian; it is exposed to JAX through a `custom_jvp`, so `jax.linearize`,
optimistix's Newton and its implicit differentiation all use it.

Robust cold start: a damped Newton method (Deuflhard's natural monotonicity test)
on the target from a refined guess (in-plane displacement and variable tension,
`_guess.refine_profile`); where that fails, from a guess whose amplitudes scale with
the depth and gravity, inside an adaptive continuation (each lane takes its own
steps). It runs in two phases
(`two_phase_solve`): first on a coarse discrete problem (one fixed Dopri8 step per
segment, `coarse_propagate`), whose root warm-starts the accurate problem (adaptive
diffrax integration, `propagate`); the accurate cold start is the fallback.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import optimistix as optx

from ._custom_types import Array
from ._guess import profile_guess, refine_profile, traced_decay_number
from ._material import AbstractMaterial, NeoHookean
from ._ode import mesh_map, rhs_u

CONTACT_LAWS = ("stick", "slip", "rounded")
# Depth / Re of the easy problem that starts the continuation when the direct solve fails.
_EASY_DEPTH = 0.08
_SOLVERS = {
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "kvaerno5": diffrax.Kvaerno5,
}


# Step budget of one pass over all segments. The segments of a pass are integrated in
# lockstep (one vmapped while loop), so a pass costs the steps of its slowest segment
# times the number of segments: with a fixed cap per segment, one bad Newton iterate
# at 2048 segments could cost 4096 x 2048 steps (measured: one case at k = 1392 ran
# ~20 s per residual evaluation and did not finish in 20 min; its converged state
# needs at most 6 steps per segment). The cap per segment therefore shrinks as the
# segments get shorter, to `_PASS_STEPS / n_segments`, between `_MIN_SEGMENT_STEPS`
# and `_MAX_SEGMENT_STEPS`. A segment that runs out of steps ends in NaN, which the
# Newton loop treats as a failed trial point (damping), as before.
# `_MAX_SEGMENT_STEPS` was 4096 (16 segments; 2048 at 32, 1024 at 64) until session 29:
# the lanes that never converge (soft deep cases next to the fold) spent their whole
# budget (150-350 evaluations) on iterates whose segments ran to the cap, and held up
# their batch (measured: the 32 stick problems of the stability map's 16-segment group
# that hold its hard lanes, 162 s warm in one batch; the test suite's rounded batch of
# 16 lanes, 84 s warm, where its one fold lane alone took 8 s). Converged states need
# 4-16 steps per segment at 16 segments (Dopri8, rtol 1e-12 to 1e-6). With 512: those
# 32 lanes 35 s warm, same outcomes and evaluations; over all 524 distinct problems of
# the map's 16-, 32- and 64-segment groups, every outcome the same but one (a
# `no_convergence` next to the fold that ends `edge_folded` in its batch; alone, still
# `no_convergence`), forces equal to 2e-12 (16 segments) and bit for bit (32, 64)
# (`benchmarks/results/step_cap_session29.md`).
_PASS_STEPS = 65536
_MIN_SEGMENT_STEPS = 64
_MAX_SEGMENT_STEPS = 512


def segment_max_steps(n_segments: int) -> int:
    """ODE step cap per segment for `n_segments` segments: 512 up to 128 segments,
    `65536 / n_segments` above, at least 64 (see `_PASS_STEPS`)."""
    return int(min(_MAX_SEGMENT_STEPS, max(_MIN_SEGMENT_STEPS, _PASS_STEPS // max(int(n_segments), 1))))


class ShootingConfig(eqx.Module):
    """Numerical configuration. The tolerances (`rtol`, `atol`, `newton_tol`) are its
    only leaves, traced in the compiled programs, so that changing them reuses the
    program; every other field is static (hashable; changing it recompiles).

    **Arguments:**

    - `contact`: "stick", "slip" or "rounded".
    - `n_segments`: number of shooting segments on R0 <= R <= Re.
    - `mesh_cluster`: node clustering `beta` in [0, 1) towards both ends.
    - `solver`: diffrax solver name (tsit5, dopri5, dopri8, kvaerno5).
    - `rtol`, `atol`: ODE tolerances on the scaled state.
    - `max_steps`: ODE step cap per segment (`solve` takes `segment_max_steps`).
    - `newton_tol`: convergence tolerance on the scaled Newton correction.
    - `newton_max_iter`: Newton iterations per continuation step; each Newton solve may
      take twice as many residual evaluations (trials included).
    - `max_continuation_steps`: total Newton solves allowed in the continuation.
    - `jacobian_substeps`: fixed steps per segment of the accurate phase's
      approximate Jacobian (`approximate_sensitivities`; the coarse phase's takes the
      steps of its own discrete problem, `_COARSE_STEPS`).
    - `tangent_solver`: the explicit method of the coarse phase's Jacobian ("dopri8",
      the default: the exact Jacobian of the coarse problem, or "tsit5";
      `coarse_sensitivities`).
    - `material`: the strain-energy law.
    """

    contact: str = eqx.field(static=True, default="stick")
    n_segments: int = eqx.field(static=True, default=16)
    mesh_cluster: float = eqx.field(static=True, default=0.7)
    solver: str = eqx.field(static=True, default="dopri8")
    rtol: float = 1e-10
    atol: float = 1e-12
    max_steps: int = eqx.field(static=True, default=_MAX_SEGMENT_STEPS)
    newton_tol: float = 1e-9
    newton_max_iter: int = eqx.field(static=True, default=12)
    max_continuation_steps: int = eqx.field(static=True, default=10)
    jacobian_substeps: int = eqx.field(static=True, default=1)
    tangent_solver: str = eqx.field(static=True, default="dopri8")
    material: AbstractMaterial = eqx.field(static=True, default=NeoHookean())

    @property
    def n_head(self) -> int:
        return 3 if self.contact == "slip" else 2

    @property
    def n_unknowns(self) -> int:
        return self.n_head + 5 * (self.n_segments - 1) + 1


class Params(eqx.Module):
    """Nondimensional problem parameters: `a/Re`, `d/Re`, `G = rho g Re^2 / C`.

    `theta` blends the rounded (0) and stick (1) edge laws, `e_phi(R0+) =
    (1 - theta) e_s(R0+)`: the continuation starts from the easier rounded law.
    """

    a: Array
    delta: Array
    G: Array
    theta: Array = 1.0


class Scales(eqx.Module):
    """Fixed magnitudes of the state components and of `P0`, and whether the lane's
    guess is a thin gravity layer (`thin_layer`); fixed per solve, not differentiated."""

    state: Array  # (5,): e_s, e_phi, alpha, z, V
    P0: Array
    thin: Array  # bool: more Newton tangent substeps (`approximate_sensitivities`)


# ---------------------------------------------------------------------------------
# Segment propagation with variational equations.


def _node_u(cfg: ShootingConfig) -> Array:
    return jnp.linspace(0.0, 1.0, cfg.n_segments + 1)


def _controller(cfg: ShootingConfig, norm=optx.rms_norm):
    return diffrax.PIDController(
        rtol=cfg.rtol,
        atol=cfg.atol,
        norm=norm,
        dtmin=1e-10,
        force_dtmin=False,
    )


_TANGENT_TOLERANCE_FACTOR = 1e-2


def _integrate_segments(cfg: ShootingConfig, vector_field, Y0, args):
    """Integrate every segment k from u_k to u_{k+1} (vmapped), end states only."""
    u = _node_u(cfg)
    solver = _SOLVERS[cfg.solver]()
    if isinstance(Y0, tuple):
        # With the variational equations, the step control follows the flow map's
        # tangents too (its state columns; the P0, R0, G columns are forced
        # responses): in flat gravity layers the state allows long steps over which
        # the tangents grow like exp(k h) unresolved (measured: the Jacobian became
        # singular, cond 5e19, at 512 segments in a case with k h up to 10.6).
        # The tangents get a 100x looser tolerance than the state (derivatives to
        # ~1e-8 at the default rtol 1e-10): measured on four 16-segment cases
        # (E 1e4-1e8 Pa, stick and slip, gravity), 49-75 steps per pass, as with the
        # state alone (+2 in one case); at equal tolerance 35-57 % more.
        def norm(e):
            return jnp.maximum(optx.rms_norm(e[0]), _TANGENT_TOLERANCE_FACTOR * optx.rms_norm(e[1][:, :5]))
    else:
        norm = optx.rms_norm

    def one(u0, u1, y0):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vector_field),
            solver,
            t0=u0,
            t1=u1,
            dt0=None,
            y0=y0,
            args=args,
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=_controller(cfg, norm),
            max_steps=cfg.max_steps,
            throw=False,
        )
        ok = sol.result == diffrax.RESULTS.successful
        end = jax.tree_util.tree_map(lambda leaf: leaf[-1], sol.ys)
        end = jax.tree_util.tree_map(lambda leaf: jnp.where(ok, leaf, jnp.nan), end)
        return end, sol.stats["num_steps"]

    return jax.vmap(one)(u[:-1], u[1:], Y0)


def _primal_vf(cfg: ShootingConfig):
    def vf(u, y, args):
        P0, R0, G, scales = args
        return rhs_u(u, y, P0, R0, G, scales, cfg.mesh_cluster, cfg.material)

    return vf


def _variational_vf(cfg: ShootingConfig):
    def f(u, y, q, scales):
        P0, R0, G = q
        return rhs_u(u, y, P0, R0, G, scales, cfg.mesh_cluster, cfg.material)

    def vf(u, state, args):
        y, S = state
        P0, R0, G, scales = args
        q = jnp.stack([P0, R0, G])
        fy, (J_y, J_q) = f(u, y, q, scales), jax.jacfwd(f, argnums=(1, 2))(u, y, q, scales)
        dS = J_y @ S + jnp.concatenate([jnp.zeros((5, 5)), J_q], axis=1)
        return fy, dS

    return vf


def propagate(cfg: ShootingConfig, Y0: Array, P0, R0, G, scales: Array) -> Array:
    """End states of all segments, shape (n_segments, 5), from start states `Y0`.

    Differentiated by the variational equations (`_propagate_jvp`). The config's
    tolerances (its leaves, traced in a compiled program) go in as an argument whose
    tangents are ignored: a traced value in a `nondiff_argnums` argument would leak out
    of an enclosing transform (optimistix's implicit differentiation)."""
    tolerances, skeleton = eqx.partition(cfg, lambda _: True)
    return _propagate(skeleton, tolerances, Y0, P0, R0, G, scales)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _propagate(skeleton: ShootingConfig, tolerances: ShootingConfig, Y0: Array, P0, R0, G, scales: Array) -> Array:
    cfg = eqx.combine(tolerances, skeleton)
    end, _ = _integrate_segments(cfg, _primal_vf(cfg), Y0, (P0, R0, G, scales))
    return end


def propagate_with_sensitivities(cfg: ShootingConfig, Y0, P0, R0, G, scales):
    """End states and `d(end)/d(start, P0, R0, G)`, shape (n_segments, 5, 8)."""
    n = Y0.shape[0]
    S0 = jnp.broadcast_to(jnp.concatenate([jnp.eye(5), jnp.zeros((5, 3))], axis=1), (n, 5, 8))
    (end, S), steps = _integrate_segments(
        cfg, _variational_vf(cfg), (Y0, S0), (P0, R0, G, scales)
    )
    return end, S, steps


@_propagate.defjvp
def _propagate_jvp(skeleton, primals, tangents):
    tolerances, Y0, P0, R0, G, scales = primals
    _, dY0, dP0, dR0, dG, _ = tangents
    cfg = eqx.combine(tolerances, skeleton)
    end, S, _ = propagate_with_sensitivities(cfg, Y0, P0, R0, G, jax.lax.stop_gradient(scales))
    dq = jnp.stack([jnp.asarray(dP0), jnp.asarray(dR0), jnp.asarray(dG)])
    d_end = jnp.einsum("nij,nj->ni", S[:, :, :5], dY0) + jnp.einsum("nij,j->ni", S[:, :, 5:], dq)
    return end, d_end


def _explicit_rk_step(tableau, f, t0, h, y0):
    """One step of the explicit Runge–Kutta method of a diffrax `ButcherTableau`.

    The stages run in a `lax.fori_loop`, stage values along the last axis, so the
    right-hand side is traced and compiled once, not once per stage (unrolled, the
    coarse phase's residual and tangents were 11 000 of the 27 000 operations of a
    solve program: 16 000 now, compile time about halved). Measured in alternation
    with the unrolled stages (256-lane batches, session 28): the same time per case,
    2.8 ms; stage values along the first axis with `tensordot` were 1.5x slower.
    Forward-mode autodiff goes through the loop (`coarse_sensitivities`). The stage
    that only serves FSAL (zero weight) is skipped.
    """
    n_stages = len(tableau.b_sol)
    if tableau.fsal and float(tableau.b_sol[-1]) == 0.0:
        n_stages -= 1
    a = np.zeros((n_stages, n_stages))
    for i in range(1, n_stages):
        a[i, :i] = np.asarray(tableau.a_lower[i - 1], dtype=float)[:i]
    c = np.concatenate([[0.0], np.asarray(tableau.c, dtype=float)])[:n_stages]
    b = np.asarray(tableau.b_sol, dtype=float)[:n_stages]
    dtype = jnp.result_type(y0)
    a, c, b = (jnp.asarray(v, dtype=dtype) for v in (a, c, b))

    def stage(i, ks):
        return ks.at[..., i].set(f(t0 + c[i] * h, y0 + h * (ks @ a[i])))

    ks = jax.lax.fori_loop(0, n_stages, stage, jnp.zeros(y0.shape + (n_stages,), dtype))
    return y0 + h * (ks @ b)


def _fixed_steps(cfg: ShootingConfig, tableau, n_steps: int, u0, u1, y0, P0, R0, G, scales):
    """End state of one segment after `n_steps` fixed steps of `tableau`."""
    vf = _primal_vf(cfg)
    args = (P0, R0, G, scales)
    h = (u1 - u0) / n_steps
    y = y0
    for i in range(n_steps):
        y = _explicit_rk_step(tableau, lambda t, v: vf(t, v, args), u0 + i * h, h, y)
    return y


# The coarse phase's discrete problem: one fixed Dopri8 step per segment. Measured at
# the segment counts `segments_for` picks: end states within 1e-9 to 1e-8 (scaled) of
# the adaptive rtol = 1e-10 integration, at 1/4 to 1/15 of its cost.
_COARSE_TABLEAU = diffrax.Dopri8.tableau
_COARSE_STEPS = 1
_TANGENT_SOLVERS = {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}


def coarse_propagate(cfg: ShootingConfig, Y0, P0, R0, G, scales):
    """End states of all segments (n_segments, 5) after one fixed Dopri8 step each:
    the discrete problem of the coarse phase (no error control)."""
    u = _node_u(cfg)

    def one(u0, u1, y0):
        return _fixed_steps(cfg, _COARSE_TABLEAU, _COARSE_STEPS, u0, u1, y0, P0, R0, G, scales)

    return jax.vmap(one)(u[:-1], u[1:], Y0)


# Fixed steps of the approximate Jacobian: at most this decay rate times step length
# per step (Dopri8 follows exp(kh) to ~1e-4 at kh = 1.5), and at most this many steps
# per segment. Measured (E = 3 kPa, h0 0.2 mm, depth 0.1 mm, a 5.5 mm, Re 110 mm,
# stick, gravity; k = 413 at the punch, 4070 at the clamp): with one step per
# segment, the Newton iteration started from solve_bvp's solution (residual 1e-7)
# diverged at 512 segments (the tangents span k h up to 10.6); with 8 steps it
# converged in 2 evaluations to a force 8e-14 from solve_bvp's.
_JACOBIAN_KH = 1.5
_JACOBIAN_MAX_SUBSTEPS = 32


def jacobian_substeps_needed(cfg: ShootingConfig, Y0, R0, G, scales):
    """Fixed steps per segment for `approximate_sensitivities`, shape (n_segments,):
    `cfg.jacobian_substeps`, or more where a segment spans more than `_JACOBIAN_KH`
    gravity decay lengths (rate `k = sqrt(G lam_s^2 cos(alpha) / T_s)` at the
    segment's two nodes; 0 without gravity)."""
    y = Y0 * scales
    e_s, e_phi, alpha = y[:, 0], y[:, 1], y[:, 2]
    T_s, _ = jax.vmap(cfg.material.tensions_from_strains)(e_s, e_phi)
    rate2 = G * (1.0 + e_s) ** 2 * jnp.abs(jnp.cos(alpha)) / jnp.maximum(T_s, 1e-300)
    rate2 = jnp.where(jnp.isfinite(rate2), rate2, 0.0)
    k = jnp.sqrt(jnp.maximum(rate2, jnp.concatenate([rate2[1:], rate2[-1:]])))
    g, _ = mesh_map(_node_u(cfg), cfg.mesh_cluster)
    width = (1.0 - R0) * jnp.diff(g)
    need = jnp.ceil(jnp.minimum(k * width / _JACOBIAN_KH, _JACOBIAN_MAX_SUBSTEPS))
    return jnp.clip(need, cfg.jacobian_substeps, max(cfg.jacobian_substeps, _JACOBIAN_MAX_SUBSTEPS))


def approximate_sensitivities(cfg: ShootingConfig, Y0, P0, R0, G, scales, thin=True):
    """`d(end)/d(start, P0, R0)` of all segments, shape (n_segments, 5, 7), cheaply.

    The Jacobian of the accurate phase (and of its cold-start fallback): the tangents
    are integrated with Dopri8 on a fixed grid of `cfg.jacobian_substeps` steps per
    segment (no error control), without the `G` column, and the volume column is the exact unit
    vector (no right-hand side depends on `V`). An approximate Jacobian only slows
    Newton's convergence from quadratic to fast linear; the residual itself, and every
    derivative the caller sees (`propagate`'s JVP), come from the accurate pass.

    Where gravity confines the deformation to thin boundary layers, a segment can span
    several decay lengths `1/k` (`k^2 = G lam_s^2 cos(alpha) / T_s`, largest where the
    tension is smallest, often at the clamp) and one fixed step no longer follows the
    tangents' growth `exp(k h)`. Each segment therefore takes at least
    `cfg.jacobian_substeps` steps and enough for `k h <= _JACOBIAN_KH` per step
    (`jacobian_substeps_needed`), at most `_JACOBIAN_MAX_SUBSTEPS`; only where `thin`
    (traced bool: the lane's guess is a thin layer, `thin_layer`), else
    `cfg.jacobian_substeps` steps everywhere.
    """
    n = Y0.shape[0]
    u = _node_u(cfg)
    # Only in lanes whose guess is a thin layer (`thin_layer`): elsewhere one step per
    # segment as before (measured: with substeps everywhere, the fold case of the
    # default test batch, E = 300 Pa, k (1 - a) = 13, ended `no_convergence` instead of
    # `no_convergence_steep`).
    n_sub = jnp.where(thin, jacobian_substeps_needed(cfg, Y0, R0, G, scales), cfg.jacobian_substeps)
    # Always an explicit method: implicit ones (kvaerno5) refuse constant steps.
    solver = diffrax.Dopri8()
    nq = 2
    tq = jnp.concatenate([jnp.zeros((4, nq)), jnp.eye(nq)], axis=0)  # (4 + nq, nq): P0, R0

    def f(t, y, q):
        return rhs_u(t, y, q[0], q[1], G, scales, cfg.mesh_cluster, cfg.material)

    def vf(t, state, args):
        y, S = state  # S: (5, 4 + nq) = 4 state columns (no V), P0, R0
        q = jnp.stack([P0, R0])

        def push(ty, tq_):
            return jax.jvp(lambda y_, q_: f(t, y_, q_), (y, q), (ty, tq_))

        fy, dS = jax.vmap(push, out_axes=(None, 1))(S.T, tq)
        return fy, dS

    S0 = jnp.broadcast_to(jnp.concatenate([jnp.eye(5)[:, :4], jnp.zeros((5, nq))], axis=1), (n, 5, 4 + nq))

    def one(u0, u1, y0, s0, m):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vf),
            solver,
            t0=u0,
            t1=u1,
            dt0=(u1 - u0) / m,
            y0=(y0, s0),
            saveat=diffrax.SaveAt(t1=True),
            stepsize_controller=diffrax.ConstantStepSize(),
            max_steps=max(cfg.jacobian_substeps, _JACOBIAN_MAX_SUBSTEPS) + 1,
            throw=False,
        )
        return sol.ys[1][-1]

    S = jax.vmap(one)(u[:-1], u[1:], Y0, S0, n_sub)
    e_V = jnp.broadcast_to(jnp.eye(5)[:, 4:], (n, 5, 1))
    return jnp.concatenate([S[:, :, :4], e_V, S[:, :, 4:]], axis=2)


def coarse_sensitivities(cfg: ShootingConfig, Y0, P0, R0, G, scales, solver: str | None = None,
                         with_G: bool = False):
    """`d(end)/d(start, P0, R0)` of all segments, shape (n_segments, 5, 7), cheaply.

    The Jacobian of the coarse phase: per segment, the tangents of the
    `_COARSE_STEPS` fixed steps of `coarse_propagate` taken with
    `cfg.tangent_solver` (`_explicit_rk_step`; the derivative of an explicit
    Runge–Kutta step is the same step applied to the variational equations). With Dopri8 (the
    default, `coarse_propagate`'s own tableau) these are the exact derivatives of
    `coarse_propagate`, so the coarse phase is a true Newton method on its own
    discrete problem (tested). Tsit5 tangents are cheaper but only
    1.1e-5 to 3.5e-4 (relative) from exact in mild cases and 17 % in a 64-segment
    gravity boundary layer (slip, G = 3, measured), where the coarse Newton then
    failed from the converged root itself; with Dopri8 tangents it converged in one
    evaluation, and a batch of 26 slip gravity cases at 32 segments took 8.2 s instead
    of 41.9 s (session 10). The volume column is the exact unit vector (no right-hand
    side depends on `V`); `G` is not an unknown and gets no column. Nothing returned
    to the caller depends on these: the accurate phase that follows re-solves on
    `propagate`, whose JVP gives every derivative the caller sees.

    `solver` overrides `cfg.tangent_solver`; `with_G` adds the `G` column (shape
    (n_segments, 5, 8)).
    """
    u = _node_u(cfg)
    tableau = _TANGENT_SOLVERS[solver or cfg.tangent_solver].tableau
    k = 7 if with_G else 6
    tangents = jnp.concatenate([jnp.eye(k)[:, :4], jnp.zeros((k, 1)), jnp.eye(k)[:, 4:]], axis=1)

    def one(u0, u1, y0):
        def f(v):
            P, R = P0 + v[5], R0 + v[6]
            GG = G + v[7] if with_G else G
            return _fixed_steps(cfg, tableau, _COARSE_STEPS, u0, u1, y0 + v[:5], P, R, GG, scales)

        _, dS = jax.vmap(lambda t: jax.jvp(f, (jnp.zeros(k + 1),), (t,)), out_axes=(None, 1))(tangents)
        return jnp.concatenate([dS[:, :4], jnp.eye(5)[:, 4:], dS[:, 4:]], axis=1)

    return jax.vmap(one)(u[:-1], u[1:], Y0)


def _jacobian_from_sensitivities(cfg, x, args, end, S):
    """Dense Jacobian of the residual at `x`, given the segments' end states and their
    sensitivities `S` (n_segments, 5, 7): the residual of the linearised propagation,
    differentiated exactly (unpacking, boundary conditions and the corner law are)."""
    _, params, scales = args
    edge0, Y0 = unpack(cfg, x, params, scales)

    def linear_residual(v):
        edge, Y = unpack(cfg, v, params, scales)
        dq = jnp.stack([edge.P0 - edge0.P0, edge.R0 - edge0.R0])
        lin_end = (
            end
            + jnp.einsum("nij,nj->ni", S[:, :, :5], Y - Y0)
            + jnp.einsum("nij,j->ni", S[:, :, 5:7], dq)
        )
        return residual_from_ends(cfg, v, params, scales, lin_end)

    return jax.jacfwd(linear_residual)(x)


def residual_and_jacobian(
    cfg: ShootingConfig, x: Array, args, coarse: bool = False
) -> tuple[Array, Array]:
    """Accurate residual and approximate dense Jacobian (`approximate_sensitivities`)
    of the cold start; with `coarse`, the coarse phase's residual and Jacobian
    (`coarse_propagate`, `coarse_sensitivities`)."""
    r, end, S = _ends_and_sensitivities(cfg, x, args, coarse)
    return r, _jacobian_from_sensitivities(cfg, x, args, end, S)


def _ends_and_sensitivities(cfg: ShootingConfig, x: Array, args, coarse: bool):
    """Residual, segment ends and Newton sensitivities at `x` (accurate or coarse)."""
    r, end = residual_and_ends(cfg, x, args, coarse)
    return r, end, _sensitivities(cfg, x, args, coarse)


def residual_and_ends(cfg: ShootingConfig, x: Array, args, coarse: bool = False):
    """Residual and segment end states at `x` (`propagate`, or with `coarse`
    `coarse_propagate`)."""
    _, params, scales = args
    edge, Y = unpack(cfg, x, params, scales)
    prop = coarse_propagate if coarse else propagate
    end = prop(cfg, Y, edge.P0, edge.R0, params.G, scales.state)
    return residual_from_ends(cfg, x, params, scales, end), end


def _sensitivities(cfg: ShootingConfig, x: Array, args, coarse: bool):
    """The Newton sensitivities of the segments at `x` (`approximate_sensitivities`,
    or with `coarse` `coarse_sensitivities`)."""
    _, params, scales = args
    edge, Y = unpack(cfg, x, params, scales)
    if coarse:
        return coarse_sensitivities(cfg, Y, edge.P0, edge.R0, params.G, scales.state)
    return approximate_sensitivities(cfg, Y, edge.P0, edge.R0, params.G, scales.state, scales.thin)


# ---------------------------------------------------------------------------------
# Linear algebra of the Newton steps. Up to `DENSE_MAX_SEGMENTS` segments, the dense
# Jacobian is LU-factored (`jax.scipy.linalg.lu_factor`: fast for a few hundred
# unknowns). Beyond, its block structure is used instead: a stabilised march
# (Godunov–Conte orthonormalisation), O(n_segments) work and memory, where the dense
# LU would cost O(n_segments^3) (measured: 1024 segments did not finish one case in
# 18 min).
#
# The march: `p` = (head unknowns, P0) are the unknowns every segment sees. The
# augmented correction `Z_j = (dY_j, dp)` (dimension d = 5 + n_p) obeys
# `Z_{j+1} = T_j Z_j + t_j`, `T_j = [[A_j, B_j], [0, I]]` (A_j, B_j: the segment's
# sensitivities to its start state and to p), `t_j = (-r_j, 0)` (r_j its continuity
# residual), from `Z_0 = [H; I] dp` (H = dY_0/dp); the n_p end rows (clamp, corner)
# close it: `[G_e, G_p] Z_N = r_tail`. The affine set of corrections that satisfy
# everything up to node j is kept as `Q_j c_j + q_j` with `Q_j` orthonormal (d x n_p)
# and `q_j` orthogonal to it; `T_j Q_j = Q_{j+1} U_{j+1}` (QR). The free directions at
# the edge (slope, strain, P0) are the growing and neutral ones (the decaying
# boundary-layer mode is fixed by `z(R0) = -d`), so the march is stable where
# condensing into single shooting (`Z_N = M dp`) would overflow.

DENSE_MAX_SEGMENTS = 128


def uses_march(cfg: ShootingConfig) -> bool:
    """Whether the Newton steps use the block march instead of a dense LU."""
    return cfg.n_segments > DENSE_MAX_SEGMENTS


class MarchFactors(eqx.Module):
    """The factorisation of the shooting Jacobian by the stabilised march."""

    T: Array  # (N, d, d) segment maps of the augmented correction
    Q: Array  # (N + 1, d, n_p) orthonormal bases
    U: Array  # (N + 1, n_p, n_p) upper triangular: T_j Q_j = Q_{j+1} U_{j+1}; [H; I] = Q_0 U_0
    W: Array  # (n_p, d) the end rows [G_e, G_p]
    K: Array  # (n_p, n_p) W Q_N


def _qr_small(M: Array) -> tuple[Array, Array]:
    """Thin QR of a small tall matrix (d x k, k <= 4): classical Gram–Schmidt applied
    twice (orthogonal to rounding), unrolled; no LAPACK call (see `continuation_solve`
    on batched LAPACK calls)."""
    k = M.shape[1]
    cols = []
    U = jnp.zeros((k, k), M.dtype)
    for i in range(k):
        v = M[:, i]
        for _ in range(2):
            for j, q in enumerate(cols):
                c = q @ v
                v = v - c * q
                U = U.at[j, i].add(c)
        nrm = jnp.sqrt(v @ v)
        U = U.at[i, i].set(nrm)
        cols.append(v / nrm)
    return jnp.stack(cols, axis=1), U


def _back_substitute(U: Array, b: Array) -> Array:
    """`U^-1 b` for a small upper-triangular `U`, unrolled."""
    k = U.shape[0]
    x = [None] * k
    for i in reversed(range(k)):
        s = b[i]
        for j in range(i + 1, k):
            s = s - U[i, j] * x[j]
        x[i] = s / U[i, i]
    return jnp.stack(x)


def _solve_small(K: Array, b: Array) -> Array:
    Q, U = _qr_small(K)
    return _back_substitute(U, Q.T @ b)


def _block_jacobian(cfg: ShootingConfig, x, params, scales, end, S):
    """The blocks of the shooting Jacobian at `x`: `A` (N, 5, 5), `B` (N, 5, n_p),
    `H` (5, n_p), `G_e` (n_p, 5), `G_p` (n_p, n_p), with p = (head unknowns, P0)
    (scaled) and `S` the segments' sensitivities (columns: 5 states, P0, R0, ...)."""
    nh, N = cfg.n_head, cfg.n_segments

    def with_p(p):
        return x.at[:nh].set(p[:nh]).at[-1].set(p[-1])

    def head_map(p):
        edge, Y = unpack(cfg, with_p(p), params, scales)
        return Y[0], jnp.stack([edge.P0, edge.R0])

    def tail(e_last, p):
        return residual_from_ends(cfg, with_p(p), params, scales, end.at[-1].set(e_last))[5 * (N - 1) :]

    p0 = jnp.concatenate([x[:nh], x[-1:]])
    H, D = jax.jacfwd(head_map)(p0)
    G_e, G_p = jax.jacfwd(tail, argnums=(0, 1))(end[-1], p0)
    B = jnp.einsum("nij,jk->nik", S[:, :, 5:7], D)
    return S[:, :, :5], B, H, G_e, G_p


def march_factor(A, B, H, G_e, G_p) -> MarchFactors:
    """Factor the shooting Jacobian from its blocks (`_block_jacobian`)."""
    N, n_p = A.shape[0], H.shape[1]
    bottom = jnp.broadcast_to(jnp.concatenate([jnp.zeros((n_p, 5)), jnp.eye(n_p)], axis=1), (N, n_p, 5 + n_p))
    T = jnp.concatenate([jnp.concatenate([A, B], axis=2), bottom], axis=1)
    Q0, U0 = _qr_small(jnp.concatenate([H, jnp.eye(n_p)], axis=0))

    def step(Q, Tj):
        Qn, Un = _qr_small(Tj @ Q)
        return Qn, (Qn, Un)

    QN, (Qs, Us) = jax.lax.scan(step, Q0, T)
    W = jnp.concatenate([G_e, G_p], axis=1)
    return MarchFactors(
        T=T,
        Q=jnp.concatenate([Q0[None], Qs]),
        U=jnp.concatenate([U0[None], Us]),
        W=W,
        K=W @ QN,
    )


def march_solve(cfg: ShootingConfig, f: MarchFactors, r: Array) -> Array:
    """`J^-1 r` from the march factors (`r` in the residual's layout)."""
    N, n_p, nh = cfg.n_segments, f.K.shape[0], cfg.n_head
    d = 5 + n_p
    t = jnp.concatenate([-r[: 5 * (N - 1)].reshape(N - 1, 5), jnp.zeros((1, 5))], axis=0)
    t = jnp.concatenate([t, jnp.zeros((N, n_p))], axis=1)

    def forward(q, inp):
        Tj, tj, Qn = inp
        s = Tj @ q + tj
        v = Qn.T @ s
        qn = s - Qn @ v
        return qn, (qn, v)

    qN, (qs, vs) = jax.lax.scan(forward, jnp.zeros(d), (f.T, t, f.Q[1:]))
    cN = _solve_small(f.K, r[5 * (N - 1) :] - f.W @ qN)

    def backward(c, inp):
        Un, vn = inp
        cj = _back_substitute(Un, c - vn)
        return cj, cj

    c0, cs = jax.lax.scan(backward, cN, (f.U[1:], vs), reverse=True)
    Z = jnp.einsum("jak,jk->ja", f.Q[:N], cs) + jnp.concatenate([jnp.zeros((1, d)), qs[:-1]], axis=0)
    dp = _back_substitute(f.U[0], c0)
    return jnp.concatenate([dp[:nh], Z[1:, :5].reshape(-1), dp[nh:]])


def identity_factors(cfg: ShootingConfig):
    """Placeholder factors (of the identity for the dense LU; finite for the march)."""
    m = cfg.n_unknowns
    if not uses_march(cfg):
        return jnp.eye(m), jnp.arange(m, dtype=jnp.int32)
    N, n_p = cfg.n_segments, cfg.n_head + 1
    d = 5 + n_p
    E = jnp.eye(d)[:, :n_p]
    return MarchFactors(
        T=jnp.broadcast_to(jnp.eye(d), (N, d, d)),
        Q=jnp.broadcast_to(E, (N + 1, d, n_p)),
        U=jnp.broadcast_to(jnp.eye(n_p), (N + 1, n_p, n_p)),
        W=E.T,
        K=jnp.eye(n_p),
    )


def factor_solve(cfg: ShootingConfig, factors, r: Array) -> Array:
    """`J^-1 r` from `factors` (dense LU factors or `MarchFactors`)."""
    if uses_march(cfg):
        return march_solve(cfg, factors, r)
    return jsl.lu_solve(factors, r)


def residual_and_factors(cfg: ShootingConfig, x: Array, args, coarse: bool = False):
    """`residual_and_jacobian`, the Jacobian factored: dense LU factors, or the march
    (`MarchFactors`) beyond `DENSE_MAX_SEGMENTS` segments, never forming it."""
    r, end = residual_and_ends(cfg, x, args, coarse)
    return r, factors_at(cfg, x, args, end, coarse)


def factors_at(cfg: ShootingConfig, x: Array, args, end: Array, coarse: bool = False):
    """The factored Jacobian at `x` (see `residual_and_factors`), given the segments'
    end states `end` there (`residual_and_ends`)."""
    S = _sensitivities(cfg, x, args, coarse)
    if not uses_march(cfg):
        return jsl.lu_factor(_jacobian_from_sensitivities(cfg, x, args, end, S))
    _, params, scales = args
    return march_factor(*_block_jacobian(cfg, x, params, scales, end, S))


def coarse_residual(x: Array, args) -> Array:
    """Shooting residual of the fixed-step discrete problem (`coarse_propagate`)."""
    return residual_and_ends(args[0], x, args, coarse=True)[0]


# ---------------------------------------------------------------------------------
# Unknowns, residual and outputs.


class EdgeState(eqx.Module):
    """The physical (unscaled, nondimensional) state at the punch edge R0+."""

    e_s: Array
    e_phi: Array
    alpha: Array
    R0: Array
    P0: Array


def unpack(cfg: ShootingConfig, x: Array, params: Params, scales: Scales):
    """Split the scaled unknowns into (edge state, node states (scaled), P0)."""
    sc = scales.state
    head, body, P0 = x[: cfg.n_head], x[cfg.n_head : -1], x[-1] * scales.P0
    if cfg.contact == "slip":
        e_s0, alpha0, e_phi0 = head[0] * sc[0], head[1] * sc[2], head[2] * sc[1]
    else:
        # stick (theta = 1): lam_phi = 1, R0 = a; rounded (theta = 0): lam_s = lam_phi
        # at R0+, the meridional tension is continuous over the corner.
        e_s0, alpha0 = head[0] * sc[0], head[1] * sc[2]
        e_phi0 = (1.0 - params.theta) * e_s0
    R0 = params.a / (1.0 + e_phi0)
    edge = EdgeState(e_s=e_s0, e_phi=e_phi0, alpha=alpha0, R0=R0, P0=P0)
    y0 = jnp.stack([e_s0, e_phi0, alpha0, -params.delta, jnp.zeros_like(e_s0)]) / sc
    Y = jnp.concatenate([y0[None], body.reshape(cfg.n_segments - 1, 5)], axis=0)
    return edge, Y


def corner_balance(material: AbstractMaterial, edge: EdgeState) -> Array:
    """A4: equibiaxial tension under the punch = `T_s(R0+) cos(alpha)` (divided by C)."""
    T_under, _ = material.tensions_from_strains(edge.e_phi, edge.e_phi)
    T_s, _ = material.tensions_from_strains(edge.e_s, edge.e_phi)
    return T_under - T_s * jnp.cos(edge.alpha)


def residual_from_ends(cfg, x, params, scales, end):
    edge, Y = unpack(cfg, x, params, scales)
    sc = scales.state
    continuity = (end[:-1] - Y[1:]).reshape(-1)
    last = end[-1]
    volume = last[4] - jnp.pi * params.a**2 * params.delta / sc[4]
    parts = [continuity, jnp.stack([last[3], last[1], volume])]
    if cfg.contact == "slip":
        parts.append((corner_balance(cfg.material, edge) / sc[0])[None])
    return jnp.concatenate(parts)


def residual(x: Array, args) -> Array:
    """Shooting residual (scaled); zero at the solution."""
    return residual_and_ends(args[0], x, args)[0]


def forces(cfg: ShootingConfig, edge: EdgeState, params: Params):
    """Nondimensional `(F, Fm, Fp)` (divided by `C Re`), eqs. 11–12."""
    T_s, _ = cfg.material.tensions_from_strains(edge.e_s, edge.e_phi)
    Fm = 2.0 * jnp.pi * params.a * T_s * jnp.sin(edge.alpha)
    Fp = jnp.pi * params.a**2 * (edge.P0 + params.G * params.delta)
    return Fm + Fp, Fm, Fp


def scale_vector(cfg: ShootingConfig, scales: Scales) -> Array:
    """Magnitude of every unknown: the physical unknowns are `x * scale_vector`."""
    sc = scales.state
    head = jnp.stack([sc[0], sc[2], sc[1]])[: cfg.n_head]
    return jnp.concatenate([head, jnp.tile(sc, cfg.n_segments - 1), scales.P0[None]])


def root_sensitivities(cfg: ShootingConfig, x: Array, params: Params, scales: Scales, exact: bool = True):
    """Derivatives of a root with respect to the depth and gravity numbers, by the
    implicit function theorem: `dx/d(delta, G) = -J_x^-1 J_(delta, G)`, both Jacobians
    from ONE pass of the variational equations, the scales held fixed. `exact`: the
    adaptive integration of the residual (`propagate_with_sensitivities`); otherwise
    `coarse_sensitivities(..., "dopri8", with_G=True)` (one fixed Dopri8 step per
    segment, no error control: ~5x cheaper, derivatives within ~1e-7 of the exact ones
    at the segment counts `segments_for` picks; see `curve_batch`).

    **Returns:** `(dx, factors)`: `dx`, shape `(n_unknowns, 2)` (scaled unknowns;
    columns `delta`, `G`), and the factors of `J_x` (a `Warm` start's factors: dense
    LU, or `MarchFactors` beyond `DENSE_MAX_SEGMENTS` segments).
    """
    edge0, Y0 = unpack(cfg, x, params, scales)
    if exact:
        end, S, _ = propagate_with_sensitivities(cfg, Y0, edge0.P0, edge0.R0, params.G, scales.state)
    else:
        end = jnp.zeros(Y0.shape, Y0.dtype)  # the root's ends: unused by the Jacobians
        S = coarse_sensitivities(cfg, Y0, edge0.P0, edge0.R0, params.G, scales.state, "dopri8", with_G=True)

    def linear_residual(v, p):
        prm = Params(params.a, p[0], p[1], params.theta)
        edge, Y = unpack(cfg, v, prm, scales)
        dq = jnp.stack([edge.P0 - edge0.P0, edge.R0 - edge0.R0, p[1] - params.G])
        lin_end = end + jnp.einsum("nij,nj->ni", S[:, :, :5], Y - Y0) + jnp.einsum("nij,j->ni", S[:, :, 5:], dq)
        return residual_from_ends(cfg, v, prm, scales, lin_end)

    p0 = jnp.stack([params.delta, params.G])
    if uses_march(cfg):
        J_p = jax.jacfwd(linear_residual, argnums=1)(x, p0)
        factors = march_factor(*_block_jacobian(cfg, x, params, scales, end, S))
        dx = jax.vmap(lambda col: march_solve(cfg, factors, col), in_axes=1, out_axes=1)(J_p)
        return -dx, factors
    J_x, J_p = jax.jacfwd(linear_residual, argnums=(0, 1))(x, p0)
    factors = jsl.lu_factor(J_x)
    return -jsl.lu_solve(factors, J_p), factors


# ---------------------------------------------------------------------------------
# Initial guess.


def guess_nodes(cfg: ShootingConfig, params: Params, points_per_segment: int = 32, refined: bool = False):
    """Physical node states `(n_segments + 1, 5)`, `P0` and `e_phi(R0+)` of the guess
    (`_guess_nodes_and_tension`, which also gives the guess's tension)."""
    return _guess_nodes_and_tension(cfg, params, points_per_segment, refined)[:3]


def _guess_nodes_and_tension(
    cfg: ShootingConfig, params: Params, points_per_segment: int = 32, refined: bool = False
):
    """Physical node states `(n_segments + 1, 5)`, `P0`, `e_phi(R0+)` and the tension
    `T` (/ C, the profile's uniform tension, independent of `refined`) of the guess.

    The profile comes from `profile_guess` (the Bessel-function membrane solution).
    Without `refined`, material points are taken to move vertically (`lam_s =
    1/cos(alpha)`), which is consistent with `e_phi = 0`; slip and rounded edges start
    from a mean hoop strain at R0+ relaxed linearly to 0 at the clamp. In thin gravity
    layers (`k (1 - a) > _THIN_LAYER_DECAY`) the strains are instead the uniform ones
    of the guess's tension `T` (`e = T / (dT_s/dlam_s)` at rest). With `refined`,
    strains, angle, profile and `P0` come from `refine_profile` (in-plane
    displacement and variable tension; the edge law `theta` of `params`, or slip): far
    closer at large depth (measured: the stick target then converges directly in 5–9
    evaluations, where the unrefined guess needs the rounded-edge continuation).
    One lane (scalar parameters); not differentiated.
    """
    p = jax.lax.stop_gradient(params)
    a, delta, G, theta = (jnp.reshape(jnp.asarray(v, jnp.float64), (1, 1)) for v in (p.a, p.delta, p.G, p.theta))
    n_fine = cfg.n_segments * points_per_segment + 1
    u = jnp.linspace(0.0, 1.0, n_fine)[None, :]
    beta = cfg.mesh_cluster
    g = u - beta * jnp.sin(2 * jnp.pi * u) / (2 * jnp.pi)
    R = a + (1.0 - a) * g
    z, dz, e_mean, T_guess, P0 = profile_guess(R, a, delta, G)
    if refined:
        edge_law = 0.0 if cfg.contact == "slip" else theta[0, 0]
        e_s, e_phi, alpha, z, P0 = (
            v[None] for v in refine_profile(R[0], z[0], a[0, 0], delta[0, 0], G[0, 0], edge_law, cfg.material)
        )
        e_phi0 = e_phi[:, :1]
    else:
        cos_a = 1.0 / jnp.sqrt(1.0 + dz**2)
        alpha = jnp.arctan(dz)
        e_phi0 = e_mean[:, None] * (1.0 if cfg.contact == "slip" else (1.0 - theta))
        # Material points moved vertically only (u = 0) is kinematically consistent
        # with e_phi = 0 and lam_s = 1/cos(alpha); e_phi(R0+) is then relaxed to 0.
        e_s = 1.0 / cos_a - 1.0
        # A thin gravity layer is the exception: there the membrane is drawn in towards
        # the punch and its strains are set by the tension that gravity leaves
        # (`T_guess`, nearly uniform), far below the slope's `alpha^2 / 2`. Measured
        # (E = 1 MPa, h0 1 mm, depth 3 um, a/Re 0.5, k (1 - a) = 80): strains 7.7e-7
        # at the edge, 4e-7 at the clamp, where `alpha^2 / 2` is 6e-5; from the slope's
        # strains (and the scales taken from them) stick and slip did not converge (210
        # and 422 evaluations), from these they do (24 and 19).
        thin = _thin_from_guess(a[0, 0], G[0, 0], T_guess[0])
        _, stiffness, _ = cfg.material.tension_s_derivatives_from_strains(jnp.zeros(()), jnp.zeros(()))
        e_layer = T_guess[0] / stiffness
        e_s = jnp.where(thin, jnp.full_like(e_s, e_layer), e_s)
        e_phi0 = jnp.where(thin, e_layer * (1.0 if cfg.contact == "slip" else (1.0 - theta)), e_phi0)
        e_phi = e_phi0 * (1.0 - g)
    r = R * (1.0 + e_phi)
    dr = jnp.gradient(r, axis=1) / jnp.gradient(R, axis=1)
    f = 2.0 * jnp.pi * r * z * dr
    V = jnp.concatenate(
        [jnp.zeros_like(a), jnp.cumsum(0.5 * (f[:, 1:] + f[:, :-1]) * jnp.diff(R, axis=1), axis=1)],
        axis=1,
    )
    nodes = jnp.stack([e_s, e_phi, alpha, z, V], axis=2)[0, ::points_per_segment]
    if cfg.contact != "slip":
        nodes = nodes.at[0, 0].set(jnp.where(theta[0, 0] < 1.0, e_phi0[0, 0], nodes[0, 0]))
    return nodes, P0[0], e_phi0[0, 0], T_guess[0]


def scales_from_guess(params: Params, nodes: Array, P0: Array, thin: Array | None = None) -> Scales:
    """Magnitudes of the state components and of `P0`, from guessed node states;
    `thin` (`thin_layer(params)`, computed when not given) rides along."""
    tiny = 1e-300
    e = jnp.maximum(jnp.max(jnp.abs(nodes[:, :2])), tiny)
    alpha = jnp.maximum(jnp.max(jnp.abs(nodes[:, 2])), tiny)
    delta = params.delta
    state = jnp.stack([e, e, alpha, delta, jnp.pi * params.a**2 * delta])
    P_scale = jnp.maximum(jnp.abs(P0), alpha**3)
    thin = thin_layer(params) if thin is None else thin
    return jax.lax.stop_gradient(Scales(state=state, P0=P_scale, thin=thin))


def pack_guess(cfg: ShootingConfig, guess, scales: Scales) -> Array:
    """Scaled unknowns from `guess_nodes` output."""
    nodes, P0, e_phi0 = guess
    sc = scales.state
    y0 = nodes[0]
    head = jnp.stack([y0[0] / sc[0], y0[2] / sc[2], e_phi0 / sc[1]])[: cfg.n_head]
    body = nodes[1:-1] / sc
    return jnp.concatenate([head, body.reshape(-1), (P0 / scales.P0)[None]])


def initial_guess(cfg: ShootingConfig, params: Params, scales: Scales) -> Array:
    """Cold-start unknowns (scaled) from `guess_nodes`."""
    return pack_guess(cfg, guess_nodes(cfg, params), scales)


# ---------------------------------------------------------------------------------
# Damped Newton and continuation.


def _any(flag: Array, axis_name: str | None) -> Array:
    """`flag` for one lane, or whether any lane of the named vmap axis has it."""
    if axis_name is None:
        return flag
    return jax.lax.psum(flag.astype(jnp.int32), axis_name) > 0


class _Carry(eqx.Module):
    # The current Newton solve.
    x: Array  # last accepted iterate (scaled unknowns)
    dx: Array  # Newton correction at x, from the factors
    factors: object  # of the Jacobian (`factor_solve`)
    fresh: Array  # the factors were computed at x
    lam: Array  # damping factor of the next trial
    start: Array  # the next evaluation is at x itself (new solve or Jacobian refresh)
    need_jac: Array  # this lane asks for a Jacobian at the next evaluation
    it: Array  # evaluations in the current solve
    # The continuation around it.
    x_base: Array  # last converged solution
    s: Array
    ds: Array
    stage: Array  # 0 direct base problem, 1 easy base problem, 2 continuation
    gravity_on: Array
    s_try: Array
    gravity_try: Array
    n: Array  # Newton solves finished
    evals: Array  # residual evaluations in all


class Warm(eqx.Module):
    """A warm start: the scaled unknowns of a nearby solved case (read in the target's
    scales, which follow the guess and make the unknowns nearly depth-invariant);
    `use` (traced bool) switches it on."""

    x: Array
    use: Array
    # Factors of an approximate Jacobian near `x` (`factor_solve`: LU factors from
    # `jax.scipy.linalg.lu_factor`, or `MarchFactors`): with them, the first
    # evaluation needs no Jacobian.
    factors: object = None


# Gravity layers with more decay lengths than this in Re - a get the tension's strains
# in the unrefined guess (`guess_nodes`), not the slope's, and the Newton tangents'
# substeps (`approximate_sensitivities`).
_THIN_LAYER_DECAY = 20.0


def _thin_from_guess(a, G, T_guess):
    return _is_thin(jnp.sqrt(G / T_guess) * (1.0 - a), G)


def _is_thin(decay, G):
    return (G > 0.0) & (decay > _THIN_LAYER_DECAY)


def thin_layer(params: Params) -> Array:
    """Whether the guess of `params` (one lane) is a thin gravity layer,
    `k (1 - a) > _THIN_LAYER_DECAY` with the guess's tension (`_guess.decay_number`).
    Computed once per solve, with its `Scales` (`scales_from_guess`), not at every
    Jacobian: the guess runs a fixed-point iteration."""
    p = jax.lax.stop_gradient(params)
    a, delta, G = (jnp.reshape(jnp.asarray(v, jnp.float64), (1,)) for v in (p.a, p.delta, p.G))
    return _is_thin(traced_decay_number(a, delta, G)[0], G[0])


# Evaluations the first attempt at the target (stage -1: the warm start, or the
# refined guess) may take before the continuation from the unrefined guess takes over.
_WARM_EVALS = 12
# Old factors are kept while the simplified Newton corrections contract at least
# this fast; slower (measured: 0.2 per iteration for 12 iterations on a soft case), a
# fresh Jacobian is cheaper than the extra iterations.
_KEEP_CONTRACTION = 0.1
# Newton tolerance of the intermediate problems of the continuation: each is only the
# start point of the next step; the target itself is solved to `cfg.newton_tol`.
_INTERMEDIATE_TOL = 1e-5


def _params_at(cfg: ShootingConfig, params: Params, s, gravity_from_start):
    """The problem at continuation parameter `s` (see `continuation_solve`)."""
    theta_target = 1.0 if cfg.contact == "stick" else 0.0
    delta_easy = jnp.minimum(params.delta, _EASY_DEPTH)
    G = jnp.where(gravity_from_start, params.G, params.G * s)
    delta = jnp.where(gravity_from_start, params.delta, delta_easy + (params.delta - delta_easy) * s)
    return Params(params.a, delta, G, theta_target * s)


def start_guesses(cfg: ShootingConfig, params: Params, scales: Scales) -> tuple[Array, Array]:
    """`(x_direct, x_easy)` of `continuation_solve`, packed in `scales`: the unrefined
    guesses of its base problems (stages 0 and 1)."""
    x_direct = initial_guess(cfg, _params_at(cfg, params, 0.0, True), scales)
    x_easy = initial_guess(cfg, _params_at(cfg, params, 0.0, False), scales)
    return x_direct, x_easy


def refined_start(cfg: ShootingConfig, params: Params, scales: Scales) -> Array:
    """The refined guess of the target itself (`guess_nodes(..., refined=True)`),
    packed in `scales`: the start of `continuation_solve`'s first attempt."""
    theta_target = 1.0 if cfg.contact == "stick" else 0.0
    target = Params(params.a, params.delta, params.G, jnp.asarray(theta_target))
    return pack_guess(cfg, guess_nodes(cfg, target, refined=True), scales)


def _direct_guess_and_scales(cfg: ShootingConfig, params: Params):
    # The direct base problem has the target's a, depth and G, so its guess's tension
    # is the one `thin_layer(params)` would compute again (the guess's fixed point).
    nodes, P0, e_phi0, T_guess = _guess_nodes_and_tension(cfg, _params_at(cfg, params, 0.0, True))
    p = jax.lax.stop_gradient(params)
    thin = _thin_from_guess(jnp.asarray(p.a, jnp.float64), jnp.asarray(p.G, jnp.float64), T_guess)
    return (nodes, P0, e_phi0), scales_from_guess(params, nodes, P0, thin=thin)


def cold_start_scales(cfg: ShootingConfig, params: Params) -> Scales:
    """The scales of `continuation_solve`'s unknowns: from the unrefined guess of the
    direct base problem."""
    return _direct_guess_and_scales(cfg, params)[1]


def cold_start_points(cfg: ShootingConfig, params: Params) -> tuple[Scales, Array, Array]:
    """`(scales, x_direct, x_easy)`: `cold_start_scales` and `start_guesses` in them
    (computed once, shared by the coarse and accurate phases of `continuation_solve`;
    the direct base problem's guess, computed once, gives both its scales and
    `x_direct`)."""
    guess_direct, scales = _direct_guess_and_scales(cfg, params)
    x_direct = pack_guess(cfg, guess_direct, scales)
    x_easy = initial_guess(cfg, _params_at(cfg, params, 0.0, False), scales)
    return scales, x_direct, x_easy


def continuation_solve(
    cfg: ShootingConfig,
    params: Params,
    axis_name: str | None = None,
    warm: Warm | None = None,
    coarse: bool = False,
    points: tuple[Scales, Array | None, Array | None] | None = None,
    return_factors: bool = False,
    eval_cap: Array | None = None,
):
    """Cold-start solve of one case (one lane of a `vmap` named `axis_name`).

    Stage -1 solves the target itself from the refined guess (`guess_nodes(...,
    refined=True)`) or from the warm start `warm` (below), with a budget of
    `_WARM_EVALS` evaluations; measured, the refined guess converges there in 5–9
    evaluations over most of the parameter space. Where it fails, the continuation
    from the unrefined guess follows (stages 0–2), as if stage -1 had not been tried.
    The base problem is the target with the rounded edge law in place of stick (the
    rounded law converges from the guess far more often). Stage 0 solves it from the
    guess; if that fails, stage 1 solves it without gravity and at a depth of at most
    `_EASY_DEPTH` Re. Then adaptive continuation steps in `s` move `(theta, G, d)` from
    where the last success was to the target (`theta = theta_target s`; gravity and
    depth at the target if stage 0 succeeded, else `G s` and `d_easy + (d - d_easy) s`).

    Every Newton solve is Deuflhard's damped Newton method (NLEQ-ERR: natural
    monotonicity test on the simplified correction, convergence when the simplified
    correction of a full step is below tolerance), written as one flat loop in which
    each iteration is ONE residual evaluation: at the trial point, with the Jacobian
    there only when it is asked for. An accepted step whose simplified correction
    contracts fast (ratio <= 1/4, undamped) keeps the old factors (simplified Newton);
    a step rejected with old factors is retried with a fresh Jacobian first, before any
    damping. Under `vmap` with `axis_name`, a Jacobian is evaluated for all lanes when
    any lane asks (a real branch, not a select), and continuation steps of one lane
    do not wait for the Newton iterations of another: lanes stay in one loop.
    Intermediate problems of the continuation are solved to `_INTERMEDIATE_TOL`
    only (each is just the start of the next step); the target to `cfg.newton_tol`.

    With `warm` (and `warm.use`), stage -1 starts from `warm.x` instead, with a fresh
    Jacobian unless `warm` brings factors.

    With `coarse`, every residual is that of the fixed-step discrete problem
    (`coarse_propagate`, about 1e-9 from the accurate one at the segment counts that
    `segments_for` picks, for a fraction of the cost) and the Jacobian comes from
    `coarse_sensitivities` (the exact tangents of the coarse step): a
    cheap first phase whose root warm-starts the accurate solve. `points`
    passes `cold_start_points(cfg, params)` in when the caller has them, or
    `(scales, None, None)` to have the base problems' guesses computed only when a
    lane falls back to them (warm-started batches); with
    `return_factors`, the last factors of the Jacobian come back too (a sixth
    element), for a `Warm` start of the next phase. `eval_cap` (traced int): stop
    after this many residual evaluations even though the budget is not spent (the
    lane then reports no convergence); `solve` uses it to stop slow lanes of a batch
    early and re-solve them apart (`_solve._solve_chunked`).

    **Returns:** `(x, converged, residual evaluations, Newton solves, scales)`; `x` is
    scaled by `scales`.
    """
    theta_target = 1.0 if cfg.contact == "stick" else 0.0
    delta_easy = jnp.minimum(params.delta, _EASY_DEPTH)

    def params_at(s, gravity_from_start):
        return _params_at(cfg, params, s, gravity_from_start)

    scales, x_direct, x_easy = cold_start_points(cfg, params) if points is None else points
    # `points = (scales, None, None)`: the base problems' guesses are computed only when
    # some lane falls back to them (a warm-started batch rarely does; measured, eagerly
    # they cost ~4.4 ms per 24-lane evaluation of the fit's model).
    lazy_guesses = x_direct is None
    needs_continuation = (params.G > 0.0) | (theta_target > 0.0) | (params.delta > delta_easy)
    # Stage 0 solves the target itself unless the edge law is stick (slip and rounded:
    # `theta = 0` throughout, and stage 0 has the target's gravity and depth).
    direct_is_target = theta_target == 0.0
    m = cfg.n_unknowns
    lam_min = 1e-3
    max_evals = 2 * cfg.newton_max_iter
    total_evals = cfg.max_continuation_steps * max_evals

    def finished(c):
        return (c.s >= 1.0) | (c.n >= cfg.max_continuation_steps) | (c.ds <= 1e-3)

    def norm(v):
        return jnp.max(jnp.abs(v))

    def body(c):
        active = ~finished(c)
        args = (cfg, params_at(c.s_try, c.gravity_try), scales)
        point = jnp.where(c.start, c.x, c.x + c.lam * c.dx)
        got_jac = _any(c.need_jac & active, axis_name)

        # The residual outside the branch: one copy of the propagation in the program.
        r, end = residual_and_ends(cfg, point, args, coarse)
        factors_new = jax.lax.cond(
            got_jac, lambda: factors_at(cfg, point, args, end, coarse), lambda: c.factors
        )
        # Both corrections (old and new factors) in ONE batched LAPACK call that depends
        # on the factorisation: XLA's CPU runtime can deadlock when two batched LAPACK
        # calls run at once and occupy every thread of its pool (seen with 2 cores).
        stacked = jax.tree_util.tree_map(lambda o, n: jnp.stack([o, n]), c.factors, factors_new)
        both = jax.vmap(lambda f: factor_solve(cfg, f, r))(stacked)
        dx_bar, dx_new = -both[0], -both[1]
        finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(dx_new))
        n_dx, n_bar, n_new = norm(c.dx), norm(dx_bar), norm(dx_new)
        is_target = (c.s_try >= 1.0) | ((c.stage == 0) & direct_is_target) | ((c.stage <= 1) & ~needs_continuation)
        newton_tol = jnp.where(is_target, cfg.newton_tol, jnp.maximum(cfg.newton_tol, _INTERMEDIATE_TOL))
        tol = newton_tol * (1.0 + norm(point))
        monotone = jnp.isfinite(n_bar) & (n_bar <= (1.0 - c.lam / 4.0) * n_dx)
        accepted = finite & (c.start | monotone)
        conv_new = accepted & (n_new <= tol)
        conv_bar = accepted & ~c.start & (c.lam == 1.0) & (n_bar <= tol)
        converged = conv_new | conv_bar
        x_conv = point + jnp.where(conv_new, dx_new, dx_bar)
        # Rejections: with old factors, refresh the Jacobian at x and retry; with
        # fresh ones, damp. A start point without finite correction: refresh, or fail.
        refresh = (~accepted & ~c.fresh & ~c.start) | (c.start & ~finite & ~got_jac)
        damp = ~accepted & ~refresh & ~c.start
        # Deuflhard's a posteriori damping estimate after a rejected trial, and his a
        # priori prediction for the next step (NLEQ-ERR), both from the same norms.
        mu_post = 0.5 * n_dx * c.lam**2 / jnp.maximum(norm(dx_bar - (1.0 - c.lam) * c.dx), 1e-300)
        lam_damped = jnp.clip(jnp.nan_to_num(mu_post, nan=0.0), c.lam / 10.0, c.lam / 2.0)
        mu_prior = n_dx * n_bar * c.lam / jnp.maximum(norm(dx_bar - dx_new) * n_new, 1e-300)
        lam_up = jnp.minimum(1.0, jnp.nan_to_num(mu_prior, nan=1.0))
        failed = (c.start & ~finite & got_jac) | (damp & (lam_damped < lam_min))
        budget = jnp.where(c.stage < 0, _WARM_EVALS, max_evals)
        failed = failed | (~converged & (c.it + 1 >= budget))
        contraction = n_bar / jnp.maximum(n_dx, 1e-300)

        x = jnp.where(accepted, point, c.x)
        dx = jnp.where(accepted, dx_new, c.dx)
        keep = accepted & got_jac
        factors = jax.tree_util.tree_map(lambda n, o: jnp.where(keep, n, o), factors_new, c.factors)
        fresh = jnp.where(accepted, got_jac, c.fresh)
        lam = jnp.where(accepted & ~c.start, lam_up, jnp.where(damp, lam_damped, c.lam))
        start = refresh
        need_jac = refresh | damp | (accepted & ~c.start & ((contraction > _KEEP_CONTRACTION) | (lam_up < 1.0)))
        need_jac = need_jac | (accepted & c.start & ~got_jac & (c.lam < 1.0))
        it = c.it + 1

        # A finished Newton solve moves the continuation on.
        done = converged | failed
        ok = converged
        stage = c.stage
        x_base = jnp.where(ok, x_conv, c.x_base)
        s_new = jnp.where(ok, c.s_try, c.s)
        gravity_on = jnp.where(stage < 2, jnp.where(ok, c.gravity_try, c.gravity_on), c.gravity_on)
        s_new = jnp.where((stage < 2) & ok & ~needs_continuation, 1.0, s_new)
        s_new = jnp.where((stage == 0) & ok & direct_is_target, 1.0, s_new)
        # Both base attempts failed: give up (s = 2 ends the loop as a failure).
        s_new = jnp.where((stage == 1) & ~ok, 2.0, s_new)
        ds = jnp.where(stage == 2, jnp.where(ok, 2.0 * c.ds, c.ds / 4.0), c.ds)
        # Stage -1 (warm start of the target): success ends, failure goes to stage 0.
        stage_new = jnp.where(ok & (stage <= 0), 2, jnp.minimum(stage + 1, 2))
        s_try = jnp.where(stage_new < 2, 0.0, jnp.minimum(1.0, s_new + ds))
        if lazy_guesses:
            guesses = jax.lax.cond(
                _any(active & done & (stage_new < 2), axis_name),
                lambda: start_guesses(cfg, params, scales),
                lambda: (jnp.zeros(m), jnp.zeros(m)),
            )
        else:
            guesses = (x_direct, x_easy)
        x_next = jnp.where(stage_new == 1, guesses[1], jnp.where(stage_new == 0, guesses[0], x_base))
        gravity_try = jnp.where(stage_new == 1, False, jnp.where(stage_new == 0, True, gravity_on))

        def pick(after_solve, during):
            return jnp.where(done, after_solve, during)

        new = _Carry(
            x=pick(x_next, x),
            dx=dx,
            factors=factors,
            fresh=pick(jnp.array(False), fresh),
            lam=pick(jnp.array(1.0), lam),
            start=pick(jnp.array(True), start),
            # Old factors serve a continuation step in gravity or depth; a new guess,
            # a retry after a failed step, or a step in the edge law (which changes
            # the Jacobian's edge rows) gets a fresh Jacobian.
            need_jac=pick((stage_new == 1) | ~ok | (theta_target > 0.0), need_jac),
            it=pick(jnp.array(0), it),
            x_base=x_base,
            s=pick(s_new, c.s),
            ds=pick(ds, c.ds),
            stage=pick(stage_new, c.stage),
            gravity_on=pick(gravity_on, c.gravity_on),
            s_try=pick(s_try, c.s_try),
            gravity_try=pick(gravity_try, c.gravity_try),
            n=c.n + done.astype(c.n.dtype),
            evals=c.evals + 1,
        )
        return jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, c)

    def cond(c):
        keep_going = ~finished(c) & (c.evals < total_evals + _WARM_EVALS)
        return keep_going if eval_cap is None else keep_going & (c.evals < eval_cap)

    factors0, have_factors = identity_factors(cfg), jnp.array(False)
    # Stage -1, the first attempt at the target itself: from the warm start, or from
    # the refined guess.
    # the refined guess (computed only when some lane needs it: it costs about as much
    # as one or two residual evaluations, measured ~0.3 ms per lane).
    if warm is None:
        use_warm = jnp.array(False)
        x0 = refined_start(cfg, params, scales)
    else:
        use_warm = jnp.asarray(warm.use)
        x_refined = jax.lax.cond(
            _any(~use_warm, axis_name),
            lambda: refined_start(cfg, params, scales),
            lambda: jnp.zeros(m),
        )
        x0 = jnp.where(use_warm, jax.lax.stop_gradient(warm.x), x_refined)
        if warm.factors is not None:
            have_factors = use_warm
            factors0 = jax.tree_util.tree_map(
                lambda w, i: jnp.where(use_warm, jax.lax.stop_gradient(w), i), warm.factors, factors0
            )
    init = _Carry(
        x=x0,
        dx=jnp.zeros(m),
        factors=factors0,
        fresh=jnp.array(False),
        lam=jnp.array(1.0),
        start=jnp.array(True),
        need_jac=~have_factors,
        it=jnp.array(0),
        x_base=x0,
        s=jnp.array(-1.0),
        ds=jnp.array(1.0),
        stage=jnp.array(-1),
        gravity_on=jnp.array(True),
        s_try=jnp.array(1.0),
        gravity_try=jnp.array(True),
        n=jnp.array(0),
        evals=jnp.array(0),
    )
    c = jax.lax.while_loop(cond, body, init)
    if return_factors:
        return c.x_base, c.s == 1.0, c.evals, c.n, scales, c.factors
    return c.x_base, c.s == 1.0, c.evals, c.n, scales


def two_phase_solve(
    cfg: ShootingConfig, params: Params, axis_name: str | None = None, warm: Warm | None = None,
    eval_cap: Array | None = None, points: tuple[Scales, Array, Array] | None = None,
) -> tuple[Array, Array, Array, Array, Scales]:
    """`continuation_solve` in two phases: the whole cold start (or the warm start
    `warm`) on the coarse fixed-step problem, then the accurate problem warm-started
    from the coarse root (usually one or two evaluations). Where the coarse phase
    fails, or its root does not lead to an accurate one within `_WARM_EVALS`
    evaluations, the accurate cold start runs as if there had been no coarse phase.

    `eval_cap`: as in `continuation_solve`, for both phases together. `points`:
    `cold_start_points(cfg, params)`, when the caller has them already.

    **Returns:** as `continuation_solve`; the evaluation and Newton-solve counts are
    those of both phases together.
    """
    points = cold_start_points(cfg, params) if points is None else points
    x_c, conv_c, evals_c, n_c, _, factors = continuation_solve(
        cfg, params, axis_name, warm, coarse=True, points=points, return_factors=True, eval_cap=eval_cap
    )
    accurate_warm = Warm(x=x_c, use=conv_c, factors=factors)
    x, conv, evals, n, scales = continuation_solve(cfg, params, axis_name, accurate_warm, points=points,
                                                   eval_cap=None if eval_cap is None else eval_cap - evals_c)
    return x, conv, evals + evals_c, n + n_c, scales


# ---------------------------------------------------------------------------------
# Dense evaluation of a converged state: checks and profiles.


def dense_states(cfg: ShootingConfig, x: Array, params: Params, scales: Scales, per_segment: int):
    """States on `per_segment` points per segment (ends included), and `W(R)`.

    `W = int_R0^R pi G r^2 dz` is the gravity correction to the first integral:
    `Q(R) + W(R) = F` all along an exact solution (model.md).

    **Returns:** `(R, y, W)`: material radii / Re, physical states (n, 5), `W` (n,).
    """
    edge, Y = unpack(cfg, x, params, scales)
    sc = scales.state
    beta = cfg.mesh_cluster
    solver = _SOLVERS[cfg.solver]()
    u = _node_u(cfg)

    def vf(t, state, args):
        y, _ = state
        dy = rhs_u(t, y, edge.P0, edge.R0, params.G, sc, beta, cfg.material)
        phys, dphys = y * sc, dy * sc
        g, _ = mesh_map(t, beta)
        r = (edge.R0 + (1.0 - edge.R0) * g) * (1.0 + phys[1])
        return dy, jnp.pi * params.G * r**2 * dphys[3]

    def one(u0, u1, y0):
        ts = jnp.linspace(u0, u1, per_segment)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(vf),
            solver,
            t0=u0,
            t1=u1,
            dt0=None,
            y0=(y0, jnp.zeros(())),
            saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=_controller(cfg, lambda e: optx.rms_norm(e[0])),
            max_steps=cfg.max_steps,
            throw=False,
        )
        ok = sol.result == diffrax.RESULTS.successful
        ys, Ws = sol.ys
        return jnp.where(ok, ys, jnp.nan), jnp.where(ok, Ws, jnp.nan), ts

    ys, Ws, ts = jax.vmap(one)(u[:-1], u[1:], Y)
    # W restarts at each segment: accumulate the segment totals.
    offsets = jnp.concatenate([jnp.zeros(1), jnp.cumsum(Ws[:, -1])[:-1]])
    W = (Ws + offsets[:, None]).reshape(-1)
    g, _ = mesh_map(ts.reshape(-1), beta)
    R = edge.R0 + (1.0 - edge.R0) * g
    return R, ys.reshape(-1, 5) * sc, W


class Checks(eqx.Module):
    """Validity figures of a converged state (nondimensional)."""

    max_alpha: Array
    min_T_phi: Array
    first_integral_error: Array
    finite: Array


def check_state(cfg: ShootingConfig, x, params, scales, per_segment: int = 9) -> Checks:
    """Dense checks: largest |alpha|, smallest T_phi, first-integral violation."""
    edge, _ = unpack(cfg, x, params, scales)
    F, _, _ = forces(cfg, edge, params)
    R, y, W = dense_states(cfg, x, params, scales, per_segment)
    T_s, T_phi = jax.vmap(cfg.material.tensions_from_strains)(y[:, 0], y[:, 1])
    r = R * (1.0 + y[:, 1])
    p = edge.P0 - params.G * y[:, 3]
    Q = 2.0 * jnp.pi * r * T_s * jnp.sin(y[:, 2]) + jnp.pi * p * r**2
    err = jnp.max(jnp.abs(Q + W - F)) / jnp.abs(F)
    finite = jnp.all(jnp.isfinite(y)) & jnp.isfinite(err) & jnp.all(jnp.isfinite(x))
    return Checks(
        max_alpha=jnp.max(jnp.abs(y[:, 2])),
        min_T_phi=jnp.min(T_phi),
        first_integral_error=err,
        finite=finite,
    )
