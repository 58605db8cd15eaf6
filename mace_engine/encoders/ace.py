"""ACE's encoder, exactly (Brachmann et al., CVPR 2023): grayscale in, normalised with mean 0.4 and
std 0.25, conv1..conv4 (strides 1, 2, 2, 2), two residual blocks, 512-d output, no final ReLU.

Weights are a bare state_dict with ACE's key names (``conv1.weight`` ... ``res2_skip.bias``), e.g. ACE's
``ace_encoder_pretrained.pt`` (non-commercial licence; not shipped), loaded with ``weights_only=True``.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from mace_engine.encoders.base import Encoder, EncoderInfo
from mace_engine.errors import MaceError

ACE_MEAN, ACE_STD = 0.4, 0.25


class AceEncoderNet(nn.Module):
    def __init__(self, out_channels: int = 512):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 32, 3, 1, 1)
        self.conv2 = nn.Conv2d(32, 64, 3, 2, 1)
        self.conv3 = nn.Conv2d(64, 128, 3, 2, 1)
        self.conv4 = nn.Conv2d(128, 256, 3, 2, 1)
        self.res1_conv1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.res1_conv2 = nn.Conv2d(256, 256, 1, 1, 0)
        self.res1_conv3 = nn.Conv2d(256, 256, 3, 1, 1)
        self.res2_conv1 = nn.Conv2d(256, 512, 3, 1, 1)
        self.res2_conv2 = nn.Conv2d(512, 512, 1, 1, 0)
        self.res2_conv3 = nn.Conv2d(512, out_channels, 3, 1, 1)
        self.res2_skip = nn.Conv2d(256, out_channels, 1, 1, 0)

    def forward(self, gray_B1HW: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.conv1(gray_B1HW))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        res = F.relu(self.conv4(x))
        x = F.relu(self.res1_conv1(res))
        x = F.relu(self.res1_conv2(x))
        x = F.relu(self.res1_conv3(x))
        res = res + x
        x = F.relu(self.res2_conv1(res))
        x = F.relu(self.res2_conv2(x))
        x = F.relu(self.res2_conv3(x))
        return self.res2_skip(res) + x


def rgb_to_ace_input(image_B3HW: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] -> ACE's normalised grayscale (torchvision's luma weights, as ACE's Grayscale)."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=image_B3HW.dtype).view(1, 3, 1, 1)
    return ((image_B3HW * w).sum(dim=1, keepdim=True) - ACE_MEAN) / ACE_STD


class AceEncoder(Encoder):
    cell_offset_px = 4.0  # ACE's own choice (8 o + 4), kept so ACE-trained heads line up

    def __init__(self, path: str | Path):
        super().__init__()
        path = Path(path)
        if not path.is_file():
            raise MaceError(f"{path}: ACE encoder weights not found")
        raw = path.read_bytes()
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises several types for corrupt or unsafe files
            raise MaceError(f"{path}: not a loadable weights-only state_dict ({str(e).splitlines()[0]})") from None
        if not isinstance(state, dict) or "res2_skip.weight" not in state:
            raise MaceError(f"{path}: not an ACE encoder state_dict (no res2_skip.weight)")
        out_channels = state["res2_skip.weight"].shape[0]
        self.net = AceEncoderNet(out_channels)
        try:
            self.net.load_state_dict(state)
        except RuntimeError as e:
            raise MaceError(f"{path}: state_dict does not match ACE's encoder ({str(e).splitlines()[0]})") from None
        self.net.eval().requires_grad_(False)
        self.info = EncoderInfo(f"ace:{path}", out_channels, hashlib.sha256(raw).hexdigest())

    def _features(self, image_B3HW: torch.Tensor) -> torch.Tensor:
        return self.net(rgb_to_ace_input(image_B3HW))
