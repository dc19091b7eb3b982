"""Batches of nondimensional problems on the core: bucketing, chunking, refinement.

The only host-side work around the core (`_core`): the mesh of each case is chosen from
its concrete inputs (`segments_for`), cases are solved in `vmap`-ed chunks of a few
fixed sizes (so few programs are compiled), and a case whose discretisation error is
above the tolerance is solved again on the mesh twice as fine, warm-started from its
coarse root, whose nodes are a subset of the fine ones (discretisation continuation).
A case whose continuation fails on a mesh below the ladder's top is tried again, cold,
on the next mesh, up to `COLD_RETRIES` times (thin gravity layers need the resolution to
converge at all).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _core, _programs
from ._guess import decay_number
from ._material import AbstractMaterial, NeoHookean, Prestretched
from ._solution import RESULTS

SEGMENT_LADDER = (32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768)
# The finest first mesh; the finer rungs are reached by refinement and retries only.
MAX_FIRST_SEGMENTS = 8192
# Segments per unit of `k (Re - a)`, `k = sqrt(rho g / T)` the guess's inverse
# boundary-layer width: one order-8 step per segment resolves `k h` up to ~0.8.
_SEGMENTS_PER_DECAY = 1.3
# Small punches: the first segment must not be much longer than the punch radius,
# where the profile varies like log R.
_SEGMENTS_PER_INVERSE_RADIUS = 1.35
# Cases with more decay lengths than the finest first mesh resolves are reported, not tried.
MAX_DECAY_NUMBER = MAX_FIRST_SEGMENTS / _SEGMENTS_PER_DECAY
# A root is verified when the global vertical balance holds to this (a wrong root
# misses it by O(1); a right one meets it to about the integration accuracy).
FIRST_INTEGRAL_TOL = 1e-6
# The discretisation error (max over segments of the scaled local error of one step,
# estimated by two half steps) may be this multiple of `rtol`: measured against
# solve_bvp, the force's relative error is 30-1000x below this estimate.
DISCRETISATION_FACTOR = 10.0
# Above this many segments, chunks have one lane each (one hard lane would hold the
# others in lockstep, and such cases are few).
SINGLE_LANE_ABOVE = 1024
# Cold retries of a failed continuation, each on the mesh twice as fine. The mesh is
# chosen from the guess's decay length, which does not see hoop compression: a thin
# gravity layer whose taut solution has `T_phi ~ -400 T_s` (a/Re = 0.02, d/Re ~ 1e-4)
# stalls where the path's first-integral error reaches ~5e-8, on 2048 and on 4096
# segments, and converges on 8192 (4x the chosen mesh); at d/Re = 2e-5 one chosen at
# 8192 converges on 32768.
COLD_RETRIES = 2


def segments_for(a, delta, G, contact: str = "stick", T0=0.0) -> np.ndarray:  # noqa: ARG001
    """Initial mesh per case from the ladder (nondimensional inputs; `T0` the flat
    membrane's tension / C, a pre-stretch's); 0 marks a case whose gravity boundary
    layer is too thin to attempt."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    k = decay_number(a, delta, G, T0).reshape(a.shape)
    thin = np.isfinite(k) & (k > MAX_DECAY_NUMBER)
    need = _SEGMENTS_PER_DECAY * np.where(np.isfinite(k), k, 0.0)
    need = np.maximum(need, _SEGMENTS_PER_INVERSE_RADIUS * (1.0 - a) / a)
    ladder = np.asarray([n for n in SEGMENT_LADDER if n <= MAX_FIRST_SEGMENTS])
    seg = ladder[np.minimum(np.searchsorted(ladder, need), len(ladder) - 1)]
    return np.where(thin, 0, seg)


def _flat_tension(material, prestretch):
    """The flat pre-stretched membrane's tension / C."""
    return _core.tension_under_punch(Prestretched(material, prestretch), jnp.zeros_like(prestretch))


class LaneResult(eqx.Module):
    """One batch's results (arrays with a leading lane axis)."""

    outputs: _core.Outputs
    x: jax.Array
    scale: jax.Array
    pressure_scale: jax.Array
    status: jax.Array
    evaluations: jax.Array
    midpoints: jax.Array


# The lane axis of the batched programs (`_core.any_lane`: a Newton step computes the
# Jacobian only when a lane of the chunk needs one).
LANES = "lanes"


def _lane_cold(mesh, budget, tol, a, delta, G, prestretch, contact):
    target, x_direct, delta_start, thin = _core.target_problem(mesh, a, delta, G, contact, prestretch)
    x, status, evals, max_alpha = _core.continue_to_target(
        mesh, target, x_direct, thin, delta_start, tol, budget, lane_axis=LANES
    )
    out, mid = _core.verify(mesh, target, x)
    out = eqx.tree_at(lambda o: o.max_alpha, out, jnp.maximum(out.max_alpha, max_alpha))
    return LaneResult(out, x, target.scale, target.pressure_scale, status, evals, mid)


def _lane_warm(mesh, budget, tol, a, delta, G, prestretch, contact, scale, pressure_scale, x0):
    one = jnp.ones((), x0.dtype)
    problem = _core.Problem(a, delta, G, contact, one, scale, pressure_scale, prestretch)
    x, ok, evals = _core.newton(mesh, problem, x0, tol, budget.newton_steps, lane_axis=LANES)
    out, mid = _core.verify(mesh, problem, x)
    status = jnp.where(ok, 1, 2)
    return LaneResult(out, x, scale, pressure_scale, status, evals, mid)


def _cold_batch(mesh, budget, tol, a, delta, G, prestretch, contact) -> LaneResult:
    """Cold starts of a batch of lanes on `mesh` (the continuation driver)."""
    return jax.vmap(functools.partial(_lane_cold, mesh, budget, tol), axis_name=LANES)(a, delta, G, prestretch, contact)


def _warm_batch(mesh, budget, tol, a, delta, G, prestretch, contact, scale, pressure_scale, x0) -> LaneResult:
    """Newton from given unknowns on `mesh` (the refinement step)."""
    lane = functools.partial(_lane_warm, mesh, budget, tol)
    return jax.vmap(lane, axis_name=LANES)(a, delta, G, prestretch, contact, scale, pressure_scale, x0)


def _refined_x(mesh, x, mid):
    return jax.vmap(lambda xx, mm: _core.refine_root(mesh, xx, mm))(x, mid)


# Kept between processes as exported programs (`_programs`): no tracing in a warm start.
cold_batch = _programs.persistent(jax.jit(_cold_batch, static_argnums=(0, 1)), static_argnums=(0, 1))
warm_batch = _programs.persistent(jax.jit(_warm_batch, static_argnums=(0, 1)), static_argnums=(0, 1))
_refined_x_jit = _programs.persistent(jax.jit(_refined_x, static_argnums=0), static_argnums=(0,))


def _chunks(n: int, N: int, n_devices: int = 1):
    """`(start, stop, size)` of each chunk: each device's share padded to one of the
    batched programs' widths (`_programs.WIDTHS`; one lane above `SINGLE_LANE_ABOVE`
    segments)."""
    widths = (1,) if N > SINGLE_LANE_ABOVE else _programs.WIDTHS
    if n_devices == 1:
        yield from _programs.chunk_plan(n, widths)
        return
    width = widths[-1] * n_devices
    for start in range(0, n, width):
        stop = min(n, start + width)
        lanes = -(-(stop - start) // n_devices)
        yield start, stop, n_devices * _programs.width_for(lanes, widths)


def local_devices(devices=None) -> tuple:
    """The devices a batch is spread over: `None` every local accelerator JAX sees (one
    device on a CPU, whose devices would only take turns, see `_run_chunked`; the one of
    an enclosing `jax.default_device`), an integer the first that many, or a sequence
    of devices."""
    every = jax.local_devices()
    if devices is None:
        chosen = jax.config.jax_default_device  # an enclosing `jax.default_device`'s
        if isinstance(chosen, jax.Device):
            return (chosen,)
        return tuple(every[:1]) if every[0].platform == "cpu" else tuple(every)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= int(devices) <= len(every):
            raise ValueError(f"devices: between 1 and {len(every)} (the local devices), got {int(devices)}")
        return tuple(every[: int(devices)])
    chosen = tuple(devices)
    if not chosen:
        raise ValueError("devices: an empty sequence of devices")
    return chosen


def _run_chunked(batch, mesh, budget, tol, n_lanes: int, N: int, arrays, devices: tuple = ()):
    """`batch(mesh, budget, tol, *chunk)` over chunks of the lanes (padded by repeating
    the last lane), on one device or spread over `devices`: each device gets its share
    of a chunk as a program of its own, all dispatched before any result is awaited
    (JAX's asynchronous dispatch), so accelerators run at once and a hard lane holds
    back only the lanes of its device. Host (CPU) devices take turns instead: XLA:CPU
    deadlocks when two host devices run these programs at once (seen with 2 forced
    host devices on 2 cores, with threads, async dispatch or `shard_map` alike); on a
    CPU, processes (`run_study`'s shards) are what runs cases in parallel."""
    fn = functools.partial(batch, mesh, budget)
    n_dev = max(1, len(devices))

    def on(device, arrays):
        return fn(jax.device_put(tol, device), *(jax.device_put(v, device) for v in arrays))

    parts = []
    for start, stop, size in _chunks(n_lanes, N, n_dev):
        padded = [_programs.pad_lanes(np.asarray(v), start, stop, size) for v in arrays]
        if n_dev == 1:
            outs = [jax.device_get(fn(tol, *padded))]
        else:
            share = size // n_dev
            shares = [[v[k * share : (k + 1) * share] for v in padded] for k in range(n_dev)]
            if devices[0].platform == "cpu":
                outs = [jax.device_get(on(d, arrays)) for d, arrays in zip(devices, shares, strict=True)]
            else:
                outs = jax.device_get([on(d, arrays) for d, arrays in zip(devices, shares, strict=True)])
        out = jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves), *outs)
        parts.append(jax.tree_util.tree_map(lambda leaf, k=stop - start: leaf[:k], out))
    return jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves), *parts)


class HostResult:
    """Per-lane NumPy results of `solve_lanes` (nondimensional)."""

    def __init__(self, n: int):
        nan = np.full(n, np.nan)
        self.fields = {name: nan.copy() for name in _core.Outputs.__dataclass_fields__}
        self.fields["switch_R"] = np.full((n, _core.MAX_REPORTED_SWITCHES), np.nan)
        self.result = np.full(n, RESULTS.boundary_layer_too_thin, dtype=np.int64)
        self.iterations = np.zeros(n, dtype=np.int64)
        self.n_segments = np.zeros(n, dtype=np.int64)
        self.roots: dict[int, tuple[np.ndarray, LaneResult]] = {}


def result_codes(out: _core.Outputs, converged, rtol, xp=jnp):
    """Result codes of roots from their checks (`_core.verify`) and whether the
    continuation converged: folded, first integral, discretisation error. The one
    classification of `solve`, `sweep` and the fit (`xp`: `numpy` on the host, or
    `jax.numpy` inside a program)."""
    folded = (out.max_alpha >= 0.5 * np.pi) | (xp.abs(out.alpha0) >= 0.5 * np.pi)
    finite = xp.isfinite(out.F) & xp.isfinite(out.first_integral_error)
    fi_ok = finite & (out.first_integral_error < xp.maximum(FIRST_INTEGRAL_TOL, 100.0 * rtol))
    disc_ok = out.discretisation_error <= DISCRETISATION_FACTOR * rtol
    steep = xp.abs(out.max_alpha) > 1.0
    verified = xp.where(fi_ok, xp.where(disc_ok, RESULTS.successful, RESULTS.mesh_too_coarse), RESULTS.verification_failed)
    verified = xp.where(out.switch_overflow, RESULTS.wrinkles_unresolved, verified)
    verified = xp.where(out.min_T_s <= 0.0, RESULTS.membrane_slack, verified)
    return xp.where(
        ~converged,
        xp.where(steep, RESULTS.no_convergence_steep, RESULTS.no_convergence),
        xp.where(folded, RESULTS.edge_folded, verified),
    )


def solve_lanes(
    a, delta, G, contact: int, rtol: float, n_segments: int | None = None,
    material: AbstractMaterial = NeoHookean(), budget: _core.Budget = _core.Budget(),
    keep_roots: bool = False, prestretch=1.0, wrinkling: str = "taut", devices: tuple = (),
) -> HostResult:
    """Solve the lanes `(a, delta, G, prestretch)` (nondimensional, concrete, 1-D) with
    one contact law code, choosing and refining each lane's mesh (see the module
    docstring); with several `devices`, each chunk is split over them."""
    a, delta, G, prestretch = (
        np.asarray(v, dtype=np.float64).reshape(-1) for v in np.broadcast_arrays(a, delta, G, prestretch)
    )
    n = a.size
    res = HostResult(n)
    if n == 0:
        return res
    contact_name = {v: k for k, v in _core.CONTACT_CODES.items()}[int(contact)]
    if n_segments:
        seg = np.full(n, int(n_segments))
    else:
        T0 = 0.0 if np.all(prestretch == 1.0) else np.asarray(jax.vmap(_flat_tension, in_axes=(None, 0))(material, prestretch))
        seg = segments_for(a, delta, G, contact_name, T0)
    tol = np.float64(0.1 * rtol)
    disc_tol = DISCRETISATION_FACTOR * rtol
    codes = np.full(n, int(contact), dtype=np.int64)
    top = int(n_segments) if n_segments else SEGMENT_LADDER[-1]

    def run(lanes: np.ndarray, wrinkling: str):
        """The work queue over `lanes` with one wrinkling law, into `res`."""
        # Work queue: (mesh size, lane indices, warm start or None).
        queue: list[tuple[int, np.ndarray, LaneResult | None]] = []
        for N in np.unique(seg[lanes][seg[lanes] > 0]):
            # Chunks run in lockstep: similar depths together, so that the few deep lanes
            # that need long continuations share chunks.
            idx = lanes[seg[lanes] == N]
            queue.append((int(N), idx[np.argsort(delta[idx] / a[idx], kind="stable")], None))
        cold_retried = np.zeros(n, dtype=np.int64)
        while queue:
            queue.sort(key=lambda item: item[0])
            N, idx, warm = queue.pop(0)
            mesh = _core.Mesh(N, material=material, wrinkling=wrinkling)
            if warm is None:
                arrays = (a[idx], delta[idx], G[idx], prestretch[idx], codes[idx])
                out = _run_chunked(cold_batch, mesh, budget, tol, idx.size, N, arrays, devices)
            else:
                coarse = _core.Mesh(N // 2, material=material, wrinkling=wrinkling)
                x0 = np.asarray(_refined_x_jit(coarse, warm.x, warm.midpoints))
                arrays = (a[idx], delta[idx], G[idx], prestretch[idx], codes[idx], warm.scale, warm.pressure_scale, x0)
                out = _run_chunked(warm_batch, mesh, budget, tol, idx.size, N, arrays, devices)
            out_np = jax.tree_util.tree_map(np.asarray, out.outputs)
            result = result_codes(out_np, np.asarray(out.status) == 1, rtol, xp=np)
            res.iterations[idx] += np.asarray(out.evaluations)
            auto = (N < top) and n_segments is None
            # Converged but not accurate enough: the mesh twice as fine, from this root.
            refine = np.isin(result, (RESULTS.mesh_too_coarse, RESULTS.verification_failed)) & ~(
                out_np.discretisation_error <= disc_tol
            ) & auto
            # Not converged (or a wrong root): again, cold, on the mesh twice as fine.
            retry = (
                np.isin(result, (RESULTS.no_convergence, RESULTS.no_convergence_steep, RESULTS.verification_failed))
                & ~refine & auto & (cold_retried[idx] < COLD_RETRIES)
            )
            final = ~refine & ~retry
            fi = idx[final]
            res.result[fi] = result[final]
            res.n_segments[fi] = N
            for name in res.fields:
                res.fields[name][fi] = np.asarray(getattr(out.outputs, name))[final]
            if keep_roots and final.any():
                res.roots[N] = res.roots.get(N, ()) + ((fi, jax.tree_util.tree_map(lambda v: v[final], out)),)
            if refine.any():
                sub = jax.tree_util.tree_map(lambda v: v[refine], out)
                queue.append((2 * N, idx[refine], sub))
            if retry.any():
                cold_retried[idx[retry]] += 1
                queue.append((2 * N, idx[retry], None))

    everything = np.arange(n)
    run(everything, "taut")
    if wrinkling == "relaxed":
        # The relaxed law is the taut one wherever the hoop tension is not compressive,
        # so a taut solution with `T_phi >= 0` everywhere is the relaxed solution (bit
        # for bit); the other lanes are solved again with the relaxed law.
        done = (res.result == RESULTS.successful) & (res.fields["min_T_phi"] >= 0.0)
        redo = everything[~done & (seg > 0)]
        if redo.size:
            for N, parts in list(res.roots.items()):
                kept = []
                for fi, lanes in parts:
                    keep = ~np.isin(fi, redo)
                    if keep.any():
                        kept.append((fi[keep], jax.tree_util.tree_map(lambda v, k=keep: v[k], lanes)))
                res.roots[N] = tuple(kept)
            run(redo, "relaxed")
    return res
