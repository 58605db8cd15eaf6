"""User-facing errors: each names the file and the problem; the CLI prints them on one line."""
from __future__ import annotations

from pathlib import Path


class MaceError(Exception):
    """An error caused by the user's input or environment (not a bug): printed, exit code 2."""


class DatasetError(MaceError):
    """Bad dataset input; ``str()`` is ``"<path>: <problem>"``."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")
