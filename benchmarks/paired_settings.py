"""What the default costs against the settings the work-precision rule picks, measured
in alternation (issue 5, item 2).

`work_precision.py` times each setting once, one after the other, and on this machine the
time of a solve drifts by up to 2-3x with the host's load over minutes: in its runs the
fastest setting that meets 1e-8 on the force changed from run to run among the explicit
solvers at rtol 1e-6 to 1e-8. Here the settings take turns: in each of `--bursts`
bursts every setting (in a fresh random order) runs `--per-burst` times, and the burst's
median time of each setting is divided by the default's in the same burst. The median
of these paired ratios over the bursts (and their quartiles) is what the default costs
relative to each setting, with the drift taken out. Both the single solve (each of the
work-precision benchmark's 4 stick cases alone, summed) and the batch (its 4 stick and 4
slip cases, one call per contact law) are measured. Compile time is excluded (one call
of each program first).

Usage:
  python benchmarks/paired_settings.py [--settings dopri8:1e-10 dopri8:1e-8 dopri5:1e-8 ...]
      [--bursts 20] [--per-burst 5] [--out benchmarks/results/paired_settings.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import work_precision as wp  # noqa: E402  (its cases, `solve` and machine description)

DEFAULT = f"{wp.DEFAULT_SOLVER}:{wp.DEFAULT_RTOL:g}"


def parse(setting: str) -> tuple[str, float]:
    solver, rtol = setting.split(":")
    return solver, float(rtol)


def programs(setting: str):
    """The single-solve and the batched work of one setting, as callables that block."""
    solver, rtol = parse(setting)

    def single():
        for case in wp.CASES:
            wp.block(wp.solve("stick", [case], solver=solver, rtol=rtol))

    def batched():
        for contact in wp.CONTACTS:
            wp.block(wp.solve(contact, wp.CASES, solver=solver, rtol=rtol))

    return dict(single=single, batched=batched)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--settings",
        nargs="+",
        default=[DEFAULT, "dopri8:1e-8", "dopri8:1e-6", "dopri5:1e-8", "tsit5:1e-8"],
        help="solver:rtol pairs; the first is the one the others are compared with",
    )
    parser.add_argument("--bursts", type=int, default=20)
    parser.add_argument("--per-burst", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(wp.ROOT, "benchmarks", "results", "paired_settings.md"))
    args = parser.parse_args(argv)
    base = args.settings[0]
    progs = {s: programs(s) for s in args.settings}
    for line in wp.machine_lines(wp.machine_info()):
        print(line)
    t_start = time.perf_counter()
    compile_s = {}
    for s in args.settings:
        for kind, fn in progs[s].items():
            t, _ = wp.first_call(lambda fn=fn: fn())
            compile_s[s, kind] = t
            wp.log(f"{s} {kind}: first call {t:.1f} s")
    rng = np.random.default_rng(args.seed)
    # times[kind][setting] = per-burst medians (s)
    times = {k: {s: [] for s in args.settings} for k in ("single", "batched")}
    for b in range(args.bursts):
        for kind in times:
            for s in rng.permutation(args.settings):
                fn = progs[s][kind]
                ts = []
                for _ in range(args.per_burst):
                    t0 = time.perf_counter()
                    fn()
                    ts.append(time.perf_counter() - t0)
                times[kind][s].append(float(np.median(ts)))
        wp.log(
            f"burst {b + 1}/{args.bursts}: "
            + ", ".join(f"{s} {times['single'][s][-1] / len(wp.CASES) * 1e3:.2f}" for s in args.settings)
            + " ms single"
        )
    wall = time.perf_counter() - t_start

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=wp.ROOT, capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = "?"
    per = {"single": len(wp.CASES), "batched": len(wp.CASES) * len(wp.CONTACTS)}
    lines = [
        "# The default against the rule's picks, in alternation",
        "",
        f"`python benchmarks/paired_settings.py {' '.join(sys.argv[1:] if argv is None else argv)}` "
        f"(commit {commit}; {platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}; "
        f"{wall:.0f} s). {args.bursts} bursts; in each, every setting in a random order, "
        f"{args.per_burst} runs, their median. Single: the work-precision benchmark's "
        f"{len(wp.CASES)} stick cases, each alone; batched: its {len(wp.CASES)} cases per "
        "contact law in one call, stick and slip. Times per case; the ratio is the burst's "
        f"time of `{base}` over the setting's time in the same burst (median and quartiles "
        "over the bursts): above 1, the first setting costs more.",
        "",
        "| setting | single (ms/case, median of bursts) | batched (ms/case) | "
        f"`{base}` / setting, single (median [quartiles]) | `{base}` / setting, batched |",
        "|---|---|---|---|---|",
    ]
    for s in args.settings:
        cells = [f"`{s}`"]
        for kind in ("single", "batched"):
            cells.append(f"{np.median(times[kind][s]) / per[kind] * 1e3:.2f}")
        for kind in ("single", "batched"):
            r = np.array(times[kind][base]) / np.array(times[kind][s])
            q1, q2, q3 = np.percentile(r, [25, 50, 75])
            cells.append(f"{q2:.2f} [{q1:.2f}, {q3:.2f}]")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "First calls (compile and one run, s): " + ", ".join(
        f"{s} {k} {compile_s[s, k]:.0f}" for s in args.settings for k in ("single", "batched")), ""]
    text = "\n".join(lines)
    print(text)
    with open(args.out, "w") as f:
        f.write(text)
    wp.log(f"wrote {os.path.relpath(args.out, wp.ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
