from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """Size and sampling of a synthetic town.

    ``blocks``: city blocks along x and y (each ``block_m`` square, streets ``street_m`` wide between and
    around them); ``districts``: how the block grid is cut into visually distinct districts (x, y).
    Frames are rendered at ``width`` x ``height`` with ``samples`` Cycles samples per pixel. The cameras walk
    the street serpentine (its first ``route_m`` metres when set) twice, ``n_map // 2`` frames a pass: ACE
    learns depth only from views that overlap, so spacing stays near 1.5 m (consecutive frames then share
    about three quarters of their view; at 6 m they shared a quarter and one expert could not fit them).
    """

    name: str
    blocks: tuple[int, int]
    districts: tuple[int, int]
    n_map: int
    n_query: int
    width: int
    height: int
    samples: int
    route_m: float | None = None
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
    # Tests: two districts, one street walked both ways (56 m, 1.4 m spacing), small frames (~2 min to render).
    "tiny": Preset("tiny", blocks=(2, 1), districts=(2, 1), n_map=80, n_query=16, width=160, height=120, samples=8,
                   route_m=56.0),
    # The demo scene: a 120 m x 64 m town in four districts (176 m x 120 m with its outskirts), 392 m of
    # streets walked twice at 1.5 m spacing.
    "default": Preset("default", blocks=(4, 2), districts=(2, 2), n_map=520, n_query=104,
                      width=320, height=240, samples=10),
}
