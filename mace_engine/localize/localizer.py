"""Localize one image with a map: encoder -> gate -> ONE expert -> one 3D point per cell -> PnP.

Routing: ``gate`` (MACE; a one-expert map needs none), or ``all`` (Poker: every expert localizes the image
and the most inliers win; K times the head and RANSAC cost, the baseline MACE is measured against).
With the gate, ``fallback`` > 0 lets the next experts in the gate's order try an image the routed one does
not localize (the most inliers win; it stops at the first that localizes): a localized image still costs
one expert, a rejected one up to ``1 + fallback``.

Cells the map was built without (too little texture, ``BufferConfig.min_cell_std``) are left out of PnP
too, and the inlier ratio of the not-localized guard is over the cells kept.

Keypoint refinement (``localize.refine``; maps with landmarks, on unless ``RefineConfig(enabled=False)``):
the chosen expert's pose, or RANSAC's where the guard rejected it, is refined on the map's triangulated
keypoints matched to the query's own; the expert's pose stands where the refinement does not hold."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from mace_engine.encoders import Encoder, cell_centers
from mace_engine.encoders.texture import textured_cells
from mace_engine.localize.pnp import PnPConfig, PnPResult, solve_pnp
from mace_engine.localize.refine import RefineConfig, refine_pose
from mace_engine.model.gate import gate_from_state_dict
from mace_engine.model.mapfile import SceneMap
from mace_engine.precision import resolve_bf16
from mace_engine.train.buffer import to_tensor

ROUTINGS = ("gate", "all")


@dataclass
class LocalizeResult:
    pnp: PnPResult
    expert: int  # the expert whose pose this is
    timings_ms: dict = field(default_factory=dict)  # encoder, gate, head, ransac, total
    confidence: float = 1.0  # the gate's confidence in the routed expert (``GateReadout.confidence``; 1: one expert)
    routed: int | None = None  # the gate's first choice (None: same as ``expert``)
    experts_run: int = 1
    #: Keypoint refinement: ``{"refined": bool, "matches": int, "inliers": int}``; None when it did not run.
    refinement: dict | None = None
    #: The routed expert's share of the gate memory's vote (0..1); None without a memory. At a high vote power
    #: ``confidence`` is ~1 whatever the vote: this says how many of the nearest mapping samples agree.
    vote_share: float | None = None
    #: The image's encoder features ``(C, h, w)``, kept so a caller can reuse them (a photo's splats,
    #: ``make_view(feats_Chw=)``) without running the encoder again; not in ``to_dict``.
    feats_Chw: torch.Tensor | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """The per-frame fields every report shares (``c2w``: camera-to-world, OpenCV axes, or None)."""
        p = self.pnp
        return {"localized": p.localized, "c2w": p.c2w_44.tolist() if p.localized else None, "inliers": p.inliers,
                "inlier_ratio": p.inlier_ratio, "expert": self.expert, "gate_confidence": self.confidence,
                "reason": p.reason, "timings_ms": self.timings_ms,
                "routed_expert": self.expert if self.routed is None else self.routed, "experts_run": self.experts_run,
                "refinement": self.refinement, "gate_vote": self.vote_share}


class Localizer:
    def __init__(self, scene_map: SceneMap, encoder: Encoder, pnp: PnPConfig = PnPConfig(), bf16: bool | None = None,
                 routing: str = "gate", fallback: int = 0, refine: RefineConfig = RefineConfig()):
        if routing not in ROUTINGS:
            raise ValueError(f"routing must be one of {ROUTINGS}, got {routing!r}")
        if fallback < 0:
            raise ValueError(f"fallback must be >= 0 experts, got {fallback}")
        self.fallback = fallback
        self.map = scene_map
        self.encoder = encoder
        self.pnp = pnp
        self.bf16 = resolve_bf16(bf16)  # None: native bf16 only (mace_engine.precision)
        self.routing = routing
        self.gate = gate_from_state_dict(scene_map.gate["state_dict"]) if scene_map.gate else None
        # Maps from before the texture filter have no such key: they used every cell.
        self.min_cell_std = float(scene_map.map_config.get("buffer", {}).get("min_cell_std", 0.0))
        self.refine = refine
        self._detector = None  # the keypoint detector, made on the first refinement
        self._refine_s = 0.0   # time spent refining in the current ``localize`` call
        self._kps = None       # the current image's keypoints and descriptors, once detected

    @property
    def refines(self) -> bool:
        """Whether ``localize`` runs the keypoint refinement (enabled, and the map has landmarks)."""
        return self.refine.enabled and self.map.landmarks is not None and len(self.map.landmarks) > 0

    @torch.no_grad()
    def route(self, feats_Chw: torch.Tensor, keep_N: np.ndarray | None = None) -> tuple[int, float]:
        """(expert, the gate's confidence in it) from the kept cells (``keep_N``; all if None)."""
        order, _, conf, _ = self._gate_outputs(feats_Chw, keep_N)
        return order[0], conf

    @torch.no_grad()
    def ranking(self, feats_Chw: torch.Tensor, keep_N: np.ndarray | None = None) -> tuple[list[int], np.ndarray]:
        """The experts in the gate's order (most probable first) and its probabilities ``(K,)``; without a gate
        (a one-expert map) expert 0 with probability 1."""
        order, probs_K, _, _ = self._gate_outputs(feats_Chw, keep_N)
        return order, probs_K

    def _gate_outputs(self, feats_Chw: torch.Tensor, keep_N: np.ndarray | None):
        """``ranking``'s outputs, the gate's confidence in its first choice (``GateReadout.confidence``) and that
        expert's share of the memory's vote (None: no gate, or no memory)."""
        if self.gate is None:
            return list(range(len(self.map.experts))), np.eye(len(self.map.experts))[0], 1.0, None
        emb_1D = self.gate.embed(feats_Chw, None if keep_N is None else torch.from_numpy(keep_N))[None]
        r = self.gate.readout(emb_1D)  # one MLP pass and one vote for all four
        p_K = r.probs_BK[0]
        order = [int(k) for k in torch.argsort(p_K, descending=True, stable=True)]
        conf = float(r.confident_BK[0, order[0]])
        vote = None if r.vote_BK is None else float(r.vote_BK[0, order[0]])
        return order, p_K.numpy(), conf, vote

    @torch.no_grad()
    def expert_points(self, feats_Chw: torch.Tensor, expert: int) -> torch.Tensor:
        C = feats_Chw.shape[0]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            return self.map.experts[expert].points(feats_Chw.reshape(C, -1).T).float()

    @torch.no_grad()
    def predict(self, image_HW3: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, int, dict]:
        """Encoder features ``(C, h, w)``, the routed expert's scene coordinates per cell ``(h * w, 3)``
        (world frame, row-major over the cell grid), the expert index and stage timings (ms, with the
        gate's confidence under ``"confidence"`` and the routed expert's vote share, or None, under ``"vote"``)."""
        feats, _, pts_N3, order, timings = self._forward(image_HW3)
        return feats, pts_N3, order[0], timings

    @torch.no_grad()
    def _forward(self, image_HW3: np.ndarray):
        """``predict``'s outputs plus the kept cells (``cells()``), computed once for the gate and for PnP, and
        the experts in the gate's order instead of the routed one."""
        t0 = time.perf_counter()
        feats = self.encoder(to_tensor(image_HW3)[None])[0]
        cells = self.cells(image_HW3, *feats.shape[1:])
        t1 = time.perf_counter()
        order, _, conf, vote = self._gate_outputs(feats, cells[0] if self.gate else None)
        t2 = time.perf_counter()
        pts_N3 = self.expert_points(feats, order[0])
        t3 = time.perf_counter()
        return feats, cells, pts_N3, order, {"encoder": 1e3 * (t1 - t0), "gate": 1e3 * (t2 - t1),
                                             "head": 1e3 * (t3 - t2), "confidence": conf, "vote": vote}

    def cells(self, image_HW3: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        """The cells PnP uses (bool over the row-major ``(h, w)`` grid: the textured ones, as in mapping) and
        their pixels ``(M, 2)``, OpenCV convention."""
        keep_N = textured_cells(image_HW3, self.encoder.cell_offset_px, self.min_cell_std).reshape(-1).numpy()
        return keep_N, cell_centers(h, w, self.encoder.cell_offset_px).reshape(-1, 2).numpy()[keep_N]

    def solve(self, image_HW3: np.ndarray, K_33: np.ndarray, feats_Chw: torch.Tensor, expert: int,
              pts_N3: torch.Tensor | None = None, cells: tuple[np.ndarray, np.ndarray] | None = None) -> PnPResult:
        """PnP of one expert's scene coordinates (``pts_N3`` when already predicted) on the kept cells
        (``cells``: ``self.cells()`` of this image when already computed)."""
        keep_N, pix_M2 = self.cells(image_HW3, *feats_Chw.shape[1:]) if cells is None else cells
        pts_N3 = self.expert_points(feats_Chw, expert) if pts_N3 is None else pts_N3
        H, W = image_HW3.shape[:2]
        return solve_pnp(pix_M2, pts_N3.numpy()[keep_N], K_33, W, H, self.pnp)

    def localize(self, image_HW3: np.ndarray, K_33: np.ndarray) -> LocalizeResult:
        """``image_HW3`` at the map's working resolution with its K (OpenCV convention)."""
        t0 = time.perf_counter()
        feats, cells, pts_N3, order, timings = self._forward(image_HW3)  # cells: once, for every expert
        conf, vote = timings.pop("confidence"), timings.pop("vote")
        t2 = time.perf_counter()
        routed = expert = order[0]
        self._refine_s, self._kps = 0.0, None
        res = self.solve(image_HW3, K_33, feats, expert, pts_N3, cells)
        refinement = None
        if self.routing == "all":
            others = order[1:]
            conf = float("nan") if others else conf  # Poker has no routed expert to be confident in
            vote = None if others else vote
        else:
            res, refinement = self._refined(image_HW3, K_33, res)  # before any fallback: cheaper than an expert
            others = [] if res.localized else order[1:1 + self.fallback]
        run = 1
        for k in others:
            r = self.solve(image_HW3, K_33, feats, k, cells=cells)
            run += 1
            if r.inliers > res.inliers:
                res, expert = r, k
                if self.routing == "gate":
                    res, refinement = self._refined(image_HW3, K_33, res)
            if self.routing == "gate" and res.localized:
                break
        if self.routing == "all":  # Poker: the expert with the most inliers wins, then its pose is refined
            res, refinement = self._refined(image_HW3, K_33, res)
        t3 = time.perf_counter()
        return LocalizeResult(res, expert, {**timings, "ransac": 1e3 * (t3 - t2 - self._refine_s),
                                            "refine": 1e3 * self._refine_s, "total": 1e3 * (t3 - t0)},
                              conf, routed, run, refinement, vote, feats)

    def _refined(self, image_HW3: np.ndarray, K_33: np.ndarray, res: PnPResult) -> tuple[PnPResult, dict | None]:
        """``res`` with its pose refined on the landmarks, or unchanged where the refinement does not hold (or
        does not run: ``refines``); the refinement's record, None when it did not run."""
        if not self.refines:
            return res, None
        t0 = time.perf_counter()
        try:
            return self._refine_once(image_HW3, K_33, res)
        finally:
            self._refine_s += time.perf_counter() - t0

    def _refine_once(self, image_HW3: np.ndarray, K_33: np.ndarray, res: PnPResult) -> tuple[PnPResult, dict | None]:
        prior = res.c2w_44 if res.localized else (res.estimate_c2w_44 if self.refine.from_rejected else None)
        if prior is None:
            return res, None
        if self._detector is None:
            from mace_engine.encoders.keypoints import KeypointDetector

            tri = self.map.map_config.get("triangulation", {})  # detect as the mapping did
            subpixel = self.refine.subpixel if self.refine.subpixel is not None else tri.get("subpixel")
            self._detector = KeypointDetector(**{k: v for k, v in (("top_k", tri.get("keypoints")),
                                                                  ("detection_threshold", tri.get("detection_threshold")),
                                                                  ("subpixel", subpixel))
                                                 if v is not None})
        if self._kps is None:  # once per image, however many experts' poses are refined
            self._kps = self._detector(image_HW3)
        kp_N2, desc_NC = self._kps
        H, W = image_HW3.shape[:2]
        r = refine_pose(kp_N2, desc_NC.astype(np.float32), K_33, W, H, prior, self.map.landmarks, self.refine)
        info = {"refined": r.c2w_44 is not None, "matches": r.matches, "inliers": r.inliers}
        if r.c2w_44 is None:
            return res, info
        return PnPResult(True, r.c2w_44, res.inliers, res.inlier_ratio, "", r.c2w_44), info
