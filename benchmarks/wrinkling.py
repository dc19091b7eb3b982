"""Wrinkling (`wrinkling="relaxed"`, docs/model.md "Wrinkling"): accuracy, where it
matters, and what ignoring it does to a fitted modulus.

Parts (`--part`, default all; each writes `benchmarks/results/wrinkling_<part>.md`):

- `convergence`: the specification's case (E = 1 kPa, h0 = 1 mm, depth 1 mm, a = 5.5 mm,
  Re = 50 mm, stick, water) on fixed meshes of 16-512 segments, relaxed and taut, the
  force's error against SciPy `solve_bvp` with the same law (tests/reference_scipy.py,
  tol 1e-10; the relaxed reference splits the domain at the switch points), and the
  observed order; then `solve`'s own mesh choice at rtol 1e-6 to 1e-11.
- `map`: taut against relaxed force on a grid over the stability map's box (E 1 kPa -
  1 GPa, depth 1 um - 20 mm, h0 0.1 - 3 mm, a/Re 0.02 - 0.5, stick and slip, gravity on
  and off): where they differ by more than 0.1 %, 1 % and 10 %. `--points` sets the E and
  depth values; with one `--minor-points` (default) h0 = 1 mm and a/Re = 0.11, written to
  `wrinkling_map.md`; with more, a/Re takes that many values and, since E and h0 enter
  only as E h0, E spans the box's E h0 range at h0 = 1 mm (100 Pa - 3 GPa), written to
  `wrinkling_map_box.md`.
- `fit`: synthetic relaxed force-depth curves (no noise) fitted with the taut law: the
  bias of E by modulus and depth range.

A few minutes to tens of minutes on the 2-core CPU machine (mostly compilation: the
relaxed programs are separate from the taut ones).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import membrane_jax as mj  # noqa: E402
from membrane_jax._process import release_if_crowded  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
SPEC = dict(E=1e3, h0=1e-3, depth=1e-3, a=5.5e-3, Re=0.05, rho=1000.0, g=9.81)


def _write(name: str, lines: list[str]) -> None:
    path = os.path.join(RESULTS, f"wrinkling_{name}.md")
    with open(path + ".tmp", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    os.replace(path + ".tmp", path)
    print("\n".join(lines))
    print(f"wrote {path}", file=sys.stderr)


def convergence(contact: str = "stick") -> None:
    from reference_scipy import reference_solve

    lines = [f"# Wrinkling: convergence on the specification's case ({contact})", "",
             "E = 1 kPa, h0 = 1 mm, depth 1 mm, a = 5.5 mm, Re = 50 mm, water. Reference: SciPy "
             "`solve_bvp` with the same law, tol 1e-10 (relaxed: domain split at the switch points).", ""]
    refs = {}
    for law in ("taut", "relaxed"):
        t = time.perf_counter()
        r = reference_solve(SPEC["E"], SPEC["h0"], SPEC["depth"], contact, a=SPEC["a"], Re=SPEC["Re"],
                            rho=SPEC["rho"], tol=1e-10, wrinkling=law)
        refs[law] = r["force"]
        lines.append(f"- reference {law}: F = {r['force']:.15g} N (success {r['success']}, "
                     f"{time.perf_counter() - t:.1f} s)")
    lines += ["", "## Fixed meshes", "",
              "| segments | taut error | taut order | relaxed error | relaxed order | relaxed zones |",
              "|---|---|---|---|---|---|"]
    prev = {}
    for N in (16, 32, 64, 128, 256, 512):
        row = [str(N)]
        zones = ""
        for law in ("taut", "relaxed"):
            s = mj.solve(**SPEC, contact=contact, n_segments=N, wrinkling=law, throw=False)
            ok = bool(s.success) or int(s.result) == mj.RESULTS.mesh_too_coarse
            err = abs(float(s.force) / refs[law] - 1.0) if ok else float("nan")
            order = np.log2(prev[law] / err) if law in prev and err > 0 else float("nan")
            prev[law] = err
            row += [f"{err:.2e} ({mj.RESULTS.name(int(s.result))})", f"{order:.1f}"]
            if law == "relaxed":
                z = np.asarray(s.wrinkled_zones)[0] * 1e3
                zones = f"{z[0]:.4f}-{z[1]:.4f} mm"
        lines.append("| " + " | ".join(row + [zones]) + " |")
        print(lines[-1], flush=True)
    lines += ["", "Errors of `solve` with the taut force's meshes are printed even where its own error "
              "estimate asks for a finer mesh (`mesh_too_coarse`); the order is log2 of successive "
              "errors (8 is the design's, until rounding, ~1e-13, is reached).", "",
              "## solve's mesh choice against rtol", "",
              "| rtol | relaxed error | taut error | relaxed time (warm) | taut time (warm) |", "|---|---|---|---|---|"]
    for rtol in (1e-6, 1e-8, 1e-10, 1e-11):
        row = [f"{rtol:g}"]
        times = []
        for law in ("relaxed", "taut"):
            mj.solve(**SPEC, contact=contact, rtol=rtol, wrinkling=law, throw=False)  # compile
            best = float("inf")
            for _ in range(3):
                t = time.perf_counter()
                s = mj.solve(**SPEC, contact=contact, rtol=rtol, wrinkling=law, throw=False)
                s.force.block_until_ready()
                best = min(best, time.perf_counter() - t)
            row.append(f"{abs(float(s.force) / refs[law] - 1.0):.2e}")
            times.append(f"{best * 1e3:.0f} ms")
        lines.append("| " + " | ".join(row + times) + " |")
        print(lines[-1], flush=True)
    _write("convergence", lines)


def grid_map(points: int, minor: int) -> None:
    # E and h0 enter only through C = E h0 / 3 (docs/model.md), so the box's h0 axis is its
    # E axis again: with minor points, h0 stays 1 mm and E spans the box's E h0 = 0.1 N/m
    # (1 kPa x 0.1 mm) to 3e6 N/m (1 GPa x 3 mm), and a/Re is the one further axis.
    E = np.logspace(3, 9, points) if minor == 1 else np.logspace(2, np.log10(3e9), points)
    depth = np.logspace(np.log10(1e-6), np.log10(20e-3), points)
    h0 = np.array([1e-3])
    ratio = np.logspace(np.log10(0.02), np.log10(0.5), minor) if minor > 1 else np.array([0.11])
    Re = 0.05
    g = np.stack(np.meshgrid(E, depth, h0, ratio, indexing="ij"), -1).reshape(-1, 4)
    lines = ["# Wrinkling: taut against relaxed force over the stability map's box", "",
             f"E {E[0]:g}-{E[-1]:g} Pa ({points}) x depth {depth[0]:g}-{depth[-1]:g} m ({points}) x "
             f"h0 {h0[0]:g}-{h0[-1]:g} m ({h0.size}; E h0 {E[0] * h0[0]:g}-{E[-1] * h0[-1]:g} N/m) x "
             f"a/Re {ratio[0]:g}-{ratio[-1]:g} ({ratio.size}), "
             "Re = 50 mm, water or no gravity. `diff` = |F_relaxed / F_taut - 1| over the cases both "
             "solve; `compressive` = the taut solution has T_phi < 0 somewhere.", "",
             "| contact | gravity | cases | both solved | compressive | > 0.1 % | > 1 % | > 10 % | max diff | "
             "relaxed failed (taut solved) | time |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    detail = []
    for contact in ("stick", "slip"):
        for rho in (1000.0, 0.0):
            t = time.perf_counter()
            kw = dict(E=g[:, 0], depth=g[:, 1], h0=g[:, 2], a=g[:, 3] * Re, Re=Re, rho=rho, contact=contact,
                      throw=False)
            taut = mj.solve(**kw)
            relaxed = mj.solve(**kw, wrinkling="relaxed")
            release_if_crowded()
            Ft, Fr = np.asarray(taut.force), np.asarray(relaxed.force)
            both = np.asarray(taut.success) & np.asarray(relaxed.success)
            diff = np.abs(Fr / Ft - 1.0)
            comp = np.asarray(taut.success) & (np.asarray(taut.min_hoop_tension) < 0)
            lost = np.asarray(taut.success) & ~np.asarray(relaxed.success)
            counts = [int(np.sum(both & (diff > c))) for c in (1e-3, 1e-2, 1e-1)]
            mx = float(np.max(diff[both])) if both.any() else float("nan")
            lines.append(f"| {contact} | {'on' if rho else 'off'} | {len(g)} | {int(both.sum())} | "
                         f"{int(comp.sum())} | " + " | ".join(map(str, counts))
                         + f" | {100 * mx:.3g} % | {int(lost.sum())} | {time.perf_counter() - t:.0f} s |")
            print(lines[-1], flush=True)
            for i in np.flatnonzero(lost):
                detail.append(f"- {contact}, rho {rho:g}: E {g[i, 0]:.3g} Pa, d {g[i, 1]:.3g} m, h0 {g[i, 2]:.3g} m, "
                              f"a/Re {g[i, 3]:.3g}: relaxed {mj.RESULTS.name(int(np.asarray(relaxed.result)[i]))}")
            if rho and contact == "stick":
                # By regime: the largest difference per modulus.
                lines_E = ["", f"Largest difference by modulus ({contact}, gravity on):", "",
                           "| E (Pa) | compressive cases | max diff | at depth (m) |", "|---|---|---|---|"]
                for e in E:
                    sel = both & (g[:, 0] == e)
                    k = np.flatnonzero(sel)[np.argmax(diff[sel])] if sel.any() else None
                    lines_E.append(f"| {e:.3g} | {int(np.sum(comp & (g[:, 0] == e)))} | "
                                   + (f"{100 * diff[k]:.3g} % | {g[k, 1]:.3g} |" if k is not None else "n/a | |"))
                if ratio.size > 1:
                    lines_E += ["", f"Largest difference by indenter size ({contact}, gravity on):", "",
                                "| a/Re | compressive cases | cases > 1 % | max diff | at E (Pa), depth (m) |",
                                "|---|---|---|---|---|"]
                    for q in ratio:
                        sel = both & (g[:, 3] == q)
                        k = np.flatnonzero(sel)[np.argmax(diff[sel])] if sel.any() else None
                        lines_E.append(f"| {q:.3g} | {int(np.sum(comp & (g[:, 3] == q)))} | "
                                       f"{int(np.sum(sel & (diff > 1e-2)))} | "
                                       + (f"{100 * diff[k]:.3g} % | {g[k, 0]:.3g}, {g[k, 1]:.3g} |"
                                          if k is not None else "n/a | |"))
                by_E = lines_E
    lines += by_E + (["", "Cases the taut law solves and the relaxed does not:", ""] + detail if detail else [])
    _write("map" if minor == 1 else "map_box", lines)


def fit_bias() -> None:
    depths = {"0.5-10 mm": np.linspace(0.5e-3, 10e-3, 20), "0.2-3 mm": np.linspace(0.2e-3, 3e-3, 15)}
    lines = ["# Wrinkling: the modulus fitted with the taut law to relaxed data", "",
             "Synthetic curves from `solve(..., wrinkling=\"relaxed\")` (no noise; h0 = 1 mm, a = 5.5 mm, "
             "Re = 50 mm, stick, water), fitted by `fit` with the default taut law (noise \"relative\"): the "
             "bias of E.", "",
             "| E true (Pa) | depths | wrinkled points | E fitted taut (Pa) | bias | rms / max F |",
             "|---|---|---|---|---|---|"]
    for name, d in depths.items():
        for E in (1e3, 3e3, 1e4, 3e4, 1e5, 1e6):
            s = mj.solve(E, 1e-3, d, "stick", wrinkling="relaxed", throw=False)
            ok = np.asarray(s.success)
            if not ok.all():
                lines.append(f"| {E:g} | {name} | forward failed at {int((~ok).sum())} points | | | |")
                continue
            F = np.asarray(s.force)
            r = mj.fit(d, F, 1e-3, noise="relative")
            release_if_crowded()  # many programs: stay below the mapping limit
            bias = r.E / E - 1.0 if r.success else float("nan")
            lines.append(f"| {E:g} | {name} | {int(np.sum(np.asarray(s.n_wrinkled_zones) > 0))}/{d.size} | "
                         f"{r.E:.5g} | {100 * bias:+.2f} % | {r.rms / F.max():.1e} |")
            print(lines[-1], flush=True)
    _write("fit", lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("convergence", "map", "fit", "all"), default="all")
    p.add_argument("--points", type=int, default=7, help="E and depth values of the map (default 7)")
    p.add_argument("--minor-points", type=int, default=1,
                   help="h0 and a/Re values of the map (default 1: h0 = 1 mm, a/Re = 0.11)")
    args = p.parse_args(argv)
    if args.part in ("convergence", "all"):
        convergence()
    if args.part in ("fit", "all"):
        fit_bias()
    if args.part in ("map", "all"):
        grid_map(args.points, args.minor_points)
    return 0


if __name__ == "__main__":
    sys.exit(main())
