"""Work-precision benchmark: run time against the error of the force and of P0.

What it measures. For several diffrax solvers and a ladder of `rtol`, on a fixed set of
representative cases (stick and slip, gravity on, h0 = 1 mm, E 1e5-1e7 Pa, depth 1-12 mm):

- the warm time of a single solve (each stick case alone, best of `--repeats`),
- the warm time per case of a batch (one batched call per contact law, best of repeats),
- the compile time (first call) separately,
- the largest relative error of the force and of `P0` against two tight references:
  membrane_jax itself (dopri8, rtol 1e-13) and SciPy `solve_bvp` at tol 1e-10
  (`tests/reference_scipy.py`, independent collocation); both are reported, and so is
  their mutual disagreement.

SciPy `solve_bvp` at several tolerances on the same cases is the peer, timed in the same
run. The scaling part times a case against the batch size (1, 10, 100, 1000, 10^4; 10^5
with `--big`, meant for an accelerator: ~16 min more on the 2-core CPU) and against the
number of shooting segments (16-128), at the default settings of `membrane_jax.solve`.

Compilation dominates: every distinct (solver, contact, batch shape, segment count)
compiles once per process (~20-60 s on the 2-core CPU machine). The tolerances are traced
values in the compiled programs, so the rtol ladder of one solver shares its programs:
only the first rtol of each solver pays the compile, and the compile columns of the others
show the first call's run. The default solver's ladder runs first, on the programs the
references (same solver, rtol 1e-13) compiled, and the scaling sections (default settings)
reuse its single-case and 4-case programs. kvaerno5 runs on the stick cases only, batched.
The plan is printed with an estimate before anything runs.

How long, on the 2-core CPU machine with nothing else running: the precision part ~5.5
min, the scaling part ~5.5 min (~23 min with `--big`), `--quick` ~2 min.

Where it writes (under `--out`, default `benchmarks/results/`): `work_precision.md`
(tables, machine and versions, the fastest setting that meets 1e-8 on the force),
`work_precision.png` (time against error, log-log, one line per method) and
`work_precision.json` (raw numbers); the scaling part alone writes
`work_precision_scaling.{md,json}`.

Two parts, one command each (`--part`): `precision` (the default: references, the
SciPy peer, the solver/rtol ladder, single and batched) and `scaling` (the references,
SciPy at the reference tolerance for the speed-up, the batch sizes and the segment
counts). `--part all` runs both in one process, sharing the default solver's programs
between them (one compile fewer).

Usage:
  python benchmarks/work_precision.py                  # precision part
  python benchmarks/work_precision.py --part scaling   # scaling part
  python benchmarks/work_precision.py --part all       # both, one process (~10 min)
  python benchmarks/work_precision.py --quick          # smoke run: 2 cases, dopri8 at 1e-10
  options: --solvers ... --rtols ... --implicit-rtols ... --implicit-contacts ...
           --repeats N --batch-sizes ... --big (adds 10^5) --segments ... --out DIR
"""

from __future__ import annotations

import argparse
import datetime
import inspect
import json
import math
import os
import platform
import subprocess
import sys
import time
from importlib import metadata

import jax
import membrane_jax as mj
import numpy as np
from membrane_jax._process import release_if_crowded

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)


def _padded_sizes(n: int) -> set[int]:
    """The chunk widths a batch of `n` cases runs in (the solver's few widths): one
    compiled program per width. Read for the plan's estimate only."""
    from membrane_jax._programs import chunk_plan  # private: the solver's chunk widths

    return {w for _, _, w in chunk_plan(n)}


H0 = 1e-3
RHO, G_ACC = 1000.0, 9.81
CONTACTS = ("stick", "slip")
# (E [Pa], depth [m]): soft/shallow to stiff/deep; each is solved with both contact laws.
CASES = ((1e5, 3e-3), (1e6, 1e-3), (1e6, 6e-3), (1e7, 12e-3))
QUICK_CASES = ((1e6, 6e-3),)
IMPLICIT = ("kvaerno5",)
DEFAULT_SOLVER = inspect.signature(mj.solve).parameters["solver"].default
DEFAULT_RTOL = inspect.signature(mj.solve).parameters["rtol"].default
REF_RTOL = 1e-13
REF_SCIPY_TOL = 1e-10
TARGET = 1e-8
ERR_FLOOR = 1e-16  # zero errors are drawn here on the log axis
# rough compile cost per distinct jit configuration on the 2-core machine (for the plan)
COMPILE_GUESS_S = {"explicit": 25.0, "implicit": 45.0}


# --------------------------------------------------------------------------- helpers
_T0 = time.perf_counter()


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - _T0:7.1f} s] {msg}", flush=True)


def block(out):
    jax.block_until_ready(out.force if hasattr(out, "force") else out)
    return out


def first_call(fn):
    t0 = time.perf_counter()
    out = block(fn())
    return time.perf_counter() - t0, out


def best_of(fn, repeats: int):
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = block(fn())
        times.append(time.perf_counter() - t0)
    return min(times), out


def rel_err(x, ref) -> np.ndarray:
    x, ref = np.asarray(x, dtype=float), np.asarray(ref, dtype=float)
    with np.errstate(all="ignore"):
        return np.abs(x / ref - 1.0)


def max_or_nan(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else float("nan")


def fmt(x, spec=".1e") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)


def version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "-"


def machine_info() -> dict:
    def git(*args):
        try:
            return subprocess.run(
                ["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    dev = jax.devices()[0]
    return {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or "",
        "cores": os.cpu_count(),
        "load_avg_1min_at_start": round(os.getloadavg()[0], 2)
        if hasattr(os, "getloadavg")
        else None,
        "python": platform.python_version(),
        "device": f"{dev.platform} ({getattr(dev, 'device_kind', '')}), "
        f"{jax.device_count()} device(s)",
        **{
            pkg: version(pkg)
            for pkg in (
                "membrane_jax",
                "jax",
                "jaxlib",
                "diffrax",
                "optimistix",
                "equinox",
                "scipy",
                "numpy",
            )
        },
        "git_commit": git("rev-parse", "--short", "HEAD"),
        "membrane_jax_dirty": bool(git("status", "--porcelain", "--", "membrane_jax")),
    }


def machine_lines(info: dict) -> list[str]:
    dirty = ", membrane_jax/ has uncommitted changes" if info["membrane_jax_dirty"] else ""
    return [
        f"- machine: {info['platform']}, {info['machine']} {info['processor']}, "
        f"{info['cores']} cores, load average at start {info['load_avg_1min_at_start']}",
        f"- device: {info['device']}",
        f"- versions: python {info['python']}, membrane_jax {info['membrane_jax']} (git "
        f"{info['git_commit']}{dirty}), "
        f"jax {info['jax']}, jaxlib {info['jaxlib']}, diffrax {info['diffrax']}, optimistix "
        f"{info['optimistix']}, equinox {info['equinox']}, scipy {info['scipy']}, numpy "
        f"{info['numpy']}",
        f"- date: {info['date']}",
    ]


def solve(contact, cases, **kw):
    E = np.array([c[0] for c in cases], dtype=float)
    d = np.array([c[1] for c in cases], dtype=float)
    return mj.solve(E=E, h0=H0, depth=d, contact=contact, rho=RHO, g=G_ACC, throw=False, **kw)


# --------------------------------------------------------------------------- parts
def references(cases, log_):
    """membrane_jax dopri8 rtol 1e-13 and scipy solve_bvp 1e-10 (also the scipy 1e-10 row)."""
    ref = {}
    for contact in CONTACTS:
        t, out = first_call(
            lambda contact=contact: solve(contact, cases, solver="dopri8", rtol=REF_RTOL)
        )
        ref[contact] = dict(
            mj_force=np.asarray(out.force, dtype=float),
            mj_P0=np.asarray(out.pressure, dtype=float),
            mj_ok=np.asarray(out.success),
            mj_compile_s=t,
        )
        log_(
            f"reference membrane_jax dopri8 rtol {REF_RTOL:g}, {contact}: {t:.1f} s "
            "(compile + run), "
            f"success {int(ref[contact]['mj_ok'].sum())}/{len(cases)}"
        )
    return ref


def scipy_peer(cases, tols, repeats, log_):
    from tests.reference_scipy import reference_solve  # test-only dependency (scipy)

    rows = {}
    for tol in tols:
        per = {}
        for contact in CONTACTS:
            F, P, ok, times = [], [], [], []
            for E, d in cases:
                best, r = float("inf"), None
                for _ in range(max(1, repeats)):
                    t0 = time.perf_counter()
                    r = reference_solve(E, H0, d, contact, rho=RHO, g=G_ACC, tol=tol)
                    best = min(best, time.perf_counter() - t0)
                F.append(r["force"])
                P.append(r["pressure"])
                ok.append(bool(r["success"]))
                times.append(best)
            per[contact] = dict(
                force=np.array(F), P0=np.array(P), ok=np.array(ok), times=np.array(times)
            )
        rows[tol] = per
        n_ok = sum(int(per[c]["ok"].sum()) for c in CONTACTS)
        t_case = np.mean(np.concatenate([per[c]["times"] for c in CONTACTS]))
        log_(
            f"scipy solve_bvp tol {tol:g}: {t_case:.3f} s per case, success {n_ok}/{2 * len(cases)}"
        )
    return rows


def errors(force, P0, ok, ref, scipy_ref, contacts=CONTACTS):
    """Max relative errors over successful cases vs both references (per-contact dicts)."""
    eF_mj, eF_sp, eP_mj, eP_sp = [], [], [], []
    for c in contacts:
        good = ok[c] & ref[c]["mj_ok"]
        eF_mj.append(rel_err(force[c], ref[c]["mj_force"])[good])
        eP_mj.append(rel_err(P0[c], ref[c]["mj_P0"])[good])
        good = ok[c] & scipy_ref[c]["ok"]
        eF_sp.append(rel_err(force[c], scipy_ref[c]["force"])[good])
        eP_sp.append(rel_err(P0[c], scipy_ref[c]["P0"])[good])
    cat = np.concatenate
    return dict(
        force_vs_mj=max_or_nan(cat(eF_mj)),
        force_vs_scipy=max_or_nan(cat(eF_sp)),
        P0_vs_mj=max_or_nan(cat(eP_mj)),
        P0_vs_scipy=max_or_nan(cat(eP_sp)),
    )


def method_row(solver, rtol, cases, ref, scipy_ref, repeats, single, log_, contacts=CONTACTS):
    only = "" if tuple(contacts) == CONTACTS else f" ({', '.join(contacts)} only)"
    row = dict(
        method=f"membrane_jax {solver}{only}",
        solver=solver,
        rtol=rtol,
        compile_batch_s={},
        compile_single_s=None,
        single_s=None,
        batch_per_case_s=None,
    )
    force, P0, ok, iters, codes, row["batch_s"] = {}, {}, {}, [], set(), {}
    for contact in contacts:
        fn = lambda contact=contact: solve(contact, cases, solver=solver, rtol=rtol)  # noqa: E731
        row["compile_batch_s"][contact], _ = first_call(fn)
        row["batch_s"][contact], out = best_of(fn, repeats)
        force[contact] = np.asarray(out.force, dtype=float)
        P0[contact] = np.asarray(out.pressure, dtype=float)
        ok[contact] = np.asarray(out.success)
        iters.append(np.asarray(out.iterations))
        codes |= {int(v) for v in np.asarray(out.result).ravel()}
    row["batch_per_case_s"] = sum(row["batch_s"].values()) / (len(contacts) * len(cases))
    row["n_ok"] = int(sum(ok[c].sum() for c in contacts))
    row["n_cases"] = len(contacts) * len(cases)
    row["mean_iterations"] = float(np.mean(np.concatenate(iters)))
    row["codes"] = sorted(codes)
    if single:
        # each stick case alone (batch shape 1: one more compile, shared by the cases)
        times = []
        for i, case in enumerate(cases):
            fn = lambda case=case: solve("stick", [case], solver=solver, rtol=rtol)  # noqa: E731
            if i == 0:
                row["compile_single_s"], _ = first_call(fn)
            t, _ = best_of(fn, repeats)
            times.append(t)
        row["single_s"] = float(np.mean(times))
        row["single_max_s"] = float(np.max(times))
    row.update(errors(force, P0, ok, ref, scipy_ref, contacts))
    row["err"] = max_or_nan([row["force_vs_mj"], row["force_vs_scipy"]])
    log_(
        f"{solver:8s} rtol {rtol:7.0e}: batch {row['batch_per_case_s'] * 1e3:8.2f} ms/case, "
        f"single {fmt(row['single_s'] and row['single_s'] * 1e3, '.2f')} ms, "
        f"force err {fmt(row['force_vs_mj'])} (mj ref) / {fmt(row['force_vs_scipy'])} (scipy), "
        f"P0 err {fmt(row['P0_vs_mj'])} / {fmt(row['P0_vs_scipy'])}, success "
        f"{row['n_ok']}/{row['n_cases']}, "
        f"compile {sum(row['compile_batch_s'].values()) + (row['compile_single_s'] or 0):.0f} s"
    )
    return row


def scipy_rows(peer, ref, scipy_ref):
    rows = []
    for tol, per in peer.items():
        force = {c: per[c]["force"] for c in CONTACTS}
        P0 = {c: per[c]["P0"] for c in CONTACTS}
        ok = {c: per[c]["ok"] for c in CONTACTS}
        row = dict(
            method="scipy solve_bvp",
            solver="solve_bvp",
            rtol=tol,
            single_s=float(np.mean(np.concatenate([per[c]["times"] for c in CONTACTS]))),
            batch_per_case_s=None,
            n_ok=int(sum(ok[c].sum() for c in CONTACTS)),
            n_cases=sum(len(ok[c]) for c in CONTACTS),
        )
        row.update(errors(force, P0, ok, ref, scipy_ref))
        # the tol-1e-10 row is the scipy reference itself: its scipy error is 0 by definition
        row["err"] = max_or_nan([row["force_vs_mj"], row["force_vs_scipy"]])
        rows.append(row)
    return rows


def scaling_batch(sizes, cases, ref, repeats, log_):
    """Default settings of `solve`, stick, gravity on: random cases in the representative
    box; the first lanes are the representative stick cases (their error is reported)."""
    rng = np.random.default_rng(5)
    rows = []
    for n in sizes:
        E = 10 ** rng.uniform(5, 7, n)
        d = rng.uniform(1e-3, 12e-3, n)
        k = min(n, len(cases))
        E[:k] = [c[0] for c in cases[:k]]
        d[:k] = [c[1] for c in cases[:k]]
        fn = lambda E=E, d=d: mj.solve(
            E=E, h0=H0, depth=d, contact="stick", rho=RHO, g=G_ACC, throw=False
        )  # noqa: E731
        first, out = first_call(fn)
        t, out = best_of(fn, 1 if n >= 1000 else repeats)
        ok = np.asarray(out.success)
        err = max_or_nan(rel_err(np.asarray(out.force)[:k], ref["stick"]["mj_force"][:k]))
        rows.append(
            dict(
                n=n,
                first_call_s=first,
                warm_s=t,
                per_case_s=t / n,
                rate=n / t,
                success=float(ok.mean()),
                err_vs_mj=err,
            )
        )
        log_(
            f"batch {n:6d}: first call {first:.1f} s, warm {t:.3f} s = {t / n * 1e3:.2f} ms/case "
            f"({n / t:.1f} cases/s), success {ok.mean():.0%}, force err {fmt(err)}"
        )
    return rows


def scaling_segments(segments, cases, ref, scipy_ref, repeats, log_):
    rows = []
    for N in segments:
        fn = lambda N=N: solve("stick", cases, n_segments=N)  # noqa: E731
        first, _ = first_call(fn)
        t, out = best_of(fn, repeats)
        ok = np.asarray(out.success)
        e_mj = max_or_nan(rel_err(out.force, ref["stick"]["mj_force"])[ok])
        e_sp = max_or_nan(
            rel_err(out.force, scipy_ref["stick"]["force"])[ok & scipy_ref["stick"]["ok"]]
        )
        rows.append(
            dict(
                n_segments=N,
                first_call_s=first,
                per_case_s=t / len(cases),
                success=f"{int(ok.sum())}/{len(cases)}",
                err_vs_mj=e_mj,
                err_vs_scipy=e_sp,
                mean_iterations=float(np.mean(np.asarray(out.iterations))),
            )
        )
        log_(
            f"n_segments {N:4d}: first call {first:.1f} s, warm {t / len(cases) * 1e3:.2f} "
            "ms/case, "
            f"force err {fmt(e_mj)} (mj ref) / {fmt(e_sp)} (scipy)"
        )
    return rows


# --------------------------------------------------------------------------- output
def fastest(rows, key):
    ok = [
        r
        for r in rows
        if r.get(key) is not None
        and r["n_ok"] == r["n_cases"]
        and math.isfinite(r["err"])
        and r["err"] <= TARGET
    ]
    return min(ok, key=lambda r: r[key]) if ok else None


def describe(r, key):
    if r is None:
        return "none of the measured settings meets it"
    what = "single solve" if key == "single_s" else "batched, per case"
    return (
        f"**{r['method']} at {'rtol' if r['solver'] != 'solve_bvp' else 'tol'} {r['rtol']:g}**: "
        f"{r[key] * 1e3:.2f} ms ({what}), force error {r['err']:.1e}"
    )


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharex=True)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for ax, key, title in (
        (axes[0], "single_s", "single solve (warm)"),
        (axes[1], "batch_per_case_s", "batched, per case (warm)"),
    ):
        for m in methods:
            k = "single_s" if m == "scipy solve_bvp" else key  # scipy: one case at a time
            rs = sorted(
                [r for r in rows if r["method"] == m and r.get(k) is not None],
                key=lambda r: -r["rtol"],
            )
            if not rs:
                continue
            x = [max(r["err"], ERR_FLOOR) if math.isfinite(r["err"]) else np.nan for r in rs]
            y = [r[k] for r in rs]
            style = (
                dict(ls="--", marker="s") if m == "scipy solve_bvp" else dict(ls="-", marker="o")
            )
            ax.loglog(
                x, y, label=m + (" (one case at a time)" if m == "scipy solve_bvp" else ""), **style
            )
            for xi, yi, r in zip(x, y, rs, strict=True):
                if np.isfinite(xi):
                    ax.annotate(
                        f"{r['rtol']:.0e}",
                        (xi, yi),
                        textcoords="offset points",
                        xytext=(3, 3),
                        fontsize=7,
                    )
        ax.axvline(TARGET, color="grey", ls=":", lw=1)
        ax.set_xlabel("max relative force error vs both references (zero drawn at 1e-16)")
        ax.set_ylabel("time per solve (s)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("membrane_jax work-precision (labels: rtol / solve_bvp tol)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def time_against_error(rows, peer_ref) -> list[str]:
    """The ladder's table, the fastest settings that meet `TARGET`, and the default's
    speed-up over SciPy at the references' tolerance (same run)."""
    L = []
    L += [
        "## Time against error",
        "",
        "`single`: each stick case alone, mean of the per-case best times. `batched`: one call per "
        "contact law with all cases, time per case. SciPy solves one case at a time.",
        "",
        "| method | rtol / tol | success | single (ms) | batched (ms/case) | compile batch "
        "/ single (s) "
        "| force err vs mj ref | force err vs scipy ref | P0 err vs mj ref | P0 err vs "
        "scipy ref | iterations |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        comp = ""
        if r["solver"] != "solve_bvp":
            comp = f"{sum(r['compile_batch_s'].values()):.0f} / {fmt(r['compile_single_s'], '.0f')}"
        L.append(
            f"| {r['method']} | {r['rtol']:g} | {r['n_ok']}/{r['n_cases']} | "
            f"{fmt(r['single_s'] and r['single_s'] * 1e3, '.2f')} | "
            f"{fmt(r['batch_per_case_s'] and r['batch_per_case_s'] * 1e3, '.2f')} | {comp} | "
            f"{fmt(r['force_vs_mj'])} | {fmt(r['force_vs_scipy'])} | {fmt(r['P0_vs_mj'])} | "
            f"{fmt(r['P0_vs_scipy'])} | {fmt(r.get('mean_iterations'), '.1f')} |"
        )
    mj_rows = [r for r in rows if r["solver"] != "solve_bvp"]
    sp_rows = [r for r in rows if r["solver"] == "solve_bvp"]
    L += [
        "",
        f"Fastest setting that meets a relative {TARGET:g} on the force (every case successful, "
        "error against both references):",
        "",
        f"- single solve: {describe(fastest(mj_rows, 'single_s'), 'single_s')}",
        f"- batched: {describe(fastest(mj_rows, 'batch_per_case_s'), 'batch_per_case_s')}",
        f"- SciPy peer: {describe(fastest(sp_rows, 'single_s'), 'single_s')}",
        "",
    ]
    t_sp = float(np.mean(np.concatenate([peer_ref[c]["times"] for c in CONTACTS])))
    default = [r for r in mj_rows if r["solver"] == DEFAULT_SOLVER and r["rtol"] == DEFAULT_RTOL]
    if default and default[0]["single_s"]:
        r = default[0]
        L += [
            f"Default ({DEFAULT_SOLVER}, rtol {DEFAULT_RTOL:g}) against solve_bvp at tol "
            f"{REF_SCIPY_TOL:g} ({t_sp:.3f} s per case, same run): {t_sp / r['single_s']:.0f}x "
            f"single, {t_sp / r['batch_per_case_s']:.0f}x batched ({len(r['batch_s'])} calls "
            f"of {r['n_cases'] // len(r['batch_s'])} cases; the scaling part measures large "
            "batches).",
            "",
        ]
    return L


def write_markdown(path, info, args, cases, ref, peer_ref, rows, batch_rows, seg_rows, png, wall):
    L = ["# Work-precision: membrane_jax against SciPy solve_bvp", ""]
    L += machine_lines(info)
    L += [
        f"- command: `python benchmarks/work_precision.py {' '.join(args.argv)}`".rstrip(),
        f"- total wall time: {wall:.0f} s",
        "",
    ]
    L += [
        "Cases: gravity on (rho = 1000 kg/m^3, g = 9.81 m/s^2), h0 = 1 mm, a = 5.5 mm, Re = 50 mm,"
        " each (E, depth) with both contact laws. Errors are relative, the largest over the cases"
        " that succeeded; times are the best of "
        f"{args.repeats} warm repeats after `block_until_ready` (SciPy: best of "
        f"{args.scipy_repeats}"
        " per case), compile time (first call, includes one run) separately. The tolerances"
        " are traced in the compiled programs: the rtol ladder of a solver shares its programs,"
        " so only its first row's first calls compile (the other rows' show one run); the"
        f" default solver ({DEFAULT_SOLVER}) shares them with the references, which run"
        " first, and with the scaling sections"
        + {
            "precision": " (`--part scaling`, not run here).",
            "scaling": " (this run: the scaling part only, the ladder is `--part precision`).",
            "all": " (both parts in this run).",
        }[args.part],
        "",
    ]
    L += [
        "| contact | E (Pa) | depth (mm) | F ref (N) | P0 ref (Pa) | F: mj vs scipy ref | "
        "P0: mj vs scipy ref |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in CONTACTS:
        for i, (E, d) in enumerate(cases):
            L.append(
                f"| {c} | {E:.0e} | {d * 1e3:g} | {ref[c]['mj_force'][i]:.10g} | "
                f"{ref[c]['mj_P0'][i]:.8g} | "
                f"{fmt(float(rel_err(ref[c]['mj_force'][i], peer_ref[c]['force'][i])))} | "
                f"{fmt(float(rel_err(ref[c]['mj_P0'][i], peer_ref[c]['P0'][i])))} |"
            )
    dF = max_or_nan(
        np.concatenate([rel_err(ref[c]["mj_force"], peer_ref[c]["force"]) for c in CONTACTS])
    )
    dP = max_or_nan(np.concatenate([rel_err(ref[c]["mj_P0"], peer_ref[c]["P0"]) for c in CONTACTS]))
    L += [
        "",
        f"The two references (membrane_jax dopri8 rtol {REF_RTOL:g}, SciPy solve_bvp tol "
        f"{REF_SCIPY_TOL:g}) disagree by at most **{fmt(dF)}** on the force and "
        f"**{fmt(dP)}** on P0: "
        "errors below that level are not resolved.",
        "",
    ]
    if rows:
        L += time_against_error(rows, peer_ref)
    if batch_rows:
        L += [
            "## Scaling with the batch size",
            "",
            "Default settings of `solve` (no solver/rtol given), stick, gravity on; random "
            "cases with "
            "E 1e5-1e7 Pa (log-uniform), depth 1-12 mm, the first lanes being the "
            "representative stick "
            "cases (force error over those). Warm = best of "
            f"{args.repeats} (1 for >= 1000 cases).",
            "",
            "| batch size | first call (s) | warm (s) | per case (ms) | cases/s | success "
            "| force err vs mj ref |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in batch_rows:
            L.append(
                f"| {r['n']} | {r['first_call_s']:.1f} | {r['warm_s']:.3f} | "
                f"{r['per_case_s'] * 1e3:.2f} | "
                f"{r['rate']:.1f} | {r['success']:.0%} | {fmt(r['err_vs_mj'])} |"
            )
        best = max(batch_rows, key=lambda r: r["rate"])
        L += [
            "",
            f"Batched throughput on this machine: **{best['rate']:.0f} solves/s** (batch of "
            f"{best['n']}).",
        ]
        t_sp = float(np.mean(np.concatenate([peer_ref[c]["times"] for c in CONTACTS])))
        L.append(
            f"Speed-up per case over solve_bvp (tol {REF_SCIPY_TOL:g}, {t_sp:.3f} s per case, same "
            f"run): {t_sp / best['per_case_s']:.0f}x batched (batch of {best['n']}), "
            f"{t_sp / batch_rows[0]['per_case_s']:.0f}x for a batch of {batch_rows[0]['n']}."
        )
        L.append("")
    if seg_rows:
        L += [
            "## Scaling with the number of shooting segments",
            "",
            "Default solver and rtol, the representative stick cases in one batch, "
            "`n_segments` forced.",
            "",
            "| n_segments | first call (s) | warm per case (ms) | success | force err vs mj ref "
            "| force err vs scipy ref | iterations |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in seg_rows:
            L.append(
                f"| {r['n_segments']} | {r['first_call_s']:.1f} | "
                f"{r['per_case_s'] * 1e3:.2f} | {r['success']} | "
                f"{fmt(r['err_vs_mj'])} | {fmt(r['err_vs_scipy'])} | {r['mean_iterations']:.1f} |"
            )
        L.append("")
    if rows:
        L += [f"![work-precision]({os.path.basename(png)})", ""]
    with open(path, "w") as fh:
        fh.write("\n".join(L))
    return L


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: one case per contact, dopri8 at rtol 1e-10, scipy tol 1e-6, "
        "batch sizes 1 and 2, segments 16 and 32",
    )
    parser.add_argument("--solvers", nargs="+", default=["tsit5", "dopri5", "dopri8", "kvaerno5"])
    parser.add_argument(
        "--rtols",
        nargs="+",
        type=float,
        default=[1e-6, 1e-8, 1e-10, 1e-12],
        help="rtol ladder of the explicit solvers",
    )
    parser.add_argument(
        "--implicit-rtols",
        nargs="+",
        type=float,
        default=[1e-6, 1e-8, 1e-10],
        help="rtol ladder of kvaerno5 (one compile for the ladder, ~45 s per contact law)",
    )
    parser.add_argument(
        "--implicit-contacts",
        nargs="+",
        default=["stick"],
        choices=list(CONTACTS),
        help="contact laws for kvaerno5 (default stick only: each adds a ~45 s compile)",
    )
    parser.add_argument(
        "--implicit-single",
        action="store_true",
        help="also time kvaerno5 single solves (one more compile, ~30 s)",
    )
    parser.add_argument("--scipy-tols", nargs="+", type=float, default=[1e-4, 1e-6, 1e-8, 1e-10])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--scipy-repeats", type=int, default=2)
    parser.add_argument("--batch-sizes", nargs="*", type=int, default=[1, 10, 100, 1000, 10000])
    parser.add_argument("--big", action="store_true", help="add a batch of 100000 to the scaling")
    parser.add_argument("--segments", nargs="*", type=int, default=[16, 32, 64, 128])
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    parser.add_argument(
        "--part",
        choices=["precision", "scaling", "all"],
        default="precision",
        help="precision: the solver/rtol ladder and the SciPy peer (default); scaling: batch "
        "sizes and segment counts; all: both in one process",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the plan and estimate only")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv
    if args.quick:
        args.solvers, args.rtols, args.implicit_rtols = ["dopri8"], [1e-10], []
        args.scipy_tols, args.batch_sizes, args.segments = [1e-6], [1, 2], [16, 32]
        args.repeats, args.scipy_repeats = 2, 1
    if args.big and 100000 not in args.batch_sizes:
        args.batch_sizes.append(100000)
    if args.part == "precision":
        args.batch_sizes, args.segments = [], []
    elif args.part == "scaling":
        # the speed-up is taken against SciPy at the references' tolerance
        args.solvers, args.scipy_tols = [], []
    cases = QUICK_CASES if args.quick else CASES
    os.makedirs(args.out, exist_ok=True)
    stem = "work_precision_quick" if args.quick else "work_precision"
    if args.part == "scaling":
        stem += "_scaling"
    md, png, js = (os.path.join(args.out, f"{stem}.{ext}") for ext in ("md", "png", "json"))

    info = machine_info()
    for line in machine_lines(info):
        print(line)
    # The default solver first: its ladder runs on the programs the references compiled
    # (the tolerances are traced), and the scaling sections (default settings) at the end
    # reuse them too, unless `release_if_crowded` dropped them in between.
    solvers = sorted(args.solvers, key=lambda s: s != DEFAULT_SOLVER)
    configs = [
        (s, r) for s in solvers for r in (args.implicit_rtols if s in IMPLICIT else args.rtols)
    ]
    tols = sorted(set(args.scipy_tols) | {REF_SCIPY_TOL}, reverse=True)
    # the programs of one solver are shared by its rtol ladder (traced tolerances)
    n_exp = len({s for s, _ in configs if s not in IMPLICIT})
    n_imp = len({s for s, _ in configs if s in IMPLICIT})
    n_imp_runs = sum(1 for s, _ in configs if s in IMPLICIT)
    single_shape = 1 if len(cases) > 1 else 0  # one case: the single call is the batch call
    # a batch of one runs on the default solver's single-case program, compiled by its
    # ladder when that ran first, and a batch of len(cases) on the references' programs
    shared_sizes = (len(cases),) + ((1,) if DEFAULT_SOLVER in args.solvers else ())
    per_exp = len(CONTACTS) + single_shape
    per_imp = len(args.implicit_contacts) + (single_shape if args.implicit_single else 0)
    # batches run in chunks of a few widths (`chunk_plan`): one program per width
    shapes = set().union(*map(_padded_sizes, args.batch_sizes))
    shapes -= set().union(*map(_padded_sizes, shared_sizes))
    n_scaling = len(shapes) + len([N for N in args.segments if N != 16])
    # the references' programs (default solver, both contact laws) serve its ladder
    shared = len(CONTACTS) if any(s == DEFAULT_SOLVER for s, _ in configs) else 0
    n_exp_compiles = len(CONTACTS) + n_exp * per_exp + n_scaling - shared
    n_imp_compiles = n_imp * per_imp
    n_compiles = n_exp_compiles + n_imp_compiles
    est = (
        COMPILE_GUESS_S["explicit"] * n_exp_compiles
        + COMPILE_GUESS_S["implicit"] * n_imp_compiles
        + 5.0 * n_imp_runs * len(args.implicit_contacts)
        + 0.005 * 2 * sum(args.batch_sizes)  # ~4 ms per case warm, first call and one repeat
        + 2.0 * args.scipy_repeats * len(tols) * len(cases) * len(CONTACTS) / 4
    )
    log(
        f"plan ({args.part}): {len(configs)} solver/rtol settings, {len(args.scipy_tols)} scipy "
        f"tolerances, {len(args.batch_sizes)} batch sizes, {len(args.segments)} segment counts, "
        f"{len(cases) * len(CONTACTS)} cases, ~{n_compiles} compilations; rough estimate "
        f"{est / 60:.0f} min on a 2-core CPU"
    )
    if args.dry_run:
        return 0
    t_start = time.perf_counter()

    ref = references(cases, log)
    peer = scipy_peer(cases, tols, args.scipy_repeats, log)
    scipy_ref = peer[REF_SCIPY_TOL]
    peer = {t: v for t, v in peer.items() if t in args.scipy_tols}

    rows = []
    for solver, rtol in configs:
        single = len(cases) > 1 and (solver not in IMPLICIT or args.implicit_single)
        row = method_row(
            solver,
            rtol,
            cases,
            ref,
            scipy_ref,
            args.repeats if solver not in IMPLICIT else min(args.repeats, 3),
            single,
            log,
            CONTACTS if solver not in IMPLICIT else tuple(args.implicit_contacts),
        )
        if len(cases) == 1:  # one case per contact: the stick batch call is the single solve
            row["single_s"] = row["single_max_s"] = row["batch_s"]["stick"]
        rows.append(row)
        # Every XLA:CPU executable holds memory mappings of its own, and ~45
        # compilations in one process ran into the kernel's per-process limit
        # (vm.max_map_count: "LLVM compilation error: Cannot allocate memory", when every
        # rtol compiled its own programs): drop the compiled programs if the count is high.
        release_if_crowded()
    rows += scipy_rows(peer, ref, scipy_ref)

    batch_rows = (
        scaling_batch(args.batch_sizes, cases, ref, args.repeats, log) if args.batch_sizes else []
    )
    seg_rows = (
        scaling_segments(args.segments, cases, ref, scipy_ref, args.repeats, log)
        if args.segments
        else []
    )

    wall = time.perf_counter() - t_start
    if configs:
        plot(rows, png)
    lines = write_markdown(
        md, info, args, cases, ref, scipy_ref, rows, batch_rows, seg_rows, png, wall
    )

    def clean(v):
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, (np.floating, float)):
            return float(v) if math.isfinite(v) else None
        if isinstance(v, (np.integer, np.bool_)):
            return v.item()
        return v

    with open(js, "w") as fh:
        json.dump(
            clean(
                dict(
                    machine=info,
                    cases=cases,
                    rows=rows,
                    batch=batch_rows,
                    segments=seg_rows,
                    references={
                        c: dict(
                            mj_force=ref[c]["mj_force"],
                            mj_P0=ref[c]["mj_P0"],
                            scipy_force=scipy_ref[c]["force"],
                            scipy_P0=scipy_ref[c]["P0"],
                        )
                        for c in CONTACTS
                    },
                )
            ),
            fh,
            indent=1,
        )
    print()
    print("\n".join(lines))
    log(f"wrote {md}, {png + ', ' if configs else ''}{js} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
