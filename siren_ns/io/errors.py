"""Errors for unreadable maps and runs: one line naming the file and the problem."""

from __future__ import annotations

from pathlib import Path


class MapReadError(ValueError):
    """A map, run or checkpoint could not be read. str() is a one-line message naming the file."""

    def __init__(self, path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
