"""``mace map``: capture -> training buffer -> expert head(s) -> ``.mace`` map file.

This issue's scope is one expert (= ACE, with or without the position decoder); MACE's K experts and
gate build on the same pieces.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from mace_engine.data import Capture
from mace_engine.encoders import make_encoder
from mace_engine.errors import MaceError
from mace_engine.model.head import ExpertHead, HeadConfig
from mace_engine.model.kmeans import kmeans
from mace_engine.model.mapfile import SceneMap, save_map
from mace_engine.train.buffer import BufferConfig, build_buffer
from mace_engine.train.trainer import TrainConfig, train_head

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MapConfig:
    encoder: str = "xfeat"
    experts: int = 1
    decoder_centres: int = 50
    width: int = 512
    blocks: int = 1
    buffer: BufferConfig = field(default_factory=BufferConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    seed: int = 0


def decoder_centres(centers_N3: np.ndarray, n: int, seed: int) -> torch.Tensor:
    """Position-decoder centres: k-means of the camera positions (n == 1: their mean, as ACE)."""
    if n <= 1:
        return torch.from_numpy(centers_N3.mean(axis=0, keepdims=True)).float()
    C, _ = kmeans(centers_N3, n, seed)
    if len(C) < n:  # fewer distinct cameras than centres: repeat some (their logits share the weight)
        C = np.concatenate([C, C[np.arange(n - len(C)) % len(C)]])
    return torch.from_numpy(C).float()


def build_map(capture: Capture, cfg: MapConfig, out: Path | None = None) -> SceneMap:
    if cfg.experts != 1:
        raise MaceError("--experts > 1 (MACE) is not built yet: this engine maps one expert (ACE)")
    torch.manual_seed(cfg.seed)
    frames = capture.split("train")
    t0 = time.perf_counter()
    encoder = make_encoder(cfg.encoder)
    buf = build_buffer(encoder, frames, cfg.buffer, seed=cfg.seed)
    t_buffer = time.perf_counter() - t0
    centres = decoder_centres(capture.camera_centers("train"), cfg.decoder_centres, cfg.seed)
    head = ExpertHead(HeadConfig(encoder.channels, cfg.width, cfg.blocks, len(centres)), centres)
    log_ = train_head(head, buf, cfg.train, task="train expert")
    cams = [{"name": f.name, "K": f.K_33.tolist(), "width": f.width, "height": f.height,
             "c2w": f.c2w_44.tolist(), "expert": 0} for f in frames]
    scene_map = SceneMap(
        encoder=encoder.info.to_dict(), short_side=cfg.buffer.short_side, experts=[head],
        config={"map": _jsonable(asdict(cfg))},
        scene={"unit": capture.unit, "format": capture.format, "root": str(capture.root), "mapping_cameras": cams},
        stats={"buffer_s": t_buffer, "train_s": log_.seconds, "mapping_s": time.perf_counter() - t0,
               "buffer_cells": len(buf), "buffer_mb": buf.memory_bytes() / 1e6, "history": log_.history})
    if out is not None:
        save_map(scene_map, out)
    return scene_map


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d
