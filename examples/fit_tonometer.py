"""Fit Young's modulus to a tonometer-like force-depth curve with an unknown contact
point and two outliers, and plot the fit.

Run:  python examples/fit_tonometer.py [OUT_DIR]      (default: ./out)

A tonometer pressed into the skin records force against the travel of its tip, but the
depth at which the tip first touches is not known exactly, and a few readings are
spoiled. This script makes such a curve from the model itself (E = 0.5 MPa, h0 = 1 mm,
the paper's punch and membrane; 1 % noise; the recorded depths start 0.4 mm late; two
readings off by +30 % and -25 %), then fits `E` and the depth offset together with a
robust (Huber) loss, which down-weights the outliers and lists them, under the default
noise model (mixed: a floor plus a part proportional to the force), with the
profile-likelihood interval of `E`. Gravity is off here (`rho=0`, the fit's fastest
path); for water under the membrane leave `rho` at its default 1000.

Writes `OUT_DIR/fit_tonometer.csv` (data, fitted force, robust weights),
`OUT_DIR/fit_tonometer.png` (data, fit and residuals) and
`OUT_DIR/fit_tonometer.json` (the fitted values), and prints the fit's summary.
"""

import argparse
import csv
import json
import pathlib

import membrane_jax as mj
import numpy as np

E_TRUE, H0, OFFSET = 0.5e6, 1e-3, 0.4e-3  # Pa, m, m


def measured_curve(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic tonometer data: recorded depth (m) and force (N)."""
    depth = np.linspace(1e-3, 8e-3, 12)  # the true indentation depths
    force = np.asarray(mj.solve(E=E_TRUE, h0=H0, depth=depth, rho=0.0).force)
    force = force * (1 + 0.01 * np.random.default_rng(seed).standard_normal(depth.size))
    force[3] *= 1.30  # two spoiled readings
    force[8] *= 0.75
    return depth - OFFSET, force  # the recorded depth misses the first 0.4 mm


def main(out_dir: str = "out") -> None:
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    depth, force = measured_curve()
    # depth_offset=True: the model's depth is the recorded depth + an unknown offset.
    res = mj.fit(depth, force, h0=H0, rho=0.0, depth_offset=True, loss="huber", interval="profile")
    print(res.summary())
    print(f"outliers (0-based points): {list(res.outliers)}")
    print(f"true values: E = {E_TRUE:.6g} Pa, depth offset = {OFFSET:.6g} m")

    mj.plot_fit(res, out / "fit_tonometer.png", title="tonometer curve: robust fit, unknown contact point")
    with open(out / "fit_tonometer.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["depth_recorded_m", "force_N", "fitted_force_N", "robust_weight"])
        writer.writerows(zip(res.depth, res.force, res.fitted_force, res.robust_weights, strict=True))
    with open(out / "fit_tonometer.json", "w") as fh:
        json.dump(res.to_dict(), fh, indent=2)
    print(f"wrote {out / 'fit_tonometer.png'}, fit_tonometer.csv and fit_tonometer.json")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", default="out", help="output directory (default ./out)")
    main(parser.parse_args().out_dir)
