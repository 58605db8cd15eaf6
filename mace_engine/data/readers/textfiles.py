"""Dataset text files: reading them (UTF-8) and small numeric tables (ACE poses and calibrations)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mace_engine.errors import DatasetError


def read_text(path: Path) -> str:
    """A dataset's text file (UTF-8, as COLMAP, instant-ngp and ACE write them); one that cannot be read or
    is not UTF-8 is a DatasetError naming it."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DatasetError(path, f"not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start})") from None
    except OSError as e:
        raise DatasetError(path, f"cannot read ({e.strerror})") from None


def read_matrix(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Whitespace-separated numbers; ``shape`` checks the element count and reshapes."""
    text = read_text(path)
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError as e:
        raise DatasetError(path, f"not a table of numbers ({e})") from None
    if shape is None:
        return values
    if values.size != shape[0] * shape[1]:
        raise DatasetError(path, f"expected {shape[0]}x{shape[1]} numbers, found {values.size}")
    return values.reshape(shape)


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in np.atleast_2d(M)) + "\n")
