"""Outcomes of the stability map's problems at one segment count under another ODE step
cap per segment (`membrane_jax._shooting._MAX_SEGMENT_STEPS`), for choosing that cap.

Solves the distinct nondimensional problems of the map's grid (7 x 7 x 3 x 3, stick
and slip, gravity on and off; `stability_map.py`) whose segment count
(`segments_for`) is `--segments`, in batches of `--batch` lanes, with the cap set to
`--cap` (0: the installed default), and writes per problem `(result, force,
evaluations)` and per batch the wall time (compilation included in each contact law's
first batch) as JSON. `--compare A.json B.json` prints the outcomes that differ, the
largest relative force difference where both succeed, and the times.

    python benchmarks/step_cap_compare.py --cap 4096 --segments 16 --batch 32 --out /tmp/a.json
    python benchmarks/step_cap_compare.py --cap 512 --segments 16 --batch 128 --out /tmp/b.json
    python benchmarks/step_cap_compare.py --compare /tmp/a.json /tmp/b.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("JAX_ENABLE_X64", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def run(cap: int, segments: int, batch: int, out: str) -> None:
    import jax
    import membrane_jax as mj
    import membrane_jax._shooting as sh
    import numpy as np

    import stability_map as sm

    if cap:
        sh._MAX_SEGMENT_STEPS = cap
    g = sm.build_grid(7, 3, ("stick", "slip"))
    seg = sm.expected_segments(g)
    rep = sm.representatives(g, True)
    idx = np.array([i for i in np.unique(rep) if seg[i] == segments])
    res: dict = {}
    for law in ("stick", "slip"):
        m = idx[g["contact"][idx] == law]
        for k0 in range(0, len(m), batch):
            j = m[k0:k0 + batch]
            t = time.perf_counter()
            s = mj.solve(g["E"][j], g["h0"][j], g["depth"][j], law, g["a"][j], g["Re"][j],
                         g["rho"][j], g["g"][j], throw=False)
            jax.block_until_ready(s.force)
            dt = time.perf_counter() - t
            print(f"{law} lanes {k0}-{k0 + len(j) - 1}: {dt:.1f} s, results "
                  f"{np.bincount(np.asarray(s.result), minlength=8).tolist()}", flush=True)
            for n, i in enumerate(j):
                res[int(i)] = (int(s.result[n]), float(s.force[n]), int(s.iterations[n]))
            res[f"time_{law}_{k0}"] = dt
    with open(out, "w") as f:
        json.dump(res, f)


def compare(a_path: str, b_path: str) -> None:
    a, b = json.load(open(a_path)), json.load(open(b_path))
    same = differ = 0
    worst = 0.0
    for k, ra in a.items():
        if k.startswith("time") or k not in b:
            continue
        rb = b[k]
        if ra[0] != rb[0]:
            differ += 1
            print(f"case {k}: result {ra[0]} ({ra[2]} evaluations) -> {rb[0]} ({rb[2]})")
        else:
            same += 1
            if ra[0] == 0:
                worst = max(worst, abs(ra[1] - rb[1]) / abs(ra[1]))
    print(f"{same} outcomes the same, {differ} different; forces of common successes "
          f"within {worst:.2g} (relative)")
    for name, r in ((a_path, a), (b_path, b)):
        t = {k[5:]: round(v, 1) for k, v in r.items() if k.startswith("time")}
        print(f"{name}: batch times (s) {t}, total {sum(t.values()):.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cap", type=int, default=0, help="steps per segment (0: the default)")
    ap.add_argument("--segments", type=int, default=16)
    ap.add_argument("--batch", type=int, default=32, help="lanes per solve")
    ap.add_argument("--out", default="step_cap.json")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    args = ap.parse_args()
    if args.compare:
        compare(*args.compare)
    else:
        run(args.cap, args.segments, args.batch, args.out)


if __name__ == "__main__":
    main()
