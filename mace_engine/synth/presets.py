from __future__ import annotations

from dataclasses import dataclass


#: Cycles' own default; a spec carries its preset's prefilter only where it is another (``spec.build_spec``).
DEFAULT_DENOISE_PREFILTER = "ACCURATE"


@dataclass(frozen=True)
class Preset:
    """Size and sampling of a synthetic town.

    ``blocks``: city blocks along x and y (each ``block_m`` square, streets ``street_m`` wide between and
    around them); ``districts``: how the block grid is cut into visually distinct districts (x, y).
    Frames are rendered at ``width`` x ``height`` with ``samples`` Cycles samples per pixel, denoised by OIDN
    with ``denoise_prefilter`` ("ACCURATE": the albedo and normal passes prefiltered first; "FAST": denoised
    together with the colour, 0.6 s a frame less at 160x120 on 2 cores, images within 42 dB PSNR of
    ACCURATE's). The cameras walk
    the street serpentine (its first ``route_m`` metres when set) twice, ``n_map // 2`` frames a pass: ACE
    learns depth only from views that see the same surface with similar features, so frames are dense
    (0.35 m on tiny: consecutive frames share ~85 % of their view; at 1.4 m spacing one expert put points
    25-70x too deep, at 6 m it could not even fit its training frames).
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
    denoise_prefilter: str = DEFAULT_DENOISE_PREFILTER

    @property
    def pitch_m(self) -> float:
        return self.block_m + self.street_m

    @property
    def extent_m(self) -> tuple[float, float]:
        return self.blocks[0] * self.pitch_m + self.street_m, self.blocks[1] * self.pitch_m + self.street_m


PRESETS = {
    # Tests: two districts, 28 m of one street walked twice (0.35 m spacing), small frames (~2.7 min to render on
    # 2 cores; 0.72x ACCURATE's time with the FAST prefilter, docs/results/LOG.md, "A faster test suite").
    "tiny": Preset("tiny", blocks=(2, 1), districts=(2, 1), n_map=160, n_query=16, width=160, height=120, samples=8,
                   route_m=28.0, denoise_prefilter="FAST"),
    # The demo scene: a 4 x 2 block town in four districts with 12 m streets; the cameras walk the first
    # 200 m of the street serpentine (a 128 m street, the 32 m one joining it to the next, 40 m of that)
    # twice, 0.6 m apart.
    "default": Preset("default", blocks=(4, 2), districts=(2, 2), n_map=640, n_query=120,
                      width=320, height=240, samples=10, route_m=200.0, street_m=12.0),
    # 1.8x the demo's route, for the question the demo cannot answer: does one ACE head still cover it with
    # the same budget? A 6 x 3 block town in six districts, the first 360 m of the serpentine (a 192 m
    # street, the 32 m join, 136 m of the next) walked twice, 0.6 m apart like the demo (~50 min to render).
    "large": Preset("large", blocks=(6, 3), districts=(3, 2), n_map=1200, n_query=120,
                    width=320, height=240, samples=10, route_m=360.0, street_m=12.0),
}
