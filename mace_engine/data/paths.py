"""Dataset paths may not escape their root (a ``file_path: ../../etc/passwd`` is refused)."""
from __future__ import annotations

import os
from pathlib import Path

from mace_engine.errors import DatasetError


def resolve_inside(root: Path, relative: str | Path, source: Path) -> Path:
    """``root / relative``, resolved; refuses absolute paths and paths that leave ``root``.

    ``source`` is the file that named the path, for the error message.
    """
    rel = Path(relative)
    if rel.is_absolute():
        raise DatasetError(source, f"path {str(relative)!r} is absolute; dataset paths must be relative to {root}")
    # Lexical check (normpath, not resolve): '..' tricks are refused, links the user made are honoured.
    root_abs = Path(os.path.normpath(os.path.abspath(root)))
    path = Path(os.path.normpath(root_abs / rel))
    if not path.is_relative_to(root_abs):
        raise DatasetError(source, f"path {str(relative)!r} escapes the dataset root {root}")
    return path
