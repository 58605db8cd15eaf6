"""Atomic outputs (the implementation lives in :mod:`export.atomic`, which the asset writers share)."""
from export.atomic import atomic_dir, atomic_file, atomic_path, replace_dir

__all__ = ["atomic_dir", "atomic_file", "atomic_path", "replace_dir"]
