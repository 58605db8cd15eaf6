from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """Size and sampling of a synthetic town.

    ``blocks``: city blocks along x and y (each ``block_m`` square, streets ``street_m`` wide between and
    around them); ``districts``: how the block grid is cut into visually distinct districts (x, y).
    Frames are rendered at ``width`` x ``height`` with ``samples`` Cycles samples per pixel.
    """

    name: str
    blocks: tuple[int, int]
    districts: tuple[int, int]
    n_map: int
    n_query: int
    width: int
    height: int
    samples: int
    hfov_deg: float = 70.0
    block_m: float = 20.0
    street_m: float = 8.0

    @property
    def pitch_m(self) -> float:
        return self.block_m + self.street_m

    @property
    def extent_m(self) -> tuple[float, float]:
        return self.blocks[0] * self.pitch_m + self.street_m, self.blocks[1] * self.pitch_m + self.street_m


PRESETS = {
    # Tests: two districts, a short loop, small frames (well under a minute to render on 2 cores).
    "tiny": Preset("tiny", blocks=(2, 1), districts=(2, 1), n_map=48, n_query=12, width=160, height=120, samples=8),
    # The demo scene: a 148 m x 92 m town in six districts (204 m x 148 m with its outskirts).
    "default": Preset("default", blocks=(5, 3), districts=(3, 2), n_map=400, n_query=100,
                      width=320, height=240, samples=16),
}
