"""Cold-start guesses that scale correctly with depth and gravity (NumPy).

The guess profile is the exact small-slope solution of a membrane under a uniform
isotropic tension `T` on the liquid: `T lap(z) - G z = -P0`, i.e.
`z = c0 + c1 K0(k R) + c2 I0(k R)` with `k = sqrt(G / T)` (for `G -> 0`:
`z = c0 + c1 log R + c2 R^2`). The three constants meet `z(R0) = -d`, `z(1) = 0`
and zero volume change (eqs. 4, 7, 10 with `r ~ R`); `T` follows from the mean
stretch that the profile's slope implies, by a short fixed-point iteration. This
reproduces the boundary layers of width `1/k` that soft membranes form near the punch
and the clamp, where a parabola (paper eq. 9) is far off.

`refine_profile` improves it for large deformations (`guess_nodes(..., refined=True)`,
the cold start's first attempt): the in-plane displacement `u` of Föppl–von Kármán
theory for that profile (the membrane is pulled in towards the punch, so the hoop
strain is negative in between and the meridional strain spreads out, where
"material points move vertically" puts all the strain where the slope is), the
neo-Hookean tensions of those strains, and the profile again with that variable
meridional tension, `(1/R) (R T_s z')' - G z = -P0` by finite differences, twice.

The guess is never differentiated (inputs pass through `stop_gradient`). It is
written in `jax.numpy`, so it runs inside the compiled solve (no host callback);
`decay_number` runs it jitted on concrete NumPy inputs.
"""

from __future__ import annotations

import jax
import jax.numpy as np
import numpy as onp

from . import _programs

# Abramowitz & Stegun 9.8.1–9.8.8 (relative error < 2e-7): good enough for a guess.
_I0_SMALL = (1.0, 3.5156229, 3.0899424, 1.2067492, 0.2659732, 0.0360768, 0.0045813)
_I1_SMALL = (0.5, 0.87890594, 0.51498869, 0.15084934, 0.02658733, 0.00301532, 0.00032411)
_I0_LARGE = (0.39894228, 0.01328592, 0.00225319, -0.00157565, 0.00916281, -0.02057706,
             0.02635537, -0.01647633, 0.00392377)  # fmt: skip
_I1_LARGE = (0.39894228, -0.03988024, -0.00362018, 0.00163801, -0.01031555, 0.02282967,
             -0.02895312, 0.01787654, -0.00420059)  # fmt: skip
_K0_SMALL = (-0.57721566, 0.42278420, 0.23069756, 0.03488590, 0.00262698, 0.00010750, 0.00000740)
_K1_SMALL = (1.0, 0.15443144, -0.67278579, -0.18156897, -0.01919402, -0.00110404, -0.00004686)
_K0_LARGE = (1.25331414, -0.07832358, 0.02189568, -0.01062446, 0.00587872, -0.00251540, 0.00053208)
_K1_LARGE = (1.25331414, 0.23498619, -0.03655620, 0.01504268, -0.00780353, 0.00325614, -0.00068245)


def _poly(coeffs, t):
    out = np.zeros_like(t)
    for c in reversed(coeffs):
        out = out * t + c
    return out


def i0e(x):
    """`exp(-x) I0(x)`, x >= 0."""
    xs, xl = np.minimum(x, 3.75), np.maximum(x, 3.75)
    small = _poly(_I0_SMALL, (xs / 3.75) ** 2) * np.exp(-xs)
    large = _poly(_I0_LARGE, 3.75 / xl) / np.sqrt(xl)
    return np.where(x <= 3.75, small, large)


def i1e(x):
    """`exp(-x) I1(x)`, x >= 0."""
    xs, xl = np.minimum(x, 3.75), np.maximum(x, 3.75)
    small = xs * _poly(_I1_SMALL, (xs / 3.75) ** 2) * np.exp(-xs)
    large = _poly(_I1_LARGE, 3.75 / xl) / np.sqrt(xl)
    return np.where(x <= 3.75, small, large)


def k0e(x):
    """`exp(x) K0(x)`, x > 0."""
    xs, xl = np.minimum(x, 2.0), np.maximum(x, 2.0)
    i0 = i0e(xs) * np.exp(xs)
    small = (-np.log(xs / 2.0) * i0 + _poly(_K0_SMALL, (xs / 2.0) ** 2)) * np.exp(xs)
    large = _poly(_K0_LARGE, 2.0 / xl) / np.sqrt(xl)
    return np.where(x <= 2.0, small, large)


def k1e(x):
    """`exp(x) K1(x)`, x > 0."""
    xs, xl = np.minimum(x, 2.0), np.maximum(x, 2.0)
    i1 = i1e(xs) * np.exp(xs)
    small = (np.log(xs / 2.0) * i1 + _poly(_K1_SMALL, (xs / 2.0) ** 2) / xs) * np.exp(xs)
    large = _poly(_K1_LARGE, 2.0 / xl) / np.sqrt(xl)
    return np.where(x <= 2.0, small, large)


def _basis(grid, a, k):
    """Values, slopes and `int_R0^1 R f dR` of the decaying and growing solutions.

    `grid` has shape (B, M) and starts with the columns `R0` (= `a`) and 1, where the
    integrals need the functions (each Bessel function is evaluated once, on the whole
    grid: the program is that much smaller); `a`, `k` have shape (B, 1).
    """
    R = grid
    R0 = grid[:, :1]
    small = k * (1.0 - a) < 1e-2
    k = np.where(small, 1.0, k)
    # G -> 0: log R and R^2.
    f1_0, d1_0 = np.log(R), 1.0 / R
    f2_0, d2_0 = R**2, 2.0 * R
    i1_0 = -0.25 - (R0**2 / 2 * np.log(R0) - R0**2 / 4)
    i2_0 = (1.0 - R0**4) / 4
    # G > 0: K0(kR)/K0(ka) and I0(kR)/I0(k), scaled so nothing overflows.
    x = k * R
    K0, K1, I0, I1 = k0e(x), k1e(x), i0e(x), i1e(x)
    K0_a, K1_a, I1_a = K0[:, :1], K1[:, :1], I1[:, :1]  # at R0 = a
    K1_1, I0_1, I1_1 = K1[:, 1:2], I0[:, 1:2], I1[:, 1:2]  # at R = 1
    e1 = np.exp(-k * (R - a))
    f1_g = K0 / K0_a * e1
    d1_g = -k * K1 / K0_a * e1
    e2 = np.exp(k * (R - 1.0))
    f2_g = I0 / I0_1 * e2
    d2_g = k * I1 / I0_1 * e2
    i1_g = (R0 * K1_a * np.exp(-k * (R0 - a)) - K1_1 * np.exp(-k * (1.0 - a))) / (k * K0_a)
    i2_g = (I1_1 - R0 * I1_a * np.exp(k * (R0 - 1.0))) / (k * I0_1)
    pick = lambda x0, xg: np.where(small, x0, xg)
    return (
        (pick(f1_0, f1_g), pick(d1_0, d1_g), pick(i1_0, i1_g)),
        (pick(f2_0, f2_g), pick(d2_0, d2_g), pick(i2_0, i2_g)),
    )


def _profile(R, R0, a, delta, k):
    """`z`, `dz/dR` on `R` (B, M) and the constants `c` (B, 3) of the guess profile."""
    # One basis evaluation on [R0, 1, R...] (NumPy call overhead dominates here).
    grid = np.concatenate([R0 * np.ones_like(R[:, :1]), np.ones_like(R[:, :1]), R], axis=1)
    (f1, d1, i1), (f2, d2, i2) = _basis(grid, a, k)
    one = np.ones_like(R0)
    A = np.stack(
        [
            np.concatenate([one, f1[:, :1], f2[:, :1]], axis=1),
            np.concatenate([one, f1[:, 1:2], f2[:, 1:2]], axis=1),
            np.concatenate([(1 - R0**2) / 2, i1, i2], axis=1),
        ],
        axis=1,
    )
    b = np.concatenate([-delta, 0.0 * one, a**2 * delta / 2], axis=1)
    c = np.linalg.solve(A, b[..., None])[..., 0]
    z = c[:, :1] + c[:, 1:2] * f1[:, 2:] + c[:, 2:3] * f2[:, 2:]
    return z, c[:, 1:2] * d1[:, 2:] + c[:, 2:3] * d2[:, 2:], c


def profile_guess(R, a, delta, G, T0=0.0, n_fixed_point: int = 8):
    """Guess `(z, dz/dR, mean strain, tension, P0)` on the grid `R` (nondimensional).

    **Arguments:**

    - `R`: increasing grids on [a, 1], shape (B, M) (material radius / Re).
    - `a`, `delta`, `G`: punch radius, depth (both / Re) and gravity number, (B,).
    - `T0`: the tension of the flat membrane (/ C; a pre-stretch's), (B,) or scalar;
      the guess's tension is `T0` plus that of the mean strain.

    **Returns:** profile `z` and slope (B, M), the uniform strain `e`, the tension `T`
    (/ C) and the pressure constant `P0` (/ (C/Re)), each (B,).
    """
    a, delta, G = (np.asarray(v, dtype=np.float64).reshape(-1, 1) for v in (a, delta, G))
    T0 = np.broadcast_to(np.asarray(T0, dtype=np.float64).reshape(-1, 1), a.shape)
    a, delta, G, T0 = jax.lax.stop_gradient((a, delta, G, T0))
    R0 = a

    # The fixed point only needs the mean strain: a coarse grid (clustered at both
    # ends like the shooting mesh) does.
    u = np.linspace(0.0, 1.0, 97)[None, :]
    R_coarse = R0 + (1.0 - R0) * (u - 0.9 * np.sin(2 * np.pi * u) / (2 * np.pi))

    def mean_strain(dz, grid):
        f = 0.5 * dz**2
        return np.sum(0.5 * (f[:, 1:] + f[:, :-1]) * np.diff(grid, axis=1), axis=1, keepdims=True) / (
            1.0 - R0
        )

    _, dz, _ = _profile(R_coarse, R0, a, delta, np.zeros_like(G))
    e = mean_strain(dz, R_coarse)

    # Without gravity the tension does not enter the profile: no fixed point needed.
    def body(_, c):
        e, done = c
        k = np.sqrt(G / (T0 + 5.0 * e))
        _, dz, _ = _profile(R_coarse, R0, a, delta, k)
        e_new = np.where(done, e, np.sqrt(e * mean_strain(dz, R_coarse)))
        return e_new, done | (np.abs(e_new - e) <= 1e-3 * np.abs(e))

    # A fixed number of passes (a guess needs no more than three digits of the mean
    # strain); a fixed-count loop is cheaper to trace and batch than a while loop.
    e, _ = jax.lax.fori_loop(0, n_fixed_point, body, (e, ~(G > 0)))
    T = T0 + 5.0 * e
    k = np.sqrt(G / T)
    z, dz, c = _profile(R, R0, a, delta, k)
    small = k * (1.0 - a) < 1e-2
    # T lap(z) - G z = -P0: P0 = G c0 on the Bessel basis, -4 T c2 on (log R, R^2).
    P0 = np.where(small, -4.0 * T * c[:, 2:3] + G * c[:, :1], G * c[:, :1])
    return z, dz, e[:, 0], T[:, 0], P0[:, 0]


def traced_decay_number(a, delta, G, T0):
    """`k (1 - a)` of the guess (`decay_number`), traceable; 1-D inputs of one shape."""
    R = a[:, None] + (1.0 - a[:, None]) * np.linspace(0.0, 1.0, 2)[None, :]
    _, _, _, T, _ = profile_guess(R, a, delta, G, T0)
    return np.sqrt(G / T) * (1.0 - a)


_decay_number = _programs.persistent(jax.jit(traced_decay_number))


def decay_number(a, delta, G, T0=0.0) -> onp.ndarray:
    """`k (1 - a)` of the guess: how many boundary-layer widths fit in `Re - a`
    (`T0`: the flat membrane's tension / C, a pre-stretch's).

    Concrete (NumPy) inputs of one shape, flattened; computed jitted, in chunks of
    the batched programs' widths (`_programs.chunk_plan`), so that few shapes are
    compiled.
    """
    a, delta, G, T0 = (
        onp.asarray(v, dtype=onp.float64).reshape(-1) for v in onp.broadcast_arrays(a, delta, G, T0)
    )
    parts = [onp.asarray(_decay_number(*chunk))[: stop - start]
             for start, stop, chunk in _programs.padded_chunks(a.size, a, delta, G, T0)]
    return onp.concatenate(parts) if parts else onp.zeros(0)


# ---------------------------------------------------------------------------------
# Refinement: in-plane displacement and a variable-tension profile (one lane, 1-D).


def _trapezoid(f, R):
    return np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(R))


def inplane_strains(R, dz, a, theta):
    """Strains and meridian angle from the in-plane (FvK) displacement of a profile.

    Solves `u'' + u'/R - u/R^2 = -phi' - phi/(2R)`, `phi = z'^2/2` (small-strain
    equilibrium of an incompressible sheet, Poisson ratio 1/2), with `u(1) = 0` and at
    the punch edge `e_phi = (1 - theta) e_s` (`theta = 1`: stick, `u(a) = 0`; `0`:
    slip/rounded, equal strains), by second-order finite differences on `R`.

    **Arguments:** `R` increasing grid on [a, 1], `dz` the slope `dz/dR` there, `a`
    punch radius / Re, `theta` edge-law blend (scalars: one lane).

    **Returns:** `(e_s, e_phi, alpha)` on `R`: `lam - 1` from the exact kinematics
    `lam_s^2 = (1 + u')^2 + z'^2`, `lam_phi = 1 + u/R`, and `tan(alpha) = z'/(1 + u')`.
    """
    phi = 0.5 * dz**2
    rhs = -np.gradient(phi, R) - 0.5 * phi / R
    hm, hp, Ri = R[1:-1] - R[:-2], R[2:] - R[1:-1], R[1:-1]
    s = hm + hp
    free = 1.0 - theta
    h_first = R[1] - R[0]
    one, zero = np.ones(1), np.zeros(1)
    lower = np.concatenate([zero, 2.0 / (hm * s) - 1.0 / (Ri * s), zero])
    diag = np.concatenate([np.reshape(-free / h_first - 1.0 / a, (1,)), -2.0 / (hm * hp) - 1.0 / Ri**2, one])
    upper = np.concatenate([np.reshape(free / h_first, (1,)), 2.0 / (hp * s) + 1.0 / (Ri * s), zero])
    b = np.concatenate([np.reshape(-free * phi[0], (1,)), rhs[1:-1], zero])
    u = jax.lax.linalg.tridiagonal_solve(lower, diag, upper, b[:, None])[:, 0]
    du = np.gradient(u, R)
    q = 2.0 * du + du**2 + dz**2  # lam_s^2 - 1
    return q / (1.0 + np.sqrt(1.0 + q)), u / R, np.arctan2(dz, 1.0 + du)


def variable_tension_profile(R, T, a, delta, G):
    """`(z, P0)`: `(1/R) (R T z')' - G z = -P0` with `z(a) = -delta`, `z(1) = 0` and
    zero volume change `int_a^1 R z dR = a^2 delta / 2` (finite differences on `R`;
    `T` the meridional tension / C on `R`)."""
    hm, hp, Ri = R[1:-1] - R[:-2], R[2:] - R[1:-1], R[1:-1]
    half = 0.5 * (hm + hp)
    RT = R * T
    lo = 0.5 * (RT[1:-1] + RT[:-2]) / (hm * half * Ri)
    up = 0.5 * (RT[2:] + RT[1:-1]) / (hp * half * Ri)
    one, zero = np.ones(1), np.zeros(1)
    diag = np.concatenate([one, -lo - up - G, one])
    lower = np.concatenate([zero, lo, zero])
    upper = np.concatenate([zero, up, zero])
    # z = z_d + P0 z_p: the depth alone, and a unit pressure alone.
    b = np.stack(
        [
            np.concatenate([-np.reshape(delta, (1,)), np.zeros_like(Ri), zero]),
            np.concatenate([zero, -np.ones_like(Ri), zero]),
        ],
        axis=1,
    )
    zz = jax.lax.linalg.tridiagonal_solve(lower, diag, upper, b)
    z_d, z_p = zz[:, 0], zz[:, 1]
    P0 = (a**2 * delta / 2 - _trapezoid(R * z_d, R)) / _trapezoid(R * z_p, R)
    return z_d + P0 * z_p, P0


def refine_profile(R, z, a, delta, G, theta, material, passes: int = 2):
    """The refined guess on `R` from the profile `z` (see the module docstring).

    **Returns:** `(e_s, e_phi, alpha, z, P0)` on `R` (nondimensional; one lane).
    """
    P0 = np.zeros(())
    for _ in range(passes):
        e_s, e_phi, _ = inplane_strains(R, np.gradient(z, R), a, theta)
        # vmap: a generic material's autodiff tensions take scalars
        T, _ = jax.vmap(material.tensions_from_strains)(e_s, e_phi)
        z, P0 = variable_tension_profile(R, np.maximum(T, 1e-3 * np.max(T)), a, delta, G)
    e_s, e_phi, alpha = inplane_strains(R, np.gradient(z, R), a, theta)
    return e_s, e_phi, alpha, z, P0
