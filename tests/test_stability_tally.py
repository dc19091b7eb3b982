"""`benchmarks/stability_tally.py`: re-solves override the map, later ones win, copies
follow their representative, and cases a re-solve did not run keep the map's outcome."""

from __future__ import annotations

import csv
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import stability_tally  # noqa: E402

FIELDS = ("contact", "gravity", "E", "depth", "h0", "a_over_Re", "solved_as", "result_name")
HEAD = ("| contact | gravity | E (Pa) | depth (m) | h0 (m) | a/Re | segments | copies | map | outcome | "
        "evaluations | first-integral error | first call (s) | warm (s) | limit (s) | verdict |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")


def _retry(path, rows):
    with open(path, "w") as f:
        f.write(HEAD)
        for contact, E, outcome in rows:
            f.write(f"| {contact} | on | {E} | 1e-06 | 0.001 | 0.1 | 16 | 1 | timed_out | {outcome} |"
                    " 7 | 1e-12 | 1.0 | 1.0 | 30 | compile only |\n")


def test_later_re_solves_win_and_copies_follow(tmp_path):
    rows = [  # 0: fails in the map, 1: a copy of 0, 2: folded, 3: fails, never re-solved
        ("stick", "on", "1000", "1e-06", "0.001", "0.1", "0", "timed_out"),
        ("slip", "on", "1000", "1e-06", "0.001", "0.1", "0", "timed_out"),
        ("stick", "on", "2000", "1e-06", "0.001", "0.1", "2", "edge_folded"),
        ("stick", "on", "3000", "1e-06", "0.001", "0.1", "3", "no_convergence"),
    ]
    path = tmp_path / "map.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIELDS)
        w.writerows(rows)
    _retry(tmp_path / "r1.md", [("stick", "1e+03", "no_convergence"), ("stick", "3e+03", "not run (budget)")])
    _retry(tmp_path / "r2.md", [("stick", "1e+03", "successful")])
    out = tmp_path / "tally.md"
    stability_tally.main(["--csv", str(path), str(tmp_path / "r1.md"), str(tmp_path / "r2.md"), "--out", str(out)])
    text = out.read_text()
    assert "**2 of 4 successful (50.0 %)**, 1 folded" in text
    assert "| `no_convergence` | 1 | 1 | 0 |" in text  # row 3 keeps the map's outcome
    # with only the first re-solve, rows 0 and 1 take its no_convergence
    stability_tally.main(["--csv", str(path), str(tmp_path / "r1.md"), "--out", str(out)])
    assert "| `no_convergence` | 3 | 1 | 2 |" in out.read_text()


def _write_map(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIELDS)
        w.writerows(rows)


def test_failures_with_evidence_of_the_fold_are_counted_apart(tmp_path):
    rows = [  # 0, 1: fail in the map (re-solved below); 2: successful; 3, 4: a column that folds
        ("stick", "on", "1000", "1e-06", "0.001", "0.1", "0", "no_convergence"),
        ("stick", "on", "2000", "1e-06", "0.001", "0.1", "1", "no_convergence"),
        ("stick", "on", "3000", "1e-06", "0.001", "0.1", "2", "successful"),
        ("stick", "on", "4000", "1e-06", "0.001", "0.1", "3", "edge_folded"),
        ("stick", "on", "4000", "0.02", "0.001", "0.1", "4", "no_convergence_steep"),
    ]
    _write_map(tmp_path / "map.csv", rows)
    folded = "single, k = 5; solve_bvp: folded solution (tol 1e-10), edge angle 2.00 rad, 3 s"
    unconverged = "single, k = 5; solve_bvp: not converged (last iterate folded), 9 s"
    with open(tmp_path / "r.md", "w") as f:
        f.write(HEAD)
        for E, verdict in (("1e+03", folded), ("2e+03", unconverged)):
            f.write(f"| stick | on | {E} | 1e-06 | 0.001 | 0.1 | 16 | 1 | no_convergence | no_convergence_steep |"
                    f" 190 | 0.5 | 1.0 | | | {verdict} |\n")
    out = tmp_path / "tally.md"
    stability_tally.main(["--csv", str(tmp_path / "map.csv"), str(tmp_path / "r.md"), "--out", str(out)])
    text = out.read_text()
    assert "**1 of 5 successful (20.0 %)**, 1 folded" in text
    # Row 0 by the peer's converged fold, row 4 by the fold above it in its column; row 1
    # (the peer's unconverged iterate proves nothing) stays a numerical failure.
    assert "Of the 3 numerical failures, 1 are cases where `solve_bvp` converges to a folded solution and 1 more" in text
    assert "1 columns have a fold, none has a success deeper than it" in text
    assert "within the model: 1 of 2 (50.0 %)." in text
    assert ("| stick | on | 1e+03 | 1e-06 | 0.001 | 0.1 | `no_convergence_steep` | r.md | 1 | folded solution "
            "(tol 1e-10), edge angle 2.00 rad, 3 s | solve_bvp folds |") in text
    assert "| `no_convergence_steep` | r.md | 1 | not converged (last iterate folded), 9 s | - |" in text
    assert "| `no_convergence_steep` | map | 1 | - | deeper than the fold at 1e-06 m |" in text
    # A success deeper than a fold anywhere on the map: depth is no evidence at all.
    rows.append(("stick", "on", "4000", "0.01", "0.001", "0.1", "5", "successful"))
    _write_map(tmp_path / "map.csv", rows)
    stability_tally.main(["--csv", str(tmp_path / "map.csv"), str(tmp_path / "r.md"), "--out", str(out)])
    text = out.read_text()
    assert "but 1 have a success deeper than it, so depth is not used as evidence" in text
    assert "| `no_convergence_steep` | map | 1 | - | - |" in text


def test_the_derived_map_is_drawn(tmp_path, monkeypatch):
    rows = [
        ("stick", "on", "1000", "1e-06", "0.001", "0.1", "0", "boundary_layer_too_thin"),
        ("stick", "on", "1000", "0.02", "0.001", "0.1", "1", "edge_folded"),
        ("slip", "off", "1e+06", "1e-06", "0.001", "0.1", "2", "successful"),
    ]
    _write_map(tmp_path / "map.csv", rows)
    _retry(tmp_path / "r1.md", [("stick", "1e+03", "successful")])
    drawn = {}
    import stability_map

    real_plot = stability_map.plot_map

    def spy(g, out, path):  # records what the figure gets, then draws it
        drawn.update(g=g, result=out["result"], path=path)
        real_plot(g, out, path)

    monkeypatch.setattr(stability_map, "plot_map", spy)
    png = tmp_path / "tally.png"
    stability_tally.main(["--csv", str(tmp_path / "map.csv"), str(tmp_path / "r1.md"),
                          "--out", str(tmp_path / "t.md"), "--png", str(png)])
    import membrane_jax as mj

    assert drawn["path"] == str(png)
    assert list(drawn["result"]) == [mj.RESULTS.successful, mj.RESULTS.edge_folded, mj.RESULTS.successful]
    assert list(drawn["g"]["gravity"]) == [True, True, False]
    assert list(drawn["g"]["E"]) == [1000.0, 1000.0, 1e6]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Figure:" in (tmp_path / "t.md").read_text()
