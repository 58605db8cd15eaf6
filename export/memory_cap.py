"""A ceiling on the memory a third-party reader may take, for files whose damage can ask for gigabytes.

usd-core trusts the counts inside a crate (``.usdc``) file: a few overwritten bytes in a 6 KB file made it fill
up to 16 GB over 8-32 s before it reported the file corrupt (5 of 240 seeded damages, session 47). Under an
address-space limit the same allocation fails at once and USD reports the same error (``Corrupt asset ...``)
in milliseconds. Linux only (``RLIMIT_AS`` over ``/proc/self/statm``); elsewhere the read runs without one.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

from .errors import AssetError

GiB = 1 << 30
MIN_HEADROOM = 2 * GiB
EXPANSION = 64  # of the file's size: float arrays of real splats barely compress; damage asks for far more
LIMIT_ENV = "MACE_READ_LIMIT_GB"  # 0 switches the ceiling off; a number of GiB replaces the default headroom


def headroom_bytes(path: Path) -> int | None:
    """The memory a read of ``path`` may add to this process (bytes), or None for no ceiling."""
    setting = os.environ.get(LIMIT_ENV, "").strip()
    if setting:
        try:
            gb = float(setting)
        except ValueError:
            raise AssetError(path, f"{LIMIT_ENV}={setting!r} is not a number of GiB") from None
        return None if gb <= 0 else int(gb * GiB)
    return max(MIN_HEADROOM, EXPANSION * Path(path).stat().st_size)


def _address_space() -> int | None:
    """This process's virtual size in bytes, or None where /proc is not there."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE")


@contextlib.contextmanager
def address_space_cap(headroom: int | None):
    """Within the block, allocations that would take this process ``headroom`` bytes past its current virtual
    size fail (``std::bad_alloc`` in C++, ``MemoryError`` in Python); the previous limit comes back after it.
    The limit is the whole process's, so it is held only around one reader's call. Yields the ceiling in
    bytes, or None where none could be set (not Linux, no headroom given, or a tighter limit already holds)."""
    try:
        import resource
    except ImportError:  # Windows
        yield None
        return
    now = _address_space()
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    want = None if headroom is None or now is None else now + headroom
    if hard != resource.RLIM_INFINITY and want is not None:
        want = min(want, hard)
    if want is None or (soft != resource.RLIM_INFINITY and soft <= want):
        yield None
        return
    try:
        resource.setrlimit(resource.RLIMIT_AS, (want, hard))
    except (OSError, ValueError):
        yield None
        return
    try:
        yield want - now
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
