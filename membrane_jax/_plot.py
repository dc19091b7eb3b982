"""The paper's figures (Figs. 3–9), a gravity on/off figure, a force–depth curve and
force–depth curves of pre-stretched membranes.

Data first, pictures second: `paper_data` solves every case the figures need in ONE
batched `solve` call per contact law (profiles on, so one compiled program per law);
`paper_metrics` measures the paper's claims on those data (used by the docs and the
claim tests); `make_figures` draws and writes the PNGs (matplotlib, Agg backend).
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

# The paper's parameters (Section 3).
PAPER = dict(a=5.5e-3, h0=1.0e-3, Re=0.05, E=1.0e6, rho=1000.0, g=9.81)
PAPER_DEPTHS: tuple[float, ...] = (2e-3, 6e-3, 10e-3)
CONTACTS: tuple[str, ...] = ("stick", "slip")
DEFAULT_E_VALUES = np.logspace(4, 7, 19)  # 0.01 .. 10 MPa, 6 per decade
DEFAULT_FORCE_DEPTHS = np.linspace(0.5e-3, 12e-3, 24)
# Pre-stretches of the pre-stretched force-depth curves (1: none).
PRESTRETCHES: tuple[float, ...] = (1.0, 1.001, 1.01, 1.02, 1.05, 1.1)

FIGURE_FILES: dict[str, str] = {
    "fig3": "fig3_stretches_vs_R.png",
    "fig4": "fig4_line_tensions_vs_R.png",
    "fig5": "fig5_membrane_profiles.png",
    "fig6": "fig6_deviation_from_parabola.png",
    "fig7": "fig7_force_and_pressure_vs_E_loglog.png",
    "fig8": "fig8_force_and_pressure_vs_E_linear.png",
    "fig9": "fig9_pressure_share_of_force_vs_E.png",
    "gravity": "gravity_on_vs_off_profiles_and_stretches.png",
    "force_depth": "force_vs_depth.png",
    "prestretch": "force_vs_depth_prestretched.png",
    "wrinkling": "wrinkling_map.png",
}


# --------------------------------------------------------------------------- data


@dataclasses.dataclass
class ContactData:
    """All the paper's cases for one contact law (NumPy, SI).

    - `E_grid`: dict of outputs of shape `(n_E, n_depths)` (gravity on): `force`,
      `force_pressure`, `pressure`, `ratio` (`Fp/F`), `success`.
    - `profiles` / `profiles_nog`: per depth (E = E_ref), gravity on / off: a dict of
      1-D arrays `R, r, z, lam_s, lam_phi, T_s, T_phi` (0 <= R <= Re) plus scalars
      `R0`, `force`, `edge_tension`, `edge_hoop_tension`, `success`.
    - `depth_curve` / `depth_curve_nog`: `force`, `success` over `force_depths`.
    - `prestretch_curves`: `prestretch` (k,), `force`, `success` (k, n) over
      `force_depths` at E_ref with gravity, one row per pre-stretch.
    """

    contact: str
    E_grid: dict[str, np.ndarray]
    profiles: list[dict[str, Any]]
    profiles_nog: list[dict[str, Any]]
    depth_curve: dict[str, np.ndarray]
    depth_curve_nog: dict[str, np.ndarray]
    prestretch_curves: dict[str, np.ndarray] | None = None


@dataclasses.dataclass
class PaperData:
    """The inputs and solutions behind the figures (see `paper_data`)."""

    E_values: np.ndarray
    depths: np.ndarray
    force_depths: np.ndarray
    params: dict[str, float]
    contacts: dict[str, ContactData]
    solve_seconds: dict[str, float]
    wrinkling: dict[str, np.ndarray] | None = None


def paper_data(
    E_values: Sequence[float] | np.ndarray = DEFAULT_E_VALUES,
    depths: Sequence[float] = PAPER_DEPTHS,
    force_depths: Sequence[float] | np.ndarray = DEFAULT_FORCE_DEPTHS,
    contacts: Sequence[str] = CONTACTS,
    n_profile_points: int = 256,
    prestretches: Sequence[float] = PRESTRETCHES,
    **params: float,
) -> PaperData:
    """Solve every case of the figures: one batched `solve` per contact law.

    The batch of a law holds the E x depth grid (gravity on), the profile cases at
    `E_ref` with gravity on and off, and the force–depth curve with gravity on and
    off, all with profiles (so each law compiles one XLA program).

    **Arguments:**

    - `E_values`: moduli of Figs. 7–9 (Pa).
    - `depths`: the indentation depths of Figs. 3–9 (m).
    - `force_depths`: depths of the force–depth curve (m).
    - `contacts`: contact laws to solve.
    - `n_profile_points`: profile resolution on `R0 <= R <= Re`.
    - `prestretches`: pre-stretches of the pre-stretched force-depth curves (gravity
      on, E_ref); empty for none.
    - `params`: overrides of `PAPER` (`a`, `h0`, `Re`, `E` (= E_ref), `rho`, `g`).

    **Returns:** a `PaperData`.
    """
    import time

    from ._solve import solve

    p = dict(PAPER)
    unknown = set(params) - set(p)
    if unknown:
        raise TypeError(f"unknown parameters: {sorted(unknown)}")
    p.update({k: float(v) for k, v in params.items()})
    E_values = np.asarray(E_values, dtype=np.float64)
    depths_ = np.asarray(depths, dtype=np.float64)
    force_depths = np.asarray(force_depths, dtype=np.float64)
    nE, nd, nD = E_values.size, depths_.size, force_depths.size
    lps = np.asarray(prestretches, dtype=np.float64).reshape(-1)
    nP = lps.size

    # Flat batch: [E grid | profiles g | profiles no g | depth curve g | depth curve no g |
    # pre-stretched depth curves]
    E_list = [np.repeat(E_values, nd), np.full(nd, p["E"]), np.full(nd, p["E"]),
              np.full(nD, p["E"]), np.full(nD, p["E"]), np.full(nP * nD, p["E"])]  # fmt: skip
    d_list = [np.tile(depths_, nE), depths_, depths_, force_depths, force_depths, np.tile(force_depths, nP)]
    rho_list = [np.full(nE * nd, p["rho"]), np.full(nd, p["rho"]), np.zeros(nd),
                np.full(nD, p["rho"]), np.zeros(nD), np.full(nP * nD, p["rho"])]  # fmt: skip
    sizes = [nE * nd, nd, nd, nD, nD, nP * nD]
    bounds = np.cumsum([0, *sizes])
    E_all, d_all, rho_all = (np.concatenate(v) for v in (E_list, d_list, rho_list))
    lp_all = np.concatenate([np.ones(bounds[5]), np.repeat(lps, nD)])

    out: dict[str, ContactData] = {}
    seconds: dict[str, float] = {}
    for contact in contacts:
        t0 = time.perf_counter()
        sol = solve(
            E_all, p["h0"], d_all, contact=contact, a=p["a"], Re=p["Re"], rho=rho_all,
            g=p["g"], prestretch=lp_all, profiles=True, n_profile_points=n_profile_points, throw=False,
        )  # fmt: skip
        sol.force.block_until_ready()
        seconds[contact] = time.perf_counter() - t0
        out[contact] = _collect(contact, sol, E_all, d_all, p["h0"], bounds, nE, nd)
        s = slice(bounds[5], bounds[6])
        out[contact].prestretch_curves = {
            "prestretch": lps,
            "force": np.asarray(sol.force)[s].reshape(nP, nD),
            "success": np.asarray(sol.success)[s].reshape(nP, nD),
        }
    return PaperData(E_values, depths_, force_depths, p, out, seconds)


WRINKLING_E = np.logspace(3, 7, 9)  # 1 kPa .. 10 MPa
WRINKLING_DEPTHS = np.logspace(-4, np.log10(15e-3), 7)  # 0.1 .. 15 mm


def wrinkling_data(E_values=WRINKLING_E, depths=WRINKLING_DEPTHS, contact: str = "stick",
                   **params: float) -> dict[str, np.ndarray]:
    """Taut against relaxed force on an E x depth grid (the paper's geometry, gravity
    on): `E` (Pa), `depth` (m), and `(n_E, n_depth)` arrays `diff` (`|F_relaxed/F_taut -
    1|`, NaN where either failed), `compressive` (the taut `T_phi < 0` somewhere),
    `zones` (wrinkled zones of the relaxed solution), `seconds`."""
    import time

    from ._solve import solve

    p = dict(PAPER)
    p.update({k: float(v) for k, v in params.items()})
    E_values, depths = np.asarray(E_values, float), np.asarray(depths, float)
    E_all, d_all = (v.reshape(-1) for v in np.meshgrid(E_values, depths, indexing="ij"))
    kw = dict(contact=contact, a=p["a"], Re=p["Re"], rho=p["rho"], g=p["g"], throw=False)
    t0 = time.perf_counter()
    taut = solve(E_all, p["h0"], d_all, **kw)
    relaxed = solve(E_all, p["h0"], d_all, wrinkling="relaxed", **kw)
    shape = (E_values.size, depths.size)
    ok = np.asarray(taut.success) & np.asarray(relaxed.success)
    diff = np.where(ok, np.abs(np.asarray(relaxed.force) / np.asarray(taut.force) - 1.0), np.nan)
    return dict(E=E_values, depth=depths, diff=diff.reshape(shape),
                compressive=(np.asarray(taut.success) & (np.asarray(taut.min_hoop_tension) < 0)).reshape(shape),
                zones=np.asarray(relaxed.n_wrinkled_zones).reshape(shape), contact=contact,
                seconds=time.perf_counter() - t0)


def _collect(contact, sol, E_all, d_all, h0, bounds, nE, nd) -> ContactData:
    """Split one law's flat batch (see `paper_data`) into its blocks."""
    ok = np.asarray(sol.success)
    F = np.asarray(sol.force)
    Fp = np.asarray(sol.force_pressure)
    P0 = np.asarray(sol.pressure)
    R0 = np.asarray(sol.R0)
    edge_tension = np.asarray(sol.edge_tension)
    prof = {k: np.asarray(getattr(sol.profiles, k)) for k in
            ("R", "r", "z", "lam_s", "lam_phi", "T_s", "T_phi", "alpha")}  # fmt: skip
    C = np.asarray(E_all) * h0 / 3.0
    lam_s0, lam_phi0 = np.asarray(sol.lam_s0), np.asarray(sol.lam_phi0)
    T_phi0 = C * (lam_phi0 / lam_s0 - 1.0 / (lam_phi0**3 * lam_s0**3))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = Fp / F

    def grid(v: np.ndarray) -> np.ndarray:
        return v[bounds[0] : bounds[1]].reshape(nE, nd)

    def profile_rows(block: int) -> list[dict[str, Any]]:
        rows = []
        for i in range(bounds[block], bounds[block + 1]):
            keep = np.isfinite(prof["R"][i])
            row: dict[str, Any] = {k: v[i][keep] for k, v in prof.items()}
            row.update(
                depth=float(d_all[i]), R0=float(R0[i]), force=float(F[i]),
                edge_tension=float(edge_tension[i]), edge_hoop_tension=float(T_phi0[i]),
                success=bool(ok[i]),
            )  # fmt: skip
            rows.append(row)
        return rows

    def curve(block: int) -> dict[str, np.ndarray]:
        s = slice(bounds[block], bounds[block + 1])
        return {"force": F[s], "success": ok[s], "ratio": ratio[s]}

    return ContactData(
        contact=contact,
        E_grid={"force": grid(F), "force_pressure": grid(Fp), "pressure": grid(P0),
                "ratio": grid(ratio), "success": grid(ok),
                "min_hoop_tension": grid(np.asarray(sol.min_hoop_tension))},  # fmt: skip
        profiles=profile_rows(1),
        profiles_nog=profile_rows(2),
        depth_curve=curve(3),
        depth_curve_nog=curve(4),
    )


def parabola_coefficients(R0: float, a: float, depth: float, Re: float) -> np.ndarray:
    """The paper's parabolic profile `z_p = c1 R^2 + c2 R + c3` (eq. 9).

    Fitted, as in the paper, to `z_p(R0) = -d` (eq. 4), `z_p(Re) = 0` (eq. 7) and zero
    volume change (eq. 10) with `r ~ R` in the volume integral:
    `int_R0^Re 2 pi R z_p dR - pi a^2 d = 0`.

    **Returns:** `(c1, c2, c3)` (SI: 1/m, -, m).
    """

    def moment(n: int) -> float:  # int_R0^Re R^(n+1) dR
        return (Re ** (n + 2) - R0 ** (n + 2)) / (n + 2)

    A = np.array(
        [[R0**2, R0, 1.0], [Re**2, Re, 1.0], [2 * np.pi * moment(2), 2 * np.pi * moment(1),
         2 * np.pi * moment(0)]]  # fmt: skip
    )
    b = np.array([-depth, 0.0, np.pi * a**2 * depth])
    return np.linalg.solve(A, b)


def parabola_deviation(row: dict[str, Any], a: float, Re: float) -> tuple[np.ndarray, np.ndarray]:
    """`(R, (z - z_p)/z0)` on `R0 <= R <= Re` for one profile row (z0 = -d)."""
    c = parabola_coefficients(row["R0"], a, row["depth"], Re)
    R = row["R"]
    keep = R >= row["R0"] * (1 - 1e-12)
    R = R[keep]
    z_p = c[0] * R**2 + c[1] * R + c[2]
    return R, (row["z"][keep] - z_p) / (-row["depth"])


# --------------------------------------------------------------------------- metrics


def _loglog_slope(E: np.ndarray, F: np.ndarray, lo: float, hi: float) -> float:
    """Least-squares slope of log F against log E on lo <= E <= hi."""
    m = (E >= lo * (1 - 1e-9)) & (E <= hi * (1 + 1e-9)) & np.isfinite(F) & (F > 0)
    return float(np.polyfit(np.log(E[m]), np.log(F[m]), 1)[0])


def _common_grid(row1: dict[str, Any], row2: dict[str, Any], key: str, n: int = 400):
    lo = max(row1["R0"], row2["R0"])
    hi = min(row1["R"][-1], row2["R"][-1])
    R = np.linspace(lo, hi, n)
    return R, np.interp(R, row1["R"], row1[key]), np.interp(R, row2["R"], row2[key])


def paper_metrics(data: PaperData) -> dict[str, Any]:
    """Measure the paper's claims on `data` (plain floats, JSON-ready).

    Keys per contact law `c` and depth in mm `d` (e.g. `"stick/2mm"`):

    - `slope_0.1-10MPa`, `slope_1-10MPa`, `slope_0.01-0.1MPa`: log–log slopes of F(E)
      (exactly 1 without gravity); `max_ratio`, `ratio_at_Emax`: `Fp/F` (-).
    - `max_abs_parabola_deviation`: max |(z - z_p)/z0| at E_ref (-).
    - `edge_Ts_slip_vs_stick`, `edge_Tphi_slip_vs_stick`: `T_slip/T_stick - 1` at the
      punch edge, E_ref (-).
    - `gravity_max_dz_over_d`, `gravity_max_dlam_s`, `gravity_max_dlam_phi`,
      `gravity_max_dlam_phi_rel`: max differences gravity on vs off at E_ref
      (stretches absolute, and the hoop one relative to max |lam_phi - 1|).
    """
    E = data.E_values
    a, Re = data.params["a"], data.params["Re"]
    metrics: dict[str, Any] = {"all_success": True, "params": dict(data.params)}
    for c, cd in data.contacts.items():
        metrics["all_success"] &= bool(np.all(cd.E_grid["success"]))
        for j, d in enumerate(data.depths):
            key = f"{c}/{d * 1e3:g}mm"
            F = cd.E_grid["force"][:, j]
            ratio = cd.E_grid["ratio"][:, j]
            m: dict[str, float] = {}
            if E.min() <= 1e5 and E.max() >= 1e7:
                m["slope_0.1-10MPa"] = _loglog_slope(E, F, 1e5, 1e7)
                m["slope_1-10MPa"] = _loglog_slope(E, F, 1e6, 1e7)
            if E.min() <= 1e4:
                m["slope_0.01-0.1MPa"] = _loglog_slope(E, F, 1e4, 1e5)
            m["max_ratio"] = float(np.nanmax(ratio))
            m["ratio_at_Emax"] = float(ratio[np.argmax(E)])
            row, row0 = cd.profiles[j], cd.profiles_nog[j]
            _, dev = parabola_deviation(row, a, Re)
            m["max_abs_parabola_deviation"] = float(np.max(np.abs(dev)))
            m["parabola_zero_crossing_R"] = float(_parabola_zero(row["R0"], a, d, Re))
            if "stick" in data.contacts and c != "stick":
                st = data.contacts["stick"].profiles[j]
                m["edge_Ts_slip_vs_stick"] = row["edge_tension"] / st["edge_tension"] - 1.0
                m["edge_Tphi_slip_vs_stick"] = (
                    row["edge_hoop_tension"] / st["edge_hoop_tension"] - 1.0
                )
                m["force_slip_vs_stick"] = row["force"] / st["force"] - 1.0
            _, zg, z0 = _common_grid(row, row0, "z")
            m["gravity_max_dz_over_d"] = float(np.max(np.abs(zg - z0)) / d)
            _, lg, l0 = _common_grid(row, row0, "lam_s")
            m["gravity_max_dlam_s"] = float(np.max(np.abs(lg - l0)))
            m["gravity_max_dlam_s_rel"] = float(np.max(np.abs(lg - l0)) / np.max(np.abs(l0 - 1)))
            _, pg, p0 = _common_grid(row, row0, "lam_phi")
            m["gravity_max_dlam_phi"] = float(np.max(np.abs(pg - p0)))
            m["gravity_max_dlam_phi_rel"] = float(
                np.max(np.abs(pg - p0)) / np.max(np.abs(p0 - 1))
            )
            m["gravity_force_change"] = row["force"] / row0["force"] - 1.0
            metrics[key] = {k: float(v) for k, v in m.items()}
    return metrics


def _parabola_zero(R0: float, a: float, d: float, Re: float) -> float:
    """Where the fitted parabola crosses z = 0 inside (R0, Re) (paper: ~0.025 m)."""
    c1, c2, c3 = parabola_coefficients(R0, a, d, Re)
    roots = np.roots([c1, c2, c3])
    roots = roots[np.isreal(roots)].real
    inside = roots[(roots > R0) & (roots < Re * (1 - 1e-9))]
    return float(inside[0]) if inside.size else math.nan


# --------------------------------------------------------------------------- drawing

_DEPTH_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
_STYLE = {"stick": "-", "slip": "--", "rounded": ":"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str) -> None:
    from ._cli import write_bytes_atomic

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    _pyplot().close(fig)
    write_bytes_atomic(path, buffer.getvalue())


def _label(contact: str, d: float) -> str:
    return f"{contact}, d = {d * 1e3:g} mm"


def _profile_figure(data: PaperData, keys: tuple[str, str], ylabels: tuple[str, str], title: str):
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), layout="constrained")
    for ax, key, ylabel in zip(axes, keys, ylabels, strict=True):
        for c, cd in data.contacts.items():
            for j, row in enumerate(cd.profiles):
                if row["success"]:
                    ax.plot(row["R"] * 1e3, row[key], _STYLE.get(c, "-"),
                            color=_DEPTH_COLORS[j % 5], label=_label(c, row["depth"]))  # fmt: skip
        ax.axvline(data.params["a"] * 1e3, color="0.6", lw=0.8, ls=":")
        ax.set_xlabel("material radius R [mm]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title + _subtitle(data))
    return fig


def _subtitle(data: PaperData) -> str:
    p = data.params
    return (
        f"\nE = {p['E'] / 1e6:g} MPa, h0 = {p['h0'] * 1e3:g} mm, a = {p['a'] * 1e3:g} mm, "
        f"Re = {p['Re'] * 1e3:g} mm, rho g = {p['rho'] * p['g']:g} N/m^3"
    )


def fig_stretches(data: PaperData):
    """Fig. 3: stretches lam_s, lam_phi against R."""
    return _profile_figure(data, ("lam_s", "lam_phi"),
                           ("meridional stretch λ_s [-]", "hoop stretch λ_φ [-]"),
                           "Fig. 3: principal stretches (stick solid, slip dashed)")  # fmt: skip


def fig_tensions(data: PaperData):
    """Fig. 4: line tensions T_s, T_phi against R."""
    return _profile_figure(data, ("T_s", "T_phi"),
                           ("meridional line tension T_s [N/m]", "hoop line tension T_φ [N/m]"),
                           "Fig. 4: line tensions (stick solid, slip dashed)")  # fmt: skip


def fig_profiles(data: PaperData):
    """Fig. 5: membrane shapes z(R), with the fitted parabolas (thin dotted)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), layout="constrained")
    a, Re = data.params["a"], data.params["Re"]
    for c, cd in data.contacts.items():
        for j, row in enumerate(cd.profiles):
            if not row["success"]:
                continue
            color = _DEPTH_COLORS[j % 5]
            ax.plot(row["R"] * 1e3, row["z"] * 1e3, _STYLE.get(c, "-"), color=color,
                    label=_label(c, row["depth"]))  # fmt: skip
            if c == "stick":
                cc = parabola_coefficients(row["R0"], a, row["depth"], Re)
                R = np.linspace(row["R0"], Re, 200)
                ax.plot(R * 1e3, (cc[0] * R**2 + cc[1] * R + cc[2]) * 1e3, ":", color=color,
                        lw=0.9)  # fmt: skip
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("material radius R [mm]")
    ax.set_ylabel("z [mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="dotted: parabola eq. 9 (stick)", title_fontsize=8)
    ax.set_title("Fig. 5: membrane profiles" + _subtitle(data), fontsize=10)
    return fig


def fig_parabola_deviation(data: PaperData):
    """Fig. 6: (z - z_p)/z0 against R."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), layout="constrained")
    a, Re = data.params["a"], data.params["Re"]
    for c, cd in data.contacts.items():
        for j, row in enumerate(cd.profiles):
            if row["success"]:
                R, dev = parabola_deviation(row, a, Re)
                ax.plot(R * 1e3, dev, _STYLE.get(c, "-"), color=_DEPTH_COLORS[j % 5],
                        label=_label(c, row["depth"]))  # fmt: skip
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("material radius R [mm]")
    ax.set_ylabel("(z - z_p) / z0 [-]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Fig. 6: deviation from the parabolic profile (z0 = -d)" + _subtitle(data),
                 fontsize=10)  # fmt: skip
    return fig


def _E_figure(data: PaperData, log: bool):
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    E = data.E_values
    for c, cd in data.contacts.items():
        for j, d in enumerate(data.depths):
            ok = cd.E_grid["success"][:, j]
            for ax, key in zip(axes, ("force", "pressure"), strict=True):
                y = cd.E_grid[key][:, j]
                m = ok & (y > 0) if log else ok
                ax.plot(E[m] / 1e6, y[m], _STYLE.get(c, "-"), marker="o", ms=3,
                        color=_DEPTH_COLORS[j % 5], label=_label(c, d))  # fmt: skip
    if log and "stick" in data.contacts:
        # F exactly proportional to E without gravity: the reference for linearity.
        rows = data.contacts["stick"].profiles_nog
        for j, row in enumerate(rows):
            if row["success"]:
                axes[0].plot(E / 1e6, row["force"] * E / data.params["E"],
                             color=_DEPTH_COLORS[j % 5], lw=0.7, alpha=0.6,
                             ls=(0, (1, 2)))  # fmt: skip
        axes[0].plot([], [], color="0.4", lw=0.7, ls=(0, (1, 2)), label="stick, ρg = 0 (F ∝ E)")
    ylabels = ("total punch force F [N]", "liquid pressure P0 [Pa]")
    for ax, ylabel in zip(axes, ylabels, strict=True):
        ax.set_xlabel("Young's modulus E [MPa]")
        ax.set_ylabel(ylabel)
        if log:
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    p = data.params
    name = "Fig. 7: force and pressure against E (log–log)" if log else (
        "Fig. 8: force and pressure against E (linear)")  # fmt: skip
    fig.suptitle(f"{name}\nh0 = {p['h0'] * 1e3:g} mm, a = {p['a'] * 1e3:g} mm, "
                 f"Re = {p['Re'] * 1e3:g} mm, rho g = {p['rho'] * p['g']:g} N/m^3")  # fmt: skip
    return fig


def fig_force_pressure_loglog(data: PaperData):
    """Fig. 7: F and P0 against E, log–log."""
    return _E_figure(data, log=True)


def fig_force_pressure_linear(data: PaperData):
    """Fig. 8: F and P0 against E, linear axes."""
    return _E_figure(data, log=False)


def fig_pressure_ratio(data: PaperData):
    """Fig. 9: Fp/F against E."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), layout="constrained")
    E = data.E_values
    for c, cd in data.contacts.items():
        for j, d in enumerate(data.depths):
            ok = cd.E_grid["success"][:, j]
            ax.plot(E[ok] / 1e6, 100 * cd.E_grid["ratio"][ok, j], _STYLE.get(c, "-"), marker="o",
                    ms=3, color=_DEPTH_COLORS[j % 5], label=_label(c, d))  # fmt: skip
    ax.axhline(35.0, color="0.5", lw=0.8, ls=":", label="35 % (paper's bound)")
    ax.set_xscale("log")
    ax.set_xlabel("Young's modulus E [MPa]")
    ax.set_ylabel("Fp / F [%]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    p = data.params
    ax.set_title(f"Fig. 9: pressure share of the punch force\nh0 = {p['h0'] * 1e3:g} mm, "
                 f"a = {p['a'] * 1e3:g} mm, Re = {p['Re'] * 1e3:g} mm", fontsize=10)  # fmt: skip
    return fig


def fig_gravity(data: PaperData):
    """Gravity on vs off (paper Section 4): z, lam_s, lam_phi at E_ref, each depth."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), layout="constrained")
    contact = "stick" if "stick" in data.contacts else next(iter(data.contacts))
    cd = data.contacts[contact]
    for j, (row, row0) in enumerate(zip(cd.profiles, cd.profiles_nog, strict=True)):
        color = _DEPTH_COLORS[j % 5]
        for ax, key, scale in zip(axes, ("z", "lam_s", "lam_phi"), (1e3, 1, 1), strict=True):
            if row["success"]:
                ax.plot(row["R"] * 1e3, row[key] * scale, "-", color=color,
                        label=f"d = {row['depth'] * 1e3:g} mm, gravity on")  # fmt: skip
            if row0["success"]:
                ax.plot(row0["R"] * 1e3, row0[key] * scale, "--", color=color,
                        label=f"d = {row['depth'] * 1e3:g} mm, gravity off (ρ = 0)")  # fmt: skip
    for ax, ylabel in zip(axes, ("z [mm]", "meridional stretch λ_s [-]", "hoop stretch λ_φ [-]"),
                          strict=True):  # fmt: skip
        ax.set_xlabel("material radius R [mm]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Gravity on (solid) vs off (dashed), {contact} contact" + _subtitle(data))
    return fig


def fig_force_depth(data: PaperData):
    """Force against indentation depth at E_ref, gravity on and off, each law."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    D = data.force_depths * 1e3
    for k, (c, cd) in enumerate(data.contacts.items()):
        color = _DEPTH_COLORS[k % 5]
        for curve, ls, what in ((cd.depth_curve, "-", "gravity on"),
                                (cd.depth_curve_nog, "--", "gravity off")):  # fmt: skip
            ok = curve["success"]
            axes[0].plot(D[ok], curve["force"][ok], ls, marker="o", ms=3, color=color,
                         label=f"{c}, {what}")  # fmt: skip
            axes[1].plot(D[ok], 100 * curve["ratio"][ok], ls, marker="o", ms=3, color=color,
                         label=f"{c}, {what}")  # fmt: skip
    axes[0].set_ylabel("total punch force F [N]")
    axes[1].set_ylabel("Fp / F [%]")
    for ax in axes:
        ax.set_xlabel("indentation depth d [mm]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Force against indentation depth" + _subtitle(data))
    return fig


def fig_prestretch(data: PaperData):
    """Force against depth at E_ref for several pre-stretches, each law (log-log: the
    pre-stretched curves start linear, the unstretched one steeper)."""
    plt = _pyplot()
    laws = [(c, cd) for c, cd in data.contacts.items() if cd.prestretch_curves is not None]
    fig, axes = plt.subplots(1, max(1, len(laws)), figsize=(5.5 * max(1, len(laws)), 4.6),
                             layout="constrained", squeeze=False)  # fmt: skip
    D = data.force_depths * 1e3
    for ax, (c, cd) in zip(axes[0], laws, strict=False):
        pc = cd.prestretch_curves
        for k, lp in enumerate(pc["prestretch"]):
            ok = pc["success"][k]
            ax.loglog(D[ok], pc["force"][k][ok], "-", marker="o", ms=3,
                      color=plt.cm.viridis(k / max(1, len(pc["prestretch"]) - 1)),
                      label="no pre-stretch" if lp == 1.0 else f"pre-stretch {lp:g}")  # fmt: skip
        ax.set_title(f"{c} contact")
        ax.set_xlabel("indentation depth d [mm]")
        ax.set_ylabel("total punch force F [N]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle("Force against depth, pre-stretched membranes" + _subtitle(data))
    return fig


def fig_wrinkling(data: PaperData):
    """Where wrinkling matters: the relative force difference between the relaxed
    (tension-field) and the taut membrane over modulus and depth, in classes (identical,
    below 0.1 %, 0.1-1 %, 1-10 %, above 10 %); crosses mark cases whose taut solution is
    compressive."""
    plt = _pyplot()
    from matplotlib.colors import BoundaryNorm, ListedColormap

    w = data.wrinkling
    fig, ax = plt.subplots(figsize=(6.6, 4.8), layout="constrained")
    D, E = np.meshgrid(w["depth"] * 1e3, w["E"])
    diff = w["diff"]
    classes = np.where(diff == 0.0, 0, 1 + np.digitize(diff, [1e-3, 1e-2, 1e-1])).astype(float)
    classes[~np.isfinite(diff)] = np.nan
    cmap = ListedColormap(["#f2f2f2", "#fde0c5", "#f59e72", "#d1495b", "#6a040f"]).with_extremes(bad="white")
    mesh = ax.pcolormesh(D, E, classes, shading="nearest", cmap=cmap, norm=BoundaryNorm(np.arange(-0.5, 5), 5))
    bar = fig.colorbar(mesh, ax=ax, ticks=range(5), label="|F_relaxed / F_taut - 1|")
    bar.ax.set_yticklabels(["identical", "< 0.1 %", "0.1-1 %", "1-10 %", "> 10 %"])
    c = w["compressive"]
    ax.plot(D[c], E[c], "x", color="k", ms=5, label="taut solution compressive (T_phi < 0)")
    bad = ~np.isfinite(diff)
    ax.plot(D[bad], E[bad], "s", mfc="none", color="0.4", ms=6, label="not solved (fold)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("indentation depth d [mm]")
    ax.set_ylabel("Young's modulus E [Pa]")
    ax.legend(fontsize=7, loc="lower left", framealpha=0.9)
    ax.set_title(f"Wrinkling: relaxed vs taut force ({w['contact']}, h0 = {data.params['h0'] * 1e3:g} mm, water)",
                 fontsize=10)
    return fig


_DRAW = {
    "fig3": fig_stretches,
    "fig4": fig_tensions,
    "fig5": fig_profiles,
    "fig6": fig_parabola_deviation,
    "fig7": fig_force_pressure_loglog,
    "fig8": fig_force_pressure_linear,
    "fig9": fig_pressure_ratio,
    "gravity": fig_gravity,
    "force_depth": fig_force_depth,
    "prestretch": fig_prestretch,
    "wrinkling": fig_wrinkling,
}


def make_figures(data: PaperData, out_dir: str, names: Sequence[str] | None = None) -> list[str]:
    """Draw the figures of `data` and write them (atomically) as PNGs in `out_dir`.

    **Arguments:**

    - `data`: from `paper_data`.
    - `out_dir`: an existing, writable directory.
    - `names`: keys of `FIGURE_FILES` to draw (default all).

    **Returns:** the paths written, in order.
    """
    paths = []
    for name in names if names is not None else FIGURE_FILES:
        if name == "wrinkling" and data.wrinkling is None:
            if names is not None:
                raise ValueError("the wrinkling figure needs data.wrinkling (from wrinkling_data)")
            continue
        fig = _DRAW[name](data)
        path = os.path.join(out_dir, FIGURE_FILES[name])
        _save(fig, path)
        paths.append(path)
    return paths
