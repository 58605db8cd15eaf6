"""Splats of new photos: the Gaussian head ``mace splat`` trained, run on a localized photo at its localized
pose (``mace localize --splat-head``). Feed-forward, so a photo becomes one Gaussian per pixel (at the map's
working resolution) in a fraction of a second, in the map's world frame: no per-scene optimisation."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from export.splats import SplatSet
from mace_engine.data import Frame
from mace_engine.errors import MaceError
from mace_engine.localize.localizer import Localizer
from mace_engine.splat.head import HEAD_FILE, GaussianHead, head_from_state_dict
from mace_engine.splat.merge import to_splat_set
from mace_engine.splat.train import view_gaussians
from mace_engine.splat.views import make_view

def load_head(path: Path, channels: int | None = None) -> GaussianHead:
    """The head in ``path`` (a ``gaussian_head.pt``, or the ``mace splat`` folder holding one), checked to
    take ``channels`` feature channels (the map's encoder) when given."""
    path = Path(path)
    file = path / HEAD_FILE if path.is_dir() else path
    if not file.is_file():
        raise MaceError(f"{file}: no Gaussian head there (give the folder `mace splat -o` wrote, or its {HEAD_FILE})")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)  # never unpickle code from a file
    except Exception as e:  # corrupt, truncated, not a torch file
        raise MaceError(f"{file}: not a readable Gaussian head ({str(e).splitlines()[0][:160]})") from None
    if not isinstance(state, dict) or "stem.weight" not in state:  # e.g. a .mace map
        raise MaceError(f"{file}: not a Gaussian head (no head weights in it; `mace splat -o DIR` writes DIR/{HEAD_FILE})")
    try:
        head = head_from_state_dict(state)
    except (RuntimeError, KeyError) as e:  # layers missing or of other shapes
        raise MaceError(f"{file}: not a Gaussian head of this engine ({str(e).splitlines()[0][:160]})") from None
    if channels is not None and head.cfg.in_channels != channels:
        raise MaceError(f"{file}: the head takes {head.cfg.in_channels}-channel features, the map's encoder "
                        f"gives {channels}; train a head for this map's encoder with `mace splat`")
    return head


@torch.no_grad()
def photo_splats(head: GaussianHead, localizer: Localizer, frame: Frame, c2w_44: np.ndarray, expert: int,
                 meta: dict | None = None) -> SplatSet:
    """One Gaussian per working-resolution pixel of ``frame``'s photo: centres on each pixel's ray at the
    depth of ``expert``'s scene coordinates, seen from ``c2w_44`` (camera-to-world, OpenCV axes, the pose
    that localized it); appearance and shape from the head. World frame of the map; ``meta`` goes into the
    file (unit, up)."""
    view = make_view(localizer, frame, c2w_44, expert=expert)
    return to_splat_set(view_gaussians(head, view), meta)
