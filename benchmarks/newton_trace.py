"""Trace a plain damped Newton iteration of the shooting problem, one case, one iterate at a time.

A diagnostic (session 30), not the solver's own iteration (`_shooting.continuation_solve`
is one compiled loop that prints nothing): the same residual, Jacobian factors and
corrections, driven from Python so that every iterate can be looked at. Per iteration it
prints the max-norm of the residual and of the Newton correction (scaled unknowns), where
the largest correction sits (node and state component: 0 e_s, 1 e_phi, 2 alpha, 3 z, 4 V),
the largest correction per component, and each damping trial (natural monotonicity test
on the simplified correction, damping by 4). When a full step gives a non-finite
residual, it lists the segments whose integration overflowed and their start states
(physical: strains, alpha, z / Re, V / Re^3) with the tensions T_s, T_phi (/ C) there.

Start points: `direct` (the direct base problem of the cold start, stage 0: the rounded
edge law with the target's depth and gravity, from the unrefined guess) or `refined`
(the target from the refined guess, stage -1).

Usage:
  python benchmarks/newton_trace.py --contact stick --E 1e3 --h0 1e-4 --depth 1e-6 \
      --a 1e-3 --Re 0.05 --segments 8192 [--start direct] [--iterations 25] \
      [--jacobian-substeps 1]

Session 30 (`benchmarks/results/thin_k5985_session30.md`): the stability map's
k = 5985 case (the values above) stagnates at 8192 segments (overflow in the far field,
R ~ 0.5 Re) and converges in 5 iterations at 16384.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import membrane_jax  # noqa: F401  (float64 on)
import numpy as np
from membrane_jax import _shooting as sh
from membrane_jax import _solve


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--contact", default="stick", choices=["stick", "slip", "rounded"])
    p.add_argument("--E", type=float, default=1e3, help="Young's modulus (Pa)")
    p.add_argument("--h0", type=float, default=1e-4, help="thickness (m)")
    p.add_argument("--depth", type=float, default=1e-6, help="indentation depth (m)")
    p.add_argument("--a", type=float, default=1e-3, help="punch radius (m)")
    p.add_argument("--Re", type=float, default=0.05, help="membrane radius (m)")
    p.add_argument("--rho", type=float, default=1000.0, help="liquid density (kg/m^3)")
    p.add_argument("--g", type=float, default=9.81, help="gravity (m/s^2)")
    p.add_argument("--segments", type=int, default=8192)
    p.add_argument("--start", default="direct", choices=["direct", "refined"])
    p.add_argument("--iterations", type=int, default=25)
    p.add_argument("--jacobian-substeps", type=int, default=1)
    args = p.parse_args(argv)

    C = args.E * args.h0 / 3.0
    G = args.rho * args.g * args.Re**2 / C
    cfg = dataclasses.replace(_solve.make_config(args.contact, args.segments),
                              jacobian_substeps=args.jacobian_substeps)
    params = _solve._params(cfg, jnp.asarray(args.a / args.Re), jnp.asarray(args.depth / args.Re), jnp.asarray(G))
    scales, x_direct, _ = jax.jit(lambda q: sh.cold_start_points(cfg, q))(params)
    if args.start == "direct":
        p_try, x = sh._params_at(cfg, params, 0.0, True), x_direct
    else:
        p_try, x = params, jax.jit(lambda q: sh.refined_start(cfg, q, scales))(params)
    pargs = (cfg, p_try, scales)
    res_factors = jax.jit(lambda v: sh.residual_and_factors(cfg, v, pargs))
    res_ends = jax.jit(lambda v: sh.residual_and_ends(cfg, v, pargs))
    solve_lin = jax.jit(lambda f, r: sh.factor_solve(cfg, f, r))
    nh = cfg.n_head

    def where(v):
        i = int(np.argmax(np.abs(v)))
        if i < nh:
            return f"head[{i}]"
        if i == len(v) - 1:
            return "P0"
        return f"node {(i - nh) // 5 + 1} comp {(i - nh) % 5}"

    def per_component(v):
        body = np.asarray(v[nh:-1]).reshape(-1, 5)
        return (" ".join(f"{np.max(np.abs(body[:, k])):.2e}" for k in range(5))
                + f" head {np.max(np.abs(v[:nh])):.2e} P0 {abs(float(v[-1])):.2e}")

    def physical_states(v, rows):
        _, Y = sh.unpack(cfg, v, p_try, scales)
        Y = np.asarray(Y) * np.asarray(scales.state)
        for j in rows:
            T = cfg.material.tensions_from_strains(jnp.asarray(Y[j, 0]), jnp.asarray(Y[j, 1]))
            print(f"      node {j}: {np.array2string(Y[j], precision=3)} T_s, T_phi {float(T[0]):.3e} {float(T[1]):.3e}")

    print(f"G = {G:.4g}, k (Re - a)/Re = {float(_solve.decay_number(np.array([args.a / args.Re]), np.array([args.depth / args.Re]), np.array([G]))[0]):.0f}; {cfg}")
    print("scales:", np.asarray(scales.state), float(scales.P0), "thin", bool(scales.thin))
    t0 = time.time()
    for it in range(args.iterations):
        r, f = res_factors(x)
        dx = -solve_lin(f, r)
        n = float(jnp.max(jnp.abs(dx)))
        print(f"it {it}: |r| {float(jnp.max(jnp.abs(r))):.2e} |dx| {n:.3e} at {where(dx)}; "
              f"per component {per_component(dx)}; {time.time() - t0:.0f} s", flush=True)
        if not np.isfinite(n):
            print("non-finite correction: stop")
            return 1
        if n < cfg.newton_tol * (1.0 + float(jnp.max(jnp.abs(x)))):
            print(f"converged after {it + 1} iterations")
            return 0
        lam = 1.0
        while lam > 1e-4:
            trial = x + lam * dx
            r_t, end = res_ends(trial)
            n_bar = float(jnp.max(jnp.abs(solve_lin(f, r_t))))
            ok = np.isfinite(n_bar) and n_bar <= (1.0 - lam / 4.0) * n
            print(f"   lam {lam:.3g}: simplified correction {n_bar:.3e} {'accepted' if ok else 'rejected'}")
            if not np.isfinite(n_bar) and lam == 1.0:
                bad = np.nonzero(~np.all(np.isfinite(np.asarray(end)), axis=1))[0]
                print(f"   {len(bad)} segments overflow, first {bad[:5].tolist()}; start states at the trial point:")
                physical_states(trial, bad[:2].tolist())
                print("   and at the current iterate:")
                physical_states(x, bad[:2].tolist())
            if ok:
                break
            lam /= 4.0
        if lam <= 1e-4:
            print("damping below 1e-4: stop")
            return 1
        x = trial
    print("no convergence within --iterations")
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
