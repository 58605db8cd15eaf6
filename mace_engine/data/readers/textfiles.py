"""Small numeric text files (ACE poses and calibrations)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mace_engine.errors import DatasetError


def read_matrix(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Whitespace-separated numbers; ``shape`` checks the element count and reshapes."""
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError as e:
        raise DatasetError(path, f"not a table of numbers ({e})") from None
    except OSError as e:
        raise DatasetError(path, f"cannot read ({e.strerror})") from None
    if shape is None:
        return values
    if values.size != shape[0] * shape[1]:
        raise DatasetError(path, f"expected {shape[0]}x{shape[1]} numbers, found {values.size}")
    return values.reshape(shape)


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in np.atleast_2d(M)) + "\n")
