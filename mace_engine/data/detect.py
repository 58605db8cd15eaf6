"""Format auto-detection and the one entry point: :func:`load_capture`."""
from __future__ import annotations

from pathlib import Path

from mace_engine.data.capture import Capture
from mace_engine.data.options import ReadOptions
from mace_engine.data.readers import ace, cambridge, colmap, transforms
from mace_engine.errors import DatasetError

# Order matters only for folders that hold several formats: the most explicit layout wins.
READERS = {ace.FORMAT: ace, cambridge.FORMAT: cambridge, transforms.FORMAT: transforms, colmap.FORMAT: colmap}


def detect_format(root: Path) -> str:
    if not root.exists():
        raise DatasetError(root, "dataset folder does not exist")
    if not root.is_dir():
        raise DatasetError(root, "not a folder (a dataset is a folder)")
    for name, reader in READERS.items():
        if reader.looks_like(root):
            return name
    raise DatasetError(root, "no known dataset layout: expected train|test/rgb (ACE), dataset_train.txt "
                             "(Cambridge), transforms.json (instant-ngp / nerfstudio) or a COLMAP model "
                             "(sparse/0/cameras.bin|txt)")


def load_capture(root: str | Path, options: ReadOptions = ReadOptions(), fmt: str | None = None,
                 require_splits: tuple[str, ...] = ("train", "test")) -> Capture:
    """Read and validate a capture; ``fmt`` forces a format instead of auto-detection."""
    root = Path(root)
    fmt = fmt or detect_format(root)
    if fmt not in READERS:
        raise DatasetError(root, f"unknown format {fmt!r} (known: {', '.join(READERS)})")
    capture = READERS[fmt].read(root, options)
    return capture.validate(require_splits)
