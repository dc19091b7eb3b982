"""The public forward solver: SI parameters in, `Solution` out.

Data flow: SI parameters -> nondimensional lanes `(a/Re, d/Re, G)` -> the core
(`_core`: continuation driver, damped Newton, verification), through `_batch` for
concrete inputs (mesh per case from its inputs, chunks, refinement) or directly, on
one mesh, for traced inputs (`jit`, `vmap`) -> SI outputs.

One derivative: the outputs at the punch edge (force, pressure, `R0`, edge angle,
tension and stretches) are a `jax.custom_jvp` function of the nondimensional inputs
whose tangent is the implicit derivative at the root that the forward solve returned
(`_core.root_at`: one linear solve with the Jacobian at that root, factored by the
core's block sweep), whatever path found it. Derivatives with respect to E, h0, depth, a, Re, rho,
g and the pre-stretch follow by the chain rule of the nondimensionalisation.
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _batch, _core, _programs, _validate
from ._material import AbstractMaterial, NeoHookean, Prestretched, Relaxed, natural_hoop_stretch
from ._solution import RESULTS, Profiles, Solution

SEGMENT_LADDER = _batch.SEGMENT_LADDER
segments_for = _batch.segments_for
MAX_DECAY_NUMBER = _batch.MAX_DECAY_NUMBER
# The mesh of traced calls (`jit`, `vmap` of `solve`) when `n_segments` is not given.
TRACED_SEGMENTS = 32

_EDGE = ("F", "Fm", "Fp", "P0", "R0", "alpha0", "T_s0", "e_s0", "e_phi0")
_CHECKS = ("min_T_phi", "first_integral_error", "result", "iterations")
# The law's switch points (R / Re, `(n, 8)`) and whether the edge is wrinkled.
_ZONES = ("switch_R", "wrinkled_at_edge")


class SolverError(RuntimeError):
    """Raised by `solve(..., throw=True)` when some case did not succeed."""


def _is_concrete(*values: Any) -> bool:
    return not any(isinstance(leaf, jax.core.Tracer) for v in values for leaf in jax.tree_util.tree_leaves(v))


class _Config:
    """Static options of one call (hashable, for `custom_jvp`'s nondiff argument)."""

    def __init__(self, contact: str, rtol: float, n_segments: int | None, material: AbstractMaterial,
                 wrinkling: str = "taut", devices: tuple = ()):
        self.contact = contact
        self.devices = devices
        self.code = _core.CONTACT_CODES[contact]
        self.rtol = float(rtol)
        self.n_segments = n_segments
        self.material = material
        self.wrinkling = wrinkling

    def mesh(self, n_segments: int) -> _core.Mesh:
        return _core.Mesh(int(n_segments), material=self.material, wrinkling=self.wrinkling)

    def _key(self):
        return (self.contact, self.rtol, self.n_segments, self.material, self.wrinkling, self.devices)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, _Config) and self._key() == other._key()


def _forward(a, delta, G, lp, config: _Config):
    """Outputs (tuple: `_EDGE`, `_CHECKS` (each `(n,)`), `_ZONES`) and the roots as groups
    `(indices, mesh, LaneResult)` for derivatives and profiles."""
    n = a.shape[0]
    if _is_concrete(a, delta, G, lp):
        res = _batch.solve_lanes(
            np.asarray(a), np.asarray(delta), np.asarray(G), config.code, config.rtol,
            config.n_segments, config.material, keep_roots=True, prestretch=np.asarray(lp),
            wrinkling=config.wrinkling, devices=config.devices,
        )
        ok = res.result == RESULTS.successful
        out = [np.where(ok | (name == "first_integral_error"), res.fields[name], np.nan) for name in _EDGE + _CHECKS[:2]]
        out += [res.result.astype(np.float64), res.iterations.astype(np.float64)]
        out += [np.where(ok[:, None], res.fields["switch_R"], np.nan), np.where(ok, res.fields["wrinkled_at_edge"], 0.0)]
        # One group per mesh (the parts of a mesh's chunks and passes joined), so that
        # each mesh's derivative and profile programs are compiled once.
        groups = [
            (np.concatenate([idx for idx, _ in parts]), config.mesh(N),
             jax.tree_util.tree_map(lambda *v: np.concatenate(v), *(lanes for _, lanes in parts)))
            for N, parts in res.roots.items() if parts
        ]
        return tuple(out), groups
    N = int(config.n_segments or TRACED_SEGMENTS)
    mesh = config.mesh(N)
    codes = jnp.full((n,), config.code)
    tol = jnp.asarray(0.1 * config.rtol)
    lanes = _batch.cold_batch(mesh, _core.Budget(), tol, a, delta, G, lp, codes)
    o = lanes.outputs
    result = _batch.result_codes(o, lanes.status == 1, config.rtol)
    ok = result == RESULTS.successful
    out = [jnp.where(ok, getattr(o, name), jnp.nan) for name in _EDGE + _CHECKS[:1]]
    out += [o.first_integral_error, result.astype(jnp.float64), lanes.evaluations.astype(jnp.float64)]
    out += [jnp.where(ok[:, None], o.switch_R, jnp.nan), jnp.where(ok, o.wrinkled_at_edge, False).astype(jnp.float64)]
    return tuple(out), [(np.arange(n), mesh, lanes)]


def _polish_lane(mesh, a, delta, G, lp, contact, scale, pressure_scale, x):
    one = jnp.ones((), x.dtype)
    problem = _core.Problem(a, delta, G, contact, one, scale, pressure_scale, lp)
    root = _core.root_at(mesh, problem, jax.lax.stop_gradient(x))
    return _core.edge_outputs(mesh, problem, root)


@functools.partial(jax.jit, static_argnums=0)
def _edge_sensitivities(mesh, a, delta, G, lp, contact, scale, pressure_scale, x):
    """`d(edge outputs)/d(a, delta, G, prestretch)` of each lane at its root `x` on
    `mesh`, `(n, 9, 4)`: the implicit derivative at the root (`_core.root_at`, one
    factorisation of the Jacobian, four solves). Computed from the primal values alone, so that under
    `grad` the tangents meet only the small linear map of `_apply_sensitivities`."""
    x = jnp.where(jnp.isfinite(x), x, 0.0)

    def lane(a, delta, G, lp, contact, scale, pressure_scale, x):
        def edge(q):
            return jnp.stack(_polish_lane(mesh, q[0], q[1], q[2], q[3], contact, scale, pressure_scale, x))

        return jax.jacfwd(edge)(jnp.stack([a, delta, G, lp]))

    return jax.vmap(lane)(a, delta, G, lp, contact, scale, pressure_scale, x)


def _padded(fn, n, mesh, *arrays):
    """`fn(mesh, *arrays)` on the lanes in chunks of the batched programs' widths
    (`_programs.chunk_plan`, each padded by repeating its last lane), so that batches
    of any size share a few programs; the padding is cut off."""
    parts = [jax.tree_util.tree_map(lambda v, k=stop - start: v if k == v.shape[0] else v[:k], fn(mesh, *chunk))
             for start, stop, chunk in _programs.padded_chunks(n, *arrays)]
    if len(parts) == 1:
        return parts[0]
    return jax.tree_util.tree_map(lambda *v: jnp.concatenate(v), *parts)


@jax.jit
def _apply_sensitivities(parts, order, ok, tangents):
    """The edge outputs' tangents in input order (`order` inverts the concatenated
    groups and then the lanes without a root), NaN where a lane failed; zeros for the
    checks."""
    n = order.shape[0]
    pad = n - sum(p.shape[0] for p in parts)
    S = jnp.concatenate(parts + (jnp.zeros((pad,) + parts[0].shape[1:], parts[0].dtype),))[order]
    t = jnp.stack([jnp.broadcast_to(v, (n,)) for v in tangents], axis=1)
    t_edge = jnp.where(ok[:, None], jnp.einsum("njk,nk->nj", S, t), jnp.nan)
    return tuple(t_edge.T) + _zero_tangents(n)


def _zero_tangents(n):
    """Tangents of the checks and zones (not differentiated)."""
    zeros = jnp.zeros(n)
    return tuple(zeros for _ in _CHECKS) + (jnp.zeros((n, _core.MAX_REPORTED_SWITCHES)), zeros)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _outputs(a, delta, G, lp, config: _Config):
    return tuple(jnp.asarray(v) for v in _forward(a, delta, G, lp, config)[0])


@_outputs.defjvp
def _outputs_jvp(config, primals, tangents):
    # Concrete primals are solved outside the transformation (`jax.grad` runs this rule
    # under partial evaluation, which hands each program inside it a copy stripped of
    # its argument and result names: a different program to JAX's caches, so every
    # solver program was compiled again, measured 20-40 s each): the same compiled
    # programs as a plain `solve`.
    context = jax.core.eval_context() if _is_concrete(*primals) else contextlib.nullcontext()
    with context:
        out, groups, parts = _forward_and_sensitivities(config, *primals)
    ok = out[len(_EDGE) + 2] == RESULTS.successful
    a = primals[0]
    if not parts:  # no lane reached a root
        nan = jnp.full_like(a, jnp.nan)
        return out, tuple(nan for _ in _EDGE) + _zero_tangents(a.shape[0])
    solved = np.concatenate([np.asarray(idx) for idx, _, _ in groups])
    rest = np.setdiff1d(np.arange(a.shape[0]), solved)
    order = np.argsort(np.concatenate([solved, rest]))
    return out, _apply_sensitivities(parts, jnp.asarray(order), ok, tangents)


def _forward_and_sensitivities(config: _Config, a, delta, G, lp):
    """`_forward`'s outputs and groups, and `d(edge outputs)/d(a, delta, G, prestretch)`
    of each group's lanes at their roots."""
    out, groups = _forward(a, delta, G, lp, config)
    out = tuple(jnp.asarray(v) for v in out)
    groups = [(idx, mesh, lanes) for idx, mesh, lanes in groups if len(idx)]
    # Concrete inputs: the lanes gathered and padded in NumPy (no device operation each).
    xp = np if _is_concrete(a, delta, G, lp) else jnp
    a, delta, G, lp = (xp.asarray(v) for v in (a, delta, G, lp))
    parts = tuple(
        _padded(_edge_sensitivities, len(idx), mesh, a[idx], delta[idx], G[idx], lp[idx],
                xp.full((len(idx),), config.code), *(xp.asarray(v) for v in (lanes.scale, lanes.pressure_scale, lanes.x)))
        for idx, mesh, lanes in groups
    )
    return out, groups, parts


def _profiles_si(config: _Config, groups, n, n_profile, a_nd, delta, G, lp, R0_nd, e_phi0, ok, Re, C, n_under=16):
    """Profiles in SI on `0 <= R <= Re`, the flat part under the punch prepended; rows
    of unsuccessful cases NaN. Meshes of different sizes are padded with NaN."""
    material = config.material
    parts = []
    for idx, mesh, lanes in groups:
        if len(idx) == 0:
            continue
        per_segment = max(1, math.ceil(n_profile / mesh.n_segments))
        dense = functools.partial(_dense_states, per_segment=per_segment)
        R, y = _padded(dense, len(idx), mesh, a_nd[idx], delta[idx], G[idx], lp[idx],
                       jnp.full((len(idx),), config.code), lanes.scale, lanes.pressure_scale,
                       jnp.where(jnp.isfinite(lanes.x), lanes.x, 0.0))
        parts.append((idx, R, y, lp[idx]))
    width = max((R.shape[1] for _, R, _, _ in parts), default=1) + n_under
    fields = {name: jnp.full((n, width), jnp.nan) for name in Profiles.__dataclass_fields__}
    t = jnp.linspace(0.0, 1.0, n_under, endpoint=False)
    for idx, R, y, lp_idx in parts:
        R0 = R[:, :1]
        e_under = jnp.broadcast_to(jnp.where(config.code == _core.STICK, 0.0, e_phi0[idx])[:, None], (len(idx), n_under))
        R_under = R0 * t[None, :]
        laws = jax.vmap(lambda q: Prestretched(material, q))(lp_idx)
        T_under = jax.vmap(lambda m, e: jax.vmap(lambda ee: m.tensions_from_strains(ee, ee)[0])(e))(laws, e_under)
        if config.wrinkling == "relaxed":
            relaxed = jax.vmap(Relaxed)(laws)
            T_s, T_phi = jax.vmap(lambda m, es, ep: jax.vmap(m.tensions_from_strains)(es, ep))(relaxed, y[..., 0], y[..., 1])
            wrinkled = jax.vmap(lambda m, es, ep: jax.vmap(m.wrinkled)(es, ep))(relaxed, y[..., 0], y[..., 1])
            lam_n = jax.vmap(natural_hoop_stretch)(laws, 1.0 + y[..., 0])
            wrinkle = jnp.where(wrinkled, 1.0 - (1.0 + y[..., 1]) / lam_n, 0.0)
        else:
            T_s, T_phi = jax.vmap(lambda m, es, ep: jax.vmap(m.tensions_from_strains)(es, ep))(laws, y[..., 0], y[..., 1])
            wrinkle = jnp.zeros_like(T_s)
        lam_under = 1.0 + e_under
        z_under = y[:, :1, 3] * jnp.ones_like(R_under)
        Re_, C_ = Re[idx][:, None], C[idx][:, None]

        def cat(under, over):
            return jnp.concatenate([under, over], axis=1)

        values = dict(
            R=cat(R_under, R) * Re_,
            r=cat(R_under * lam_under, R * (1.0 + y[..., 1])) * Re_,
            z=cat(z_under, y[..., 3]) * Re_,
            lam_s=cat(lam_under, 1.0 + y[..., 0]),
            lam_phi=cat(lam_under, 1.0 + y[..., 1]),
            T_s=cat(T_under, T_s) * C_,
            T_phi=cat(T_under, T_phi) * C_,
            alpha=cat(jnp.zeros_like(R_under), y[..., 2]),
            wrinkle=cat(jnp.zeros_like(R_under), wrinkle),
        )
        k = values["R"].shape[1]
        for name, v in values.items():
            v = jnp.where(ok[idx][:, None], v, jnp.nan)
            fields[name] = fields[name].at[idx, :k].set(v)
    return Profiles(**fields)


def _dense_states(mesh, *arrays, per_segment):
    return _dense_batch(mesh, per_segment, *arrays)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _dense_batch(mesh, per_segment, a, delta, G, lp, contact, scale, pressure_scale, x):
    def lane(a, delta, G, lp, contact, scale, pressure_scale, x):
        problem = _core.Problem(a, delta, G, contact, jnp.ones((), x.dtype), scale, pressure_scale, lp)
        return _core.dense_states(mesh, problem, x, per_segment)

    return jax.vmap(lane)(a, delta, G, lp, contact, scale, pressure_scale, x)


_SI_INPUTS = ("E", "h0", "depth", "a", "Re", "rho", "g", "prestretch")
_THIRD = 1.0 / 3.0


def _nondimensional(xp, E, h0, depth, a, Re, rho, g, prestretch):
    """`(C, Re, a/Re, d/Re, G, prestretch)` per case (1-D), `C = E h0 / 3` (N/m),
    `G = rho g Re^2 / C`."""
    # Times the constant 1/3, not divided by 3: XLA turns a division by a constant into a
    # product with its reciprocal, and the traced path must give the concrete one's bits.
    C = E * h0 * _THIRD
    return C, Re, a / Re, depth / Re, rho * g * Re**2 / C, prestretch


@functools.partial(jax.jit, static_argnums=0)
def _nondimensional_jit(shape, *values):
    values = [jnp.reshape(jnp.broadcast_to(jnp.asarray(v, jnp.float64), shape), -1) for v in values]
    return _nondimensional(jnp, *values)


def _dimensional(xp, shape, out, C, Re):
    """`Solution`'s fields (SI, shaped) from the core's nondimensional outputs."""
    F, Fm, Fp, P0, R0, alpha0, T_s0, e_s0, e_phi0, min_T_phi, fi, result, iterations, switch_R, edge = out

    def shaped(v):
        return xp.reshape(v, shape)

    # Wrinkled zones: the switch points in order, from the edge R0 when it is wrinkled;
    # a zone left open ends at the clamp.
    n_zones = _core.MAX_REPORTED_SWITCHES // 2
    switch_R = xp.asarray(switch_R)
    start = xp.where(xp.asarray(edge) > 0.0, R0, xp.nan)[:, None]
    points = xp.sort(xp.concatenate([start, switch_R], axis=1), axis=1)[:, : 2 * n_zones]
    points = xp.reshape(points, (-1, n_zones, 2))
    starts = points[..., 0]
    ends = xp.where(xp.isfinite(starts) & ~xp.isfinite(points[..., 1]), 1.0, points[..., 1])
    zones = xp.stack([starts, ends], axis=-1) * xp.reshape(Re, (-1, 1, 1))
    count = xp.sum(xp.isfinite(starts), axis=1)

    result = xp.asarray(result).astype(xp.int64)
    return dict(
        force=shaped(F * C * Re),
        force_membrane=shaped(Fm * C * Re),
        force_pressure=shaped(Fp * C * Re),
        pressure=shaped(P0 * C / Re),
        R0=shaped(R0 * Re),
        edge_angle=shaped(alpha0),
        edge_tension=shaped(T_s0 * C),
        lam_s0=shaped(1.0 + e_s0),
        lam_phi0=shaped(1.0 + e_phi0),
        min_hoop_tension=shaped(min_T_phi * C),
        wrinkled=shaped((min_T_phi < 0.0) | (count > 0)),
        wrinkled_zones=xp.reshape(zones, shape + (n_zones, 2)),
        n_wrinkled_zones=shaped(count.astype(xp.int64)),
        first_integral_error=shaped(fi),
        success=shaped(result == RESULTS.successful),
        result=shaped(result),
        iterations=shaped(xp.asarray(iterations).astype(xp.int64)),
    )


_dimensional_jit = jax.jit(functools.partial(_dimensional, jnp), static_argnums=0)


def solve(
    E: Any,
    h0: Any,
    depth: Any,
    contact: str = "stick",
    a: Any = 5.5e-3,
    Re: Any = 0.05,
    rho: Any = 1000.0,
    g: Any = 9.81,
    prestretch: Any = 1.0,
    *,
    profiles: bool = False,
    n_profile_points: int = 256,
    throw: bool = True,
    n_segments: int | None = None,
    rtol: float = 1e-10,
    solver: str = "dopri8",
    material: AbstractMaterial = NeoHookean(),
    sequential: bool = False,
    wrinkling: str = "taut",
    devices: Any = None,
) -> Solution:
    """Solve the indentation of a membrane on an incompressible liquid.

    Array-valued parameters broadcast together and are solved as one batch in which
    every case succeeds or fails on its own. Each case is solved by the same
    algorithm (docs/numerics.md): a direct damped-Newton attempt on a fixed mesh from a
    guess, and where that fails a continuation from an easy problem (rounded edge, no
    gravity, shallow depth) along the edge law, the gravity number and the loading
    path; a fold on the way (edge angle pi/2) is reported as `edge_folded`. The
    root is then verified (global vertical balance) and its discretisation error
    estimated; with concrete inputs, a case whose error is above `rtol` is solved
    again on a mesh twice as fine from its coarse root. `jax.grad` / `jax.jacfwd` of
    the edge outputs (force, pressure, R0, edge angle, tension, stretches) with respect
    to any numeric parameter give the implicit derivative at the returned root. Under
    `jit` or `vmap` (traced inputs) the mesh is `n_segments` (default 32) and the
    inputs are not validated; a case that needs a finer mesh then reports
    `mesh_too_coarse`.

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
    - `prestretch`: equibiaxial pre-stretch `lam_pre` of the membrane before it is
      clamped (dimensionless, 1 <= prestretch <= 3; 1: none). `E` and `h0` are those
      of the stress-free membrane; stretches (`lam_s0`, `lam_phi0`, profiles) are
      measured from the pre-stretched flat state, and the tension of the flat state
      (under a stuck punch) is `C (1 - prestretch^-6)` (neo-Hookean).
    - `profiles`: also return `Solution.profiles` (costs one dense pass more).
    - `n_profile_points`: approximate number of profile points on `R0 <= R <= Re`.
    - `throw`: raise `SolverError` if any case fails (use False for batches).
    - `n_segments`: shooting segments (fixed: no refinement); default chosen per case
      from the expected boundary-layer width and refined until the discretisation
      error meets `rtol` (32 to 8192 at first, up to 32768 by refinement and retries;
      cases beyond 8192 at first are reported, not tried).
    - `rtol`: relative accuracy asked of the force; the Newton and discretisation
      tolerances follow it.
    - `solver`: accepted for compatibility; the core integrates every segment with
      one fixed-step Runge-Kutta method of order 8 (Dormand-Prince).
    - `material`: strain-energy law, `NeoHookean()` by default.
    - `sequential`: accepted for compatibility; every case is solved in the batch
      (the results do not depend on it).
    - `wrinkling`: "taut" (default: the law as it is; where the hoop tension comes out
      compressive, `wrinkled` says so and the answer is not the real membrane's) or
      "relaxed" (Pipkin's tension-field membrane: wrinkled, with no hoop tension, where
      it would be compressive; docs/model.md, "Wrinkling"). `wrinkled_zones` reports
      the zones; a membrane that goes slack fails with `membrane_slack`.
    - `devices`: where a batch of concrete inputs is solved: `None` (default) spreads
      each chunk of cases over every local accelerator JAX sees, one device on a CPU;
      an integer the first that many, or a sequence of devices. Each device runs its own
      share (its own Newton loop), accelerators at once; host (CPU) devices (made with
      `XLA_FLAGS=--xla_force_host_platform_device_count=K`) take turns, since XLA:CPU
      deadlocks running two at once, so on a CPU processes run cases in parallel
      (`run_study`'s shards). Results agree with one device's to ~1e-15.

    **Returns:** a `Solution` (SI units; see its docstring).
    """
    _validate.check_options(rtol=rtol, solver=solver, n_segments=n_segments, n_profile_points=n_profile_points)
    del sequential
    numeric = dict(E=E, h0=h0, depth=depth, a=a, Re=Re, rho=rho, g=g, prestretch=prestretch)
    concrete = _is_concrete(*numeric.values())
    config = _Config(_validate.check_contact(contact), rtol, None if n_segments is None else int(n_segments), material,
                     _validate.check_wrinkling(wrinkling), _batch.local_devices(devices) if concrete else ())
    if concrete:
        # Concrete inputs: NumPy on the host around the batched core (no JAX
        # dispatch per field).
        checked = _validate.check_parameters(contact=contact, **numeric)
        del checked["contact"]
        shape = np.shape(checked["E"])
        values = [np.reshape(np.asarray(checked[k], dtype=np.float64), -1) for k in _SI_INPUTS]
        C, Re_, a_nd, delta, G, lp = _nondimensional(np, *values)
        out, groups = _forward(a_nd, delta, G, lp, config)
        fields = {k: jnp.asarray(v) for k, v in _dimensional(np, shape, out, C, Re_).items()}
    else:
        # Traced inputs (`jit`, `vmap`, `grad`): the conversions are one compiled call
        # each, so that a transformation sees three operations, not a hundred.
        shape = jnp.broadcast_shapes(*(jnp.shape(v) for v in numeric.values()))
        C, Re_, a_nd, delta, G, lp = _nondimensional_jit(shape, *(numeric[k] for k in _SI_INPUTS))
        out = _outputs(a_nd, delta, G, lp, config)
        groups = None
        fields = _dimensional_jit(shape, out, C, Re_)
    profs = None
    if profiles:
        if groups is None:
            _, groups = _forward(jax.lax.stop_gradient(a_nd), jax.lax.stop_gradient(delta),
                                 jax.lax.stop_gradient(G), jax.lax.stop_gradient(lp), config)
        ok = jnp.reshape(fields["success"], -1)
        R0_nd, e_phi0 = jnp.asarray(out[4]), jnp.asarray(out[8])
        profs = _profiles_si(config, groups, a_nd.shape[0], int(n_profile_points), jnp.asarray(a_nd),
                             jnp.asarray(delta), jnp.asarray(G), jnp.asarray(lp), R0_nd, e_phi0, ok, jnp.asarray(Re_),
                             jnp.asarray(C))
        profs = jax.tree_util.tree_map(lambda v: jnp.reshape(v, shape + v.shape[-1:]), profs)
    sol = Solution(**fields, contact=config.contact, profiles=profs)
    if throw and _is_concrete(sol.result):
        codes = np.reshape(np.asarray(sol.result), -1)
        bad = np.nonzero(codes != RESULTS.successful)[0]
        if bad.size:
            lines = [f"case {int(i)}: {RESULTS.message(codes[i])}" for i in bad[:10]]
            more = f" (and {bad.size - 10} more)" if bad.size > 10 else ""
            raise SolverError(
                f"{bad.size} of {codes.size} case(s) failed{more}; pass throw=False to get "
                "the per-case results:\n" + "\n".join(lines)
            )
    return sol
