"""A parameter study: the punch force over modulus x depth for two contact laws.

Run:  python examples/parameter_study.py [OUT_DIR]      (default: ./out)

`membrane_jax.sweep` solves the outer-product grid (2 laws x 4 moduli x 4 depths = 32
cases) in batched chunks, one compiled program per contact law. The result goes to
`OUT_DIR/parameter_study.csv` (one row per case, every output of `Solution`) and
`OUT_DIR/parameter_study.png` (force against depth, one line per modulus and law); the
log-log slope of F in E at each depth is printed (1 would be exactly proportional: with
gravity it is not, least of all for soft membranes at small depth).
"""

import argparse
import pathlib

import matplotlib
import membrane_jax as mj
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

E = np.array([1e5, 3e5, 1e6, 3e6])  # Pa
DEPTH = np.array([2e-3, 4e-3, 6e-3, 8e-3])  # m
CONTACTS = ["stick", "slip"]


def main(out_dir: str = "out") -> None:
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = mj.sweep(E=E, depth=DEPTH, h0=1e-3, contact=CONTACTS, progress=False)
    res.to_csv(out / "parameter_study.csv")
    print(f"{res.size} cases in {res.elapsed:.1f} s (compilation included), "
          f"{int(res.success.sum())} solved")

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    for i, law in enumerate(res.axes["contact"]):
        for j, modulus in enumerate(E):
            ax.plot(DEPTH * 1e3, res.force[i, j, :], "-o" if law == "stick" else "--s", ms=3,
                    color=f"C{j}", label=f"{law}, E = {modulus / 1e6:g} MPa")
    ax.set_xlabel("depth (mm)")
    ax.set_ylabel("punch force (N)")
    ax.set_yscale("log")
    ax.set_title("h0 = 1 mm, a = 5.5 mm, Re = 50 mm, water")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "parameter_study.png", dpi=120)
    plt.close(fig)

    print("log-log slope of F in E (1 = proportional):")
    print("  depth (mm):  " + "  ".join(f"{d * 1e3:5.1f}" for d in DEPTH))
    for i, law in enumerate(res.axes["contact"]):
        slopes = [np.polyfit(np.log(E), np.log(res.force[i, :, j]), 1)[0] for j in range(len(DEPTH))]
        print(f"  {law:5s}        " + "  ".join(f"{s:5.3f}" for s in slopes))
    print(f"largest pressure share Fp/F: {np.nanmax(res.force_pressure_ratio):.3f}; "
          f"wrinkled cases: {int(res.wrinkled.sum())}")
    print(f"wrote {out / 'parameter_study.csv'} and {out / 'parameter_study.png'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", default="out", help="output directory (default ./out)")
    main(parser.parse_args().out_dir)
