"""The work-precision benchmark's two parts: what each one plans to run (dry runs only;
the benchmark itself is timed in `benchmarks/`, never here)."""

from __future__ import annotations

import os
import re
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import work_precision  # noqa: E402


def _plan(capsys, *argv) -> dict:
    assert work_precision.main([*argv, "--dry-run"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "plan (" in x)
    counts = re.search(
        r"plan \((\w+)\): (\d+) solver/rtol settings, (\d+) scipy tolerances, (\d+) batch sizes, "
        r"(\d+) segment counts, \d+ cases, ~(\d+) compilations",
        line,
    )
    assert counts, line
    part, *n = counts.groups()
    return dict(part=part, **dict(zip(("settings", "scipy", "batches", "segments", "compiles"), map(int, n))))


def test_the_default_part_is_the_ladder_without_the_scaling(capsys):
    plan = _plan(capsys)
    assert plan["part"] == "precision"
    # 3 explicit solvers x 4 rtols + kvaerno5 x 3, SciPy at 4 tolerances
    assert (plan["settings"], plan["scipy"]) == (15, 4)
    assert (plan["batches"], plan["segments"]) == (0, 0)


def test_the_scaling_part_runs_no_ladder(capsys):
    plan = _plan(capsys, "--part", "scaling")
    assert (plan["settings"], plan["scipy"]) == (0, 0)
    assert (plan["batches"], plan["segments"]) == (5, 4)


@pytest.mark.parametrize("extra", [(), ("--quick",)])
def test_all_is_both_parts_and_shares_their_programs(capsys, extra):
    """`--part all` plans every setting of both parts, and compiles fewer programs than the
    two parts run apart (the references' and the default solver's programs are shared)."""
    parts = [_plan(capsys, *extra, "--part", p) for p in ("precision", "scaling", "all")]
    prec, scal, both = parts
    for key in ("settings", "scipy", "batches", "segments"):
        assert both[key] == prec[key] + scal[key]
    assert both["compiles"] < prec["compiles"] + scal["compiles"]
