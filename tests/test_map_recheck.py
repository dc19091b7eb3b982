"""`benchmarks/map_recheck.py`: a map's non-successes are re-solved at the grid's exact
values through the map's harness, and the report says what changed. The solver is
stood in for by a fake `Worker` (no JAX solve)."""

from __future__ import annotations

import csv
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import map_recheck  # noqa: E402
import stability_map  # noqa: E402


def _write_csv(path, g, names, digits=6):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["contact", "E", "depth", "h0", "a", "result_name"])
        w.writeheader()
        for i, name in enumerate(names):
            w.writerow({"contact": g["contact"][i], "result_name": name,
                        **{k: format(float(g[k][i]), f".{digits}g") for k in ("E", "depth", "h0", "a")}})


def test_only_the_non_successes_are_solved_again_at_exact_values(monkeypatch, tmp_path):
    g = stability_map.build_grid(2, 3, ("stick", "slip"))  # h0 3.16e-4: not 6 digits
    n = len(g["E"])
    names = ["successful"] * n
    mid = np.sort(np.unique(g["h0"]))[1]
    deep = int(np.argmax((g["depth"] == np.max(g["depth"])) & (g["h0"] == mid)))
    shallow = int(np.argmax((g["depth"] == np.min(g["depth"])) & (g["h0"] == mid)))
    assert format(mid, ".6g") != repr(mid)
    names[deep] = names[shallow] = "no_convergence_steep"
    path = tmp_path / "map.csv"
    _write_csv(path, g, names)  # 6 digits: the inputs must come from the grid, not the CSV
    seen = []

    class FakeWorker:
        def __init__(self, in_process):
            self.compiled, self.restarts = set(), 0

        def run(self, key, contact, kw, limit):
            seen.extend(zip(kw["E"], kw["h0"], kw["depth"], strict=True))
            m = len(kw["E"])
            folded = kw["depth"] == np.max(g["depth"])  # the fix: deep lanes fold now
            result = np.where(folded, 3, 2)
            self.compiled.add(key)
            return "ok", dict(result=result, iterations=np.full(m, 5), first_integral_error=np.zeros(m),
                              force=np.full(m, np.nan), pressure=np.zeros(m), edge_angle=np.zeros(m)), 0.0

        def close(self):
            pass

    monkeypatch.setattr(stability_map, "Worker", FakeWorker)
    out = tmp_path / "report.md"
    assert map_recheck.main(["--csv", str(path), "--points", "2", "--minor-points", "3", "--workers", "1",
                             "--out", str(out)]) == 0
    exact = {(g["E"][i], g["h0"][i], g["depth"][i]) for i in (deep, shallow)}
    assert set(seen) == exact  # the two cases, at the grid's exact values
    report = out.read_text()
    assert "| `no_convergence_steep` | `edge_folded` | 1 |" in report
    assert "| `no_convergence_steep` | `no_convergence_steep` | 1 |" in report
    assert "Changed:" in report and stability_map.case_str(g, deep) in report
    assert stability_map.case_str(g, shallow) not in report


def test_a_csv_of_another_grid_is_refused(tmp_path):
    g = stability_map.build_grid(2, 2, ("stick", "slip"))
    path = tmp_path / "map.csv"
    _write_csv(path, g, ["edge_folded"] * len(g["E"]))
    with pytest.raises(SystemExit):
        map_recheck.main(["--csv", str(path), "--points", "3", "--minor-points", "2"])
    rows = list(csv.DictReader(open(path)))
    rows[0]["E"], rows[1]["E"] = rows[1]["E"], rows[0]["E"]
    if rows[0]["E"] != rows[1]["E"]:
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        with pytest.raises(SystemExit):
            map_recheck.main(["--csv", str(path), "--points", "2", "--minor-points", "2"])


_CHUNKS_RUN = []


class _OkWorker:
    """Every lane successful, force from its inputs (no JAX solve); counts its chunks."""

    def __init__(self, in_process):
        self.compiled, self.restarts = set(), 0

    def run(self, key, contact, kw, limit):
        m = len(kw["E"])
        self.compiled.add(key)
        _CHUNKS_RUN.append(key)
        return "ok", dict(result=np.zeros(m, dtype=int), iterations=np.full(m, 5),
                          first_integral_error=np.zeros(m), force=kw["E"] * kw["depth"],
                          pressure=kw["h0"], edge_angle=np.full(m, 0.1)), 0.0

    def close(self):
        pass


def _machine_lines_counted(monkeypatch):
    """`machine_lines` stood in for by one that says how many chunks had been solved when
    it was called: the report must carry the run's start (its commit, load and date)."""
    _CHUNKS_RUN.clear()
    monkeypatch.setattr(stability_map, "machine_lines",
                        lambda: [f"- machine: after {len(_CHUNKS_RUN)} chunks"])


def test_the_map_report_names_the_machine_as_the_run_started(monkeypatch, tmp_path):
    _machine_lines_counted(monkeypatch)
    monkeypatch.setattr(stability_map, "Worker", _OkWorker)
    real_check = stability_map.cross_check
    monkeypatch.setattr(stability_map, "cross_check", lambda g, out, k, *a: real_check(g, out, 0, *a))
    assert stability_map.main(["--quick", "--workers", "1", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "stability_map_quick.md").read_text()
    assert _CHUNKS_RUN and "- machine: after 0 chunks" in report


def test_the_recheck_report_names_the_machine_as_the_run_started(monkeypatch, tmp_path):
    g = stability_map.build_grid(2, 1, ("stick",))
    path = tmp_path / "map.csv"
    _write_csv(path, g, ["edge_folded"] * len(g["E"]), digits=17)
    _machine_lines_counted(monkeypatch)
    monkeypatch.setattr(stability_map, "Worker", _OkWorker)
    out = tmp_path / "report.md"
    assert map_recheck.main(["--csv", str(path), "--points", "2", "--minor-points", "1",
                             "--workers", "1", "--out", str(out)]) == 0
    report = out.read_text()
    assert _CHUNKS_RUN and "- machine: after 0 chunks" in report
