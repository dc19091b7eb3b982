"""A report that is printed and rewritten to a file line by line (shared by the
benchmarks that write `benchmarks/results/*.txt`)."""

from __future__ import annotations

import os


class Report:
    """`say(line)` prints a line and rewrites `path` with every line so far (`"-"`:
    stdout only), so a killed run leaves what it had measured."""

    def __init__(self, path: str = "-"):
        self.path = path
        self.lines: list[str] = []

    def say(self, line: str) -> None:
        print(line, flush=True)
        self.lines.append(line)
        if self.path != "-":
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            with open(self.path, "w") as fh:
                fh.write("\n".join(self.lines) + "\n")
