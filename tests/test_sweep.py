"""`membrane_jax.sweep`: grid layout, chunking, progress, CSV (fake solver), and one
real batched sweep against `solve`."""

from __future__ import annotations

import csv
import io
import math

import membrane_jax  # noqa: F401  (switches on float64)
import numpy as np
import pytest
from membrane_jax import _solve
from membrane_jax._solution import RESULTS
from membrane_jax._sweep import AXIS_ORDER, CSV_COLUMNS, sweep


class FakeSolution:
    def __init__(self, **fields):
        self.__dict__.update(fields)


class FakeSolve:
    """force = E*h0*depth (N, nonsense physics, exact bookkeeping); E < 1e3 fails."""

    def __init__(self):
        self.calls = []

    def __call__(self, *, E, h0, depth, a, Re, rho, g, contact, throw, n_segments, **kw):
        E, h0, depth = (np.asarray(v, dtype=float) for v in (E, h0, depth))
        self.calls.append(dict(n=E.size, contact=contact, n_segments=n_segments, throw=throw,
                               E=E.copy(), depth=depth.copy(), **kw))  # fmt: skip
        ok = E >= 1e3
        F = np.where(ok, E * h0 * depth * (2.0 if contact == "slip" else 1.0), np.nan)
        nan = np.where(ok, 1.0, np.nan)
        return FakeSolution(
            force=F, force_membrane=0.9 * F, force_pressure=0.1 * F, pressure=F * 10,
            R0=np.asarray(a) * nan, edge_angle=0.1 * nan, edge_tension=E * nan,
            lam_s0=1.01 * nan, lam_phi0=0.99 * nan, min_hoop_tension=-E * nan,
            first_integral_error=1e-12 * nan, wrinkled=ok, n_wrinkled_zones=ok.astype(int),
            result=np.where(ok, RESULTS.successful, RESULTS.no_convergence),
        )  # fmt: skip


@pytest.fixture
def fake(monkeypatch):
    f = FakeSolve()
    monkeypatch.setattr(_solve, "solve", f)
    return f


def test_grid_shape_axes_and_values(fake):
    E = [1e5, 1e6, 1e7]
    d = [2e-3, 6e-3]
    res = sweep(E=E, depth=d, h0=2e-3, chunk_size=4, progress=False)
    assert res.shape == (3, 2)
    assert list(res.axes) == ["E", "depth"]
    assert res.parameters["E"].shape == (3, 2)
    assert res.parameters["h0"][0, 0] == 2e-3
    want = np.asarray(E)[:, None] * 2e-3 * np.asarray(d)[None, :]
    np.testing.assert_allclose(res.force, want, rtol=0, atol=0)
    np.testing.assert_allclose(res.force_pressure_ratio, 0.1)
    assert res.success.all() and res.wrinkled.all()
    # 6 cases in chunks of at most 4 (solve pads its own batches).
    assert sorted(c["n"] for c in fake.calls) == [2, 4]
    assert all(c["throw"] is False for c in fake.calls)
    assert res.cases_per_second > 0


def test_axis_order_is_canonical_and_contact_axis_leads(fake):
    res = sweep(depth=[1e-3, 2e-3], E=[1e6, 2e6, 3e6], rho=[0.0, 1000.0],
                contact=["stick", "slip"], progress=False)  # fmt: skip
    assert list(res.axes) == ["contact", "E", "depth", "rho"]
    assert res.shape == (2, 3, 2, 2)
    assert res.parameters["contact"][1, 0, 0, 0] == "slip"
    np.testing.assert_allclose(res.force[1], 2 * res.force[0])
    assert {c["contact"] for c in fake.calls} == {"stick", "slip"}


def test_failures_are_per_case_and_nan(fake):
    res = sweep(E=[1e2, 1e6], progress=False)
    assert res.success.tolist() == [False, True]
    assert math.isnan(res.force[0]) and not res.wrinkled[0]
    assert res.message[0].startswith("no convergence") and res.message[1] == ""


def test_progress_bar_goes_to_the_stream(fake):
    stream = io.StringIO()
    sweep(E=np.linspace(1e6, 2e6, 5), chunk_size=2, stream=stream)
    lines = stream.getvalue().strip().splitlines()
    assert len(lines) == 3  # one line per chunk on a non-tty stream
    assert lines[-1].startswith("sweep [") and "5/5 cases (0 failed)" in lines[-1]
    quiet = io.StringIO()
    sweep(E=[1e6, 2e6], chunk_size=8, stream=quiet)  # one chunk: no bar by default
    assert quiet.getvalue() == ""


def test_solve_kwargs_are_passed_on(fake):
    sweep(E=1e6, depth=[1e-3, 2e-3, 6e-3, 7e-3], Re=0.05, rtol=1e-8, progress=False)
    assert sum(c["n"] for c in fake.calls) == 4
    assert all(c["rtol"] == 1e-8 and c["n_segments"] is None for c in fake.calls)
    fake.calls.clear()
    sweep(E=[1e6, 2e6], n_segments=64, progress=False)
    assert fake.calls[0]["n_segments"] == 64


def test_csv_round_trip(fake, tmp_path):
    res = sweep(E=[1e2, 1e6], depth=[3e-3], contact="slip", progress=False)
    path = tmp_path / "sweep.csv"
    res.to_csv(path)
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == list(CSV_COLUMNS)
    assert len(rows) == 2 and rows[0]["contact"] == "slip"
    assert rows[0]["force"] == "" and rows[0]["success"] == "false"
    assert float(rows[1]["force"]) == res.force[1, 0]
    for name in AXIS_ORDER:
        assert float(rows[1][name]) == res.parameters[name][1, 0]
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temporary


def test_bad_input_is_rejected_before_solving(fake):
    with pytest.raises(ValueError):
        sweep(E=[1e6, -1.0])
    with pytest.raises(ValueError):
        sweep(E=np.ones((2, 2)) * 1e6)
    with pytest.raises(ValueError):
        sweep(E=[])
    with pytest.raises(ValueError):
        sweep(contact="glue")
    with pytest.raises(ValueError):
        sweep(chunk_size=0)
    with pytest.raises(TypeError):
        sweep(profiles=True)
    assert fake.calls == []


@pytest.mark.integration
def test_real_sweep_matches_solve_and_scales_with_E():
    """Without gravity F is exactly proportional to E h0 (docs/model.md): a real sweep of 16
    cases in one 16-lane chunk agrees with that and with a direct batched solve."""
    E = np.array([0.5e6, 1e6, 2e6, 4e6])
    d = np.array([2e-3, 4e-3, 6e-3, 8e-3])
    res = sweep(E=E, depth=d, rho=0.0, chunk_size=16, progress=False)
    assert res.shape == (4, 4) and res.success.all()
    per_E = res.force / E[:, None]
    np.testing.assert_allclose(per_E, np.broadcast_to(per_E[1], per_E.shape), rtol=1e-7)
    EE, DD = np.meshgrid(E, d, indexing="ij")
    direct = membrane_jax.solve(EE.ravel(), 1e-3, DD.ravel(), rho=0.0)
    np.testing.assert_allclose(res.force.ravel(), np.asarray(direct.force), rtol=1e-12)
    np.testing.assert_allclose(res.pressure.ravel(), np.asarray(direct.pressure), rtol=1e-12)
    assert res.force[0, 0] > 0 and np.all(np.diff(res.force, axis=1) > 0)
