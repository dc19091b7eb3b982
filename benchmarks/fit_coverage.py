"""Coverage and bias of the fit's 95 % intervals on device-like synthetic curves.

What it measures: curves like a tonometer's (E = 200 kPa, h0 = 1.1 mm, the paper's
geometry, on water; 25 depths from 0.5 to 10 mm as the device reads them, the contact
point 0.35 mm below the first reading, so an unknown depth offset is fitted), stick and
slip, with two kinds of noise: relative (2 % of the force) and mixed (2 % of the force
plus a floor of 0.5 % of the largest force), each clean and with two outliers (two
random points scaled by 1.3 and 0.7, fitted with the Huber and with Tukey's bisquare
loss). Each curve is fitted
with the default noise model (mixed) and the profile-likelihood interval, which also
reports the Wald interval; per configuration: fits that succeeded, the share of Wald and
profile intervals that hold the true E, the median relative error of E and its ratio to
the median standard error (the bias in standard errors), how often the outliers were
found, and the time per fit. `--absolute K` also fits the first K curves of each
configuration with `noise="absolute"` (unweighted least squares, the old default) to
show what the noise model changes. `--bootstrap N` adds N-replicate bootstrap intervals
on the first `--bootstrap-curves` curves per configuration (slow on a CPU: ~1 s per
replicate).

How long, on the 2-core CPU machine: ~3 min of compilation, then ~5 s per curve; the
default (50 seeds x 12 configurations, `--absolute 10`) ~70 min, `--seeds 30
--absolute 5` ~40 min.

Where it writes: one line per configuration as it goes, to stdout and to
`benchmarks/results/fit_coverage.txt` (`--out FILE` elsewhere, `--out -` for stdout).

    python benchmarks/fit_coverage.py [--seeds 50] [--absolute 10] [--bootstrap 0]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

import jax
import membrane_jax as mj
import numpy as np
from membrane_jax._process import release_if_crowded

from _report import Report

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
E_TRUE, H0, OFFSET = 2e5, 1.1e-3, 0.35e-3
DEPTH = np.linspace(0.5e-3, 10e-3, 25)
NOISES = {"relative": (0.02, 0.0), "mixed": (0.02, 0.005)}  # (relative, floor / max force)

_REPORT = Report()


def say(line: str) -> None:
    _REPORT.say(line)


def curve(F0: np.ndarray, noise: str, outliers: bool, seed: int) -> tuple[np.ndarray, list[int]]:
    """A noisy copy of `F0` and the indices of its outliers."""
    rng = np.random.default_rng(seed)
    rel, floor = NOISES[noise]
    F = F0 * (1 + rel * rng.standard_normal(F0.size)) + floor * float(np.max(F0)) * rng.standard_normal(F0.size)
    bad: list[int] = []
    if outliers:
        bad = sorted(int(i) for i in rng.choice(F0.size, 2, replace=False))
        F[bad] *= [1.3, 0.7]
    return F, bad


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--absolute", type=int, default=10)
    p.add_argument("--bootstrap", type=int, default=0)
    p.add_argument("--bootstrap-curves", type=int, default=10)
    p.add_argument("--contacts", default="stick,slip")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "fit_coverage.txt"))
    args = p.parse_args()
    _REPORT.path = args.out
    say(f"# fit_coverage ({datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores, "
        f"JAX {jax.__version__})")
    say(f"E = {E_TRUE:g} Pa, h0 = {H0:g} m, water, depth offset {OFFSET * 1e3:g} mm fitted; {DEPTH.size} depths "
        f"{DEPTH[0] * 1e3:g}-{DEPTH[-1] * 1e3:g} mm; {args.seeds} seeds per configuration; fitted with the "
        "default noise model (mixed), robust losses where there are outliers")
    say("")
    say("| contact | noise | outliers | loss | ok | Wald covers | profile covers | E err median | bias / se | "
        "outliers found | s/fit | absolute noise: covers, E err spread | bootstrap covers |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    totals = {"wald": [0, 0], "profile": [0, 0]}
    config = 0
    for contact in args.contacts.split(","):
        F0 = np.asarray(mj.solve(E=E_TRUE, h0=H0, depth=DEPTH + OFFSET, contact=contact).force)
        for noise in NOISES:
            for outliers, loss in ((False, "linear"), (True, "huber"), (True, "tukey")):
                # Each configuration draws its own noise (seeds config * 10^4 + 0, 1, ...),
                # so that the configurations' coverages are independent.
                config += 1
                seeds = [config * 10_000 + k for k in range(args.seeds)]
                ok = cov_w = cov_p = found = 0
                err, se = [], []
                t0 = time.perf_counter()
                for seed in seeds:
                    F, bad = curve(F0, noise, outliers, seed)
                    r = mj.fit(DEPTH, F, H0, contact=contact, depth_offset=True, loss=loss, interval="profile")
                    if not r.success:
                        say(f"  {contact}, {noise}, outliers {outliers}, seed {seed}: failed: {r.message}")
                        continue
                    ok += 1
                    lo, hi = r.intervals["wald"]
                    cov_w += lo <= E_TRUE <= hi
                    lo, hi = r.intervals["profile"]
                    cov_p += lo <= E_TRUE <= hi
                    found += set(bad) <= set(r.outliers) if outliers else 0
                    err.append(r.E / E_TRUE - 1)
                    se.append(r.E_stderr / r.E)
                per_fit = (time.perf_counter() - t0) / max(1, args.seeds)
                totals["wald"][0] += cov_w
                totals["profile"][0] += cov_p
                totals["wald"][1] += ok
                totals["profile"][1] += ok
                abs_text = "-"
                if args.absolute:
                    cov_a, err_a, n_a = 0, [], 0
                    for seed in seeds[:args.absolute]:
                        F, _ = curve(F0, noise, outliers, seed)
                        r = mj.fit(DEPTH, F, H0, contact=contact, depth_offset=True, loss=loss, noise="absolute")
                        if r.success:
                            n_a += 1
                            cov_a += r.E_ci95[0] <= E_TRUE <= r.E_ci95[1]
                            err_a.append(r.E / E_TRUE - 1)
                    abs_text = f"{cov_a}/{n_a}, {np.std(err_a):.2%}" if err_a else "n/a"
                boot_text = "-"
                if args.bootstrap:
                    cov_b, n_b = 0, 0
                    for seed in seeds[:args.bootstrap_curves]:
                        F, _ = curve(F0, noise, outliers, seed)
                        r = mj.fit(DEPTH, F, H0, contact=contact, depth_offset=True, loss=loss,
                                   interval="bootstrap", bootstrap=args.bootstrap, seed=seed)
                        if r.success and np.all(np.isfinite(r.E_ci95)):
                            n_b += 1
                            cov_b += r.E_ci95[0] <= E_TRUE <= r.E_ci95[1]
                    boot_text = f"{cov_b}/{n_b}"
                e = np.asarray(err)
                bias = np.median(e) / np.median(se) if e.size else float("nan")
                say(f"| {contact} | {noise} | {2 if outliers else 0} | {loss} | {ok}/{args.seeds} | {cov_w}/{ok} | "
                    f"{cov_p}/{ok} | {np.median(e) if e.size else float('nan'):+.2%} | {bias:+.2f} | "
                    f"{f'{found}/{ok}' if outliers else '-'} | {per_fit:.1f} | {abs_text} | {boot_text} |")
                release_if_crowded()
    say("")
    for k, (c, n) in totals.items():
        say(f"all configurations, {k}: {c}/{n} = {c / max(n, 1):.1%} of the 95 % intervals hold the true E")
    say("'bias / se' is the median error of E over the median standard error; 'outliers found' counts fits "
        "whose outliers list holds both planted outliers.")


if __name__ == "__main__":
    main()
