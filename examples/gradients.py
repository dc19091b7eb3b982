"""Gradients and sensitivities of the punch force: `jax.grad` through the solver.

Run:  python examples/gradients.py [OUT_DIR]      (default: ./out)

`membrane_jax.solve` is differentiable in every numeric input (implicit differentiation
of its shooting root): this script takes the force and its derivatives with respect to
`E`, `h0` and the depth at three depths, with gravity (water under the membrane) and
without it, checks `dF/dE` against a central finite difference, and shows the exact
identity of the gravity-free problem, `dF/dE = F/E` (the force is proportional to
`E h0`), to round-off; with gravity or without, `E` and `h0` enter only through `E h0`,
so their elasticities `(E/F) dF/dE` and `(h0/F) dF/dh0` are equal. Writes
`OUT_DIR/sensitivities.csv` and prints a table.
"""

import argparse
import csv
import pathlib

import jax
import membrane_jax as mj

E, H0 = 1e6, 1e-3  # Pa, m: the paper's membrane
DEPTHS = (2e-3, 6e-3, 10e-3)  # m


def force(E, h0, depth, rho):
    """Punch force (N); `throw=False` inside a transformation (failures are NaN)."""
    return mj.solve(E=E, h0=h0, depth=depth, rho=rho, throw=False).force


# One compiled program gives the force and its three derivatives for any inputs.
force_and_grad = jax.jit(jax.value_and_grad(force, argnums=(0, 1, 2)))


def main(out_dir: str = "out") -> None:
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for rho in (1000.0, 0.0):
        for depth in DEPTHS:
            F, (dF_dE, dF_dh0, dF_dd) = force_and_grad(E, H0, depth, rho)
            step = 1e-4 * E  # central difference in E with the same program
            F_plus, _ = force_and_grad(E + step, H0, depth, rho)
            F_minus, _ = force_and_grad(E - step, H0, depth, rho)
            rows.append(dict(
                gravity="on" if rho else "off", depth_m=depth, force_N=float(F),
                dF_dE_N_per_Pa=float(dF_dE), F_over_E_N_per_Pa=float(F) / E,
                dF_dE_finite_difference=float(F_plus - F_minus) / (2 * step),
                elasticity_E=float(dF_dE) * E / float(F), elasticity_h0=float(dF_dh0) * H0 / float(F),
                dF_ddepth_N_per_m=float(dF_dd),
            ))  # fmt: skip
    path = out / "sensitivities.csv"
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    print("gravity  depth (mm)  F (N)      (E/F) dF/dE  (h0/F) dF/dh0  dF/dE vs finite diff.")
    for r in rows:
        fd = abs(r["dF_dE_N_per_Pa"] / r["dF_dE_finite_difference"] - 1)
        print(f"{r['gravity']:7s}  {r['depth_m'] * 1e3:10.1f}  {r['force_N']:9.5f}  "
              f"{r['elasticity_E']:11.8f}  {r['elasticity_h0']:13.8f}  {fd:.1e}")
    worst = max(abs(r["dF_dE_N_per_Pa"] / r["F_over_E_N_per_Pa"] - 1) for r in rows if r["gravity"] == "off")
    print(f"without gravity dF/dE = F/E to {worst:.1e} (exact: F is proportional to E h0)")
    same = max(abs(r["elasticity_E"] - r["elasticity_h0"]) for r in rows)
    print(f"(E/F) dF/dE = (h0/F) dF/dh0 to {same:.1e} (exact: E and h0 enter only as E h0)")
    print(f"wrote {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", default="out", help="output directory (default ./out)")
    main(parser.parse_args().out_dir)
