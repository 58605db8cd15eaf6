"""The map's landmarks: the mapping photos' triangulated XFeat keypoints, kept for the localizer's keypoint
refinement (``localize.refine``).

World points in the capture's unit and frame; each landmark belongs to the mapping frame it was detected
in (the same 3D point may appear once per frame that saw it, each with that view's descriptor). Frames
are kept as camera centres and optical axes (world frame, OpenCV camera axes: +z looks forward), enough
to pick the frames that saw what a query sees. Descriptors are stored as int8 (round(127 d) of XFeat's
unit 64-d descriptor): 64 bytes instead of 128 at float16, cosines within 0.01.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

DESC_SCALE = 127.0


@dataclass
class Landmarks:
    points_L3: np.ndarray       # float32 world points
    descriptors_LC: np.ndarray  # int8, DESC_SCALE x unit descriptor
    frame_L: np.ndarray         # int32 index of the mapping frame that holds the landmark
    centres_F3: np.ndarray      # float32 camera centres of the mapping frames
    axes_F3: np.ndarray         # float32 unit optical axes (camera +z in world)

    def __len__(self) -> int:
        return len(self.points_L3)

    @staticmethod
    def from_frames(points_F, c2ws_F44: np.ndarray) -> "Landmarks":
        """From ``triangulate.FramePoints`` per mapping frame (only the rows with a descriptor: keypoints)."""
        pts, desc, frame = [], [], []
        for i, p in enumerate(points_F):
            n = 0 if p.descriptors_PC is None else len(p.descriptors_PC)
            pts.append(p.points_M3[:n])
            desc.append(p.descriptors_PC[:n] if n else np.zeros((0, 64), np.float16))
            frame.append(np.full(n, i, dtype=np.int32))
        d = np.concatenate(desc).astype(np.float32)
        c2ws_F44 = np.asarray(c2ws_F44, dtype=np.float64)
        return Landmarks(np.concatenate(pts).astype(np.float32),
                         np.clip(np.round(d * DESC_SCALE), -127, 127).astype(np.int8),
                         np.concatenate(frame), c2ws_F44[:, :3, 3].astype(np.float32),
                         c2ws_F44[:, :3, 2].astype(np.float32))

    def descriptors(self, idx_L: np.ndarray) -> np.ndarray:
        """Unit float32 descriptors ``(len(idx_L), C)`` of the landmarks ``idx_L``."""
        d = self.descriptors_LC[idx_L].astype(np.float32)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)

    def near_frames(self, c2w_44: np.ndarray, n: int, max_angle_deg: float) -> np.ndarray:
        """Up to ``n`` mapping frames nearest the camera ``c2w_44`` (camera-to-world) whose optical axes lie
        within ``max_angle_deg`` of its own."""
        ok = self.axes_F3 @ c2w_44[:3, 2].astype(np.float32) >= np.cos(np.radians(max_angle_deg))
        d_F = np.linalg.norm(self.centres_F3 - c2w_44[:3, 3].astype(np.float32), axis=1)
        cand = np.nonzero(ok)[0]
        return cand[np.argsort(d_F[cand], kind="stable")[:n]]

    def of_frames(self, frames: np.ndarray) -> np.ndarray:
        """Indices of the landmarks held by ``frames``."""
        return np.nonzero(np.isin(self.frame_L, frames))[0]

    def to_dict(self) -> dict:
        """Tensors only: the map file loads with ``torch.load(weights_only=True)``."""
        return {k: torch.from_numpy(np.ascontiguousarray(getattr(self, k)))
                for k in ("points_L3", "descriptors_LC", "frame_L", "centres_F3", "axes_F3")}

    @staticmethod
    def from_dict(d: dict) -> "Landmarks":
        """Raises ValueError when the arrays do not fit together."""
        lm = Landmarks(*(np.asarray(d[k].numpy()) for k in ("points_L3", "descriptors_LC", "frame_L", "centres_F3",
                                                              "axes_F3")))
        L, F = len(lm.points_L3), len(lm.centres_F3)
        if (lm.points_L3.shape != (L, 3) or lm.descriptors_LC.ndim != 2 or len(lm.descriptors_LC) != L
                or lm.frame_L.shape != (L,) or lm.axes_F3.shape != (F, 3) or lm.centres_F3.shape != (F, 3)
                or (L and (lm.frame_L.min() < 0 or lm.frame_L.max() >= F))):
            raise ValueError("landmark arrays of mismatched shapes or frame indices out of range")
        return lm
