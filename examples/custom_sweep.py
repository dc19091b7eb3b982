"""A custom parameter sweep: punch force over modulus x depth for two contact laws.

Run:  python examples/custom_sweep.py [OUT.csv]

The grid (2 laws x 8 moduli x 5 depths = 80 cases) is solved in batched chunks of 40
cases (one compiled program per contact law, reused by every chunk), with a text
progress bar on stderr; the result goes to a CSV and a short table is printed.
"""

import sys

import membrane_jax as mj
import numpy as np

try:
    from membrane_jax import sweep
except ImportError:  # not yet exported from the package
    from membrane_jax._sweep import sweep


def main(out: str = "custom_sweep.csv") -> None:
    E = np.logspace(5, 7, 8)  # 0.1 .. 10 MPa
    depth = np.linspace(2e-3, 10e-3, 5)  # 2 .. 10 mm
    res = sweep(E=E, depth=depth, h0=0.5e-3, a=4e-3, contact=["stick", "slip"],
                chunk_size=40, progress=True)
    res.to_csv(out)
    print(f"{res.size} cases in {res.elapsed:.1f} s ({res.cases_per_second:.2f} cases/s, "
          f"compilation included); {int(res.success.sum())} solved -> {out}")
    print(f"axes: { {k: len(v) for k, v in res.axes.items()} }")
    # Log-log slope of F(E) at each depth (1 would be exactly linear).
    for i, law in enumerate(res.axes["contact"]):
        slopes = [np.polyfit(np.log(E), np.log(res.force[i, :, j]), 1)[0]
                  for j in range(len(depth))]
        print(law, "d [mm] :", " ".join(f"{d * 1e3:6.1f}" for d in depth))
        print(law, "slope  :", " ".join(f"{s:6.3f}" for s in slopes))
    print("max Fp/F:", f"{np.nanmax(res.force_pressure_ratio):.3f}",
          "| wrinkled cases:", int(res.wrinkled.sum()), "| version", mj.__version__)


if __name__ == "__main__":
    main(*sys.argv[1:2])
