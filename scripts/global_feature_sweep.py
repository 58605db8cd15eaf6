"""``region_sweep.py`` with a GLACE-style global feature (experiment): every cell's XFeat features get the
image's own embedding appended (the gate's input: per-channel mean and std over the textured cells, 128
values), in the buffer and at query time, so one region's expert can tell views apart by more than their
cells. Its own buffer cache (``~/.cache/mace/region_sweep_TAG``).

    python scripts/global_feature_sweep.py GLOBAL_NOISE TAG CLUSTER ITERATIONS NOISE WIDTH ['{...}']

GLOBAL_NOISE: feature noise on the appended channels (x their spread in the buffer), GLACE's diffusion of
the global feature; < 0: the same as the local channels'. The other arguments are region_sweep's.
"""
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

import mace_engine.encoders as encoders
import mace_engine.train.trainer as trainer
from mace_engine.encoders.texture import textured_cells
from mace_engine.model.gate import embed

GLOBAL_NOISE, TAG = float(sys.argv.pop(1)), sys.argv.pop(1)
NOISE = float(sys.argv[3])
MIN_STD = float(json.loads(sys.argv[5]).get("min_std", 4.0)) if len(sys.argv) > 5 else 4.0


class WithGlobal:
    """The encoder's features (C) followed by the image's embedding (2C) at every cell; batches of one."""

    def __init__(self, base):
        self.base, self.cell_offset_px = base, base.cell_offset_px
        self.info = replace(base.info, channels=3 * base.channels)

    @property
    def channels(self):
        return self.info.channels

    def __call__(self, image_13HW):
        f_1Chw = self.base(image_13HW)
        img = (image_13HW[0].permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        keep_hw = textured_cells(img, self.cell_offset_px, MIN_STD)
        g = embed(f_1Chw[0, :, :keep_hw.shape[0], :keep_hw.shape[1]], keep_hw.reshape(-1))
        return torch.cat([f_1Chw, g[None, :, None, None].expand(1, -1, *f_1Chw.shape[2:]).to(f_1Chw.dtype)], 1)


_make, _spread = encoders.make_encoder, trainer.feature_spread
encoders.make_encoder = lambda spec: WithGlobal(_make(spec))


def spread(buf, rows=None):
    s = _spread(buf, rows)
    if GLOBAL_NOISE >= 0 and NOISE > 0:  # the trainer multiplies by NOISE: rescale the global channels
        s = s.clone()
        s[s.shape[0] // 3:] *= GLOBAL_NOISE / NOISE
    return s


trainer.feature_spread = spread
src = Path(__file__).with_name("region_sweep.py").read_text().replace(
    'cache = Path.home() / ".cache/mace/region_sweep"', f'cache = Path.home() / ".cache/mace/region_sweep_{TAG}"')
sys.argv = ["region_sweep.py"] + sys.argv[1:]
sys.path.insert(0, str(Path(__file__).parent))
exec(compile(src, "region_sweep.py", "exec"), {"__name__": "__main__"})
