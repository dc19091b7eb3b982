"""Force-depth curves on the core: the fit's model (traced, inside its jitted
Levenberg-Marquardt program).

Every point is solved by the core's driver (`_core.continue_to_target`), started from a
warm root where the caller has one (an earlier evaluation's root, moved along its
tangent; the point then keeps that root's scales) and otherwise from the cold start,
whose guess is computed only when a point of the batch needs it; its force and the derivatives with respect
to `(delta, G, prestretch)` are the implicit derivative, through the factors of the
Jacobian of the last Newton step (`_core.root_with_factors`: `solve`'s derivative to
~3e-6 relative, without a Jacobian of its own at the root). The mesh is fixed per call (`CurveConfig`, chosen by
the fit from its concrete data); `curve_check` verifies roots with `solve`'s checks.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _core, _programs
from ._batch import result_codes, segments_for
from ._solution import RESULTS

__all__ = ["CURVES", "CurveConfig", "CurveOutput", "curve_batch", "curve_check", "make_config", "segments_for"]

CURVES = "curves"
# The points' `vmap` axis: with the curves' (`outer_axis`), a Newton step computes a
# Jacobian, or a cold start, only when a point of the batch needs one (`_core.any_lane`).
POINTS = "points"


class CurveConfig(eqx.Module):
    """The mesh (static), the contact law's code and the tolerance `rtol` (both data:
    fits under every contact law run one program per mesh)."""

    mesh: _core.Mesh = eqx.field(static=True)
    contact: jax.Array | int = 0
    rtol: float = 1e-10


def make_config(contact: str, n_segments: int, rtol: float = 1e-10, wrinkling: str = "taut") -> CurveConfig:
    return CurveConfig(_core.Mesh(int(n_segments), wrinkling=wrinkling), np.int64(_core.CONTACT_CODES[contact]), rtol)


class CurveOutput(eqx.Module):
    """Points of a force-depth curve (nondimensional; leading axis: points).

    `F`: force / (C Re); `dF` `(n, 3)`: its derivatives with respect to
    `(delta, G, prestretch)`; `x`: the scaled unknowns of the root, `dx` `(n, m, 3)`
    their derivatives; `scales`:
    `(state scales (n, 5), pressure scales (n,))` of the unknowns; `result`: a `RESULTS` code;
    `evals`: residual evaluations. `F`, `dF`, `x`, `dx` are NaN where a point failed.
    """

    F: jax.Array
    dF: jax.Array
    x: jax.Array
    dx: jax.Array
    scales: tuple
    result: jax.Array
    evals: jax.Array


def _point(cfg: CurveConfig, lane_axis, a, delta, G, lp, x_w, scale_w, pressure_w, use):
    mesh = cfg.mesh
    contact = jnp.asarray(cfg.contact)
    use = use & jnp.all(jnp.isfinite(x_w))

    def guessed(_):
        target, x_direct, _, thin = _core.target_problem(mesh, a, delta, G, contact, lp)
        return target.scale, target.pressure_scale, x_direct, thin

    def anchored(_):
        return scale_w, pressure_w, x_w, _core.thin_layer(mesh, a, delta, G, lp)

    # A warm point keeps its warm root's scales; the guess (a quarter to a third of a
    # warm evaluation) is computed only when a point of the batch starts cold. The
    # thin-layer flag is the same from either branch.
    guess = jax.lax.cond(_core.any_lane(~use, lane_axis), guessed, anchored, None)
    scale, pressure_scale, x_direct = jax.tree_util.tree_map(
        lambda w, g: jnp.where(use, w, g), (scale_w, pressure_w, x_w), guess[:3])
    one = jnp.ones((), x_w.dtype)
    target = _core.Problem(a, delta, G, contact, one, scale, pressure_scale, lp)
    delta_start, thin = _core.easy_depth(a, delta), guess[3]
    tol = 0.1 * cfg.rtol
    x, status, evals, max_alpha, factors = _core.continue_to_target(
        mesh, target, x_direct, thin, delta_start, tol, _core.Budget(), keep_factors=True, lane_axis=lane_axis
    )
    converged = status == 1
    x, factors = jax.lax.stop_gradient((x, factors))

    def edge(q):
        # The derivative from the last Newton step's factors (`root_with_factors`): no
        # Jacobian of its own, ~3e-6 relative.
        problem = eqx.tree_at(lambda p: p.prestretch, target.at(delta=q[0], G=q[1]), q[2])
        root = _core.root_with_factors(mesh, problem, x, factors)
        return _core.edge_outputs(mesh, problem, root)[0], root

    q = jnp.stack([delta, G, lp])
    F, root = edge(q)
    dF, droot = jax.jacfwd(edge)(q)
    alpha0 = root[2] * target.scale[2]
    folded = converged & ((max_alpha >= 0.5 * jnp.pi) | (jnp.abs(alpha0) >= 0.5 * jnp.pi))
    steep = max_alpha > 1.0
    result = jnp.where(
        ~converged,
        jnp.where(steep, RESULTS.no_convergence_steep, RESULTS.no_convergence),
        jnp.where(folded, RESULTS.edge_folded, RESULTS.successful),
    )
    ok = result == RESULTS.successful
    nan = jnp.nan
    return CurveOutput(
        F=jnp.where(ok, F, nan),
        dF=jnp.where(ok, dF, nan),
        x=jnp.where(ok, root, nan),
        dx=jnp.where(ok, droot, nan),
        scales=(target.scale, target.pressure_scale),
        result=result,
        evals=evals + 1,
    )


def curve_batch(cfg: CurveConfig, verify: bool, a, delta, G, warm=None, outer_axis=None,
                prestretch=None):
    """Points of force-depth curves with their derivatives (the fit's model).

    Lanes `(a, delta, G, prestretch)` (nondimensional, 1-D; `prestretch` default 1). `warm`: `(x, scales, use)`,
    batched, a root in those scales to start each lane from, where `use` (the lane then
    solves in them); otherwise every lane starts cold. With `verify`,
    the points get `solve`'s checks (`curve_check`). Calls with and without `warm`
    run the same program. `outer_axis`: the name of the `vmap` over curves this runs
    under, if any (the points' branches are then taken once for every curve)."""
    if warm is None:
        n, m = jnp.shape(a)[0], cfg.mesh.n_unknowns
        warm = (jnp.zeros((n, m)), (jnp.ones((n, 5)), jnp.ones(n)), jnp.zeros(n, bool))
    prestretch = jnp.ones_like(delta) if prestretch is None else jnp.broadcast_to(prestretch, jnp.shape(delta))
    lanes = (POINTS,) if outer_axis is None else (POINTS, outer_axis)
    return _curve_batch(cfg, bool(verify), lanes, a, delta, G, prestretch, warm)


def _curve_batch_traced(cfg, verify, lanes, a, delta, G, lp, warm):
    x_w, (scale_w, pressure_w), use = warm
    point = functools.partial(_point, cfg, lanes)
    out = jax.vmap(point, axis_name=POINTS)(a, delta, G, lp, x_w, scale_w, pressure_w, use)
    if verify:
        out = eqx.tree_at(lambda o: o.result, out, curve_check(cfg, a, delta, G, out, lp))
    return out


# Kept between processes as an exported program (`_programs`).
_curve_batch = _programs.persistent(jax.jit(_curve_batch_traced, static_argnums=(1, 2)), static_argnums=(1, 2))


def curve_check(cfg: CurveConfig, a, delta, G, out: CurveOutput, prestretch=None):
    """`solve`'s verification of the roots of a `curve_batch` evaluation: result codes."""
    mesh = cfg.mesh
    lp = jnp.ones_like(delta) if prestretch is None else jnp.broadcast_to(prestretch, jnp.shape(delta))

    def one(a, delta, G, lp, x, scale, pressure_scale, result):
        problem = _core.Problem(a, delta, G, jnp.asarray(cfg.contact), jnp.ones(()), scale, pressure_scale, lp)
        checks, _ = _core.verify(mesh, problem, jnp.where(jnp.isfinite(x), x, 0.0))
        verified = result_codes(checks, jnp.ones((), bool), cfg.rtol)
        return jnp.where(result == RESULTS.successful, verified, result)

    return jax.vmap(one)(a, delta, G, lp, out.x, out.scales[0], out.scales[1], out.result)
