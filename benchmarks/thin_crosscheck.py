"""Cross-check the thinnest layers the solver claims against SciPy `solve_bvp`.

The stability map's thin gravity layers beyond the old 1024-segment limit were solved
one by one in session 20 (`stability_single.py`, 2048 segments, 34 successes); three
of them had been checked against an independent reference. This script re-solves the
successes listed in `stability_single.py` tables (cold start, the segment count the
solver picks) and solves each with `tests/reference_scipy.py` (`solve_bvp`, tol 1e-9,
4001 initial nodes, as `tests/test_march.py` does at 2048 segments), and writes the
relative errors of the force and `P0`. The tables print inputs to 3 digits: they are
snapped back to the map's grid (`stability_map.axis`). Rows are written as they finish
(a stopped run keeps what it did). Where `solve_bvp` meets only a looser tolerance than
1e-9 (then its numbers are those of its last converged, looser solution), the row shows
the differences from that solution, marked `reference at tol X only`; they are
summarised apart and not counted as compared.

`solve_bvp` runs under a time limit per case (`--ref-timeout`, s): past it the row
says so and the case counts as not compared. `--resume` keeps the rows already in
`--out` and solves only the cases missing there.

Usage:
  python benchmarks/thin_crosscheck.py [--tables MD ...] [--segments 2048] [--limit N]
      [--ref-timeout 600] [--resume] [--out benchmarks/results/thin_crosscheck.md]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, os.path.join(ROOT, "tests"))

import membrane_jax as mj  # noqa: E402

import stability_map  # noqa: E402  (the map's grid: RANGES, RE, axis)
from reference_scipy import reference_solve  # noqa: E402
from stability_retry import name_of  # noqa: E402

RESULTS = os.path.join(ROOT, "benchmarks", "results")
DEFAULT_TABLES = [os.path.join(RESULTS, f"stability_single_session20_{c}.md") for c in ("stick", "slip")]


def _errors(sol, ref) -> tuple[float, float, float, float]:
    """Relative differences of force, P0, membrane force and edge angle."""
    return (
        abs(float(sol.force) / ref["force"] - 1.0),
        abs(float(sol.pressure) / ref["pressure"] - 1.0),
        abs(float(sol.force_membrane) / ref["force_membrane"] - 1.0),
        abs(float(sol.edge_angle) / ref["alpha0"] - 1.0),
    )


def _cells(sol, errs) -> str:
    """The table's five error columns (force, P0, Fm/F, Fm, edge angle)."""
    eF, eP, eM, eA = errs
    return f"{eF:.1e} | {eP:.1e} | {float(sol.force_membrane) / float(sol.force):.1e} | {eM:.1e} | {eA:.1e}"


def snap(value: float, name: str) -> float:
    """The map's grid point nearest `value` (3-digit table inputs; within 1 %)."""
    grid = stability_map.axis(name, 7 if name in ("E", "depth") else 3)
    near = grid[np.argmin(np.abs(np.log(grid / value)))]
    if abs(near / value - 1.0) > 1e-2:
        raise ValueError(f"{name} = {value:g} is not on the map's grid (nearest {near:g})")
    return float(near)


def read_cases(paths, segments):
    cases = []
    for path in paths:
        with open(path) as f:
            for line in f:
                cells = [c.strip() for c in line.strip().strip("|").split("|")]
                if len(cells) < 12 or cells[0] not in ("stick", "slip") or cells[9] != "successful":
                    continue
                if int(cells[6]) not in segments:
                    continue
                cases.append(dict(
                    contact=cells[0], gravity=cells[1] == "on", E=snap(float(cells[2]), "E"),
                    depth=snap(float(cells[3]), "depth"), h0=snap(float(cells[4]), "h0"),
                    ratio=snap(float(cells[5]), "ratio"), segments=int(cells[6]), verdict=cells[-1],
                ))
    return cases


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tables", nargs="+", default=DEFAULT_TABLES)
    parser.add_argument("--segments", nargs="+", type=int, default=[2048])
    parser.add_argument("--limit", type=int, default=None, help="only the first N cases")
    parser.add_argument("--ref-timeout", type=float, default=600.0, help="s per solve_bvp reference")
    parser.add_argument("--resume", action="store_true", help="keep the rows already in --out")
    parser.add_argument("--skip", nargs="+", type=int, default=[], metavar="I",
                        help="leave out these cases (0-based, in the order of the tables)")
    parser.add_argument("--out", default=os.path.join(RESULTS, "thin_crosscheck.md"))
    args = parser.parse_args(argv)
    cases = read_cases(args.tables, set(args.segments))[: args.limit]
    skipped = [cases[i] for i in args.skip]
    cases = [c for i, c in enumerate(cases) if i not in args.skip]
    print(f"{len(cases)} cases", flush=True)
    head = [
        "# Thin gravity layers: membrane_jax against SciPy `solve_bvp`",
        "",
        f"`python benchmarks/thin_crosscheck.py --ref-timeout {args.ref_timeout:g}"
        f"{' --limit ' + str(args.limit) if args.limit else ''}{' --resume' if args.resume else ''}"
        f"{' --skip ' + ' '.join(map(str, args.skip)) if args.skip else ''}`; "
        f"the successes at {', '.join(map(str, args.segments))} segments of "
        + ", ".join(f"`{os.path.relpath(p, ROOT)}`" for p in args.tables)
        + f"; Re = {stability_map.RE} m, rho = {stability_map.RHO} kg/m^3, g = {stability_map.G_ACC} m/s^2. "
        "Reference: `tests/reference_scipy.py`, tol 1e-9, 4001 initial nodes. Times include compilation "
        f"(the first case of each contact law compiles). jax {__import__('jax').__version__}.",
        "",
        "`Fm/F` is the membrane's share of the force (the rest, `pi a^2 (P0 + rho g d)`, is the "
        "liquid's): where it is small the force error says little about the membrane, so the "
        "membrane force `Fm` and the edge angle are compared on their own.",
        "",
        "| contact | E (Pa) | depth (m) | h0 (m) | a/Re | k | segments | outcome | force error | P0 error "
        "| Fm/F | Fm error | edge angle error | membrane_jax (s) | solve_bvp (s) | ref. tol met |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows, errors, loose = [], [], []
    done = set()
    if args.resume and os.path.exists(args.out):
        with open(args.out) as f:
            for line in f:
                cells = [c.strip() for c in line.strip().strip("|").split("|")]
                if len(cells) == 16 and cells[0] in ("stick", "slip"):
                    rows.append(line.rstrip("\n"))
                    done.add(tuple(cells[:5]))
                    if cells[7] == "successful":
                        errors.append(tuple(float(cells[i]) for i in (8, 9, 11, 12)))
                    elif cells[7].startswith("successful (reference at tol"):
                        loose.append(tuple(float(cells[i]) for i in (8, 9, 11, 12)))
        print(f"{len(rows)} rows kept from {args.out}", flush=True)

    def timeout(signum, frame):
        raise TimeoutError

    def write():
        tail = [""]
        if errors:
            eF = np.array([e[0] for e in errors])
            eP = np.array([e[1] for e in errors])
            eM = np.array([e[2] for e in errors])
            eA = np.array([e[3] for e in errors])
            tail.append(f"- {len(errors)} compared (both successful): force error worst {eF.max():.1e}, "
                        f"median {np.median(eF):.1e}; P0 worst {eP.max():.1e}; membrane force Fm worst "
                        f"{eM.max():.1e}, median {np.median(eM):.1e}; edge angle worst {eA.max():.1e}; "
                        f"{int((eF > 1e-8).sum())} above 1e-8 in the force, {int((eM > 1e-8).sum())} in Fm")
        if loose:
            e = np.array(loose)
            tail.append(f"- {len(loose)} against a reference that met only a looser tolerance (column `ref. tol "
                        f"met`; not counted as compared): force error worst {e[:, 0].max():.1e}, P0 worst "
                        f"{e[:, 1].max():.1e}, Fm worst {e[:, 2].max():.1e}, edge angle worst {e[:, 3].max():.1e}")
        tail.append(f"- {len(rows)} of {len(cases)} cases done")
        for c in skipped:
            tail.append(f"- left out (`--skip`): {c['contact']}, E {c['E']:.3g} Pa, depth {c['depth']:.3g} m, "
                        f"h0 {c['h0']:.3g} m, a/Re {c['ratio']:.3g} ({c['verdict']})")
        with open(args.out, "w") as f:
            f.write("\n".join(head + rows + tail) + "\n")

    for c in cases:
        key = (c["contact"], f"{c['E']:.3g}", f"{c['depth']:.3g}", f"{c['h0']:.3g}", f"{c['ratio']:.3g}")
        if key in done:
            continue
        a = c["ratio"] * stability_map.RE
        rho = stability_map.RHO if c["gravity"] else 0.0
        kw = dict(E=c["E"], h0=c["h0"], depth=c["depth"], a=a, Re=stability_map.RE, rho=rho, g=stability_map.G_ACC)
        G = rho * stability_map.G_ACC * stability_map.RE**2 / (c["E"] * c["h0"] / 3.0)
        k = float(mj._guess.decay_number(np.array([c["ratio"]]), np.array([c["depth"] / stability_map.RE]),
                                         np.array([G]))[0])
        segs = int(mj._solve.segments_for(np.array([c["ratio"]]), np.array([c["depth"] / stability_map.RE]),
                                          np.array([G]), c["contact"])[0])
        t0 = time.perf_counter()
        sol = mj.solve(contact=c["contact"], throw=False, **kw)
        ok = bool(sol.success)
        t1 = time.perf_counter()
        signal.signal(signal.SIGALRM, timeout)
        signal.setitimer(signal.ITIMER_REAL, args.ref_timeout)
        try:
            ref = reference_solve(contact=c["contact"], tol=1e-9, n_nodes=4001, **kw)
        except TimeoutError:
            ref = dict(success=False, tol_met=float("nan"), timed_out=True)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        t2 = time.perf_counter()
        outcome = name_of(int(sol.result))
        if ok and ref["success"]:
            errs = _errors(sol, ref)
            errors.append(errs)
            err = _cells(sol, errs)
        elif ok and ref["tol_met"] is not None and np.isfinite(ref["tol_met"]) and not ref.get("folded", False):
            # solve_bvp converged only at a looser tolerance: its numbers are those of that
            # solution; shown, and summarised apart (not counted as compared).
            errs = _errors(sol, ref)
            loose.append(errs)
            err = _cells(sol, errs)
            outcome += f" (reference at tol {ref['tol_met']:.0e} only)"
        else:
            err = "- | - | - | - | -" if ok else "failed | failed | - | - | -"
            if ok:
                outcome += " (solve_bvp past the time limit)" if ref.get("timed_out") else " (no reference)"
        met = "none" if ref["tol_met"] is None else f"{ref['tol_met']:.0e}"
        rows.append(
            f"| {c['contact']} | {c['E']:.3g} | {c['depth']:.3g} | {c['h0']:.3g} | {c['ratio']:.3g} | {k:.0f} | "
            f"{segs} | {outcome} | {err} | {t1 - t0:.1f} | {t2 - t1:.1f} | {met} |"
        )
        print(rows[-1], flush=True)
        write()
    write()
    print(open(args.out).read())
    return 0


if __name__ == "__main__":
    sys.exit(main())
