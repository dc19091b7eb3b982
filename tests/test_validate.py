"""Input validation: parameter checks and the CSV reader (pure NumPy, no solver)."""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from membrane_jax._validate import (
    CONTACT_LAWS,
    DEFAULTS,
    ParameterError,
    check_parameters,
    read_cases_csv,
)


def params(**overrides):
    base = {k: DEFAULTS[k] for k in ("E", "h0", "depth", "contact", "a", "Re", "rho", "g")}
    base.update(overrides)
    return base


def write(tmp_path: Path, text: str, name: str = "cases.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# --------------------------------------------------------------------- parameters


def test_defaults_are_the_papers_case():
    assert DEFAULTS == {
        "E": 1e6,
        "h0": 1e-3,
        "depth": 6e-3,
        "contact": "stick",
        "a": 5.5e-3,
        "Re": 0.05,
        "rho": 1000.0,
        "g": 9.81,
        "prestretch": 1.0,
    }
    assert CONTACT_LAWS == ("stick", "slip", "rounded")


def test_defaults_pass_without_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = check_parameters(**params())
    assert out["contact"] == "stick"
    for key in ("E", "h0", "depth", "a", "Re", "rho", "g"):
        assert isinstance(out[key], np.ndarray)
        assert out[key].dtype == np.float64
        assert out[key].shape == ()
        assert float(out[key]) == DEFAULTS[key]


def test_broadcasting():
    out = check_parameters(**params(E=[1e5, 1e6, 1e7], depth=[[1e-3], [2e-3]], contact="slip"))
    for key in ("E", "h0", "depth", "a", "Re", "rho", "g"):
        assert out[key].shape == (2, 3)
        assert out[key].flags.writeable
    np.testing.assert_array_equal(out["E"][1], [1e5, 1e6, 1e7])
    np.testing.assert_array_equal(out["depth"][:, 0], [1e-3, 2e-3])
    assert out["contact"] == "slip"


def test_gravity_off_is_allowed():
    out = check_parameters(**params(rho=0.0, g=0.0))
    assert float(out["rho"]) == 0.0 and float(out["g"]) == 0.0


@pytest.mark.parametrize(
    "name, value, fragment",
    [
        ("E", -1.0, "E must be finite and > 0 Pa; got E=-1.0"),
        ("E", 0.0, "E must be finite and > 0 Pa; got E=0.0"),
        ("E", math.nan, "got E=nan"),
        ("E", math.inf, "got E=inf"),
        ("h0", 0.0, "h0 must be finite and > 0 m; got h0=0.0"),
        ("h0", -1e-3, "got h0=-0.001"),
        ("depth", 0.0, "depth must be finite and > 0 m; got depth=0.0"),
        ("depth", -6e-3, "got depth=-0.006"),
        ("a", 0.0, "a must be finite and > 0 m; got a=0.0"),
        ("Re", -0.05, "Re must be finite and > 0 m; got Re=-0.05"),
        ("rho", -1.0, "rho must be finite and >= 0 kg/m^3; got rho=-1.0"),
        ("g", -9.81, "g must be finite and >= 0 m/s^2; got g=-9.81"),
        ("g", math.nan, "got g=nan"),
    ],
)
def test_out_of_range_scalar(name, value, fragment):
    with pytest.raises(ValueError) as info:
        check_parameters(**params(**{name: value}))
    assert fragment in str(info.value)
    assert "element" not in str(info.value)
    assert isinstance(info.value, ParameterError)
    assert info.value.parameter == name


def test_out_of_range_array_names_the_element():
    with pytest.raises(ValueError) as info:
        check_parameters(**params(E=[1e6, 2e6, 3e6, -1.0, -2.0]))
    assert str(info.value) == "E must be finite and > 0 Pa; got E=-1.0 (element 3)"


def test_out_of_range_2d_array_names_the_index():
    E = np.full((2, 3), 1e6)
    E[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"got E=nan \(element \(1, 2\)\)"):
        check_parameters(**params(E=E))


def test_a_must_be_below_Re():
    with pytest.raises(ValueError, match=r"a must be < Re.*a=0\.05 m, Re=0\.05 m"):
        check_parameters(**params(a=0.05))
    with pytest.raises(ValueError, match=r"a=0\.06 m, Re=0\.05 m \(element 1\)"):
        check_parameters(**params(a=[1e-3, 0.06]))
    # elementwise after broadcasting
    with pytest.raises(ValueError, match=r"a=0\.02 m, Re=0\.01 m \(element \(1, 1\)\)"):
        check_parameters(**params(a=[[1e-3], [2e-2]], Re=[0.05, 0.01]))


def test_depth_beyond_geometry():
    check_parameters(**params(depth=0.05))  # = Re: allowed
    with pytest.raises(ValueError, match=r"depth must be <= Re.*depth=0\.06 m"):
        check_parameters(**params(depth=0.06))


def test_depth_in_millimetres_is_named_in_error():
    with pytest.raises(ValueError) as info:
        check_parameters(**params(depth=6.0))
    assert "depth=6.0 m looks like millimetres; depth is in metres" in str(info.value)


@pytest.mark.parametrize("contact", ["stiff", "", "STICKY", None, 3, ["stick"]])
def test_unknown_contact(contact):
    with pytest.raises(ValueError, match=r"contact must be one of 'stick', 'slip', 'rounded'"):
        check_parameters(**params(contact=contact))


def test_contact_is_normalised():
    assert check_parameters(**params(contact=" Slip "))["contact"] == "slip"
    assert check_parameters(**params(contact="rounded"))["contact"] == "rounded"


@pytest.mark.parametrize("value", ["abc", 1 + 2j, {"E": 1}])
def test_non_numeric(value):
    with pytest.raises(ValueError, match=r"^E must be a real number"):
        check_parameters(**params(E=value))


def test_shapes_that_do_not_broadcast():
    with pytest.raises(ValueError) as info:
        check_parameters(**params(E=np.ones(3) * 1e6, depth=np.ones(2) * 1e-3))
    message = str(info.value)
    assert "broadcast" in message
    assert "E: (3,)" in message and "depth: (2,)" in message and "h0: ()" in message


@pytest.mark.parametrize(
    "name, value, fragment",
    [
        ("h0", 0.03, "h0=0.03 m looks like millimetres"),
        ("a", 0.2, "a=0.2 m looks like millimetres"),
        ("E", 50.0, "E=50.0 Pa"),
        ("E", 1e12, "E=1000000000000.0 Pa"),
    ],
)
def test_suspicious_units_warn(name, value, fragment):
    overrides = {name: value}
    if name == "a":
        overrides["Re"] = 0.5
    with pytest.warns(UserWarning, match=fragment):
        check_parameters(**params(**overrides))


def test_suspicious_depth_warns_when_geometry_allows_it():
    with pytest.warns(UserWarning, match=r"depth=0\.06 m looks like millimetres"):
        check_parameters(**params(depth=0.06, Re=0.5))
    with pytest.warns(UserWarning, match=r"Re=2\.0 m"):
        check_parameters(**params(Re=2.0))


# --------------------------------------------------------------------------- CSV


def test_csv_subset_of_columns_and_defaults(tmp_path):
    path = write(tmp_path, "depth,E,contact\n2e-3,1e5,slip\n6e-3,1e6,stick\n")
    rows = read_cases_csv(path)
    assert len(rows) == 2
    assert rows[0] == dict(DEFAULTS, depth=2e-3, E=1e5, contact="slip")
    assert rows[1] == dict(DEFAULTS, depth=6e-3, E=1e6, contact="stick")
    assert list(rows[0]) == ["E", "h0", "depth", "contact", "a", "Re", "rho", "g", "prestretch"]
    assert all(isinstance(rows[0][k], float) for k in rows[0] if k != "contact")


def test_csv_all_columns_whitespace_bom_and_blank_lines(tmp_path):
    text = (
        "\ufeff E , h0,depth,contact,a,Re,rho,g\n"
        "1e6, 1e-3 ,6e-3, Slip ,5.5e-3,0.05,0,0\n"
        "\n"
        ",,,,,,,\n"
        "2e6,2e-3,3e-3,rounded,4e-3,0.04,1000,9.81\n"
        "\n"
    )
    rows = read_cases_csv(write(tmp_path, text))
    assert [r["contact"] for r in rows] == ["slip", "rounded"]
    assert rows[0]["rho"] == 0.0 and rows[1]["Re"] == 0.04


def test_csv_header_only(tmp_path):
    with pytest.raises(ValueError, match=r"cases\.csv: no data rows"):
        read_cases_csv(write(tmp_path, "E,depth\n"))


@pytest.mark.parametrize("text", ["", "\n\n", " , \n"])
def test_csv_empty_file(tmp_path, text):
    with pytest.raises(ValueError, match=r"cases\.csv: empty file"):
        read_cases_csv(write(tmp_path, text))


def test_csv_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.csv: no such file"):
        read_cases_csv(tmp_path / "nope.csv")


def test_csv_directory(tmp_path):
    with pytest.raises(ValueError, match="is a directory"):
        read_cases_csv(tmp_path)


def test_csv_unknown_columns(tmp_path):
    with pytest.raises(ValueError) as info:
        read_cases_csv(write(tmp_path, "E,depht,mu\n1e6,1e-3,3\n"))
    message = str(info.value)
    assert "unknown column(s) 'depht', 'mu'" in message
    assert "allowed columns: E, h0, depth, contact, a, Re, rho, g" in message


def test_csv_duplicate_columns(tmp_path):
    with pytest.raises(ValueError, match=r"duplicate column\(s\) 'E'"):
        read_cases_csv(write(tmp_path, "E,E\n1e6,1e6\n"))


CELL_ERRORS = [
    ("E", "abc", r"'abc' is not a number"),
    ("E", "", r"empty cell"),
    ("E", "nan", r"'nan' is not a finite number"),
    ("depth", "inf", r"'inf' is not a finite number"),
    ("E", "-1", r"E must be finite and > 0 Pa; got E=-1\.0"),
    ("h0", "0", r"h0 must be finite and > 0 m; got h0=0\.0"),
    ("rho", "-1000", r"rho must be finite and >= 0"),
    ("contact", "sticky", r"contact must be one of 'stick', 'slip', 'rounded'"),
    ("a", "0.06", r"a must be < Re"),
    ("depth", "0.2", r"depth must be <= Re"),
]


@pytest.mark.parametrize("column, cell, fragment", CELL_ERRORS)
def test_csv_bad_cell_names_file_row_line_and_column(tmp_path, column, cell, fragment):
    header = ["E", "h0", "depth", "contact", "a", "rho"]
    good = ["1e6", "1e-3", "6e-3", "stick", "5.5e-3", "1000"]
    bad = list(good)
    bad[header.index(column)] = cell
    lines = [",".join(header), ",".join(good), "", ",".join(good), ",".join(bad)]
    path = write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(ValueError) as info:
        read_cases_csv(path)
    message = str(info.value)
    assert f"cases.csv row 3 (line 5), column '{column}': " in message
    assert re.search(fragment, message), message


def test_csv_a_not_below_default_Re_names_column_a(tmp_path):
    with pytest.raises(ValueError, match=r"row 1 \(line 2\), column 'a': a must be < Re"):
        read_cases_csv(write(tmp_path, "Re\n0.004\n"))


def test_csv_wrong_number_of_cells(tmp_path):
    with pytest.raises(ValueError, match=r"row 2 \(line 3\): expected 2 cells.*got 3"):
        read_cases_csv(write(tmp_path, "E,depth\n1e6,1e-3\n1e6,1e-3,5\n"))
    with pytest.raises(ValueError, match=r"row 1 \(line 2\): expected 2 cells.*got 1"):
        read_cases_csv(write(tmp_path, "E,depth\n1e6\n"))


def test_csv_quoted_multiline_counts_physical_lines(tmp_path):
    path = write(tmp_path, 'contact,E\n"stick",1e6\n"sli\np",1e6\nslip,x\n')
    with pytest.raises(ValueError, match=r"row 2 \(line 4\), column 'contact'"):
        read_cases_csv(path)


def test_csv_not_utf8(tmp_path):
    path = tmp_path / "cases.csv"
    path.write_bytes(b"E\n\xff\xfe\x00\x01\n")
    with pytest.raises(ValueError, match="cases.csv"):
        read_cases_csv(path)


def test_csv_suspicious_units_warn_with_row(tmp_path):
    path = write(tmp_path, "depth,Re\n6e-3,0.05\n0.06,0.5\n")
    with pytest.warns(UserWarning, match=r"cases\.csv row 2 \(line 3\): depth=0\.06 m looks"):
        rows = read_cases_csv(path)
    assert rows[1]["depth"] == 0.06


def test_csv_accepts_str_path(tmp_path):
    path = write(tmp_path, "E\n1e6\n")
    assert read_cases_csv(str(path))[0]["E"] == 1e6


@pytest.mark.parametrize(
    ("kw", "fragment"),
    [
        (dict(rtol=-1.0), r"rtol must be a number from 1e-14 to 0\.001; got rtol=-1\.0"),
        (dict(rtol=0.5), r"got rtol=0\.5"),
        (dict(rtol="tight"), r"got rtol='tight'"),
        (dict(solver="euler"), r"solver must be one of 'dopri8', 'tsit5', 'dopri5', 'kvaerno5'; got solver='euler'"),
        (dict(n_segments=0), r"n_segments must be None \(chosen per case\) or an integer from 1 to 65536; got n_segments=0"),
        (dict(n_segments=-3), r"got n_segments=-3"),
        (dict(n_segments=2.5), r"got n_segments=2\.5"),
        (dict(n_segments=True), r"got n_segments=True"),
        (dict(n_profile_points=1), r"n_profile_points must be an integer from 2 to 1000000; got n_profile_points=1"),
    ],
)
def test_bad_solver_options_are_named(kw, fragment):
    # Unchecked, n_segments=0 comes back as `boundary_layer_too_thin`, 2.5 is truncated
    # to 2, and solver="euler" raises a bare KeyError.
    import membrane_jax

    with pytest.raises(ValueError, match=fragment) as info:
        membrane_jax.solve(1e6, 1e-3, 6e-3, throw=False, **kw)
    assert info.value.parameter == next(iter(kw))


def test_integral_float_segments_and_numpy_integers_are_accepted():
    from membrane_jax._validate import check_options

    for n in (16, 16.0, np.int64(16), None):
        check_options(rtol=1e-10, solver="dopri8", n_segments=n, n_profile_points=256)


def test_csv_prestretch_column(tmp_path):
    path = write(tmp_path, "depth,prestretch\n2e-3,1.05\n6e-3,1\n")
    rows = read_cases_csv(path)
    assert [r["prestretch"] for r in rows] == [1.05, 1.0]
    bad = write(tmp_path, "depth,prestretch\n2e-3,0.9\n", name="bad.csv")
    with pytest.raises(ValueError, match=r"row 1.*prestretch.*>= 1 and <= 3"):
        read_cases_csv(bad)
