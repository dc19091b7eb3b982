"""`membrane-jax fit` on curves as devices write them: units in the header, loading-
unloading records, several labelled curves in one file, file rows of outliers.

Each test compares the fits of two equivalent inputs (the same data in other units, a
record and its loading rows alone, a labelled curve and its own file), never numbers
copied from the code's output. The synthetic data come from the solver without gravity
(`rho = 0`), with a deterministic 2 % ripple; the fits use `--rho 0` (closed form: fast).
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from membrane_jax._cli import InputError, main, write_text_atomic
from membrane_jax._fit_cli import read_curve_csv, read_curves_csv

H0 = 1e-3
GF = 9.80665e-3  # one gram-force, N
FIT = ("--h0", "1e-3", "--rho", "0")


@functools.cache
def synthetic(E: float, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(depth m, force N) of a membrane of modulus E, with a 2 % ripple on the force."""
    import membrane_jax

    depth = np.linspace(1e-3, 6e-3, n)
    force = np.asarray(membrane_jax.solve(E=E, h0=H0, depth=depth, rho=0.0).force)
    return depth, force * (1 + 0.02 * np.sin(2.3 * np.arange(n)))


def write_csv(path: Path, header: str, *columns) -> Path:
    """A CSV file with `header` and one row per element of the (equal-length) columns."""
    rows = zip(*columns, strict=True)
    lines = [header] + [",".join(c if isinstance(c, str) else repr(float(c)) for c in row)
                        for row in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def fit_json(capsys, *argv: str):
    code, out, err = run(capsys, "fit", *argv, "--json")
    assert code == 0, err
    return json.loads(out)


# --------------------------------------------------------------------------- units

# (header, SI value of one unit) for each spelling of a unit.
DEPTH_SPELLINGS = [("depth", 1.0), ("depth [m]", 1.0), ("depth_mm", 1e-3), ("Depth [mm]", 1e-3),
                   ("depth (mm)", 1e-3), ("depth( mm )", 1e-3), ("DEPTH[mm]", 1e-3),
                   ("depth_um", 1e-6), ("depth [\u00b5m]", 1e-6)]
FORCE_SPELLINGS = [("force (N)", 1.0), ("force_n", 1.0), ("force_mN", 1e-3), ("Force [mn]", 1e-3),
                   ("force (uN)", 1e-6), ("force [\u00b5N]", 1e-6), ("force_kN", 1e3),
                   ("force_kn", 1e3), ("force [gf]", GF), ("force (kgf)", 1e3 * GF)]


@pytest.mark.parametrize("depth_header, depth_unit", DEPTH_SPELLINGS)
def test_depth_units_are_converted_to_metres(tmp_path, depth_header, depth_unit):
    depth, force = synthetic(1e6)
    path = write_csv(tmp_path / "c.csv", f"{depth_header},force", depth / depth_unit, force)
    d, F, sigma = read_curve_csv(path)
    np.testing.assert_allclose(d, depth, rtol=1e-15)
    assert F.tolist() == force.tolist() and sigma is None


@pytest.mark.parametrize("force_header, force_unit", FORCE_SPELLINGS)
def test_force_and_sigma_units_are_converted_to_newtons(tmp_path, force_header, force_unit):
    depth, force = synthetic(1e6)
    sigma = 0.01 * force
    sigma_header = force_header.replace("force", "sigma").replace("Force", "Sigma")
    path = write_csv(tmp_path / "c.csv", f"depth,{force_header},{sigma_header}",
                     depth, force / force_unit, sigma / force_unit)
    d, F, s = read_curve_csv(path)
    assert d.tolist() == depth.tolist()
    np.testing.assert_allclose(F, force, rtol=1e-15)
    np.testing.assert_allclose(s, sigma, rtol=1e-15)


def test_sigma_without_unit_is_in_newtons(tmp_path):
    depth, force = synthetic(1e6)
    sigma = 0.01 * force
    path = write_csv(tmp_path / "c.csv", "depth_mm,force_mN,sigma", depth * 1e3, force * 1e3,
                     sigma)
    _, F, s = read_curve_csv(path)
    np.testing.assert_allclose(F, force, rtol=1e-15)
    assert s.tolist() == sigma.tolist()


@pytest.mark.parametrize("header, order, depth_unit, force_unit", [
    ("Depth [mm],force (mN),sigma_mN", "dfs", 1e-3, 1e-3),
    ("depth (um),force [gf],sigma [gf]", "dfs", 1e-6, GF),
    ("force_kgf,depth_mm,sigma_kgf", "fds", 1e-3, 1e3 * GF),
])
def test_fit_in_other_units_equals_the_si_fit(capsys, tmp_path, header, order, depth_unit,
                                              force_unit):
    depth, force = synthetic(1e6)
    sigma = 0.01 * force
    si = write_csv(tmp_path / "si.csv", "depth,force,sigma", depth, force, sigma)
    scaled = {"d": depth / depth_unit, "f": force / force_unit, "s": sigma / force_unit}
    other = write_csv(tmp_path / "other.csv", header, *(scaled[c] for c in order))
    want = fit_json(capsys, str(si), *FIT)
    code, out, err = run(capsys, "fit", str(other), *FIT, "--json")
    assert code == 0 and "millimetres" not in err, err
    got = json.loads(out)
    assert got["E"] == pytest.approx(want["E"], rel=1e-10)
    assert got["E_stderr"] == pytest.approx(want["E_stderr"], rel=1e-8)
    assert got["n_points"] == want["n_points"] == depth.size and "notes" not in got


@pytest.mark.parametrize("header, column, accepted", [
    ("depth_in,force", "depth_in", "m, mm, um"),
    ("depth [furlong],force", "depth [furlong]", "m, mm, um"),
    ("depth (mN),force", "depth (mN)", "m, mm, um"),
    ("depth,force_lbf", "force_lbf", "N, mN, uN"),
    ("depth,force [MN]", "force [MN]", "N, mN, uN"),
    ("depth,force,sigma (KN)", "sigma (KN)", "N, mN, uN"),
])
def test_unknown_unit_is_refused_with_the_accepted_ones(capsys, tmp_path, header, column,
                                                        accepted):
    columns = [[1e-3, 2e-3] for _ in header.split(",")]
    path = write_csv(tmp_path / "c.csv", header, *columns)
    with pytest.raises(InputError) as info:
        read_curve_csv(path)
    message = str(info.value)
    assert message.startswith(f"{path} line 1: column {column!r}: unknown ")
    assert accepted in message
    code, out, err = run(capsys, "fit", str(path), *FIT)
    assert code == 2 and out == "" and message in err


@pytest.mark.parametrize("header, quantity", [
    ("depth,depth_mm,force", "depth"), ("Force [N],depth,force", "force"),
    ("depth,force_mN,sigma,sigma (uN)", "sigma"), ("curve,depth,force,Curve", "curve"),
])
def test_two_columns_for_one_quantity_are_refused(capsys, tmp_path, header, quantity):
    n = len(header.split(","))
    path = write_csv(tmp_path / "c.csv", header, *([f"{k + 1}e-3"] for k in range(n)))
    code, out, err = run(capsys, "fit", str(path), *FIT)
    assert code == 2 and out == ""
    assert f"{path} line 1: duplicate column(s) {quantity!r}" in err


def test_curve_column_takes_no_unit(tmp_path):
    path = write_csv(tmp_path / "c.csv", "curve [mm],depth,force", ["A"], [1e-3], [0.1])
    with pytest.raises(InputError, match=r"column 'curve \[mm\]': the curve column takes no unit"):
        read_curves_csv(path)


def test_a_unit_that_overflows_is_refused(tmp_path):
    path = write_csv(tmp_path / "c.csv", "depth,force_kN", [1e-3], ["1e306"])
    with pytest.raises(InputError, match=r"row 1 \(line 2\), column 'force_kN': '1e306' kN"):
        read_curve_csv(path)


def test_cell_checks_apply_to_the_converted_values(tmp_path):
    path = write_csv(tmp_path / "c.csv", "depth_um,force", [1.0, "-0.5"], [0.1, 0.2])
    with pytest.raises(InputError, match=r"row 2 \(line 3\), column 'depth_um': depth must be"):
        read_curve_csv(path)


# --------------------------------------------------------------------------- loading-unloading


def unloading_record(depth, force, hold: int = 0):
    """A record that loads along (depth, force), holds `hold` rows, and unloads."""
    top = np.full(hold, depth[-1])
    down = depth[-2::-1][:6]
    return (np.concatenate([depth, top, down]),
            np.concatenate([force, force[-1] * (1 - 0.01 * np.arange(1, hold + 1)),
                            0.7 * force[-2::-1][:6]]))


@pytest.mark.parametrize("hold", [0, 2])
def test_loading_unloading_record_fits_its_loading_branch(capsys, tmp_path, hold):
    depth, force = synthetic(1e6)
    loading = write_csv(tmp_path / "loading.csv", "depth_mm,force", depth * 1e3, force)
    d, F = unloading_record(depth, force, hold)
    record = write_csv(tmp_path / "record.csv", "depth_mm,force", d * 1e3, F)
    n, left = depth.size, d.size - depth.size

    code, want, err = run(capsys, "fit", str(loading), *FIT)
    assert code == 0, err
    code, out, err = run(capsys, "fit", str(record), *FIT)
    assert code == 0, err
    note, rest = out.split("\n", 1)
    assert note.startswith(f"loading branch: {n} of {d.size} rows used (file rows 1-{n}); ")
    if hold:
        assert f"; {left} rows after the maximum depth 6 mm ignored ({hold} at the maximum, " \
            f"{left - hold} unloading)" in note
    else:
        assert f"; {left} unloading rows after the maximum depth 6 mm ignored" in note
    assert "maximum depth 6 mm" in note
    assert rest == want  # the same fit, reported below the note

    want = fit_json(capsys, str(loading), *FIT)
    got = fit_json(capsys, str(record), *FIT)
    assert got.pop("notes") == [note]
    assert got["E"] == pytest.approx(want["E"], rel=1e-10) and got["n_points"] == n


def test_record_that_never_unloads_is_used_whole(capsys, tmp_path):
    depth, force = synthetic(1e6)
    # A hold at the maximum with nothing after it, and noise before it: no cut.
    d = np.concatenate([depth[:4], depth[2:3], depth[4:], depth[-1:]])
    F = np.concatenate([force[:4], force[2:3], force[4:], force[-1:] * 1.01])
    path = write_csv(tmp_path / "c.csv", "depth,force", d, F)
    got = fit_json(capsys, str(path), *FIT)
    assert "notes" not in got and got["n_points"] == d.size
    code, out, _ = run(capsys, "fit", str(path), *FIT)
    assert code == 0 and "loading branch" not in out
    assert read_curve_csv(write_csv(tmp_path / "r.csv", "depth,force",
                                    *unloading_record(depth, force)))[0].size == depth.size + 6


# --------------------------------------------------------------------------- several curves


def two_curve_file(tmp_path: Path, unload_b: bool = False) -> tuple[Path, Path, Path, list[int]]:
    """A file with curves 'patient-3' and '1' on alternating rows, each curve's own file,
    and the file rows of curve '1'."""
    da, fa = synthetic(1e6)
    db, fb = synthetic(2e6)
    own_a = write_csv(tmp_path / "a.csv", "depth,force", da, fa)
    own_b = write_csv(tmp_path / "b.csv", "depth,force", db, fb)
    if unload_b:
        db, fb = unloading_record(db, fb)
    labels, depth, force, rows_b = [], [], [], []
    for i in range(max(da.size, db.size)):
        for label, d, f in (("patient-3", da, fa), ("1", db, fb)):
            if i < d.size:
                labels.append(f" {label} ")
                depth.append(d[i])
                force.append(f[i])
                if label == "1":
                    rows_b.append(len(labels))
    both = write_csv(tmp_path / "both.csv", "depth,Curve,force", depth, labels, force)
    return both, own_a, own_b, rows_b


def test_labelled_curves_fit_like_their_own_files(capsys, tmp_path):
    both, own_a, own_b, _ = two_curve_file(tmp_path)
    records = fit_json(capsys, str(both), *FIT)
    assert [(r["file"], r["curve"], r["status"]) for r in records] == [
        (str(both), "patient-3", "fitted"), (str(both), "1", "fitted")]
    for record, own in zip(records, (own_a, own_b), strict=True):
        want = fit_json(capsys, str(own), *FIT)
        assert record["result"]["E"] == pytest.approx(want["E"], rel=1e-10)
        assert record["result"]["n_points"] == want["n_points"]
        assert "notes" not in record

    code, out, err = run(capsys, "fit", str(both), *FIT)
    assert code == 0, err
    assert f"==> {both}:patient-3 <==\n" in out and f"==> {both}:1 <==\n" in out
    assert out.index(":patient-3 <==") < out.index(":1 <==")
    assert out.rstrip().splitlines()[-1] == "2 of 2 curves fitted"


def test_loading_branch_is_cut_per_curve(capsys, tmp_path):
    both, _, own_b, rows_b = two_curve_file(tmp_path, unload_b=True)
    a, b = fit_json(capsys, str(both), *FIT)
    assert "notes" not in a
    (note,) = b["notes"]
    n = synthetic(2e6)[0].size
    assert note.startswith(f"loading branch: {n} of {n + 6} rows used "
                           f"(file rows {rows_b[0]}-{rows_b[n - 1]}); 6 unloading rows")
    assert b["result"]["E"] == pytest.approx(fit_json(capsys, str(own_b), *FIT)["E"], rel=1e-10)
    code, out, _ = run(capsys, "fit", str(both), *FIT)
    assert code == 0 and f"==> {both}:1 <==\n{note}\n" in out


def test_labelled_curves_among_several_files(capsys, tmp_path):
    both, own_a, _, _ = two_curve_file(tmp_path)
    records = fit_json(capsys, str(own_a), str(both), *FIT)
    assert [(r["file"], r.get("curve")) for r in records] == [
        (str(own_a), None), (str(both), "patient-3"), (str(both), "1")]
    assert records[0]["result"]["E"] == pytest.approx(records[1]["result"]["E"], rel=1e-10)


def test_reader_groups_rows_by_label_in_order_of_appearance(tmp_path):
    path = write_csv(tmp_path / "c.csv", "curve,depth,force",
                     ["B", "A", "B", "A", "B"], [1e-3, 1e-3, 2e-3, 2e-3, 3e-3], [1, 2, 3, 4, 5])
    b, a = read_curves_csv(path)
    assert (b.label, a.label) == ("B", "A")
    assert b.rows.tolist() == [1, 3, 5] and b.force.tolist() == [1, 3, 5]
    assert a.rows.tolist() == [2, 4] and a.depth.tolist() == [1e-3, 2e-3]
    with pytest.raises(InputError, match="2 curves in the 'curve' column"):
        read_curve_csv(path)


def test_empty_curve_cell_is_refused(capsys, tmp_path):
    path = write_csv(tmp_path / "c.csv", "curve,depth,force",
                     ["A", "A", "  ", "B"], [1e-3, 2e-3, 3e-3, 1e-3], [0.1, 0.2, 0.3, 0.1])
    with pytest.raises(InputError) as info:
        read_curves_csv(path)
    assert str(info.value) == (
        f"{path} row 3 (line 4), column 'curve': empty cell; every row names its curve")
    code, out, err = run(capsys, "fit", str(path), *FIT)
    assert code == 2 and out == "" and str(info.value) in err


# --------------------------------------------------------------------------- fakes: plots, outliers


class FakeFits:
    """Stands in for `_fit.fit`, `fit_stiffness` and `plot_fit`: E = force[-1]/depth[-1];
    with `outliers`, its result marks the first and the last point as outliers."""

    def __init__(self, outliers: bool):
        self.outliers = outliers
        self.plots: list[tuple[str, str]] = []

    def fit(self, depth, force, h0=None, contact="stick", **kwargs):
        E = float(force[-1] / depth[-1])
        record = {"E": E, "contact": contact, "n_points": len(depth)}
        if self.outliers:
            record["outliers"] = [0, len(depth) - 1]
        return SimpleNamespace(success=True, contact=contact, to_dict=lambda: dict(record),
                               summary=lambda: f"fake fit {contact}: E = {E:.6g}")

    def fit_stiffness(self, depth, force, contact="stick", S0=None, **kwargs):
        return self.fit(depth, force, None, contact, **kwargs)

    def plot_fit(self, results, path, title=None):
        self.plots.append((os.path.basename(path), title))
        write_text_atomic(path, "plot")


@pytest.fixture
def fake(monkeypatch):
    from membrane_jax import _fit

    def install(outliers: bool = False) -> FakeFits:
        fits = FakeFits(outliers)
        monkeypatch.setattr(_fit, "fit", fits.fit)
        monkeypatch.setattr(_fit, "fit_stiffness", fits.fit_stiffness)
        monkeypatch.setattr(_fit, "plot_fit", fits.plot_fit)
        monkeypatch.setattr(_fit, "format_contacts", lambda results: "fake table")
        return fits

    return install


def small_two_curve_file(tmp_path: Path) -> Path:
    return write_csv(tmp_path / "run 1.csv", "curve,depth_mm,force",
                     ["A", "B/2", "A", "B/2", "A", "B/2", "B/2"],
                     [1, 1, 2, 2, 3, 3, 2], [0.1, 0.2, 0.2, 0.4, 0.3, 0.6, 0.5])


def test_one_plot_per_curve(capsys, tmp_path, fake):
    fits = fake()
    path = small_two_curve_file(tmp_path)
    plots = tmp_path / "plots"
    plots.mkdir()
    code, _, err = run(capsys, "fit", str(path), *FIT, "--plot", str(plots))
    assert code == 0, err
    assert sorted(fits.plots) == [("run 1_A.png", "run 1.csv:A"),
                                  ("run 1_B_2.png", "run 1.csv:B/2")]
    assert sorted(p.name for p in plots.iterdir()) == ["run 1_A.png", "run 1_B_2.png"]


def test_one_plot_file_for_several_curves_is_refused(capsys, tmp_path, fake):
    fits = fake()
    path = small_two_curve_file(tmp_path)
    code, out, err = run(capsys, "fit", str(path), *FIT, "--plot", str(tmp_path / "p.png"))
    assert code == 2 and out == "" and fits.plots == []
    assert f"{path} holds 2 curves" in err and "names an existing directory" in err
    # One labelled curve may go to one file.
    one = write_csv(tmp_path / "one.csv", "curve,depth,force", ["A", "A"], [1e-3, 2e-3], [1, 2])
    code, _, err = run(capsys, "fit", str(one), *FIT, "--plot", str(tmp_path / "p.png"))
    assert code == 0 and fits.plots == [("p.png", "one.csv:A")], err


def test_outlier_rows_are_file_rows(capsys, tmp_path, fake):
    fake(outliers=True)
    path = small_two_curve_file(tmp_path)
    a, b = fit_json(capsys, str(path), *FIT)
    # Curve A: rows 1, 3, 5; curve B/2: rows 2, 4, 6 (row 7 unloads, not fitted).
    assert a["result"]["outlier_rows"] == [1, 5] and a["result"]["outliers"] == [0, 2]
    assert b["result"]["outlier_rows"] == [2, 6] and len(b["notes"]) == 1
    code, out, _ = run(capsys, "fit", str(path), *FIT)
    assert code == 0
    assert "fake fit stick: E = 100\noutliers (file rows): 1, 5\n" in out
    assert "outliers (file rows): 2, 6\n" in out

    records = fit_json(capsys, str(path), *FIT, "--contact", "both")
    assert [r["result"][c]["outlier_rows"] for r in records for c in ("stick", "slip")] == [
        [1, 5], [1, 5], [2, 6], [2, 6]]
    code, out, _ = run(capsys, "fit", str(path), *FIT, "--contact", "both")
    assert "outliers (file rows, stick): 1, 5\n" in out
    assert "outliers (file rows, slip): 2, 6\n" in out


def test_no_outlier_rows_without_outliers(capsys, tmp_path, fake):
    fake(outliers=False)
    path = write_csv(tmp_path / "c.csv", "depth,force", [1e-3, 2e-3, 3e-3, 2e-3], [1, 2, 3, 2])
    got = fit_json(capsys, str(path), *FIT)
    assert "outlier_rows" not in got and got["n_points"] == 3 and len(got["notes"]) == 1
    code, out, _ = run(capsys, "fit", str(path), *FIT)
    assert code == 0 and "outliers" not in out


def test_notes_in_each_contacts_record_of_one_file(capsys, tmp_path, fake):
    fake(outliers=True)
    path = write_csv(tmp_path / "c.csv", "depth,force", [1e-3, 2e-3, 3e-3, 2e-3], [1, 2, 3, 2])
    got = fit_json(capsys, str(path), *FIT, "--contact", "both")
    assert sorted(got) == ["slip", "stick"]
    for record in got.values():
        assert record["outlier_rows"] == [1, 3]
        assert record["notes"] == [
            "loading branch: 3 of 4 rows used (file rows 1-3); 1 unloading row after the "
            "maximum depth 0.003 m ignored"]
