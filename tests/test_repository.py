"""The repository describes the code as it is, not how it came to be.

Its history belongs to git and to the issues: no tracked file of the package, the docs,
the benchmarks, the examples or the README narrates the project's development (the
word looked for below), no file points outside the repository, and there is no history
file.
"""

from __future__ import annotations

import os
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Spelled in two parts so that this file does not match itself.
NARRATION = "sess" + "ion"
OUTSIDE = "../" + "shared"
NARRATION_SCOPE = ("membrane_jax/", "docs/", "benchmarks/", "examples/", "README.md")


def _tracked_text_files() -> dict[str, str]:
    """Every tracked file that reads as text (UTF-8, no NUL byte), by path."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout (git ls-files failed)")
    texts = {}
    for path in filter(None, listed.decode().split("\0")):
        full = os.path.join(ROOT, path)
        if not os.path.isfile(full):  # deleted in the working tree, not yet committed
            continue
        with open(full, "rb") as fh:
            data = fh.read()
        if b"\0" in data:
            continue
        try:
            texts[path] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return texts


def _offending_lines(texts: dict[str, str], needle: str, scope=None) -> list[str]:
    found = []
    for path, text in sorted(texts.items()):
        if scope is not None and not path.startswith(scope):
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if needle in line.lower():
                found.append(f"{path}:{number}: {line.strip()[:120]}")
    return found


def test_there_is_no_history_file():
    assert not os.path.exists(os.path.join(ROOT, "docs", "history.md"))
    assert not any(path == "docs/history.md" for path in _tracked_text_files())


def test_no_file_points_outside_the_repository():
    found = _offending_lines(_tracked_text_files(), OUTSIDE)
    assert not found, "files that refer to a folder outside the repository:\n" + "\n".join(found)


def test_no_file_narrates_the_development():
    found = _offending_lines(_tracked_text_files(), NARRATION, NARRATION_SCOPE)
    assert not found, "lines that narrate the project's development:\n" + "\n".join(found)


def test_the_checks_see_the_files_they_should():
    texts = _tracked_text_files()
    assert "README.md" in texts and "docs/model.md" in texts
    assert any(path.startswith("membrane_jax/") for path in texts)
    assert not any(path.endswith(".png") for path in texts)
