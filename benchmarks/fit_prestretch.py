"""Joint fits of E and the pre-stretch: recovery and coverage over noisy synthetic curves.

What it measures: for pre-stretches 1.01, 1.03, 1.1 and 1.3 (E = 1 MPa, h0 = 1 mm, the
paper's geometry, stick, on water), curves of 20 depths from 0.5 to 10 mm carrying 2 %
relative Gaussian noise (seeds 0, 1, ...) are fitted with `fit(..., fit_prestretch=True)`
and `sigma` proportional to the noise-free force. Per pre-stretch: how many fits
succeeded or were refused as not identifiable, the median and spread of the relative
error of E and of `prestretch - 1`, the share of 95 % intervals that cover the truth
(E and pre-stretch), the median correlation of the two estimates, and the time per fit.
A noise-free curve per pre-stretch checks exact recovery first.

How long, on the 2-core CPU machine: ~2 min of compilation, then ~1 s per fit (~2.5 s
with `--interval profile`); the default (40 seeds x 4 pre-stretches) ~4 min,
`--seeds 50 --interval profile` ~9 min.

Where it writes: one line per pre-stretch as it goes, to stdout and to
`benchmarks/results/fit_prestretch.txt` (`--out FILE` elsewhere, `--out -` for stdout
only).

    python benchmarks/fit_prestretch.py [--seeds 40] [--interval wald|profile]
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
from _report import Report
from membrane_jax._process import release_if_crowded

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
E_TRUE, H0 = 1e6, 1e-3
DEPTH = np.linspace(0.5e-3, 10e-3, 20)
PRESTRETCHES = (1.01, 1.03, 1.1, 1.3)

_REPORT = Report()


def say(line: str) -> None:
    """Print a line and rewrite the report file with every line so far."""
    _REPORT.say(line)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--interval", default="wald", choices=("wald", "profile"),
                   help="the interval of E whose coverage is counted (profile: also the Wald one)")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "fit_prestretch.txt"))
    args = p.parse_args()
    _REPORT.path = args.out
    say(f"# fit_prestretch ({datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores, "
        f"JAX {jax.__version__})")
    say(f"E = {E_TRUE:g} Pa, h0 = {H0:g} m, stick, water; {DEPTH.size} depths "
        f"{DEPTH[0] * 1e3:g}-{DEPTH[-1] * 1e3:g} mm; 2 % relative noise, sigma = 0.02 F_true; "
        f"{args.seeds} seeds per pre-stretch")
    say("")
    say(f"E interval: {args.interval}")
    say("| pre-stretch | exact: E err, lam err | ok / refused / failed | E err median (spread) | "
        "lam-1 err median (spread) | E covered | E covered (Wald) | lam covered (Wald) | corr median | s/fit |")
    say("|---|---|---|---|---|---|---|---|---|---|")
    for lam in PRESTRETCHES:
        F_true = np.asarray(mj.solve(E=E_TRUE, h0=H0, depth=DEPTH, prestretch=lam).force)
        exact = mj.fit(DEPTH, F_true, H0, fit_prestretch=True)
        exact_text = (f"{exact.E / E_TRUE - 1:.1e}, {exact.prestretch - lam:.1e}" if exact.success
                      else f"failed: {exact.message}")
        ok = refused = failed = 0
        eE, eL, covE, covL, covW, corr = [], [], 0, 0, 0, []
        t0 = time.perf_counter()
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            F = F_true * (1 + 0.02 * rng.standard_normal(F_true.size))
            r = mj.fit(DEPTH, F, H0, sigma=0.02 * F_true, fit_prestretch=True, interval=args.interval)
            if not r.success:
                if "cannot be separated" in r.message:
                    refused += 1
                else:
                    failed += 1
                    say(f"  pre-stretch {lam:g}, seed {seed}: fit failed: {r.message}")
                continue
            ok += 1
            eE.append(r.E / E_TRUE - 1)
            eL.append((r.prestretch - 1) / (lam - 1) - 1)
            covE += r.E_ci95[0] <= E_TRUE <= r.E_ci95[1]
            lo, hi = r.intervals["wald"]
            covW += lo <= E_TRUE <= hi
            covL += r.prestretch_ci95[0] <= lam <= r.prestretch_ci95[1]
            corr.append(r.correlation)
        per_fit = (time.perf_counter() - t0) / max(1, args.seeds)

        def stat(v):
            v = np.asarray(v)
            return f"{np.median(v):+.2%} ({np.std(v):.2%})" if v.size else "n/a"

        say(f"| {lam:g} | {exact_text} | {ok} / {refused} / {failed} | {stat(eE)} | {stat(eL)} | "
            f"{covE}/{ok} | {covW}/{ok} | {covL}/{ok} | {np.median(corr) if corr else float('nan'):+.3f} | {per_fit:.2f} |")
        release_if_crowded()
    say("")
    say("Coverage counts the fits whose 95 % interval holds the true value; 'refused' fits "
        "are those the fit declined as not identifiable (|correlation| > 0.999).")


if __name__ == "__main__":
    main()
