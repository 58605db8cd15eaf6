"""Asset errors: each names the file (or array) and the problem; the CLI prints them on one line."""
from __future__ import annotations

from pathlib import Path


class AssetError(ValueError):
    """Bad splat / camera data or an unreadable asset file; ``str()`` is ``"<where>: <problem>"``."""

    def __init__(self, where: str | Path, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{where}: {problem}")
