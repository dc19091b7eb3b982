"""The scripts in `examples/` run as a user would run them and write sane outputs.

Each runs in a subprocess of its own (a fresh interpreter, the public API only) into a
temporary directory; its files are then read back and checked against the model.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from helpers import subprocess_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(ROOT, "examples")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

pytestmark = pytest.mark.integration


def _run(script: str, out_dir, timeout: float = 900.0) -> str:
    env = subprocess_env()
    done = subprocess.run(
        [sys.executable, os.path.join(EXAMPLES, script), str(out_dir)],
        cwd=str(out_dir), env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    assert done.returncode == 0, f"{script} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _rows(path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _is_png(path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(8) == PNG_MAGIC and os.path.getsize(path) > 10_000


def test_every_example_is_tested():
    scripts = sorted(f for f in os.listdir(EXAMPLES) if f.endswith(".py"))
    assert scripts == ["fit_tonometer.py", "gradients.py", "parameter_study.py"]


def test_gradients_example(tmp_path):
    stdout = _run("gradients.py", tmp_path)
    rows = _rows(tmp_path / "sensitivities.csv")
    assert len(rows) == 6
    assert {r["gravity"] for r in rows} == {"on", "off"}
    for r in rows:
        F, dF_dE = float(r["force_N"]), float(r["dF_dE_N_per_Pa"])
        assert F > 0 and dF_dE > 0
        # jax.grad against a central difference of the same program
        assert abs(dF_dE / float(r["dF_dE_finite_difference"]) - 1) < 1e-6
        # E and h0 enter only as E h0
        assert abs(float(r["elasticity_E"]) - float(r["elasticity_h0"])) < 1e-8
        if r["gravity"] == "off":  # the exact identity dF/dE = F/E
            assert abs(dF_dE / float(r["F_over_E_N_per_Pa"]) - 1) < 1e-10
        else:  # gravity makes F less than proportional to E
            assert 0.5 < float(r["elasticity_E"]) < 1.0
    forces = [float(r["force_N"]) for r in rows if r["gravity"] == "on"]
    assert forces == sorted(forces)  # deeper, larger
    assert "dF/dE = F/E" in stdout


def test_parameter_study_example(tmp_path):
    _run("parameter_study.py", tmp_path)
    rows = _rows(tmp_path / "parameter_study.csv")
    assert len(rows) == 2 * 4 * 4
    assert {r["contact"] for r in rows} == {"stick", "slip"}
    assert all(r["success"].lower() == "true" for r in rows)
    force = {(r["contact"], float(r["E"]), float(r["depth"])): float(r["force"]) for r in rows}
    for (law, E, depth), F in force.items():
        assert F > 0
        stiffer = [v for (l2, E2, d2), v in force.items() if l2 == law and d2 == depth and E2 > E]
        assert all(v > F for v in stiffer)  # a stiffer membrane needs a larger force
        if law == "stick":  # friction at the punch stiffens the response
            assert F > force[("slip", E, depth)]
    assert _is_png(tmp_path / "parameter_study.png")


@pytest.mark.slow
def test_fit_tonometer_example(tmp_path):
    stdout = _run("fit_tonometer.py", tmp_path)
    summary = json.loads((tmp_path / "fit_tonometer.json").read_text())
    assert summary["success"]
    assert summary["loss"] == "huber"
    # the truth is E = 0.5 MPa and an offset of 0.4 mm, inside the intervals' reach
    assert abs(summary["E"] / 0.5e6 - 1) < 0.05
    lo, hi = summary["E_ci95"]
    assert lo < summary["E"] < hi
    assert abs(summary["depth_offset"] - 0.4e-3) < 0.1e-3
    rows = _rows(tmp_path / "fit_tonometer.csv")
    assert len(rows) == 12
    weights = np.array([float(r["robust_weight"]) for r in rows])
    # the two spoiled readings get the smallest robust weights
    assert set(np.argsort(weights)[:2]) == {3, 8}
    assert weights[3] < 0.5 and weights[8] < 0.5
    assert {3, 8} <= set(summary["outliers"]) and summary["interval"] == "profile"
    assert _is_png(tmp_path / "fit_tonometer.png")
    assert "E " in stdout
