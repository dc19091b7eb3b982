"""The paper's claims (Sections 3–4), checked on the model rather than on pictures.

One module-scoped batch per contact law (stick, slip; profiles on: two compiled
programs) holds every case. The bounds are the measured values (see
docs/figures.md, "Measured claims") with a margin; where the model departs from the
paper's wording the test asserts what the model does and says so.
"""

from __future__ import annotations

import numpy as np
import pytest
from membrane_jax import _plot

pytestmark = pytest.mark.integration

E_VALUES = np.array([1e4, 10**4.5, 1e5, 10**5.5, 1e6, 10**6.5, 1e7])
DEPTHS = (2e-3, 6e-3, 10e-3)


@pytest.fixture(scope="module")
def data():
    return _plot.paper_data(E_values=E_VALUES, depths=DEPTHS, force_depths=[6e-3])


@pytest.fixture(scope="module")
def metrics(data):
    return _plot.paper_metrics(data)


def _m(metrics, contact, depth_mm):
    return metrics[f"{contact}/{depth_mm}mm"]


def test_every_case_solved(data, metrics):
    assert metrics["all_success"]
    for cd in data.contacts.values():
        assert all(r["success"] for r in cd.profiles + cd.profiles_nog)


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_force_close_to_linear_in_E_at_moderate_and_large_depth(metrics, contact):
    # Paper: F almost linear in E for 0.1-10 MPa. Measured log-log slopes: 0.95-0.96
    # (6 mm) and 0.98 (10 mm) over 0.1-10 MPa, 0.99-1.00 over 1-10 MPa.
    for d in (6, 10):
        m = _m(metrics, contact, d)
        assert 0.94 <= m["slope_0.1-10MPa"] <= 1.0
        assert 0.985 <= m["slope_1-10MPa"] <= 1.0
        assert m["slope_0.01-0.1MPa"] < 0.8  # the paper: non-linear below 0.1 MPa


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_force_not_linear_in_E_at_2mm(metrics, contact):
    # A departure from the paper's wording: at d = 2 mm gravity (G = rho g Re^2/C)
    # still matters at 1 MPa, so the 0.1-10 MPa slope is only ~0.77 (0.92 over 1-10).
    m = _m(metrics, contact, 2)
    assert 0.70 <= m["slope_0.1-10MPa"] <= 0.85
    assert 0.88 <= m["slope_1-10MPa"] <= 0.95


def test_pressure_share_bounds(data, metrics):
    # Paper: Fp/F < 35 % on its grid, tending to ~3 % at high E, independent of depth.
    # Measured: max 33.9 % (slip, 2 mm, 0.01 MPa); 2.1-2.5 % at 10 MPa.
    high = []
    for c in ("stick", "slip"):
        ratio = data.contacts[c].E_grid["ratio"]
        assert np.nanmax(ratio) < 0.35
        assert np.nanmax(ratio) > 0.30
        assert np.all(np.diff(ratio, axis=0) < 0)  # falls with E ...
        assert np.all(np.diff(ratio, axis=1) < 0)  # ... and with depth
        for d in (2, 6, 10):
            high.append(_m(metrics, c, d)["ratio_at_Emax"])
    high = np.array(high)
    assert np.all((high > 0.015) & (high < 0.03))
    assert high.max() - high.min() < 0.005  # nearly independent of depth


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_profiles_near_parabolic(metrics, contact):
    # Paper: < 2 % for the larger depths, up to 5 % at the smallest. Measured max
    # |(z - z_p)/z0|: stick 2.0 / 2.4 / 2.9 %, slip 3.8 / 1.9 / 2.6 % (2 / 6 / 10 mm).
    for d in (2, 6, 10):
        m = _m(metrics, contact, d)
        assert 0.01 < m["max_abs_parabola_deviation"] < 0.045
        # Paper, Fig. 5: the parabolas meet z = 0 at R ~ 0.025 m.
        assert abs(m["parabola_zero_crossing_R"] - 0.025) < 1e-3


def test_stick_slip_difference_near_the_punch(metrics):
    # Paper: up to ~20 % in the tensions near the punch. Measured at the punch edge:
    # T_s(slip)/T_s(stick) - 1 = -22 / -21 / -18 %; T_phi +53..56 % (T_phi is small
    # there); force -10 to -11 %.
    for d in (2, 6, 10):
        m = _m(metrics, "slip", d)
        assert -0.25 < m["edge_Ts_slip_vs_stick"] < -0.15
        assert 0.45 < m["edge_Tphi_slip_vs_stick"] < 0.65
        assert -0.13 < m["force_slip_vs_stick"] < -0.08


@pytest.mark.parametrize("contact", ["stick", "slip"])
def test_gravity_changes_shape_and_stretches_slightly(metrics, contact):
    # Paper: gravity's effect is insignificant except on the hoop stretch.
    for d in (6, 10):
        m = _m(metrics, contact, d)
        assert m["gravity_max_dz_over_d"] < 0.01
        assert m["gravity_max_dlam_s_rel"] < 0.03
        assert m["gravity_max_dlam_phi_rel"] < 0.06
        assert m["gravity_max_dlam_s"] < 1e-3 and m["gravity_max_dlam_phi"] < 1e-3
        assert 0 < m["gravity_force_change"] < 0.04
    for d in (2, 6, 10):
        m = _m(metrics, contact, d)
        # the hoop stretch is the one that shows it
        assert m["gravity_max_dlam_phi_rel"] > m["gravity_max_dlam_s_rel"]
    # At 2 mm (E = 1 MPa) it is not negligible: ~4 % of d in shape, ~25 % in force.
    m = _m(metrics, contact, 2)
    assert 0.02 < m["gravity_max_dz_over_d"] < 0.06
    assert 0.15 < m["gravity_force_change"] < 0.35


@pytest.mark.parametrize("contact", _plot.CONTACTS)
def test_prestretch_raises_the_force(data, contact):
    """Beyond the paper: a pre-stretched membrane is stiffer at every pre-stretch drawn,
    and the unstretched row is the unstretched curve."""
    pc = data.contacts[contact].prestretch_curves
    assert np.all(pc["success"])
    assert list(pc["prestretch"]) == sorted(pc["prestretch"]) and pc["prestretch"][0] == 1.0
    assert np.all(np.diff(pc["force"][:, 0]) > 0)
    np.testing.assert_allclose(pc["force"][0], data.contacts[contact].depth_curve["force"], rtol=1e-12)


def test_prestretch_figure_is_drawn(data, tmp_path):
    (path,) = _plot.make_figures(data, str(tmp_path), ["prestretch"])
    assert path.endswith(_plot.FIGURE_FILES["prestretch"])
    with open(path, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
