"""The `membrane-jax` command line, mostly against a fake solver (fast, no JAX)."""

from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path
from types import SimpleNamespace

import membrane_jax
import numpy as np
import pytest
from membrane_jax import _cli
from membrane_jax._cli import build_parser, main, write_text_atomic
from membrane_jax._validate import DEFAULTS

RESULT_KEYS = [
    "force",
    "force_membrane",
    "force_pressure",
    "pressure",
    "R0",
    "edge_angle",
    "edge_tension",
    "min_hoop_tension",
    "wrinkled",
    "wrinkled_zones",
    "success",
    "message",
]
INPUT_KEYS = ["E", "h0", "depth", "contact", "a", "Re", "rho", "g", "prestretch"]
PROFILE_KEYS = ["R", "r", "z", "lam_s", "lam_phi", "T_s", "T_phi", "wrinkle"]


class FakeSolver:
    """Stands in for `membrane_jax.solve`: force = E*h0*depth; records its calls.

    A case fails when E < 1e3 Pa (its force is then NaN); E == 7e7 Pa is "successful"
    but carries a NaN force, to check the CLI never reports such a case as solved.
    """

    def __init__(self):
        self.calls: list[dict] = []
        self.zones: list[list[float]] = []

    def __call__(self, *, E, h0, depth, contact, a, Re, rho, g, throw=True, **kwargs):
        self.calls.append(
            dict(
                E=E,
                h0=h0,
                depth=depth,
                contact=contact,
                a=a,
                Re=Re,
                rho=rho,
                g=g,
                throw=throw,
                **kwargs,
            )
        )
        E, h0, depth, a, Re, rho, g = np.broadcast_arrays(
            *(np.asarray(x, dtype=np.float64) for x in (E, h0, depth, a, Re, rho, g))
        )
        success = E >= 1e3
        force = np.where(success & (E != 7e7), E * h0 * depth, np.nan)
        sol = SimpleNamespace(
            force=force,
            force_membrane=0.75 * force,
            force_pressure=0.25 * force,
            pressure=rho * g * depth,
            R0=a * {"stick": 1.0, "slip": 0.9, "rounded": 0.8}[contact],
            edge_angle=np.full(E.shape, 0.5),
            edge_tension=E * h0,
            min_hoop_tension=np.where(success, depth - 3e-3, np.inf),
            wrinkled=depth < 3e-3,
            success=success,
            message=np.where(success, "converged", "no convergence: fake failure"),
        )
        zones = np.full(E.shape + (4, 2), np.nan)
        for k, zone in enumerate(self.zones):
            zones[..., k, :] = zone
        sol.wrinkled_zones = zones
        if kwargs.get("profiles"):
            R = np.linspace(0.0, float(Re), 5)
            sol.profiles = {k: R * (i + 1) for i, k in enumerate(PROFILE_KEYS)}
        return sol


@pytest.fixture
def fake(monkeypatch):
    solver = FakeSolver()
    monkeypatch.setattr(membrane_jax, "solve", solver, raising=False)
    return solver


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def write_csv(tmp_path: Path, text: str, name: str = "cases.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# ------------------------------------------------------------------- single case


def test_defaults_are_the_papers_case(fake, capsys):
    code, out, err = run(capsys, "solve", "--json")
    assert code == 0, err
    record = json.loads(out)
    assert list(record) == RESULT_KEYS + INPUT_KEYS
    for key in INPUT_KEYS:
        assert record[key] == DEFAULTS[key]
    (call,) = fake.calls
    assert call["throw"] is False
    assert call["contact"] == "stick"
    assert call["E"] == 1e6 and call["depth"] == 6e-3
    assert record["force"] == pytest.approx(1e6 * 1e-3 * 6e-3)
    assert record["success"] is True and record["message"] == "converged"
    assert record["wrinkled"] is False


def test_options_are_passed_through(fake, capsys):
    code, out, err = run(
        capsys,
        "solve",
        "--E",
        "2e5",
        "--h0",
        "5e-4",
        "--depth",
        "1e-3",
        "--contact",
        "slip",
        "--a",
        "4e-3",
        "--Re",
        "0.04",
        "--rho",
        "0",
        "--g",
        "0",
        "--prestretch",
        "1.05",
        "--json",
    )
    assert code == 0, err
    (call,) = fake.calls
    assert {k: call[k] for k in INPUT_KEYS} == dict(
        E=2e5, h0=5e-4, depth=1e-3, contact="slip", a=4e-3, Re=0.04, rho=0.0, g=0.0, prestretch=1.05
    )
    record = json.loads(out)
    assert record["prestretch"] == 1.05
    assert record["contact"] == "slip" and record["R0"] == pytest.approx(0.9 * 4e-3)
    assert record["wrinkled"] is True


def test_wrinkling_is_passed_through_and_zones_reported(fake, capsys, tmp_path):
    code, _, err = run(capsys, "solve", "--json")
    assert code == 0, err and fake.calls[-1]["wrinkling"] == "taut"
    fake.zones = [[6e-3, 2.9e-2]]
    code, out, err = run(capsys, "solve", "--wrinkling", "relaxed", "--json")
    assert code == 0, err
    assert fake.calls[-1]["wrinkling"] == "relaxed"
    assert json.loads(out)["wrinkled_zones"] == [[6e-3, 2.9e-2]]
    code, out, _ = run(capsys, "solve", "--wrinkling", "relaxed")
    assert "wrinkled zone 1" in out and "2.900000e-02" in out
    cases = write_csv(tmp_path, "E,depth\n1e3,1e-3\n1e6,6e-3\n")
    code, _, _ = run(capsys, "solve", "--cases", str(cases), "--wrinkling", "relaxed")
    assert fake.calls[-1]["wrinkling"] == "relaxed"
    code, _, err = run(capsys, "solve", "--wrinkling", "wrinkly")
    assert code == 2 and "wrinkling" in err


def test_summary_is_readable(fake, capsys):
    code, out, err = run(capsys, "solve", "--contact", "slip")
    assert code == 0, err
    assert "contact = slip" in out
    for fragment in (
        " N",
        " Pa",
        " m",
        " rad",
        " deg",
        " N/m",
        "Fp/F = 25.00 %",
        "wrinkled: no",
        "success: yes",
        "converged",
    ):
        assert fragment in out, fragment
    assert "nan" not in out.lower()


def test_failed_case_exit_1_and_null_in_json(fake, capsys):
    code, out, err = run(capsys, "solve", "--E", "500", "--json")
    assert code == 1
    assert "NaN" not in out and "Infinity" not in out
    record = json.loads(out)
    assert record["success"] is False
    assert record["force"] is None and record["min_hoop_tension"] is None
    assert record["message"] == "no convergence: fake failure"
    assert record["E"] == 500.0


def test_failed_case_summary(fake, capsys):
    code, out, _ = run(capsys, "solve", "--E", "500")
    assert code == 1
    assert "success: NO" in out and "fake failure" in out and "n/a" in out


def test_nan_marked_successful_is_demoted(fake, capsys):
    code, out, _ = run(capsys, "solve", "--E", "7e7", "--json")
    assert code == 1
    record = json.loads(out)
    assert record["success"] is False and record["force"] is None
    assert "non-finite force" in record["message"]


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--E", "-1"], "E must be finite and > 0 Pa; got E=-1.0"),
        (["--E", "nan"], "got E=nan"),
        (["--h0", "0"], "h0 must be finite and > 0 m"),
        (["--a", "0.05"], "a must be < Re"),
        (["--depth", "6"], "looks like millimetres"),
        (["--rho", "-1"], "rho must be finite and >= 0"),
    ],
)
def test_bad_single_input_exit_2(fake, capsys, argv, fragment):
    code, out, err = run(capsys, "solve", *argv)
    assert code == 2
    assert fragment in err
    assert "Traceback" not in err and out == ""
    assert fake.calls == []


@pytest.mark.parametrize(
    "argv", [["--E", "abc"], ["--contact", "sticky"], ["--bogus"], ["--d", "1e-3"]]
)
def test_argparse_errors_exit_2(fake, capsys, argv):
    code, _, err = run(capsys, "solve", *argv)
    assert code == 2 and "error" in err
    assert fake.calls == []


def test_suspicious_units_warn_on_stderr(fake, capsys):
    code, out, err = run(capsys, "solve", "--h0", "0.03", "--json")
    assert code == 0
    assert "membrane-jax: warning: h0=0.03 m looks like millimetres" in err
    json.loads(out)


def test_no_subcommand_prints_help(capsys):
    code, out, _ = run(capsys)
    assert code == 0
    assert "solve" in out and "usage" in out


def test_help_exits_0(capsys):
    code, out, _ = run(capsys, "solve", "--help")
    assert code == 0 and "--cases" in out and "--profiles-out" in out


def test_parser_is_extensible(fake, capsys, monkeypatch):
    def add_hello(subparsers):
        p = subparsers.add_parser("hello")
        p.add_argument("--name", default="world")
        p.set_defaults(handler=lambda args: print(f"hello {args.name}") or 0)

    parser = build_parser()
    assert hasattr(parser, "subparsers")
    add_hello(parser.subparsers)
    assert parser.parse_args(["hello"]).name == "world"

    import sys
    import types

    module = types.ModuleType("_fake_cli_extension")
    module.add_hello = add_hello
    monkeypatch.setitem(sys.modules, "_fake_cli_extension", module)
    monkeypatch.setattr(_cli, "_EXTRA_COMMANDS", ["_fake_cli_extension:add_hello"])
    code, out, _ = run(capsys, "hello", "--name", "membrane")
    assert code == 0 and out == "hello membrane\n"


# --------------------------------------------------------------------------- cases


CASES = (
    "E,depth,contact\n"
    "1e6,6e-3,slip\n"
    "2e6,2e-3,stick\n"
    "3e6,1e-3,slip\n"
    "4e6,4e-3,rounded\n"
    "5e6,5e-3,stick\n"
)


def test_cases_grouped_by_contact_and_in_row_order(fake, capsys, tmp_path):
    path = write_csv(tmp_path, CASES)
    code, out, err = run(capsys, "solve", "--cases", str(path), "--json")
    assert code == 0, err
    records = json.loads(out)
    assert isinstance(records, list) and len(records) == 5
    assert [r["E"] for r in records] == [1e6, 2e6, 3e6, 4e6, 5e6]
    assert [r["contact"] for r in records] == ["slip", "stick", "slip", "rounded", "stick"]
    for r in records:
        assert list(r) == RESULT_KEYS + INPUT_KEYS
        assert r["force"] == pytest.approx(r["E"] * r["h0"] * r["depth"])
        assert r["R0"] == pytest.approx(
            r["a"] * {"stick": 1.0, "slip": 0.9, "rounded": 0.8}[r["contact"]]
        )
        assert r["h0"] == DEFAULTS["h0"] and r["rho"] == DEFAULTS["rho"]

    assert sorted(c["contact"] for c in fake.calls) == ["rounded", "slip", "stick"]
    by_contact = {c["contact"]: c for c in fake.calls}
    np.testing.assert_array_equal(by_contact["slip"]["E"], [1e6, 3e6])
    np.testing.assert_array_equal(by_contact["stick"]["depth"], [2e-3, 5e-3])
    assert isinstance(by_contact["rounded"]["E"], np.ndarray)
    assert all(c["throw"] is False for c in fake.calls)


def test_cases_one_row_is_still_an_array(fake, capsys, tmp_path):
    path = write_csv(tmp_path, "E\n1e6\n")
    code, out, _ = run(capsys, "solve", "--cases", str(path), "--json")
    assert code == 0
    records = json.loads(out)
    assert isinstance(records, list) and len(records) == 1


def test_cases_some_fail_exit_1_all_printed(fake, capsys, tmp_path):
    path = write_csv(tmp_path, "E,contact\n1e6,stick\n500,stick\n2e6,slip\n")
    code, out, _ = run(capsys, "solve", "--cases", str(path), "--json")
    assert code == 1
    records = json.loads(out)
    assert [r["success"] for r in records] == [True, False, True]
    assert records[1]["force"] is None
    assert records[1]["message"] == "no convergence: fake failure"
    assert records[0]["force"] == pytest.approx(6.0)


def test_cases_table(fake, capsys, tmp_path):
    path = write_csv(tmp_path, "E,contact\n1e6,stick\n500,slip\n")
    code, out, _ = run(capsys, "solve", "--cases", str(path))
    assert code == 1
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["row", "contact", "E"]
    assert "[N]" in lines[1] and "[Pa]" in lines[1]
    assert lines[2].split()[:2] == ["1", "stick"] and "converged" in lines[2]
    assert lines[3].split()[:2] == ["2", "slip"] and "fake failure" in lines[3]
    assert lines[-1] == "1 of 2 cases solved"


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("E,depth\n1e6,6e-3\nabc,6e-3\n", "row 2 (line 3), column 'E': 'abc' is not a number"),
        ("E,depth\n-1,6e-3\n", "row 1 (line 2), column 'E': E must be finite and > 0 Pa"),
        ("E,a\n1e6,0.05\n", "row 1 (line 2), column 'a': a must be < Re"),
        ("E,contact\n1e6,stick\n1e6,sticky\n", "row 2 (line 3), column 'contact'"),
        ("E,depth\n1e6,\n", "row 1 (line 2), column 'depth': empty cell"),
        ("E,speed\n1e6,3\n", "unknown column(s) 'speed'"),
        ("", "empty file"),
        ("E,depth\n", "no data rows"),
    ],
)
def test_bad_cases_exit_2_naming_row_and_column(fake, capsys, tmp_path, text, fragment):
    path = write_csv(tmp_path, text)
    code, out, err = run(capsys, "solve", "--cases", str(path), "--json")
    assert code == 2
    assert "cases.csv" in err and fragment in err, err
    assert "Traceback" not in err and out == ""
    assert fake.calls == []


def test_missing_cases_file_exit_2(fake, capsys, tmp_path):
    code, _, err = run(capsys, "solve", "--cases", str(tmp_path / "gone.csv"))
    assert code == 2 and "no such file" in err


def test_cases_with_single_options_refused(fake, capsys, tmp_path):
    path = write_csv(tmp_path, "E\n1e6\n")
    code, _, err = run(capsys, "solve", "--cases", str(path), "--E", "1e6")
    assert code == 2 and "--cases cannot be combined with --E" in err
    code, _, err = run(capsys, "solve", "--cases", str(path), "--profiles-out", "p.csv")
    assert code == 2 and "--profiles-out" in err


# --------------------------------------------------------------------------- files


def test_out_writes_json(fake, capsys, tmp_path):
    path = write_csv(tmp_path, CASES)
    target = tmp_path / "result.json"
    code, out, _ = run(capsys, "solve", "--cases", str(path), "--out", str(target))
    assert code == 0
    assert "row" in out  # summary table on stdout
    records = json.loads(target.read_text())
    assert [r["E"] for r in records] == [1e6, 2e6, 3e6, 4e6, 5e6]
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_out_with_json_matches_stdout(fake, capsys, tmp_path):
    target = tmp_path / "one.json"
    code, out, _ = run(capsys, "solve", "--json", "--out", str(target))
    assert code == 0 and out == target.read_text()


def test_existing_out_untouched_on_bad_input(fake, capsys, tmp_path):
    target = tmp_path / "result.json"
    target.write_text("precious")
    bad = write_csv(tmp_path, "E\n1e6\n-5\n")
    code, _, _ = run(capsys, "solve", "--cases", str(bad), "--out", str(target))
    assert code == 2
    assert target.read_text() == "precious"


def test_existing_out_untouched_when_solver_raises(capsys, tmp_path, monkeypatch):
    def broken(**kwargs):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(membrane_jax, "solve", broken, raising=False)
    target = tmp_path / "result.json"
    target.write_text("precious")
    with pytest.raises(RuntimeError, match="solver crashed"):
        main(["solve", "--out", str(target)])
    assert target.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_existing_out_untouched_when_writing_fails(fake, capsys, tmp_path, monkeypatch):
    target = tmp_path / "result.json"
    target.write_text("precious")

    def fail_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_cli.os, "replace", fail_replace)
    code, _, err = run(capsys, "solve", "--json", "--out", str(target))
    assert code == 2 and "cannot write" in err and "No space left" in err
    assert target.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_out_directory_missing_is_caught_before_solving(fake, capsys, tmp_path):
    code, _, err = run(capsys, "solve", "--out", str(tmp_path / "no" / "such.json"))
    assert code == 2 and "does not exist" in err
    assert fake.calls == []


def test_profiles_out(fake, capsys, tmp_path):
    target = tmp_path / "profiles.csv"
    code, _, _ = run(capsys, "solve", "--contact", "slip", "--profiles-out", str(target))
    assert code == 0
    (call,) = fake.calls
    assert call["profiles"] is True
    lines = target.read_text().splitlines()
    assert lines[0] == ",".join(PROFILE_KEYS)
    assert len(lines) == 6
    last = [float(x) for x in lines[-1].split(",")]
    assert last == pytest.approx([0.05 * (i + 1) for i in range(len(PROFILE_KEYS))])


def test_force_only_path_does_not_ask_for_profiles(fake, capsys):
    run(capsys, "solve")
    assert "profiles" not in fake.calls[0]


def test_write_text_atomic(tmp_path):
    target = tmp_path / "a.txt"
    write_text_atomic(target, "one\r\nline é\n")
    assert target.read_bytes() == "one\r\nline é\n".encode()
    os.chmod(target, 0o640)
    write_text_atomic(str(target), "two")
    assert target.read_text() == "two"
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_write_text_atomic_failure_leaves_nothing(tmp_path):
    with pytest.raises(OSError):
        write_text_atomic(tmp_path / "missing" / "a.txt", "x")
    target = tmp_path / "b.txt"
    target.write_text("old")
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(target, "\udcff")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.txt"]


# --------------------------------------------------------------------- real solver


@pytest.mark.integration
def test_real_solver_default_case(capsys):
    pytest.importorskip("jax")
    try:
        from membrane_jax import solve  # noqa: F401
    except ImportError:
        pytest.skip("membrane_jax.solve is not available yet")
    if isinstance(getattr(membrane_jax, "solve", None), FakeSolver):
        pytest.skip("solver is faked")
    code, out, err = run(capsys, "solve", "--json")
    assert code == 0, err
    record = json.loads(out)
    assert list(record) == RESULT_KEYS + INPUT_KEYS
    assert record["success"] is True
    assert math.isfinite(record["force"]) and record["force"] > 0
    assert record["force"] == pytest.approx(
        record["force_membrane"] + record["force_pressure"], rel=1e-9
    )


# ------------------------------------------------------------------- fit, many files


class FakeFits:
    """Stands in for `_fit.fit` / `fit_stiffness` / `plot_fit` / `format_contacts`.

    E = 1e3 * force[-1] / depth[-1]; a curve whose last force is 0.9 N "fails" to fit
    (success False) and one whose last force is 0.7 N raises.
    """

    def __init__(self):
        self.calls: list[dict] = []
        self.plots: list[str] = []

    def fit(self, depth, force, h0=None, contact="stick", **kwargs):
        self.calls.append(dict(n=len(depth), last=float(force[-1]), h0=h0, contact=contact))
        if force[-1] == 0.7:
            raise RuntimeError("fake crash")
        E = 1e3 * float(force[-1]) / float(depth[-1])
        ok = bool(force[-1] != 0.9)
        message = "converged" if ok else "fake: no convergence"
        return SimpleNamespace(
            success=ok,
            message=message,
            contact=contact,
            to_dict=lambda: {"E": E, "contact": contact, "success": ok, "message": message},
            summary=lambda: f"fake fit {contact}: E = {E:.6g} Pa, {message}",
        )

    def fit_stiffness(self, depth, force, contact="stick", S0=None, **kwargs):
        return self.fit(depth, force, None, contact, **kwargs)

    def plot_fit(self, results, path, title=None):
        self.plots.append(os.path.basename(path))
        write_text_atomic(path, f"plot of {title}")


@pytest.fixture
def fake_fit(monkeypatch):
    from membrane_jax import _fit

    fits = FakeFits()
    monkeypatch.setattr(_fit, "fit", fits.fit)
    monkeypatch.setattr(_fit, "fit_stiffness", fits.fit_stiffness)
    monkeypatch.setattr(_fit, "plot_fit", fits.plot_fit)
    monkeypatch.setattr(_fit, "format_contacts", lambda results: "fake table")
    return fits


def curve(tmp_path: Path, name: str, last: float = 0.4, points: int = 4) -> Path:
    depth = np.linspace(1e-3, 4e-3, points)
    force = np.linspace(0.1, last, points)
    pairs = zip(depth.tolist(), force.tolist(), strict=True)
    lines = ["depth,force"] + [f"{d!r},{f!r}" for d, f in pairs]
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fit_one_file_output_is_unchanged(fake_fit, capsys, tmp_path):
    path = curve(tmp_path, "a.csv")
    code, out, err = run(capsys, "fit", str(path), "--h0", "1e-3")
    assert code == 0, err
    assert out == "fake fit stick: E = 100000 Pa, converged\n"
    code, out, _ = run(capsys, "fit", str(path), "--h0", "1e-3", "--json")
    assert code == 0 and json.loads(out) == {
        "E": 1e5,
        "contact": "stick",
        "success": True,
        "message": "converged",
    }
    code, out, _ = run(capsys, "fit", str(path))
    assert code == 0 and out.splitlines()[0].startswith("h0 not given")


def test_fit_several_files_one_report_each(fake_fit, capsys, tmp_path):
    a, b = curve(tmp_path, "a.csv", 0.4, 4), curve(tmp_path, "b.csv", 0.8, 7)
    code, out, err = run(capsys, "fit", str(b), str(a), "--h0", "1e-3")
    assert code == 0, err
    assert [c["n"] for c in fake_fit.calls] == [7, 4]  # command-line order
    assert all(c["h0"] == 1e-3 for c in fake_fit.calls)
    blocks = out.split("==> ")
    assert blocks[0] == ""
    assert blocks[1].startswith(f"{b} <==\nfake fit stick: E = 200000 Pa, converged\n")
    assert blocks[2].startswith(f"{a} <==\nfake fit stick: E = 100000 Pa, converged\n")
    assert out.rstrip().splitlines()[-1] == "2 of 2 curves fitted"


def test_fit_directory_takes_its_csv_files_sorted(fake_fit, capsys, tmp_path):
    folder = tmp_path / "curves"
    curve(folder, "b.csv", 0.8)
    curve(folder, "a.CSV", 0.4)
    (folder / "notes.txt").write_text("not a curve")
    (folder / "old.csv").mkdir()
    code, out, err = run(capsys, "fit", str(folder), "--h0", "1e-3", "--json")
    assert code == 0, err
    records = json.loads(out)
    assert [r["file"] for r in records] == [str(folder / "a.CSV"), str(folder / "b.csv")]
    assert [r["status"] for r in records] == ["fitted", "fitted"]
    assert [r["result"]["E"] for r in records] == pytest.approx([1e5, 2e5])
    # A directory holding one curve still gives the list.
    lone = tmp_path / "lone"
    curve(lone, "x.csv")
    code, out, _ = run(capsys, "fit", str(lone), "--h0", "1e-3", "--json")
    assert code == 0 and [r["file"] for r in json.loads(out)] == [str(lone / "x.csv")]


def test_fit_failures_do_not_stop_the_others(fake_fit, capsys, tmp_path):
    files = [
        curve(tmp_path, n, last)
        for n, last in (("ok.csv", 0.4), ("fails.csv", 0.9), ("crash.csv", 0.7), ("ok2.csv", 0.5))
    ]
    code, out, err = run(capsys, "fit", *map(str, files), "--h0", "1e-3", "--json")
    assert code == 1
    records = json.loads(out)
    assert [r["status"] for r in records] == ["fitted", "failed", "error", "fitted"]
    assert records[1]["result"]["message"] == "fake: no convergence"
    assert "RuntimeError: fake crash" in records[2]["error"] and "result" not in records[2]
    assert records[3]["result"]["E"] == pytest.approx(1.25e5)
    assert f"{files[2]}: RuntimeError: fake crash" in err
    code, out, _ = run(capsys, "fit", *map(str, files), "--h0", "1e-3")
    assert code == 1
    assert out.rstrip().splitlines()[-1] == (
        f"2 of 4 curves fitted; fit failed: {files[1]}; error: {files[2]}"
    )


def test_fit_bad_files_reported_others_fitted_exit_2(fake_fit, capsys, tmp_path):
    good = curve(tmp_path, "good.csv")
    bad_cell = tmp_path / "cell.csv"
    bad_cell.write_text("depth,force\n0.001,0.1\n0.002,abc\n")
    decreasing = tmp_path / "down.csv"
    decreasing.write_text("depth,force\n0.001,0.3\n0.002,0.2\n0.003,0.1\n")
    missing = tmp_path / "missing.csv"
    argv = [str(p) for p in (bad_cell, good, missing, decreasing)]
    code, out, err = run(capsys, "fit", *argv, "--h0", "1e-3", "--json")
    assert code == 2
    assert len(fake_fit.calls) == 1
    records = json.loads(out)
    assert [r["status"] for r in records] == ["bad_input", "fitted", "bad_input", "bad_input"]
    assert "row 2 (line 3), column 'force': 'abc' is not a number" in records[0]["error"]
    assert records[2]["error"].startswith(f"{missing}: cannot read")
    assert records[3]["error"].startswith(f"{decreasing}: ") and "increase" in records[3]["error"]
    for path in (bad_cell, missing, decreasing):
        assert f"membrane-jax fit: error: {path}" in err
    assert "Traceback" not in err
    code, out, _ = run(capsys, "fit", *argv, "--h0", "1e-3")
    assert code == 2
    assert f"==> {missing} <==\nbad input: {missing}: cannot read" in out
    assert out.rstrip().splitlines()[-1].startswith("1 of 4 curves fitted; bad input: ")


def test_fit_many_bad_options_refused_before_fitting(fake_fit, capsys, tmp_path):
    a, b = curve(tmp_path, "a.csv"), curve(tmp_path / "sub", "b.csv")
    code, _, err = run(capsys, "fit", str(a), str(b), "--plot", str(tmp_path / "p.png"))
    assert code == 2 and "names an existing directory" in err
    clash = curve(tmp_path / "other", "a.csv")
    code, _, err = run(capsys, "fit", str(a), str(clash), "--plot", str(tmp_path))
    assert code == 2 and "would both be plotted to" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = run(capsys, "fit", str(empty))
    assert code == 2 and "no *.csv files" in err
    assert fake_fit.calls == []


def test_fit_many_plots_one_per_curve(fake_fit, capsys, tmp_path):
    a, b = curve(tmp_path, "a.csv"), curve(tmp_path / "sub", "b.csv")
    plots = tmp_path / "plots"
    plots.mkdir()
    code, _, err = run(capsys, "fit", str(a), str(b), "--h0", "1e-3", "--plot", str(plots))
    assert code == 0, err
    assert sorted(p.name for p in plots.iterdir()) == ["a.png", "b.png"]
    assert (plots / "b.png").read_text() == "plot of b.csv"


def test_fit_many_both_contacts_and_stiffness(fake_fit, capsys, tmp_path):
    a, b = curve(tmp_path, "a.csv"), curve(tmp_path, "b.csv")
    code, out, _ = run(capsys, "fit", str(a), str(b), "--contact", "both", "--json")
    assert code == 0
    records = json.loads(out)
    assert [sorted(r["result"]) for r in records] == [["slip", "stick"]] * 2
    assert [c["contact"] for c in fake_fit.calls] == ["stick", "slip"] * 2
    assert all(c["h0"] is None for c in fake_fit.calls)
    code, out, _ = run(capsys, "fit", str(a), str(b))
    assert code == 0
    assert out.count("h0 not given") == 1 and out.startswith("h0 not given")


# --------------------------------------------------------------------------- warmup


def test_warmup_progress_summary_and_damaged_entries(capsys, tmp_path, monkeypatch):
    import jax
    import jax.numpy as jnp
    from jax._src.compilation_cache import compress_executable
    from membrane_jax import _cache, _warmup_cli

    (tmp_path / "good-cache").write_bytes(compress_executable(b"\0\0\0\1" + b"x" * 2048))
    (tmp_path / "cut-cache").write_bytes(b"\x78")
    monkeypatch.setattr(_cache, "cache_dir", lambda: str(tmp_path))
    ran = []

    def tiny():
        ran.append("tiny")
        return float(jax.jit(lambda x: jnp.cos(x) * 3.25 - 1.0625)(jnp.float64(0.5))) > 0

    monkeypatch.setattr(
        _warmup_cli,
        "warmup_steps",
        lambda: [("a tiny program", tiny), ("a case that fails", lambda: ran.append(2) and False)],
    )
    code, out, err = run(capsys, "warmup")
    assert code == 0, err
    assert ran == ["tiny", 2]
    lines = out.splitlines()
    assert lines[0] == f"membrane-jax warmup: compiling the common programs into {tmp_path}"
    assert lines[1] == "  removed 1 damaged cache entry"
    assert lines[2].startswith("  [1/2] a tiny program ... ") and " s (" in lines[2]
    assert "compiled" in lines[2] and "from the cache" in lines[2]
    assert lines[3].startswith("  [2/2] a case that fails ... ")
    assert lines[3].endswith("; the case itself did not succeed)")
    assert lines[4].startswith("membrane-jax warmup: 2 of 2 steps in ")
    assert lines[4].endswith(f"cache {tmp_path}: 1 entries, 0.0 MiB")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good-cache"]


def test_warmup_step_failure_is_reported_and_the_rest_run(capsys, tmp_path, monkeypatch):
    from membrane_jax import _cache, _warmup_cli

    monkeypatch.setattr(_cache, "cache_dir", lambda: str(tmp_path))
    ran = []

    def broken():
        raise RuntimeError("no memory")

    monkeypatch.setattr(
        _warmup_cli, "warmup_steps", lambda: [("broken", broken), ("next", lambda: ran.append(1))]
    )
    code, out, err = run(capsys, "warmup")
    assert code == 1 and ran == [1]
    assert "  [1/2] broken ... FAILED after " in out and "RuntimeError: no memory" in out
    assert "1 of 2 steps" in out and "membrane-jax warmup: failed: broken" in err


def test_warmup_refused_when_the_cache_is_off(capsys, monkeypatch):
    from membrane_jax import _cache, _warmup_cli

    monkeypatch.setattr(_cache, "cache_dir", lambda: None)
    monkeypatch.setattr(_warmup_cli, "warmup_steps", lambda: pytest.fail("must not compile"))
    code, out, err = run(capsys, "warmup")
    assert code == 2 and out == ""
    assert "membrane-jax warmup: error: the persistent compilation cache is off" in err


def test_warmup_steps_run_the_default_cases(fake, fake_fit, monkeypatch):
    from membrane_jax import _warmup_cli

    monkeypatch.setattr(_warmup_cli, "_curve", {})
    steps = dict(_warmup_cli.warmup_steps())
    labels = list(steps)
    assert [lab.split(",")[0] for lab in labels[:3]] == ["solve"] * 3
    assert "jax.grad" in labels[3] and labels[5].startswith("fit of a 20-point gravity curve")
    for label in labels[:3]:
        assert steps[label]() is True
    assert [c["contact"] for c in fake.calls] == ["stick", "slip", "rounded"]
    for call in fake.calls:
        assert {k: call[k] for k in INPUT_KEYS if k != "contact"} == {
            k: DEFAULTS[k] for k in INPUT_KEYS if k != "contact"
        }
    assert steps[labels[5]]() is True  # makes its curve first, then fits it
    curve_call = fake.calls[3]
    assert np.shape(curve_call["depth"]) == (20,) and curve_call["rho"] == 1000.0
    assert fake_fit.calls == [
        dict(n=20, last=pytest.approx(1e6 * 1e-3 * 6e-3), h0=1e-3, contact="stick")
    ]


@pytest.mark.integration
def test_console_script_exit_keeps_every_output_and_exit_code(tmp_path):
    """The console script ends without JAX's exit clean-up (`_cli.entry`): what it
    printed into a pipe and wrote to a file is all there, and its exit code is the
    command's (0 solved; 2 bad input, with the error and no traceback)."""
    import subprocess
    import sys

    from helpers import subprocess_env

    out = tmp_path / "out.json"
    cmd = [sys.executable, "-m", "membrane_jax._cli", "solve"]
    env = subprocess_env()
    env.pop("PYTHONUNBUFFERED", None)  # stdout into a pipe is block-buffered, as a user's is
    done = subprocess.run([*cmd, "--json", "--out", str(out), "--depth", "4e-3"], capture_output=True,
                          text=True, timeout=600, env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    printed = json.loads(done.stdout)  # the pipe's buffer was flushed whole
    assert printed == json.loads(out.read_text())
    assert printed["success"] is True and printed["depth"] == 4e-3
    bad = subprocess.run([*cmd, "--E", "-3"], capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert bad.returncode == 2
    assert "error: E must be" in bad.stderr and "Traceback" not in bad.stderr
