"""Seeded damage to a file's bytes: the one recipe the suite and ``scripts/damaged_inputs.py`` both use."""
from __future__ import annotations

import random


def damaged_bytes(data: bytes, trial: int) -> bytes:
    """Trial ``trial``'s damage: every third a cut, else 1-19 bytes overwritten anywhere or in the first 400
    (the header, where parsers decide what follows)."""
    r, b = random.Random(trial), bytearray(data)
    if trial % 3 == 0:
        return bytes(b[:r.randrange(1, len(b))])
    span = len(b) if trial % 3 == 1 else min(len(b), 400)
    for _ in range(r.randrange(1, 20)):
        b[r.randrange(span)] = r.randrange(256)
    return bytes(b)
