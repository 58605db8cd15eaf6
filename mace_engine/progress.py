"""Progress reporting: a tqdm bar on stderr for people, or JSON lines on stdout for programs.

``--progress json`` prints one line per update: ``{"event": "progress", "task": ..., "done": ..., "total": ...}``
(the Blender add-on reads these). ``--progress none`` is silent.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from tqdm import tqdm

MODES = ("bar", "json", "none")
_mode = "bar"


def set_mode(mode: str) -> None:
    global _mode
    if mode not in MODES:
        raise ValueError(f"progress mode must be one of {MODES}")
    _mode = mode


def emit(event: str, **fields) -> None:
    """A machine-readable event line (only in json mode)."""
    if _mode == "json":
        print(json.dumps({"event": event, **fields}), flush=True)


@dataclass
class Progress:
    task: str
    total: int

    def __post_init__(self):
        self.done = 0
        self._bar = tqdm(total=self.total, desc=self.task, file=sys.stderr, leave=True,
                         dynamic_ncols=True) if _mode == "bar" else None
        emit("progress", task=self.task, done=0, total=self.total)

    def update_to(self, done: int) -> None:
        if done == self.done:
            return
        if self._bar is not None:
            self._bar.update(done - self.done)
        self.done = done
        emit("progress", task=self.task, done=done, total=self.total)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
