"""The core's Newton method and block solver as optimistix / lineax solvers.

`DampedNewton` is `_core.damped_step` as an `optx.AbstractRootFinder`, and `BlockSolver`
the structured factorisation of the shooting Jacobian (`_core.factor`) as a
`lx.AbstractLinearSolver`; `root_find` solves a problem with `optx.root_find` and
`ImplicitAdjoint(BlockSolver)`, the derivative `_core.root_at` gives without lineax's
runtime check. A module of its own, imported on first use: `solve`'s programs do not
need optimistix or lineax (~0.25 s of import).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from ._core import (
    Mesh,
    Problem,
    _rms,
    blocks_from_jvp,
    damped_step,
    factor,
    residual,
    solve_factored,
    solve_factored_transpose,
)
from ._custom_types import Array


class BlockSolver(lx.AbstractLinearSolver):
    """A lineax solver for the shooting Jacobian (square; rows and unknowns in the
    layout of `residual`): blocks from 7 Jacobian-vector products, the
    orthogonal sweep `factor`, and its transpose for reverse-mode derivatives."""

    n_segments: int = eqx.field(static=True)

    def init(self, operator, options):
        del options
        return factor(*blocks_from_jvp(self.n_segments, operator.mv)), False

    def compute(self, state, vector, options):
        del options
        factors, transposed = state
        solve = solve_factored_transpose if transposed else solve_factored
        x = solve(factors, vector)
        ok = jnp.all(jnp.isfinite(x))
        return x, lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular), {}

    def transpose(self, state, options):
        factors, transposed = state
        return (factors, not transposed), {}

    def conj(self, state, options):
        return state, {}

    def assume_full_rank(self):
        return True

    # Older lineax versions ask these instead of `assume_full_rank`.
    def allow_dependent_columns(self, operator):
        return False

    def allow_dependent_rows(self, operator):
        return False


class _NewtonState(eqx.Module):
    step_size: Array  # rms of the last full correction
    damping: Array  # the last accepted damping factor
    evaluations: Array  # residual evaluations
    converged: Array
    failed: Array


class DampedNewton(optx.AbstractRootFinder):
    """Newton's method damped by the natural monotonicity test (Deuflhard): a trial
    point `y - lam dy` is accepted when its simplified correction `J^-1 F(trial)`
    (same factors) is smaller than `(1 - lam/4) |dy|`; otherwise `lam` is quartered
    (down to `min_damping`, then the solve fails). Converged when a full step's
    simplified correction is below `atol` (rms of the scaled unknowns)."""

    rtol: float
    atol: float
    norm: object = eqx.field(static=True, default=_rms)
    n_segments: int = eqx.field(static=True, default=16)
    min_damping: float = eqx.field(static=True, default=1.0 / 256.0)
    trials: int = eqx.field(static=True, default=5)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        dtype = y.dtype
        return _NewtonState(
            step_size=jnp.array(jnp.inf, dtype),
            damping=jnp.array(1.0, dtype),
            evaluations=jnp.array(0, jnp.int32),
            converged=jnp.array(False),
            failed=jnp.array(False),
        )

    def step(self, fn, y, args, options, state, tags):
        new_y, step = damped_step(
            lambda v: fn(v, args)[0], y, state.damping, self.atol, self.n_segments, self.min_damping, self.trials
        )
        new_state = _NewtonState(
            step_size=step.size,
            damping=step.damping,
            evaluations=state.evaluations + step.evaluations,
            converged=step.converged,
            failed=step.failed,
        )
        return new_y, new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        done = state.converged | state.failed
        result = optx.RESULTS.where(state.failed, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful)
        return done, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {"evaluations": state.evaluations}


def root_find(mesh: Mesh, problem: Problem, x0: Array, tol, max_steps: int):
    """`DampedNewton` on `residual` from `x0` through `optx.root_find`, the root carrying
    the implicit derivative with respect to `problem` (`ImplicitAdjoint` with
    `BlockSolver`): `(root, converged, evaluations)`."""
    solver = DampedNewton(rtol=0.0, atol=tol, n_segments=mesh.n_segments)
    adjoint = optx.ImplicitAdjoint(linear_solver=BlockSolver(mesh.n_segments))
    sol = optx.root_find(
        residual, solver, x0, args=(mesh, problem), max_steps=max_steps, throw=False, adjoint=adjoint
    )
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
    return sol.value, ok, sol.state.evaluations
