"""README.md's code runs as written.

Its ```python blocks are run in order, as one script, in a fresh interpreter (`slow`:
it compiles a handful of programs, minutes in all), and the `membrane-jax ...` commands
of its ```bash blocks (the `pip install` steps left out) are run in a directory holding
the curve the README's fit block writes.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

import pytest

from helpers import subprocess_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
# The console script `membrane-jax`, run through the interpreter under test.
CLI = [sys.executable, "-c", "import sys; from membrane_jax._cli import main; sys.exit(main())"]

pytestmark = pytest.mark.integration


def _blocks(language: str) -> list[str]:
    with open(README, encoding="utf-8") as fh:
        text = fh.read()
    return re.findall(rf"^```{language}\n(.*?)^```", text, flags=re.S | re.M)


def _commands() -> list[list[str]]:
    """The `membrane-jax ...` commands of the bash blocks, each split into arguments
    (a line `A && B` gives each part that is such a command)."""
    commands = []
    for block in _blocks("bash"):
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            for part in line.split("&&"):
                words = shlex.split(part)
                if words and words[0] == "membrane-jax":
                    commands.append(words[1:])
    return commands


_env = subprocess_env


def test_the_readme_is_short_and_has_code_to_run():
    with open(README, encoding="utf-8") as fh:
        lines = fh.read().splitlines()
    assert len(lines) <= 250
    assert len(_blocks("python")) >= 5  # solve, batch, gradient, fit, sweep
    assert "pip install . && membrane-jax solve" in lines
    assert 'pip install ".[test]" && python -m pytest' in lines
    assert any(c[:1] == ["fit"] for c in _commands())
    assert any(c[:1] == ["sweep"] for c in _commands())


@pytest.mark.slow
def test_the_python_blocks_run_in_order(tmp_path):
    script = "\n\n".join(_blocks("python"))
    (tmp_path / "readme.py").write_text(script, encoding="utf-8")
    done = subprocess.run(
        [sys.executable, "readme.py"], cwd=tmp_path, env=_env(), capture_output=True,
        text=True, timeout=1800,
    )  # fmt: skip
    assert done.returncode == 0, f"the README's Python failed:\n{done.stdout}\n{done.stderr}"
    assert "dF/dE" in done.stdout and "success: yes" in done.stdout  # the fit converged
    assert (tmp_path / "study.csv").exists() and (tmp_path / "curve.csv").exists()


def _write_curve(directory) -> None:
    """The curve the README's fit block writes, without running its fit: that block's
    lines less those that call the package."""
    block = next(b for b in _blocks("python") if "curve.csv" in b)
    lines = [line for line in block.splitlines() if "mj." not in line and "res." not in line]
    here = os.getcwd()
    try:
        os.chdir(directory)
        exec(compile("\n".join(lines), "README.md", "exec"), {})
    finally:
        os.chdir(here)


def _file_writers() -> list[str]:
    """The bash blocks' `printf ... > FILE` lines (inputs of the commands after them)."""
    return [line for block in _blocks("bash") for line in block.splitlines() if line.startswith("printf ")]


def test_the_commands_run(tmp_path):
    _write_curve(tmp_path)
    assert (tmp_path / "curve.csv").read_text().startswith("depth,force")
    for line in _file_writers():
        subprocess.run(["bash", "-c", line], cwd=tmp_path, check=True)
    for args in _commands():
        run = subprocess.run(
            CLI + args, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=900
        )
        assert run.returncode == 0, f"membrane-jax {' '.join(args)}:\n{run.stdout}\n{run.stderr}"
        assert run.stdout.strip()


def test_the_result_code_table_lists_every_code():
    """The README's table of result codes has one row per code, in order, under the
    names `RESULTS` gives them."""
    from membrane_jax import RESULTS

    with open(README) as fh:
        text = fh.read()
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", text, flags=re.M)
    assert [(int(code), name) for code, name in rows] == list(enumerate(RESULTS.names))
