"""`benchmarks/stability_map.py --crosscheck`: the thin-layer successes of a map's CSV are
re-solved and compared with `solve_bvp`, and only those.

The solver and the reference are stood in for (no JAX solve, no SciPy solve), so the test
checks which cases are picked, what is written and that `--resume` solves nothing twice.
"""

from __future__ import annotations

import os
import sys
import types

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import stability_map  # noqa: E402

pytest.importorskip("scipy")
import tests.reference_scipy  # noqa: E402


def _map_csv(path) -> dict:
    """A map's CSV over a 1x1x1x1 grid (stick, slip x gravity on, off: 4 cases) plus one
    copy: case 0 succeeds at 4096 segments, 1 at 16, 2 folds at 4096, 3 succeeds at 2048,
    and 4 is a copy of 0."""
    g = stability_map.build_grid(1, 1, ("stick", "slip"))
    for key in list(g):
        g[key] = np.concatenate([g[key], g[key][:1]])
    n = len(g["E"])
    g["segments_expected"] = np.array([4096, 16, 4096, 2048, 4096])
    g["solved_as"] = np.array([0, 1, 2, 3, 0])
    ok, folded = stability_map.mj.RESULTS.successful, stability_map.mj.RESULTS.edge_folded
    out = dict(
        result=np.array([ok, ok, folded, ok, ok]), iterations=np.full(n, 9),
        first_integral_error=np.full(n, 1e-11), force=np.full(n, 0.1), pressure=np.full(n, 1.0),
        edge_angle=np.full(n, 0.2), time_per_case_s=np.full(n, 0.5), first_chunk=np.zeros(n, dtype=bool),
    )  # fmt: skip
    chk = dict(
        checked=np.zeros(n, dtype=bool), ref_success=np.zeros(n, dtype=bool),
        ref_force=np.full(n, np.nan), ref_pressure=np.full(n, np.nan),
        rel_force_err=np.full(n, np.nan), rel_P0_err=np.full(n, np.nan),
        ref_time_s=np.full(n, np.nan), ref_note=np.full(n, "", dtype=object),
    )  # fmt: skip
    stability_map.write_csv(path, g, out, chk)
    return g


def _fake_solve(calls):
    def solve(contact, throw, **kw):
        calls.append((contact, kw["E"], kw["h0"], kw["depth"], kw["rho"]))
        force = kw["E"] * kw["depth"]
        return types.SimpleNamespace(
            force=np.float64(force), pressure=np.float64(kw["h0"]), force_membrane=np.float64(0.5 * force),
            edge_angle=np.float64(0.25), success=np.bool_(True), result=np.int64(0),
        )  # fmt: skip

    return solve


def _fake_reference(contact, tol, n_nodes, **kw):
    force = kw["E"] * kw["depth"]
    if kw["rho"] == 0.0:  # met only a looser tolerance
        return dict(success=False, folded=False, tol_met=1e-7, force=force * (1 + 1e-6),
                    pressure=kw["h0"], force_membrane=0.5 * force, alpha0=0.25)  # fmt: skip
    return dict(success=True, folded=False, tol_met=tol, force=force * (1 + 2e-12),
                pressure=kw["h0"] * (1 + 3e-12), force_membrane=0.5 * force, alpha0=0.25)  # fmt: skip


def _run(tmp_path, *extra):
    return stability_map.main(["--crosscheck", str(tmp_path / "map.csv"), "--out", str(tmp_path), *extra])


def test_only_the_thin_layer_successes_are_compared(monkeypatch, tmp_path):
    g = _map_csv(tmp_path / "map.csv")
    calls = []
    monkeypatch.setattr(stability_map.mj, "solve", _fake_solve(calls))
    monkeypatch.setattr(tests.reference_scipy, "reference_solve", _fake_reference)
    assert _run(tmp_path) == 0
    # cases 0 and 3: the successes at >= 2048 segments that are not copies
    assert sorted(c[1:] for c in calls) == sorted(
        (g["E"][i], g["h0"][i], g["depth"][i], g["rho"][i]) for i in (0, 3)
    )
    text = (tmp_path / "stability_map_crosscheck.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| st") or line.startswith("| sl")]
    assert len(rows) == 2
    assert "1 compared (both successful): force error worst 2.0e-12" in text
    assert "1 against a reference that met only a looser tolerance" in text
    assert "2 of 2 cases done" in text


def test_resume_solves_nothing_twice(monkeypatch, tmp_path):
    _map_csv(tmp_path / "map.csv")
    calls = []
    monkeypatch.setattr(stability_map.mj, "solve", _fake_solve(calls))
    monkeypatch.setattr(tests.reference_scipy, "reference_solve", _fake_reference)
    _run(tmp_path, "--limit", "1")
    assert len(calls) == 1
    _run(tmp_path, "--resume")
    assert len(calls) == 2  # only the case not done before
    text = (tmp_path / "stability_map_crosscheck.md").read_text()
    assert "2 of 2 cases done" in text
    assert "1 compared" in text and "1 against a reference" in text


def test_a_lower_segment_threshold_takes_more_cases(monkeypatch, tmp_path):
    _map_csv(tmp_path / "map.csv")
    calls = []
    monkeypatch.setattr(stability_map.mj, "solve", _fake_solve(calls))
    monkeypatch.setattr(tests.reference_scipy, "reference_solve", _fake_reference)
    _run(tmp_path, "--crosscheck-segments", "16")
    assert len(calls) == 3  # the 16-segment success too; never the fold or the copy
