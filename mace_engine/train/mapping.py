"""``mace map``: capture -> training buffer -> expert head(s) [-> gate -> joint fine-tuning] -> ``.mace``.

One expert is ACE (with or without the position decoder). K > 1 is MACE: k-means regions of the mapping
cameras, one expert pretrained per region (each with its own decoder centres), a gate trained toward
the best expert per image with ALF-LB balancing, then gate and experts fine-tuned jointly. The iteration
budget ``train.iterations`` = I is shared so that mapping costs about one ACE map: of the experts'
(1 - joint_fraction) x I steps, ``shared_start`` go first to one head over every mapping frame, which each
expert then starts from, and the rest are split evenly among the K experts; the joint phase takes
joint_fraction x I / K steps (each step runs all K experts).
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from mace_engine.data import Capture
from mace_engine.encoders import make_encoder
from mace_engine.model.gate import Gate, GateConfig
from mace_engine.model.head import ExpertHead, HeadConfig
from mace_engine.model.kmeans import kmeans
from mace_engine.model.landmarks import Landmarks
from mace_engine.model.mapfile import SceneMap, save_map
from mace_engine.model.visual_words import visual_words
from mace_engine.precision import describe, resolve_bf16
from mace_engine.train.balance import BalanceConfig, Balancer
from mace_engine.train.buffer import BufferConfig, TrainingBuffer, build_buffer, load_images
from mace_engine.train.gate_targets import expert_targets
from mace_engine.train.gate_training import (GateTrainConfig, image_embeddings, rows_per_frame, rows_per_view,
                                             train_gate, view_embeddings)
from mace_engine.train.joint import JointConfig, train_joint
from mace_engine.train.partition import auto_experts, partition_cameras, region_frames
from mace_engine.train.trainer import TrainConfig, train_head
from mace_engine.train.triangulate import TriangulationConfig, triangulate_frames

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MapConfig:
    encoder: str = "xfeat"
    experts: int = 1  # 0: auto (from the cameras' footprint)
    decoder_centres: int = 50
    # ACE's 512. On large walks ``--width 256 --iterations 8000`` is better at the same time (default town,
    # one region, equal time: 256 x 2400 steps 0.89 m train / 2.1 m query median vs 512 x 800 steps 2.8 m /
    # 3.3 m), but on the tiny scene at 1000 steps 256 was far less robust across renders (8.3 m vs 2.0 m),
    # before feature noise and the texture filter; with them 1.7-2.6 m over 3 seeds vs 1.4-1.6 m
    # (docs/results/LOG.md, "Head width").
    width: int = 512
    blocks: int = 1
    buffer: BufferConfig = field(default_factory=BufferConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    balance: BalanceConfig = field(default_factory=BalanceConfig)
    gate: GateTrainConfig = field(default_factory=GateTrainConfig)
    joint: JointConfig = field(default_factory=JointConfig)
    joint_fraction: float = 0.2
    #: MACE: the share of the experts' budget spent first on one head over every mapping frame, which each
    #: expert then starts from (``ExpertHead.start_from``) instead of from random weights. 0: none. Default
    #: town, K = 4, 0.5: 73.3 -> 85.0 % within 25 cm / 2 deg at 1200 iterations, 100 -> 97.5 % at 6000
    #: (docs/results/LOG.md, "A shared start for the experts").
    shared_start: float = 0.0
    #: Border margin of the regions (``partition.region_frames``): an expert also trains on the other
    #: regions' frames within ``1 + overlap`` times their own centre's distance of its centre. 0: disjoint.
    overlap: float = 0.0
    #: How the cells' depth targets are triangulated (used when ``train.loss.triangulation`` > 0).
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    #: Keep the triangulated keypoints in the map for the localizer's keypoint refinement
    #: (``localize.refine``; triangulates even when the loss has no triangulation term).
    landmarks: bool = True
    seed: int = 0


CAMERAS_PER_CENTRE = 4


def n_decoder_centres(n_cameras: int, n: int) -> int:
    """How many centres ``decoder_centres`` gives ``n_cameras`` cameras when asked for ``n``."""
    return max(1, min(n, n_cameras // CAMERAS_PER_CENTRE))


def decoder_centres(centers_N3: np.ndarray, n: int, seed: int) -> torch.Tensor:
    """Position-decoder centres: k-means of the camera positions (n == 1: their mean, as ACE).

    ``n`` is an upper bound: at most one centre per ``CAMERAS_PER_CENTRE`` cameras, so a capture with
    fewer than 8 cameras gets ACE's mean. K-means of a handful of cameras into many centres only repeats
    the cameras, and on fountain-P11 (7 cameras) N = 50 was worse in every run (5.1 cm vs 2.5 cm at 6000
    iterations; 3.1 vs 2.4 cm at 4000)."""
    n = n_decoder_centres(len(centers_N3), n)
    if n <= 1:
        return torch.from_numpy(centers_N3.mean(axis=0, keepdims=True)).float()
    C, _ = kmeans(centers_N3, n, seed)
    if len(C) < n:  # fewer distinct cameras than centres: repeat some (their logits share the weight)
        C = np.concatenate([C, C[np.arange(n - len(C)) % len(C)]])
    return torch.from_numpy(C).float()


NOISE_MIN_FRAMES = 50
LOW_RES_SHORT_SIDE = 160


def auto_feature_noise(n_frames: int, short_side: int) -> float:
    """The default feature noise (a fraction of each channel's spread), from the capture:

    - 0 for fewer than ``NOISE_MIN_FRAMES`` mapping photos: on Strecha's 5-7 wide-baseline photos it only
      corrupts the features (6000 iterations, noise 1.0 vs none: Herz-Jesus 17.3 vs 6.3 cm, entry 22.3 vs
      9.5 cm).
    - 1.0 for walks at a working short side of ``LOW_RES_SHORT_SIDE`` px or less: the tiny scene (160
      frames at 120 px, 1000 iterations, cells >= 4 grey levels) localizes its queries to 23.6 m without
      noise, 3.8 m with 0.5 and 1.8 m with 1.0.
    - 0.3 for walks at higher resolution: one region's expert of the default town (160 frames at 240 px,
      2400 iterations, cells >= 4 grey levels) localizes that region's queries to 59 cm / 1.3 deg
      without noise, 37 cm / 1.1 deg with 0.3 and 57 cm / 1.5 deg with 0.6; at 1.0 the town's experts did
      not even fit their mapping frames (4 m off).
    Why resolution matters is a guess: a cell at 120 px covers four times the scene of one at 240 px and
    its features change more between neighbouring views, so it takes more noise to make the head map them
    to one point."""
    if n_frames < NOISE_MIN_FRAMES:
        return 0.0
    return 1.0 if short_side <= LOW_RES_SHORT_SIDE else 0.3


def working_short_side(frames, short_side: int) -> int:
    """The working resolution: ``short_side``, or the photos' own short side when smaller (upsampling adds
    no detail, only cost)."""
    return min(short_side, min(min(f.width, f.height) for f in frames))


def build_map(capture: Capture, cfg: MapConfig, out: Path | None = None) -> SceneMap:
    torch.manual_seed(cfg.seed)
    frames = capture.split("train")
    cfg = replace(cfg, buffer=replace(cfg.buffer, short_side=working_short_side(frames, cfg.buffer.short_side)))
    if cfg.train.feature_noise is None:
        noise = auto_feature_noise(len(frames), cfg.buffer.short_side)
        cfg = replace(cfg, train=replace(cfg.train, feature_noise=noise))
        log.info("feature noise %.1f (auto: %d mapping frames at %d px)", noise, len(frames), cfg.buffer.short_side)
    # Resolved once, so the map records the precision it was trained in.
    cfg = replace(cfg, train=replace(cfg.train, bf16=resolve_bf16(cfg.train.bf16)))
    log.info("training in %s", describe(cfg.train.bf16))
    positions = capture.camera_centers("train")
    t0 = time.perf_counter()
    encoder = make_encoder(cfg.encoder)
    images = load_images(frames, cfg.buffer.short_side)
    points, t_tri, landmarks = None, 0.0, None
    c2ws_F44 = np.stack([f.c2w_44 for f in frames])
    if cfg.train.loss.triangulation > 0 or cfg.landmarks:
        t1 = time.perf_counter()
        points = triangulate_frames([im for im, _, _ in images], [K for _, K, _ in images], c2ws_F44,
                                    cfg.triangulation)
        landmarks = Landmarks.from_frames(points, c2ws_F44) if cfg.landmarks else None
        t_tri = time.perf_counter() - t1
    buf = build_buffer(encoder, frames, cfg.buffer, seed=cfg.seed, images=images,
                       points_F=points if cfg.train.loss.triangulation > 0 else None)
    t_buffer = time.perf_counter() - t0
    K = cfg.experts if cfg.experts > 0 else auto_experts(positions)
    labels, centres_K3 = partition_cameras(positions, K, cfg.seed)
    members = region_frames(positions, labels, centres_K3, cfg.overlap)
    stats = {"buffer_s": t_buffer, "triangulation_s": t_tri, "buffer_cells": len(buf),
             "buffer_mb": buf.memory_bytes() / 1e6,
             "triangulated_points": int(sum(len(p.points_M3) for p in points)) if points is not None else 0,
             "landmarks": len(landmarks) if landmarks is not None else 0,
             "cluster_sizes": np.bincount(labels, minlength=K).tolist(),
             "expert_frames": [len(m) for m in members]}
    if K == 1:
        heads, gate_info, routed = [_train_expert(encoder, buf, positions, None, cfg, cfg.train.iterations, stats)], None, labels
    else:
        heads, gate_info, routed = _train_mace(encoder, buf, frames, positions, labels, members, cfg, stats)
    stats["train_s"] = time.perf_counter() - t0 - t_buffer
    cams = [{"name": f.name, "K": f.K_33.tolist(), "width": f.width, "height": f.height,
             "c2w": f.c2w_44.tolist(), "cluster": int(labels[i]), "expert": int(routed[i])} for i, f in enumerate(frames)]
    stats["mapping_s"] = time.perf_counter() - t0
    scene_map = SceneMap(
        encoder=encoder.info.to_dict(), short_side=cfg.buffer.short_side, experts=heads,
        config={"map": _jsonable(asdict(cfg)), "experts": K},
        scene={"unit": capture.unit, "up": capture.up_axis(), "format": capture.format, "root": str(capture.root),
               "mapping_cameras": cams},
        stats=stats, gate=gate_info, landmarks=landmarks)
    if out is not None:
        save_map(scene_map, out)
    return scene_map


def _train_expert(encoder, buf: TrainingBuffer, positions: np.ndarray, frame_ids: np.ndarray | None, cfg: MapConfig,
                  iterations: int, stats: dict, k: int = 0, start: ExpertHead | None = None,
                  history: str = "expert_history", task: str | None = None) -> ExpertHead:
    """One expert on the cells of ``frame_ids`` (all frames when None), decoder centres from their cameras;
    from ``start``'s weights when given, else random ones."""
    pos = positions if frame_ids is None else positions[frame_ids]
    centres = decoder_centres(pos, cfg.decoder_centres, cfg.seed)
    head = ExpertHead(HeadConfig(encoder.channels, cfg.width, cfg.blocks, len(centres)), centres)
    if start is not None:
        head.start_from(start)
    rows = None
    if frame_ids is not None:
        in_cluster = torch.zeros(int(buf.frame_V.max()) + 1, dtype=torch.bool)
        in_cluster[torch.as_tensor(frame_ids)] = True
        rows = torch.nonzero(in_cluster[buf.frame_V[buf.view_N]]).squeeze(1)
    train_cfg = replace(cfg.train, iterations=iterations, seed=cfg.train.seed + k)
    log_ = train_head(head, buf, train_cfg, rows=rows, task=task or f"train expert {k}")
    stats.setdefault(history, []).append(log_.history)
    return head


def _train_mace(encoder, buf: TrainingBuffer, frames, positions: np.ndarray, labels: np.ndarray,
                members: list[np.ndarray], cfg: MapConfig, stats: dict) -> tuple[list[ExpertHead], dict, np.ndarray]:
    """``members``: the frames each expert pretrains on (its region's, plus the border margin's)."""
    K = int(labels.max()) + 1
    budget = (1 - cfg.joint_fraction) * cfg.train.iterations
    shared = round(cfg.shared_start * budget)
    per_expert = max(1, round((budget - shared) / K))
    start = None
    if shared > 0:
        t = time.perf_counter()
        start = _train_expert(encoder, buf, positions, None, cfg, shared, stats, K, history="shared_history",
                              task="train the experts' shared start")
        stats["shared_s"] = time.perf_counter() - t
    heads = [_train_expert(encoder, buf, positions, members[k], cfg, per_expert, stats, k, start) for k in range(K)]
    t = time.perf_counter()
    words_WC = visual_words(buf.feats_NC, cfg.gate.words, cfg.seed) if cfg.gate.words else None
    emb = image_embeddings(encoder, frames, cfg.buffer.short_side, cfg.buffer.min_cell_std, words_WC)
    rows_F = rows_per_frame(buf, len(frames))
    gate_data = _GateData(heads, buf, emb, rows_F, cfg.gate, cfg.train.bf16, words_WC)
    gate, balancer, gate_hist = _fit_gate(gate_data, gate_data.targets(cfg.seed), K, cfg, cfg.seed)
    stats["gate_s"] = time.perf_counter() - t
    t = time.perf_counter()
    joint_its = max(0, round(cfg.joint_fraction * cfg.train.iterations / K))
    joint_cfg = replace(cfg.joint, iterations=joint_its, seed=cfg.seed, bf16=cfg.train.bf16,
                        feature_noise=cfg.train.feature_noise, loss=cfg.train.loss)
    joint_hist = train_joint(gate, heads, buf, emb, rows_F, joint_cfg, balancer, cfg.balance.tau) if joint_its else []
    stats["joint_s"] = time.perf_counter() - t
    # The joint phase moves the experts (and pulls the soft router toward what the mixture, not one expert,
    # explains): the gate that routes queries is a fresh one, trained on what the final experts explain
    # best, experts frozen, with a fresh ALF-LB. Default town, one K = 4 map (width 256, 4000 iterations),
    # 120 queries: refitting the joint phase's gate for half the steps picked Poker's expert for 80.0 %
    # (70.0 % localized), fresh gates on the same samples 83.3-86.7 % (5 seeds), the map built with one
    # 85.8 % (72.5 % localized).
    t = time.perf_counter()
    target = gate_data.targets(cfg.seed + 1)
    gate, _, final_hist = _fit_gate(gate_data, target, K, cfg, cfg.seed + 1)
    if cfg.gate.knn:
        gate.remember(gate_data.emb, target, cfg.gate.knn, cfg.gate.knn_dims, cfg.gate.vote_power)
    target = target[:len(frames)]  # the mapping images' own targets, for the stats and the map
    stats["gate_refit_s"] = time.perf_counter() - t
    # with a memory, each image without its own samples' votes (it would find itself): as a photo taken there
    routed, conf = gate.route(emb, gate_data.own_samples() if cfg.gate.knn else None)
    stats["routing"] = {"own_samples_skipped": bool(cfg.gate.knn),
                        "target_accuracy": float((routed == target).float().mean()),
                        "cluster_accuracy": float((routed.numpy() == labels).mean()),
                        "usage": np.bincount(routed.numpy(), minlength=K).tolist(),
                        "confidence_median": float(conf.median())}
    log.info("MACE: %d experts, routing on training images: %.1f%% to the best expert, %.1f%% to their cluster; "
             "usage %s", K, 100 * stats["routing"]["target_accuracy"], 100 * stats["routing"]["cluster_accuracy"],
             stats["routing"]["usage"])
    gate_info = {"state_dict": gate.state_dict(), "balance": cfg.balance.enabled, "tau": cfg.balance.tau,
                 "balance_target": cfg.balance.target,
                 "history": {"gate": gate_hist, "joint": joint_hist, "final_gate": final_hist}, "targets": target.tolist()}
    return heads, gate_info, routed.numpy()


def _fit_gate(data: "_GateData", target_S: torch.Tensor, K: int, cfg: MapConfig, seed: int):
    """A new gate (on ``data``'s visual words) and ALF-LB state, trained toward ``target_S`` with the experts
    frozen: (gate, balancer, log)."""
    gate = Gate(GateConfig(channels=data.buf.feats_NC.shape[1], experts=K, words=cfg.gate.words), data.words_WC)
    balancer = Balancer.toward(gate.bias_K, cfg.balance, target_S)
    hist = train_gate(gate, data.emb, target_S, replace(cfg.gate, seed=seed), balancer, cfg.balance.tau)
    return gate, balancer, hist


class _GateData:
    """The gate's training samples: the mapping images, then (``GateTrainConfig.augmented_views``) the
    buffer's augmented views, embedded on ``words_WC`` (None: mean/std); targets from the experts as they are
    when ``targets`` is called."""

    def __init__(self, heads, buf: TrainingBuffer, emb_FD: torch.Tensor, rows_F: list, cfg: GateTrainConfig,
                 bf16: bool | None, words_WC: torch.Tensor | None):
        self.heads, self.buf, self.cfg, self.bf16, self.rows = heads, buf, cfg, bf16, list(rows_F)
        self.emb, self.words_WC = emb_FD, words_WC
        self.frames = len(emb_FD)
        self.frame_S = torch.arange(self.frames)  # the mapping image each sample comes from
        if cfg.augmented_views:
            rows_V = rows_per_view(buf)
            emb_V, idx = view_embeddings(buf, rows_V, words_WC)
            self.emb = torch.cat([emb_FD, emb_V])
            self.rows += [rows_V[v] for v in idx.tolist()]
            self.frame_S = torch.cat([self.frame_S, torch.as_tensor(buf.frame_V)[idx].long()])

    def own_samples(self) -> torch.Tensor:
        """(F, S) bool: sample s comes from mapping image f (the image itself or one of its augmented views).
        A gate with a memory of these samples routes each mapping image to its own target; skipping them
        (``Gate.route``'s ``skip_BM``) routes it as a photo taken there would be, so the training-image
        routing stats and the routing figure stay honest."""
        return self.frame_S[None, :] == torch.arange(self.frames)[:, None]

    def targets(self, seed: int) -> torch.Tensor:
        """(F + V',) index of the expert with the lowest reprojection loss on each sample's cells."""
        return expert_targets(self.heads, self.buf, self.rows, self.cfg.target_clamp_px, self.cfg.cells_per_image,
                              seed, self.bf16, self.cfg.target_first_cells, self.cfg.target_z)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d
