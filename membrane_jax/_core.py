"""The solver core: one discretisation, one Newton root finder, one continuation driver.

Everything here is pure and jittable: nondimensional inputs in (`a/Re`, `d/Re`, the
gravity number `G`, the contact law as data), root, result code and outputs out. The
same program serves a concrete call, `jit`, `vmap`, `grad` and `jacfwd`.

- **Discretisation** (`residual`): multiple shooting on a fixed mesh of `N` segments
  in the mesh coordinate `u` (`docs/numerics.md`), one explicit Runge-Kutta step of
  order 8 (Dormand-Prince) per segment (`Mesh.substeps` steps, if more). The unknowns are
  the scaled states at all `N + 1` nodes and the globals `P0` and `rho = a/R0 - 1`;
  the residuals are 4 rows at the punch edge (depth, volume origin, `R0`, the contact
  law), 5 continuity rows per segment and 3 at the clamp. The contact law changes one
  row only, so every law runs the same program.
- **Linear algebra** (`factor`, `solve_factored`; as a lineax solver,
  `_rootfind.BlockSolver`): the Jacobian is block bidiagonal with two dense global
  columns. It is recovered from 7 Jacobian-vector products (one per state component at
  every node, and the two globals) and factored by a structured orthogonal
  (Householder) sweep along the mesh, which is stable across the exponentially growing
  and decaying modes of thin gravity layers where condensing into single shooting
  overflows. The transposed solve (for reverse-mode derivatives) reuses the same factors.
- **Newton** (`damped_step`; as an `optimistix.AbstractRootFinder`, `_rootfind.DampedNewton`):
  Newton steps damped by Deuflhard's natural monotonicity test (the simplified correction
  must shrink).
- **Continuation** (`continue_to_target`): a predictor-corrector along a path in the
  parameters, from an easy problem to the target; the path is data (`Path`).
- **Derivative**: the implicit one at the returned root (`root_at`), the same as
  `optx.root_find` with `ImplicitAdjoint(linear_solver=_rootfind.BlockSolver())`; the
  continuation is not differentiated.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from ._custom_types import Array
from ._material import AbstractMaterial, NeoHookean, Prestretched, Relaxed, Switched
from ._ode import mesh_map, rhs_R, rhs_u

STICK, SLIP, ROUNDED = 0, 1, 2
CONTACT_CODES = {"stick": STICK, "slip": SLIP, "rounded": ROUNDED}
N_STATE = 5  # e_s, e_phi, alpha, z, V
N_GLOBAL = 2  # P0, rho = a/R0 - 1
N_LEFT = 4
N_RIGHT = 3
BLOCK = N_STATE + N_GLOBAL


class Mesh(eqx.Module):
    """The discretisation (static: each distinct mesh is a compiled program).

    **Arguments:**

    - `n_segments`: shooting segments on `R0 <= R <= Re`.
    - `substeps`: Runge-Kutta steps per segment.
    - `cluster`: node clustering `beta` in [0, 1) towards both ends
      (`R = R0 + (Re - R0) g(u)`, `g(u) = u - beta sin(2 pi u) / (2 pi)`).
    - `material`: the strain-energy law.
    - `wrinkling`: "taut" (the law as it is, compressive hoop tension allowed) or
      "relaxed" (Pipkin's tension-field law: wrinkled where the hoop tension would be
      compressive; every step then locates its switch points, `switching_step`).
    """

    n_segments: int = eqx.field(static=True)
    substeps: int = eqx.field(static=True, default=1)
    cluster: float = eqx.field(static=True, default=0.7)
    material: AbstractMaterial = eqx.field(static=True, default=NeoHookean())
    wrinkling: str = eqx.field(static=True, default="taut")

    @property
    def relaxed(self) -> bool:
        return self.wrinkling == "relaxed"

    @property
    def n_unknowns(self) -> int:
        return N_STATE * (self.n_segments + 1) + N_GLOBAL

    def nodes(self) -> Array:
        return jnp.linspace(0.0, 1.0, self.n_segments + 1)

    def refined(self) -> "Mesh":
        return Mesh(2 * self.n_segments, self.substeps, self.cluster, self.material, self.wrinkling)


class Problem(eqx.Module):
    """One nondimensional problem (one lane; every field a traced scalar or vector).

    `theta` blends the edge law from the rounded edge (0) to the contact law (1).
    `scale` holds the magnitudes of `(e_s, e_phi, alpha, z, V)` and `pressure_scale`
    that of `P0`; the unknowns are divided by them, and they are held fixed
    (not differentiated) during a solve. `prestretch` is the equibiaxial pre-stretch
    (1: none); the strains are measured from the pre-stretched flat state.
    """

    a: Array
    delta: Array
    G: Array
    contact: Array
    theta: Array
    scale: Array
    pressure_scale: Array
    prestretch: Array

    def at(self, delta=None, G=None, theta=None) -> "Problem":
        return Problem(
            a=self.a,
            delta=self.delta if delta is None else delta,
            G=self.G if G is None else G,
            contact=self.contact,
            theta=self.theta if theta is None else theta,
            scale=self.scale,
            pressure_scale=self.pressure_scale,
            prestretch=self.prestretch,
        )


def taut_material_of(mesh: Mesh, problem: Problem) -> AbstractMaterial:
    """The taut law of `problem`: the mesh's material, pre-stretched."""
    return Prestretched(mesh.material, problem.prestretch)


def material_of(mesh: Mesh, problem: Problem) -> AbstractMaterial:
    """The law of `problem` for pointwise evaluations: the taut law, or with
    `mesh.wrinkling == "relaxed"` its relaxed (tension-field) version."""
    taut = taut_material_of(mesh, problem)
    return Relaxed(taut) if mesh.relaxed else taut


# ---------------------------------------------------------------------------------
# Discretisation.

@functools.cache
def _rk_coefficients():
    """Dormand-Prince 8's Butcher tableau (diffrax's), as `(A, c, b)` NumPy arrays;
    diffrax is imported on first tracing only (a warm start that loads its programs
    never needs it)."""
    import diffrax

    t = diffrax.Dopri8.tableau
    n = len(t.b_sol)
    if t.fsal and float(t.b_sol[-1]) == 0.0:
        n -= 1  # the FSAL stage has zero weight
    a = np.zeros((n, n))
    for i in range(1, n):
        a[i, :i] = np.asarray(t.a_lower[i - 1], dtype=float)[:i]
    c = np.concatenate([[0.0], np.asarray(t.c, dtype=float)])[:n]
    b = np.asarray(t.b_sol, dtype=float)[:n]
    return a, c, b


def rk_step(f, t0, h, y0):
    """One explicit Runge-Kutta step (order 8) of `dy/dt = f(t, y)`, with the state
    on the leading axis of `y0` (`(d, ...)`: every segment of a mesh at once). The
    stages run in a `fori_loop` (the vector field is traced once). The stages' slopes
    are kept per state component (`d` arrays, stage axis first) and combined per
    component: the vector field's stacked output is then only ever sliced, which XLA
    folds away, so each stage is one fused kernel per component sharing the field's
    common terms. Stacked slopes (one `(stages, d, ...)` array) made the field's
    kernels recompute those terms for every component: a residual of 64 lanes at 32
    segments took 3-4x longer (measured 8 ms against 2 ms, its Jacobian 80 against
    20 ms)."""
    rk = _rk_coefficients()
    n = rk[2].shape[0]
    a, c, b = (jnp.asarray(v, jnp.result_type(y0)) for v in rk)
    d = y0.shape[0]

    def stage(i, ks):
        y = jnp.stack([y0[m] + h * jnp.tensordot(a[i], ks[m], axes=1) for m in range(d)])
        k = f(t0 + c[i] * h, y)
        return tuple(ks[m].at[i].set(k[m]) for m in range(d))

    zeros = tuple(jnp.zeros((n,) + y0.shape[1:], y0.dtype) for _ in range(d))
    ks = jax.lax.fori_loop(0, n, stage, zeros)
    return jnp.stack([y0[m] + h * jnp.tensordot(b, ks[m], axes=1) for m in range(d)])


# Switch points located per step and lane (over all of its segments at once); more in
# one step are counted (`Outputs.switch_overflow`) and fail the verification.
MAX_SWITCHES = 4
# Newton steps locating a switch point from the secant guess (quadratic convergence:
# the secant's error ~h^2 is at rounding after two, the third is a margin).
SWITCH_NEWTON = 3


class Switches(eqx.Module):
    """Switch points located by one `switching_step`: mesh coordinates `u` (`(K,)`,
    NaN where unused) and the number of segments whose law switched (`count`, which
    may exceed `K`)."""

    u: Array
    count: Array


def switching_step(field, taut: AbstractMaterial, scale: Array, t0, h, y0: Array):
    """One Runge-Kutta step of every column of `y0` (`(d, N)`, scaled, the strains in
    rows 0 and 1) under the relaxed law, with its switch points located.

    Each column is integrated with the law of its start (taut or wrinkled, `Switched`),
    a smooth law; where the switch function (the taut hoop tension) changes sign over
    the step, the crossing `tau` is found by Newton's method on the step's length (from
    the secant guess), and the column is integrated again as two steps, to the switch
    with the first law and on with the other. The step's order is kept across the kink.
    The crossing's derivative is the implicit one, `dtau = -ds / (ds/dtau)`. At most
    `MAX_SWITCHES` columns per call are located (the first ones); `Switches.count`
    says how many switched. `field(material, u, y)` is `dy/du` of the columns.

    **Returns:** `(y1, Switches)`."""

    def switch(y):
        return taut.tensions_from_strains(y[0] * scale[0], y[1] * scale[1])[1]

    n = y0.shape[-1]
    t0 = jnp.broadcast_to(t0, (n,))
    h = jnp.broadcast_to(h, (n,))
    s0 = switch(y0)
    w0 = s0 < 0.0
    y1 = rk_step(lambda u, y: field(Switched(taut, w0), u, y), t0, h, y0)
    s1 = switch(y1)
    crossed = (s1 < 0.0) != w0
    k = min(MAX_SWITCHES, n)
    idx = jnp.argsort(~crossed, stable=True)[:k]
    hit = crossed[idx]
    tk, hk, yk, wk = t0[idx], h[idx], y0[:, idx], w0[idx]
    s0k, s1k = s0[idx], s1[idx]

    def first(u, y):
        return field(Switched(taut, wk), u, y)

    def second(u, y):
        return field(Switched(taut, ~wk), u, y)

    def slope(y, u):
        _, ds = jax.jvp(switch, (y,), (first(u, y),))
        return jnp.where(ds != 0.0, ds, 1.0)

    tau = jnp.where(hit, hk * s0k / jnp.where(hit, s0k - s1k, 1.0), 0.5 * hk)
    tau = jnp.clip(tau, 0.0, hk)
    # The crossing's value only (its derivative is added below): from inputs without
    # tangents, so that derivatives do not trace through the iteration.
    yk_, tk_, hk_ = jax.lax.stop_gradient((yk, tk, hk))

    def newton(_, tau):
        ym = rk_step(first, tk_, tau, yk_)
        return jnp.clip(tau - switch(ym) / slope(ym, tk_ + tau), 0.0, hk_)

    tau = jax.lax.stop_gradient(jax.lax.fori_loop(0, SWITCH_NEWTON, newton, jax.lax.stop_gradient(tau)))
    ym = rk_step(first, tk, tau, yk)
    sm = switch(ym)
    fm = jax.lax.stop_gradient(first(tk + tau, ym))
    _, ds = jax.jvp(switch, (jax.lax.stop_gradient(ym),), (fm,))
    # Zero in value; in tangent the implicit derivative of the crossing, carried into
    # the state at the switch along `dy/dtau = f`.
    dtau = -(sm - jax.lax.stop_gradient(sm)) / jnp.where(ds != 0.0, ds, 1.0)
    ym = ym + dtau * fm
    y_end = rk_step(second, tk + tau + dtau, hk - tau - dtau, ym)
    y1 = y1.at[:, idx].set(jnp.where(hit, y_end, y1[:, idx]))
    u_switch = jnp.where(hit, tk + tau, jnp.nan)
    return y1, Switches(u=u_switch, count=jnp.sum(crossed.astype(jnp.int32)))


def advance(mesh: Mesh, problem: Problem, field, u0, h, y: Array, steps: int):
    """`steps` Runge-Kutta steps of length `h` from `u0` of the columns `y` (`(d, N)`,
    scaled), with `field(material, u, y)`: the taut law, or with the relaxed law
    switching steps (`switching_step`). **Returns:** `(y, [Switches per step])`."""
    switches = []
    if not mesh.relaxed:
        material = material_of(mesh, problem)
        for i in range(steps):
            y = rk_step(lambda uu, yy: field(material, uu, yy), u0 + i * h, h, y)
        return y, switches
    taut = taut_material_of(mesh, problem)
    for i in range(steps):
        y, sw = switching_step(field, taut, problem.scale, u0 + i * h, h, y)
        switches.append(sw)
    return y, switches


def globals_of(p: Array, problem: Problem):
    """`(P0, rho, R0)` from the scaled globals."""
    P0 = p[0] * problem.pressure_scale
    rho = p[1] * problem.scale[1]
    return P0, rho, problem.a / (1.0 + rho)


def segment_ends(mesh: Mesh, Y: Array, P0, R0, problem: Problem, steps: int | None = None) -> Array:
    """Scaled states at the ends of all segments (`(N, 5)`) from those at their starts
    `Y` (`(N, 5)`), after `steps` (default `mesh.substeps`) steps each. The segments
    are integrated together, the state on the leading axis (`(5, N)`)."""
    steps = mesh.substeps if steps is None else steps
    u = mesh.nodes()
    h = (u[1:] - u[:-1]) / steps
    scale = problem.scale[:, None]


    def field(material, uu, y):
        return rhs_u(uu, y, P0, R0, problem.G, scale, mesh.cluster, material)

    y, _ = advance(mesh, problem, field, u[:-1], h, Y.T, steps)
    return y.T


def split(mesh: Mesh, x: Array) -> tuple[Array, Array]:
    """Scaled node states `(N + 1, 5)` and scaled globals `(2,)`."""
    n = N_STATE * (mesh.n_segments + 1)
    return x[:n].reshape(mesh.n_segments + 1, N_STATE), x[n:]


def tension_under_punch(material: AbstractMaterial, e: Array) -> Array:
    """Equibiaxial tension (/ C) of the flat part under a frictionless punch."""
    return material.tensions_from_strains(e, e)[0]


def edge_rows(mesh: Mesh, y0: Array, p: Array, problem: Problem) -> Array:
    """The 4 residual rows at the punch edge (scaled state `y0`)."""
    sc = problem.scale
    e_s, e_phi, alpha = y0[0] * sc[0], y0[1] * sc[1], y0[2] * sc[2]
    _, rho, _ = globals_of(p, problem)
    theta = problem.theta
    material = material_of(mesh, problem)
    T_s, _ = material.tensions_from_strains(e_s, e_phi)
    # A4, T(rho, rho) - T_s cos(alpha), as a change of T_s plus 2 T_s sin^2(alpha/2):
    # no cancellation where both tensions are ~T0 (a pre-stretch).
    sin_h = jnp.sin(0.5 * alpha)
    corner = material.tension_s_change(e_s, e_phi, rho - e_s, rho - e_phi) + 2.0 * T_s * sin_h**2
    rounded = e_s - rho
    law = jnp.select(
        [problem.contact == STICK, problem.contact == SLIP],
        [rho - (1.0 - theta) * e_s, (1.0 - theta) * rounded + theta * corner],
        rounded,
    )
    return jnp.stack([y0[3] + problem.delta / sc[3], y0[4], (e_phi - rho) / sc[1], law / sc[0]])


def clamp_rows(yN: Array, problem: Problem) -> Array:
    """The 3 residual rows at the clamp: `z = 0`, `lam_phi = 1`, zero volume change."""
    volume = jnp.pi * problem.a**2 * problem.delta / problem.scale[4]
    return jnp.stack([yN[3], yN[1], yN[4] - volume])


def residual(x: Array, args) -> Array:
    """The discrete residual, rows `[edge (4), continuity (5 N), clamp (3)]`; zero at
    the root. `args = (mesh, problem)`."""
    mesh, problem = args
    Y, p = split(mesh, x)
    P0, _, R0 = globals_of(p, problem)
    ends = segment_ends(mesh, Y[:-1], P0, R0, problem)
    return jnp.concatenate(
        [edge_rows(mesh, Y[0], p, problem), (Y[1:] - ends).reshape(-1), clamp_rows(Y[-1], problem)]
    )


# ---------------------------------------------------------------------------------
# Structured linear algebra.


def _householder(M: Array) -> tuple[Array, Array]:
    """Full QR `M = Q R` of a small tall matrix by Householder reflections (unrolled;
    no LAPACK call, which is slow when batched under `vmap` on the CPU)."""
    m, n = M.shape
    rows = jnp.arange(m)
    Q = jnp.eye(m, dtype=M.dtype)
    R = M
    for j in range(min(n, m - 1)):
        x = jnp.where(rows >= j, R[:, j], 0.0)
        norm = jnp.sqrt(x @ x)
        sign = jnp.where(R[j, j] >= 0.0, 1.0, -1.0)
        v = x.at[j].add(sign * norm)
        vv = v @ v
        beta = jnp.where(vv > 0.0, 2.0 / jnp.where(vv > 0.0, vv, 1.0), 0.0)
        R = R - beta * jnp.outer(v, v @ R)
        Q = Q - beta * jnp.outer(Q @ v, v)
    return Q, R


class Factors(eqx.Module):
    """The Jacobian factored by the orthogonal sweep (`factor`)."""

    Q: Array  # (N, 11, 11) orthogonal transform of each step
    U: Array  # (N, 7, 7) upper triangular
    V: Array  # (N, 7, 7)
    Qf: Array  # (7, 7) QR of the final square system
    Rf: Array  # (7, 7)


def blocks_from_jvp(n_segments: int, jvp) -> tuple[Array, ...]:
    """The Jacobian's blocks from 7 products `jvp(v) = J v`.

    A continuity row is `Y_k+1 - end_k(Y_k, p)`, so its block on `Y_k+1` is the
    identity and only `D_k = d cont_k / d Y_k` must be found: one probe per state
    component, set at every node at once (each `end_k` sees only its own `Y_k`), gives
    `e_i + D_k e_i` for every segment, and the edge and clamp rows' columns on `Y_0`
    and `Y_N`; two probes give the global columns."""
    N = n_segments
    n = N_STATE * (N + 1) + N_GLOBAL
    probes = np.zeros((N_STATE + N_GLOBAL, n))
    for i in range(N_STATE):
        probes[i, N_STATE * np.arange(N + 1) + i] = 1.0
    for g in range(N_GLOBAL):
        probes[N_STATE + g, N_STATE * (N + 1) + g] = 1.0
    out = jax.vmap(jvp)(jnp.asarray(probes))  # (7, m)
    node, glob = out[:N_STATE], out[N_STATE:]
    cont = slice(N_LEFT, N_LEFT + N_STATE * N)
    D = node[:, cont].reshape(N_STATE, N, N_STATE).transpose(1, 2, 0) - jnp.eye(N_STATE, dtype=out.dtype)
    E = jnp.broadcast_to(jnp.eye(N_STATE, dtype=out.dtype), D.shape)
    F = glob[:, cont].reshape(N_GLOBAL, N, N_STATE).transpose(1, 2, 0)
    L = jnp.concatenate([node[:, :N_LEFT].T, glob[:, :N_LEFT].T], axis=1)
    R = jnp.concatenate([node[:, -N_RIGHT:].T, glob[:, -N_RIGHT:].T], axis=1)
    return L, D, E, F, R


def jacobian_blocks(f, x: Array, n_segments: int) -> tuple[Array, tuple[Array, ...]]:
    """`f(x)` and the blocks of its Jacobian (`blocks_from_jvp`), each product a
    forward-mode `jvp` (under `vmap`, far cheaper here than `jax.linearize`)."""
    return f(x), blocks_from_jvp(n_segments, lambda v: jax.jvp(f, (x,), (v,))[1])


def factor(L, D, E, F, R) -> Factors:
    """Factor the Jacobian by a sweep of orthogonal transforms from the punch to the
    clamp: at each segment the 4 rows carried on `z_k` and the segment's 5 continuity
    rows (and 2 rows `p_k+1 = p_k` that carry the globals along) are triangularised in
    `z_k`, leaving 4 rows on `z_k+1` for the next segment."""
    eye_g = jnp.eye(N_GLOBAL, dtype=D.dtype)
    zeros_gs = jnp.zeros((N_GLOBAL, N_STATE), D.dtype)
    lower = jnp.concatenate([zeros_gs, -eye_g], axis=1)
    upper = jnp.concatenate([zeros_gs, eye_g], axis=1)

    def step(S, blk):
        Dk, Ek, Fk = blk
        left = jnp.concatenate([S, jnp.concatenate([Dk, Fk], axis=1), lower], axis=0)
        right = jnp.concatenate(
            [jnp.zeros((N_LEFT, BLOCK), D.dtype), jnp.concatenate([Ek, jnp.zeros((N_STATE, N_GLOBAL), D.dtype)], axis=1), upper],
            axis=0,
        )
        Q, Rk = _householder(left)
        QtR = Q.T @ right
        return QtR[BLOCK:], (Q, Rk[:BLOCK], QtR[:BLOCK])

    SN, (Q, U, V) = jax.lax.scan(step, L, (D, E, F))
    Qf, Rf = _householder(jnp.concatenate([SN, R], axis=0))
    return Factors(Q=Q, U=U, V=V, Qf=Qf, Rf=Rf)


def _upper_solve(U, b):
    return jsl.solve_triangular(U, b, lower=False)


def solve_factored(f: Factors, r: Array) -> Array:
    """`J^-1 r` (`r` in the residual's row layout; result in the unknowns' layout)."""
    N = f.Q.shape[0]
    rl, rc, rr = r[:N_LEFT], r[N_LEFT : N_LEFT + N_STATE * N].reshape(N, N_STATE), r[-N_RIGHT:]
    pad = jnp.zeros(N_GLOBAL, r.dtype)

    def forward(s, inp):
        Qk, rck = inp
        q = Qk.T @ jnp.concatenate([s, rck, pad])
        return q[BLOCK:], q[:BLOCK]

    sN, v = jax.lax.scan(forward, rl, (f.Q, rc))
    zN = _upper_solve(f.Rf, f.Qf.T @ jnp.concatenate([sN, rr]))

    def backward(z, inp):
        Uk, Vk, vk = inp
        zk = _upper_solve(Uk, vk - Vk @ z)
        return zk, zk

    _, Z = jax.lax.scan(backward, zN, (f.U, f.V, v), reverse=True)
    return jnp.concatenate([Z[:, :N_STATE].reshape(-1), zN])


def solve_factored_transpose(f: Factors, b: Array) -> Array:
    """`J^-T b` (`b` in the unknowns' layout; result in the residual's row layout)."""
    N = f.Q.shape[0]
    bY = b[: N_STATE * (N + 1)].reshape(N + 1, N_STATE)
    bp = b[N_STATE * (N + 1) :]
    c = jnp.concatenate([bY, jnp.zeros((N + 1, N_GLOBAL), b.dtype)], axis=1)
    c = c.at[N, N_STATE:].set(bp)

    def forward(g_prev_term, inp):
        Uk, Vk, ck = inp
        gk = jsl.solve_triangular(Uk, ck - g_prev_term, lower=False, trans="T")
        return Vk.T @ gk, gk

    last_term, g = jax.lax.scan(forward, jnp.zeros(BLOCK, b.dtype), (f.U, f.V, c[:N]))
    # Final system: (Qf Rf)^T gN = c_N - V_{N-1}^T g_{N-1}.
    gN = f.Qf @ jsl.solve_triangular(f.Rf, c[N] - last_term, lower=False, trans="T")

    def backward(carried, inp):
        Qk, gk = inp
        w = Qk @ jnp.concatenate([gk, carried])
        return w[:N_LEFT], w[N_LEFT : N_LEFT + N_STATE]

    w_left, w_cont = jax.lax.scan(backward, gN[:N_LEFT], (f.Q, g), reverse=True)
    return jnp.concatenate([w_left, w_cont.reshape(-1), gN[N_LEFT:]])


# ---------------------------------------------------------------------------------
# Damped Newton.


def _rms(v: Array) -> Array:
    return jnp.sqrt(jnp.mean(v**2))


class Step(eqx.Module):
    """What one damped Newton step did."""

    size: Array  # rms of the full correction
    damping: Array  # the damping factor accepted (or the previous one, if none was)
    evaluations: Array  # residual evaluations
    converged: Array
    failed: Array
    contracted: Array  # a full step whose simplified correction shrank enough for a chord step
    residual: Array  # the residual at the new iterate (unless converged: it is one correction on)


def any_lane(flag: Array, lane_axis: str | tuple[str, ...] | None) -> Array:
    """`flag` of one lane, or whether any lane of the named `vmap` axis (or axes) has it (the same
    for every lane: a `lax.cond` on it stays a branch instead of both branches' select)."""
    if lane_axis is None:
        return flag
    return jax.lax.psum(flag.astype(jnp.int32), lane_axis) > 0


# Chord steps: a Newton step reuses the previous step's factored Jacobian when that step
# was a full one whose simplified correction contracted by at least this factor
# (`|dbar| <= CHORD_CONTRACTION |dy|`); the chord iteration then converges linearly at
# about that rate, each step one residual instead of a Jacobian (~9 residuals).
CHORD_CONTRACTION = 0.1


def linearise(f, y, n_segments: int, factors: Factors, reuse: Array, active: Array, lane_axis: str | None = None,
              fy: Array | None = None, known: Array | None = None):
    """`f(y)` and the factored Jacobian for a Newton step from `y`: the given `factors`
    where `reuse` (a chord step), else the Jacobian at `y`; `f(y)` is `fy` where `known`
    (the last step's trial residual). Each is computed when any `active` lane of the
    batch (`lane_axis`, see `any_lane`) needs it, and only then.

    **Returns:** `(f(y), factors, fresh)`, `fresh` whether the factors are at `y`."""
    if fy is None:
        fy = f(y)
    else:
        fy = jax.lax.cond(any_lane(~known & active, lane_axis), lambda _: jnp.where(known, fy, f(y)),
                          lambda _: fy, None)
    need = ~reuse

    def at_y(_):
        return factor(*jacobian_blocks(f, y, n_segments)[1])

    new = jax.lax.cond(any_lane(need & active, lane_axis), at_y, lambda _: factors, None)
    factors = jax.tree_util.tree_map(lambda n, o: jnp.where(need, n, o), new, factors)
    return fy, factors, need


def _zero_factors(mesh: Mesh, problem: Problem, x: Array) -> Factors:
    """Zeros of the factors' shapes, derived from `x` (batched as it is)."""
    f = lambda v: residual(v, (mesh, problem))  # noqa: E731
    shapes = jax.eval_shape(lambda v: factor(*jacobian_blocks(f, v, mesh.n_segments)[1]), x)
    z = jnp.zeros_like(x[0])
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype) + z, shapes)


def damped_step(f, y, damping, atol, n_segments: int, min_damping: float = 1.0 / 256.0, trials: int = 5,
                keep_factors: bool = False, linear: tuple | None = None):
    """One Newton step on `f` from `y`, damped by the natural monotonicity test.

    The Jacobian is linearised and factored once (`blocks_from_jvp`, `factor`), or given
    with `f(y)` as `linear = (f(y), factors)` (`linearise`); trial
    points `y - lam dy` start from `lam = min(1, 4 * damping)` and are accepted when
    the simplified correction `J^-1 f(trial)` is below `(1 - lam/4) |dy|` (rms), with
    `lam` quartered otherwise. Converged when a full step's simplified correction is
    below `atol`; the simplified correction is then applied too.

    **Returns:** `(new_y, Step)`, and the Jacobian's `Factors` at `y` with `keep_factors`."""
    if linear is None:
        fy, blocks = jacobian_blocks(f, y, n_segments)
        factors = factor(*blocks)
    else:
        fy, factors = linear
    dy = solve_factored(factors, fy)
    size = _rms(dy)
    finite = jnp.isfinite(size)
    lam0 = jnp.minimum(1.0, 4.0 * damping)

    def trial_cond(c):
        lam, _, _, _, _, ok, i = c
        return ~ok & (i < trials) & (lam >= min_damping) & finite

    def trial_body(c):
        lam, _, _, _, _, _, i = c
        trial = y - lam * dy
        f_trial = f(trial)
        dbar = solve_factored(factors, f_trial)
        sbar = _rms(dbar)
        ok = jnp.isfinite(sbar) & (sbar <= (1.0 - 0.25 * lam) * size)
        return jnp.where(ok, lam, lam / 4.0), trial, f_trial, dbar, sbar, ok, i + 1

    init = (lam0, y, fy, jnp.zeros_like(y), size * jnp.inf, ~finite & finite, jnp.zeros_like(size, dtype=jnp.int32))
    lam, trial, f_trial, dbar, sbar, ok, n_trials = jax.lax.while_loop(trial_cond, trial_body, init)
    converged = ok & (lam == 1.0) & (sbar <= atol)
    already = finite & (size <= 0.01 * atol)
    new_y = jnp.where(converged, trial - dbar, jnp.where(ok, trial, y))
    step = Step(
        size=size,
        damping=jnp.where(ok, lam, damping),
        evaluations=1 + n_trials,
        converged=converged | already,
        failed=~ok & ~already,
        contracted=ok & (lam == 1.0) & (sbar <= CHORD_CONTRACTION * size),
        residual=jnp.where(ok, f_trial, fy),
    )
    return (new_y, step, factors) if keep_factors else (new_y, step)


def newton(mesh: Mesh, problem: Problem, x0: Array, tol, max_steps: int, differentiable: bool = False,
           lane_axis: str | None = None):
    """Damped Newton on `residual` from `x0`: `(root, converged, evaluations)`.

    With `differentiable`, through `optx.root_find` with `_rootfind.DampedNewton`, so that the
    root carries the implicit derivative with respect to `problem` (`ImplicitAdjoint`
    with `BlockSolver`, at the root); otherwise the same steps in a plain loop, with
    chord steps (`linearise`; `lane_axis` the batch's `vmap` axis, if named), `max_steps`
    counting Jacobians."""
    if differentiable:
        from ._rootfind import root_find

        return root_find(mesh, problem, x0, tol, max_steps)

    def f(v):
        return residual(v, (mesh, problem))

    def running(c):
        return ~c[2] & ~c[3] & (c[5] < max_steps)

    def body(c):
        x, damping, _, _, evals, i, factors, reuse, fx, known = c
        fx, factors, fresh = linearise(f, x, mesh.n_segments, factors, reuse, running(c), lane_axis, fx, known)
        x, step = damped_step(f, x, damping, tol, mesh.n_segments, linear=(fx, factors))
        # A chord step that finds no acceptable damping is taken again with the Jacobian.
        failed = step.failed & fresh
        reuse = step.contracted & ~step.converged
        evals = evals + step.evaluations - known.astype(evals.dtype)
        return (x, step.damping, step.converged, failed, evals, i + fresh.astype(i.dtype), factors, reuse,
                step.residual, ~step.converged)

    zero = jnp.zeros_like(x0[0], dtype=jnp.int32)
    no = zero.astype(bool)
    init = (x0, jnp.ones_like(x0[0]), no, no, zero, zero, _zero_factors(mesh, problem, x0), no, jnp.zeros_like(x0),
            no)
    x, _, converged, _, evals, *_ = jax.lax.while_loop(running, body, init)
    return x, converged & jnp.all(jnp.isfinite(x)), evals


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def root_at(mesh: Mesh, problem: Problem, x: Array) -> Array:
    """The converged root `x` of `problem`, carrying the implicit derivative
    `dx = -J^-1 (dR/dproblem) dproblem` (the Jacobian at `x`, factored by the block
    sweep), whatever path found it. The same derivative as `newton(...,
    differentiable=True)` (optimistix's `ImplicitAdjoint` with `BlockSolver`), without
    lineax's runtime check, whose host callback would keep the program out of the
    persistent compilation cache."""
    return x


@root_at.defjvp
def _root_at_jvp(mesh, primals, tangents):
    problem, x = primals
    d_problem, _ = tangents
    _, d_residual = jax.jvp(lambda p: residual(x, (mesh, p)), (problem,), (d_problem,))
    _, blocks = jacobian_blocks(lambda v: residual(v, (mesh, problem)), x, mesh.n_segments)
    factors = factor(*blocks)
    return x, -solve_factored(factors, d_residual)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def root_with_factors(mesh: Mesh, problem: Problem, x: Array, factors: Factors) -> Array:
    """`root_at` with the Jacobian's `factors` given: those of the last Newton step
    (`continue_to_target(..., keep_factors=True)`), taken at the iterate before the
    root. That step ended with a simplified correction below `tol`, so the iterate was
    within about `sqrt(tol)` of the root (Newton's quadratic convergence; ~3e-6 in the
    scaled unknowns at the fit's `tol` of 1e-11), and so is the derivative's relative
    error; it costs no Jacobian of its own. For the fit's model, whose Jacobian steers
    Levenberg-Marquardt and gives the standard errors (the root itself stays
    `tol`-exact)."""
    del factors
    return x


@root_with_factors.defjvp
def _root_with_factors_jvp(mesh, primals, tangents):
    problem, x, factors = primals
    d_problem = tangents[0]
    _, d_residual = jax.jvp(lambda p: residual(x, (mesh, p)), (problem,), (d_problem,))
    return x, -solve_factored(factors, d_residual)


# ---------------------------------------------------------------------------------
# Cold start.


def cold_start(mesh: Mesh, a, delta, G, contact, theta, refined: bool, prestretch=1.0):
    """Guessed node states (physical, `(N + 1, 5)`), `P0`, `rho` and whether the lane has a
    thin gravity layer (more than `THIN_LAYER_DECAY` decay lengths in `Re - a`).

    The profile is the membrane under uniform tension on the liquid
    (`_guess.profile_guess`); `refined` adds the in-plane displacement and a
    variable tension (`_guess.refine_profile`), far closer at large depth. Unrefined,
    material points move vertically (`lam_s = 1 / cos(alpha)`), except in a thin
    gravity layer, where the strains are the uniform ones of the guess's tension.
    With a pre-stretch the guess's tension starts from the pre-stretch's, `T0`.
    Not differentiated."""
    from ._guess import profile_guess, refine_profile

    a, delta, G, theta, prestretch = jax.lax.stop_gradient((a, delta, G, theta, prestretch))
    material = Prestretched(mesh.material, prestretch)
    zero = jnp.zeros_like(a)
    T0 = tension_under_punch(material, zero)
    N = mesh.n_segments
    per_segment = max(2, -(-GUESS_POINTS // N))
    u = jnp.linspace(0.0, 1.0, N * per_segment + 1)
    g, _ = mesh_map(u, mesh.cluster)
    R = a + (1.0 - a) * g
    z, dz, e_mean, T_guess, P0 = profile_guess(R[None], a, delta, G, T0)
    z, dz, e_mean, T_guess, P0 = z[0], dz[0], e_mean[0], T_guess[0], P0[0]
    free = jnp.where(contact == STICK, 1.0 - theta, 1.0)
    thin = jnp.sqrt(G / T_guess) * (1.0 - a) > THIN_LAYER_DECAY
    if refined:
        edge_law = jnp.where(contact == STICK, theta, 0.0)
        e_s, e_phi, alpha, z, P0 = refine_profile(R, z, a, delta, G, edge_law, material)
    else:
        alpha = jnp.arctan(dz)
        e_s = jnp.sqrt(1.0 + dz**2) - 1.0
        e_phi0 = free * e_mean
        _, stiffness, _ = material.tension_s_derivatives_from_strains(zero, zero)
        e_layer = (T_guess - T0) / stiffness
        e_s = jnp.where(thin, jnp.full_like(e_s, e_layer), e_s)
        e_phi0 = jnp.where(thin, free * e_layer, e_phi0)
        e_phi = e_phi0 * (1.0 - g)
        e_s = e_s.at[0].set(jnp.where(contact == STICK, e_s[0], jnp.where(thin, e_s[0], e_phi0)))
    r = R * (1.0 + e_phi)
    dr = jnp.gradient(r) / jnp.gradient(R)
    f = 2.0 * jnp.pi * r * z * dr
    V = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (f[1:] + f[:-1]) * jnp.diff(R))])
    nodes = jnp.stack([e_s, e_phi, alpha, z, V], axis=1)[::per_segment]
    return nodes, P0, e_phi[0], thin


# Grid intervals of the guess's finite differences (at least 2 per segment). Measured
# over the stability map's 1650 cases that start on 512 segments or fewer: with 512
# instead of 2048 every result code is the same and the Newton evaluations 7 % more in
# all (the same on the 200 cases of `benchmarks/bench_solve.py`), and a 64-lane chunk
# at 32 segments 25 % faster (the guess's finite differences were a third of it).
GUESS_POINTS = 512


# Beyond this many decay lengths `1/k` in `Re - a` the unrefined guess takes the
# strains of the gravity layer's tension instead of the slope's (see `cold_start`).
THIN_LAYER_DECAY = 20.0


def thin_layer(mesh: Mesh, a, delta, G, prestretch=1.0):
    """Whether the problem (one lane) has a thin gravity layer: `cold_start`'s flag
    from the guess's decay number alone (`_guess.traced_decay_number`, the same tension),
    without the guess's profile."""
    from ._guess import traced_decay_number

    a, delta, G, prestretch = jax.lax.stop_gradient((a, delta, G, prestretch))
    T0 = tension_under_punch(Prestretched(mesh.material, prestretch), jnp.zeros_like(a))
    return traced_decay_number(*(jnp.reshape(v, (1,)) for v in (a, delta, G, T0)))[0] > THIN_LAYER_DECAY


def scales_of(nodes: Array, P0: Array, a, delta) -> tuple[Array, Array]:
    """Fixed magnitudes of the state components and of `P0`, from a guess."""
    tiny = 1e-300
    e = jnp.maximum(jnp.max(jnp.abs(nodes[:, :2])), tiny)
    alpha = jnp.maximum(jnp.max(jnp.abs(nodes[:, 2])), tiny)
    state = jnp.stack([e, e, alpha, delta, jnp.pi * a**2 * delta])
    return jax.lax.stop_gradient(state), jax.lax.stop_gradient(jnp.maximum(jnp.abs(P0), alpha**3))


def pack(nodes: Array, P0: Array, rho: Array, problem: Problem) -> Array:
    """Scaled unknowns from physical node states, `P0` and `rho`."""
    return jnp.concatenate(
        [(nodes / problem.scale).reshape(-1), jnp.stack([P0 / problem.pressure_scale, rho / problem.scale[1]])]
    )


# ---------------------------------------------------------------------------------
# Continuation.


class Budget(eqx.Module):
    """Work limits and tolerances of the continuation (static; see docs/numerics.md).

    - `newton_steps`: Jacobians per solve (the direct attempt, the easy problem and
      each corrector on the path; chord steps between them do not count).
    - `max_steps`: continuation steps (corrector solves), attempts included.
    - `first_step`, `min_step`: the path step after the start, and the smallest one.
    - `path_tol`: Newton tolerance at intermediate points of the path.
    """

    newton_steps: int = eqx.field(static=True, default=32)
    max_steps: int = eqx.field(static=True, default=160)  # correctors
    first_step: float = eqx.field(static=True, default=0.25)
    min_step: float = eqx.field(static=True, default=1e-3)
    path_tol: float = eqx.field(static=True, default=1e-7)


_RUNNING, _DONE, _FAILED = 0, 1, 2
_DIRECT, _THIN, _START, _PATH = 0, 1, 2, 3


# The easy problem's depth / Re: deeper targets are reached along their loading path
# (a fold on the way is found there, where the edge angle reaches pi/2). At most
# `EASY_DEPTH_PER_RADIUS` punch radii: under a small punch the rounded edge's membrane
# slides off and steepens much faster than the stuck one (measured, a/Re = 0.02,
# pre-stretch 1.3-1.5: edge angle 0.84-0.88 rad at d = 2.5 a, folded at d = 4 a, where
# the stuck membrane's is 0.93).
EASY_DEPTH = 0.08
EASY_DEPTH_PER_RADIUS = 1.0


def path_problem(target: Problem, s, delta_start):
    """The problem at `s` in [0, 1] on the path from the easy problem (rounded edge, no
    gravity, depth `delta_start`) to `target`. First leg: the edge law blends linearly
    and `G` grows like `t^2` (so that the decay number `k (Re - a)` grows linearly);
    second leg (when `delta_start` is shallower than the target): the depth grows
    linearly to the target's, at the target's law and gravity."""
    two_legs = delta_start < target.delta
    s1 = jnp.where(two_legs, 0.5, 1.0)
    t1 = jnp.clip(s / s1, 0.0, 1.0)
    t2 = jnp.where(two_legs, jnp.clip((s - s1) / (1.0 - s1), 0.0, 1.0), 0.0)
    delta = jnp.where(two_legs, delta_start + (target.delta - delta_start) * t2, target.delta)
    return target.at(delta=delta, G=target.G * t1**2, theta=target.theta * t1)


class Continuation(eqx.Module):
    it: Array  # the Newton iterate of the current corrector
    s_try: Array  # where on the path the current corrector solves
    damping: Array
    iterations: Array  # Newton iterations of the current corrector
    x: Array  # the last accepted root and where it lies on the path
    s: Array
    x_prev: Array  # the one before (secant predictor)
    s_prev: Array
    have_prev: Array
    ds: Array
    mode: Array
    status: Array
    evaluations: Array
    steps: Array  # correctors finished
    max_alpha: Array
    factors: Factors  # the last Newton step's factored Jacobian
    reuse: Array  # whether the next Newton step reuses them (a chord step)
    residual: Array  # the residual at `it`, where `known`
    known: Array


def continue_to_target(
    mesh: Mesh, target: Problem, x_direct: Array, thin: Array, delta_start, tol, budget: Budget,
    keep_factors: bool = False, lane_axis: str | None = None,
):
    """Predictor-corrector continuation from the easy problem to `target`.

    First a direct attempt on the target from `x_direct`; if it fails and the target has
    a thin gravity layer (more than `THIN_LAYER_DECAY` decay lengths), a second one from
    the unrefined guess, whose strains are the layer's (the refined guess's
    finite-difference profile is poor there); then the easy problem (`unrefined_start`), then
    steps along `path_problem` with a secant predictor, the step
    quartered after a failed corrector and doubled after a quick one (at most 4
    Jacobians). Stops when an accepted state has its edge angle at pi/2 (a fold). One
    flat loop of damped Newton steps (`damped_step`): a lane of a batch never waits
    inside a nested loop. Within a corrector the Jacobian is reused while it
    contracts (chord steps, `linearise`; `lane_axis` names the batch's `vmap` axis, so that
    a step computes Jacobians only when a lane needs one), except with `keep_factors`.
    One lane; not differentiated.

    **Returns:** `(x, status, evaluations, max_alpha)` with status 1 done, 2 failed;
    with `keep_factors` also the `Factors` of the last Newton step's Jacobian (for
    `root_with_factors`).
    """
    N = mesh.n_segments

    def cond(c):
        return (c.status == _RUNNING) & (c.steps < budget.max_steps)

    def body(c):
        problem = path_problem(target, c.s_try, delta_start)
        at_target = c.s_try >= 1.0
        tol_here = jnp.where(at_target, tol, budget.path_tol)
        f = lambda v: residual(v, (mesh, problem))  # noqa: E731
        fy, factors, fresh = linearise(f, c.it, N, c.factors, c.reuse, cond(c), lane_axis, c.residual, c.known)
        x_new, step = damped_step(f, c.it, c.damping, tol_here, N, linear=(fy, factors))
        # Newton iterations count Jacobians; a chord step without an acceptable damping
        # is taken again with the Jacobian.
        iterations = c.iterations + fresh.astype(c.iterations.dtype)
        failed = step.failed & fresh
        ok = step.converged & jnp.all(jnp.isfinite(x_new))
        finished = ok | failed | (iterations >= budget.newton_steps)
        first, start = c.mode == _DIRECT, c.mode == _START
        direct = first | (c.mode == _THIN)
        alpha0 = x_new[2] * target.scale[2]
        folded = ok & (alpha0 >= 0.5 * jnp.pi)
        quick = iterations <= 4
        # Transitions when a corrector finishes.
        failed_direct = jnp.where(first & thin, _THIN, _START)
        mode = jnp.where(direct, jnp.where(ok, c.mode, failed_direct), jnp.where(start & ok, _PATH, c.mode))
        status = jnp.where(folded | (ok & at_target & ~start), _DONE, jnp.where(start & ~ok, _FAILED, _RUNNING))
        accept = ok & ~direct
        ds = jnp.where(start, budget.first_step, jnp.where(ok, jnp.where(quick, 2.0 * c.ds, c.ds), 0.25 * c.ds))
        ds = jnp.where(direct, c.ds, ds)
        status = jnp.where((c.mode == _PATH) & ~ok & (ds < budget.min_step), _FAILED, status)
        x = jnp.where(accept | (direct & ok), x_new, c.x)
        x_prev = jnp.where(accept, c.x, c.x_prev)
        s = jnp.where(accept, c.s_try, c.s)
        s_prev = jnp.where(accept, c.s, c.s_prev)
        have_prev = jnp.where(accept, ~start, c.have_prev)
        # The next corrector's start: the easy problem's guess, or the secant predictor.
        s_next = jnp.where(mode == _START, 0.0, jnp.where(mode == _THIN, 1.0, jnp.minimum(1.0, s + ds)))
        slope = (x - x_prev) / jnp.where(have_prev, s - s_prev, 1.0)
        predicted = x + jnp.where(have_prev, s_next - s, 0.0) * slope
        # The other cold starts are computed when a lane of the batch needs one.
        active, restart = cond(c), finished & (status == _RUNNING)

        def start_for(needed, start):
            none = jnp.zeros_like(c.it)
            return jax.lax.cond(any_lane(needed & active, lane_axis), lambda _: start(), lambda _: none, None)

        cold = (mode == _START) | (mode == _THIN)
        x_cold = start_for(restart & cold, lambda: unrefined_start(mesh, target, mode == _START, delta_start))
        it_next = jnp.where(cold, x_cold, predicted)

        def pick(after, during):
            return jnp.where(finished, after, during)

        out = Continuation(
            it=pick(it_next, x_new),
            s_try=pick(s_next, c.s_try),
            damping=pick(jnp.ones_like(c.damping), step.damping),
            iterations=pick(jnp.zeros_like(iterations), iterations),
            x=pick(x, c.x),
            s=pick(s, c.s),
            x_prev=pick(x_prev, c.x_prev),
            s_prev=pick(s_prev, c.s_prev),
            have_prev=pick(have_prev, c.have_prev),
            ds=pick(ds, c.ds),
            mode=pick(mode, c.mode),
            status=pick(status, c.status),
            evaluations=c.evaluations + step.evaluations - c.known.astype(c.evaluations.dtype),
            steps=c.steps + finished.astype(c.steps.dtype),
            max_alpha=jnp.where(ok, jnp.maximum(c.max_alpha, jnp.abs(alpha0)), c.max_alpha),
            factors=factors,
            reuse=~finished & step.contracted & (not keep_factors),
            residual=step.residual,
            known=~finished & ~step.converged,
        )
        return out

    # Every carry is derived from the (batched) inputs, so that `vmap` batches the loop
    # once instead of re-tracing it until the carry's batching settles.
    z = jnp.zeros_like(x_direct[0])
    zi = z.astype(jnp.int32)
    init = Continuation(
        it=x_direct,
        s_try=z + 1.0,
        damping=z + 1.0,
        iterations=zi,
        x=x_direct,
        s=z,
        x_prev=x_direct,
        s_prev=z,
        have_prev=z > 1.0,
        ds=z + budget.first_step,
        mode=zi + _DIRECT,
        status=zi + _RUNNING,
        evaluations=zi,
        steps=zi,
        max_alpha=z,
        factors=_zero_factors(mesh, target, x_direct),
        reuse=z > 1.0,
        residual=jnp.zeros_like(x_direct),
        known=z > 1.0,
    )
    out = jax.lax.while_loop(cond, body, init)
    status = jnp.where(out.status == _RUNNING, _FAILED, out.status)
    if keep_factors:
        return out.x, status, out.evaluations, out.max_alpha, out.factors
    return out.x, status, out.evaluations, out.max_alpha


def target_problem(mesh: Mesh, a, delta, G, contact, prestretch=1.0):
    """The target problem with its scales, the direct attempt's cold start, the easy
    problem's depth and whether the target has a thin gravity layer (`cold_start`):
    `(target, x_direct, delta_start, thin)`."""
    one = jnp.ones((), jnp.result_type(float))
    nodes, P0, rho, thin = cold_start(mesh, a, delta, G, contact, one, refined=True, prestretch=prestretch)
    scale, pressure_scale = scales_of(nodes, P0, a, delta)
    target = Problem(
        a=a, delta=delta, G=G, contact=contact, theta=one, scale=scale, pressure_scale=pressure_scale,
        prestretch=prestretch,
    )
    x_direct = pack(nodes, P0, rho, target)
    return target, x_direct, easy_depth(a, delta), thin


def easy_depth(a, delta):
    """The easy problem's depth / Re (`EASY_DEPTH`)."""
    return jnp.minimum(jnp.minimum(delta, EASY_DEPTH), EASY_DEPTH_PER_RADIUS * a)


def unrefined_start(mesh: Mesh, target: Problem, easy: Array, delta_start) -> Array:
    """The unrefined cold start (`cold_start`), in the target's scales: where `easy`,
    the easy problem's (rounded edge, no gravity, depth `delta_start`), otherwise the
    target's own (a thin gravity layer's second attempt). One guess serves both, so
    that a program holds one copy of it."""
    on = jnp.where(easy, 0.0, 1.0) * jnp.ones_like(target.theta)
    nodes, P0, rho, _ = cold_start(
        mesh, target.a, jnp.where(easy, delta_start, target.delta), on * target.G, target.contact, on,
        refined=False, prestretch=target.prestretch,
    )
    return pack(nodes, P0, rho, target)


# ---------------------------------------------------------------------------------
# Outputs and the verification pass.


# Switch points reported per lane (a wrinkled zone has two, or one from the edge).
MAX_REPORTED_SWITCHES = 8


class Outputs(eqx.Module):
    """Nondimensional outputs of one lane (forces / (C Re), tensions / C, pressure /
    (C / Re), lengths / Re) and the checks of the verification pass."""

    F: Array
    Fm: Array
    Fp: Array
    P0: Array
    R0: Array
    alpha0: Array
    T_s0: Array
    e_s0: Array
    e_phi0: Array
    min_T_phi: Array
    first_integral_error: Array
    discretisation_error: Array
    max_alpha: Array
    min_T_s: Array
    switch_R: Array  # (MAX_REPORTED_SWITCHES,) R / Re of the law's switch points, sorted, NaN-padded
    n_switches: Array
    switch_overflow: Array  # a step had more switches than it locates
    wrinkled_at_edge: Array


def edge_outputs(mesh: Mesh, problem: Problem, x: Array):
    """`(F, Fm, Fp, P0, R0, alpha0, T_s0, e_s0, e_phi0)` at the punch edge (eqs. 11-12)."""
    Y, p = split(mesh, x)
    P0, rho, R0 = globals_of(p, problem)
    y0 = Y[0] * problem.scale
    T_s0, _ = material_of(mesh, problem).tensions_from_strains(y0[0], y0[1])
    Fm = 2.0 * jnp.pi * problem.a * T_s0 * jnp.sin(y0[2])
    Fp = jnp.pi * problem.a**2 * (P0 + problem.G * problem.delta)
    return Fm + Fp, Fm, Fp, P0, R0, y0[2], T_s0, y0[0], y0[1]


def _augmented_field(mesh: Mesh, problem: Problem, P0, R0):
    """`d/du` of `(y / scale, I)` with `I = int pi G r^2 dz` (the first integral's
    gravity term), as `f(material, u, w)`; `w` is `(6,)` or columns `(6, N)`."""

    def f(material, u, w):
        g, dg = mesh_map(u, mesh.cluster)
        R = R0 + (1.0 - R0) * g
        dR = (1.0 - R0) * dg
        scale = problem.scale
        y = [w[i] * scale[i] for i in range(N_STATE)]
        dy = rhs_R(R, y, P0, problem.G, material)
        r = R * (1.0 + y[1])
        dI = jnp.pi * problem.G * r**2 * dy[3]
        return jnp.stack([dy[i] * (dR / scale[i]) for i in range(N_STATE)] + [dI * dR])

    return f


def _vertical_balance(mesh: Mesh, problem: Problem, P0, R0, u, w):
    """`Q(R) = 2 pi r T_s sin(alpha) + pi p r^2`, `T_phi` and `T_s` at mesh coordinate `u`."""
    g, _ = mesh_map(u, mesh.cluster)
    R = R0 + (1.0 - R0) * g
    y = w[:N_STATE] * problem.scale
    T_s, T_phi = material_of(mesh, problem).tensions_from_strains(y[0], y[1])
    r = R * (1.0 + y[1])
    pressure = P0 - problem.G * y[3]
    return 2.0 * jnp.pi * r * T_s * jnp.sin(y[2]) + jnp.pi * pressure * r**2, T_phi, T_s


def verify(mesh: Mesh, problem: Problem, x: Array) -> tuple[Outputs, Array]:
    """Outputs and checks of a root: each segment is integrated again in two half steps
    (with the gravity term of the first integral), which gives the discretisation
    error (the difference from the single step, scaled, max over segments), the global
    vertical balance `Q + I = F` and `min T_phi` at every node and mid-point.

    **Returns:** `(Outputs, midpoints)`, the mid-point states (scaled, `(N, 5)`) for
    warm-starting a mesh twice as fine."""
    Y, p = split(mesh, x)
    P0, _, R0 = globals_of(p, problem)
    F, Fm, Fp, _, _, alpha0, T_s0, e_s0, e_phi0 = edge_outputs(mesh, problem, x)
    field = _augmented_field(mesh, problem, P0, R0)
    u = mesh.nodes()
    steps = mesh.substeps
    switches = []
    if mesh.relaxed:
        # Every segment at once (columns), each half step locating its switch points.
        hm = 0.5 * (u[1:] - u[:-1])
        w = jnp.concatenate([Y[:-1].T, jnp.zeros((1, mesh.n_segments), Y.dtype)])
        mid, sw1 = advance(mesh, problem, field, u[:-1], hm / steps, w, steps)
        end, sw2 = advance(mesh, problem, field, u[:-1] + hm, hm / steps, mid, steps)
        mid, end, switches = mid.T, end.T, sw1 + sw2
    else:
        material = material_of(mesh, problem)

        def f(uu, w):
            return field(material, uu, w)

        def seg(u0, u1, y0):
            w = jnp.concatenate([y0, jnp.zeros(1, y0.dtype)])
            hm = 0.5 * (u1 - u0)
            h = hm / steps
            for i in range(steps):
                w = rk_step(f, u0 + i * h, h, w)
            mid = w
            for i in range(steps):
                w = rk_step(f, u0 + hm + i * h, h, w)
            return mid, w

        mid, end = jax.vmap(seg)(u[:-1], u[1:], Y[:-1])
    disc = jnp.max(jnp.abs(end[:, :N_STATE] - Y[1:]))
    I_nodes = jnp.concatenate([jnp.zeros(1, x.dtype), jnp.cumsum(end[:, N_STATE])])
    I_mid = I_nodes[:-1] + mid[:, N_STATE]
    Q_nodes, Tp_nodes, Ts_nodes = jax.vmap(lambda uu, w: _vertical_balance(mesh, problem, P0, R0, uu, w))(u, Y)
    u_mid = 0.5 * (u[:-1] + u[1:])
    Q_mid, Tp_mid, Ts_mid = jax.vmap(lambda uu, w: _vertical_balance(mesh, problem, P0, R0, uu, w))(u_mid, mid)
    balance = jnp.concatenate([Q_nodes + I_nodes, Q_mid + I_mid]) - F
    first_integral = jnp.max(jnp.abs(balance)) / jnp.maximum(jnp.abs(F), 1e-300)
    alphas = jnp.concatenate([Y[:, 2], mid[:, 2]]) * problem.scale[2]
    out = Outputs(
        F=F, Fm=Fm, Fp=Fp, P0=P0, R0=R0, alpha0=alpha0, T_s0=T_s0, e_s0=e_s0, e_phi0=e_phi0,
        min_T_phi=jnp.minimum(jnp.min(Tp_nodes), jnp.min(Tp_mid)),
        first_integral_error=first_integral,
        discretisation_error=disc,
        max_alpha=jnp.max(jnp.abs(alphas)),
        min_T_s=jnp.minimum(jnp.min(Ts_nodes), jnp.min(Ts_mid)),
        **_switch_outputs(mesh, problem, R0, Y[0], switches),
    )
    return out, mid[:, :N_STATE]


def _switch_outputs(mesh: Mesh, problem: Problem, R0, y0: Array, switches: list) -> dict:
    """The switch points of the verification pass's half steps as `Outputs` fields."""
    n = MAX_REPORTED_SWITCHES
    zero = jnp.zeros((), jnp.int32)
    if not switches:
        return dict(switch_R=jnp.full(n, jnp.nan), n_switches=zero, switch_overflow=zero > 0, wrinkled_at_edge=zero > 0)
    u_sw = jnp.concatenate([sw.u for sw in switches])
    counts = jnp.stack([sw.count for sw in switches])
    u_sw = jnp.sort(u_sw)  # NaN last
    u_sw = jnp.concatenate([u_sw, jnp.full(n, jnp.nan)])[:n]
    g, _ = mesh_map(jnp.where(jnp.isfinite(u_sw), u_sw, 0.0), mesh.cluster)
    R_sw = jnp.where(jnp.isfinite(u_sw), R0 + (1.0 - R0) * g, jnp.nan)
    taut = taut_material_of(mesh, problem)
    edge_hoop = taut.tensions_from_strains(y0[0] * problem.scale[0], y0[1] * problem.scale[1])[1]
    return dict(
        switch_R=R_sw,
        n_switches=jnp.sum(counts),
        switch_overflow=jnp.any(counts > MAX_SWITCHES),
        wrinkled_at_edge=edge_hoop < 0.0,
    )


def refine_root(mesh: Mesh, x: Array, midpoints: Array) -> Array:
    """The unknowns on the mesh twice as fine (`mesh.refined()`), whose even nodes are
    the coarse nodes and odd nodes the verification pass's mid-points."""
    Y, p = split(mesh, x)
    fine = jnp.zeros((2 * mesh.n_segments + 1, N_STATE), x.dtype)
    fine = fine.at[::2].set(Y).at[1::2].set(midpoints)
    return jnp.concatenate([fine.reshape(-1), p])


def dense_states(mesh: Mesh, problem: Problem, x: Array, per_segment: int):
    """Material radius (`(N per_segment + 1,)`, / Re) and physical states `(..., 5)` on
    a dense grid: `per_segment` equal steps of the mesh coordinate in each segment,
    integrated from the segment's node."""
    Y, p = split(mesh, x)
    P0, _, R0 = globals_of(p, problem)
    u = mesh.nodes()
    if mesh.relaxed:
        # Every segment at once (columns), each step locating its switch points.
        h = (u[1:] - u[:-1]) / per_segment

        def field(material, uu, y):
            return rhs_u(uu, y, P0, R0, problem.G, problem.scale[:, None], mesh.cluster, material)

        def step(y, i):
            y_next, _ = advance(mesh, problem, field, u[:-1] + i * h, h, y, 1)
            return y_next, y

        _, ys = jax.lax.scan(step, Y[:-1].T, jnp.arange(per_segment))  # (per_segment, 5, N)
        ys = ys.transpose(2, 0, 1)
        us = u[:-1, None] + h[:, None] * jnp.arange(per_segment)
    else:
        material = material_of(mesh, problem)

        def f(uu, y):
            return rhs_u(uu, y, P0, R0, problem.G, problem.scale, mesh.cluster, material)

        def seg(u0, u1, y0):
            h = (u1 - u0) / per_segment

            def step(y, i):
                return rk_step(f, u0 + i * h, h, y), y

            _, ys = jax.lax.scan(step, y0, jnp.arange(per_segment))
            return ys, u0 + h * jnp.arange(per_segment)

        ys, us = jax.vmap(seg)(u[:-1], u[1:], Y[:-1])
    ys = jnp.concatenate([ys.reshape(-1, N_STATE), Y[-1:]]) * problem.scale
    us = jnp.concatenate([us.reshape(-1), u[-1:]])
    g, _ = mesh_map(us, mesh.cluster)
    return R0 + (1.0 - R0) * g, ys
