from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ReadOptions:
    """How to read a capture.

    ``test_every``: for formats without a train/test split (COLMAP, transforms.json), frame i of the
    name-sorted list goes to ``test`` when ``i % test_every == test_offset`` (the LLFF / Mip-NeRF 360
    rule: every 8th frame, starting with the first). ``test_every=0`` puts every frame in ``train``.
    ``undistort``: distorted cameras are undistorted on image load to a pinhole with the same K.
    """

    test_every: int = 8
    test_offset: int = 0
    undistort: bool = True

    def split_of(self, index: int) -> str:
        if self.test_every > 0 and index % self.test_every == self.test_offset:
            return "test"
        return "train"
