"""ACE's mapping augmentations, done exactly: random scale and rotation as a camera rotation.

Rotating the camera by ``R`` about its centre and rescaling the image maps pixels by the homography
``H = K' R K^-1`` (exact for any K, also fx != fy, and for any scene depth since the centre does not
move), and the world-to-camera pose by ``w2c' = R w2c``. ACE rotates about the optical axis only
(``Rz(theta)``); ``max_tilt_deg`` also turns the camera left/right and up/down (yaw and pitch), the
way a query taken from another heading sees the same façade. Pixels from outside the source image are
masked out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mace_engine.data.images import scale_intrinsics


@dataclass(frozen=True)
class AugmentConfig:
    scale_min: float = 2 / 3
    scale_max: float = 3 / 2
    max_rotation_deg: float = 15.0  # in-plane (about the optical axis), as ACE
    max_tilt_deg: float = 0.0       # yaw and pitch of the camera about its centre, each uniform in +-
    brightness: float = 0.1  # multiplicative jitter 1 +- brightness
    contrast: float = 0.1    # jitter of the deviation from the mean grey 1 +- contrast


@dataclass(frozen=True)
class AugmentedView:
    image_HW3: np.ndarray  # uint8 RGB
    mask_HW: np.ndarray    # bool, True where the pixel comes from inside the source image
    K_33: np.ndarray
    w2c_44: np.ndarray


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def augment(image_HW3: np.ndarray, K_33: np.ndarray, w2c_44: np.ndarray, cfg: AugmentConfig,
            rng: np.random.Generator) -> AugmentedView:
    H, W = image_HW3.shape[:2]
    scale = math.exp(rng.uniform(math.log(cfg.scale_min), math.log(cfg.scale_max)))
    theta = math.radians(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg))
    size = (max(8, round(W * scale)), max(8, round(H * scale)))
    K_new = scale_intrinsics(K_33, (W, H), size)
    R = rot_z(theta)
    if cfg.max_tilt_deg > 0:  # drawn after theta, so max_tilt_deg = 0 keeps the old random stream
        yaw, pitch = np.radians(rng.uniform(-cfg.max_tilt_deg, cfg.max_tilt_deg, size=2))
        R = rot_x(pitch) @ rot_y(yaw) @ R
    Hmat = K_new @ R @ np.linalg.inv(K_33)
    out = cv2.warpPerspective(image_HW3, Hmat, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.warpPerspective(np.ones((H, W), np.uint8), Hmat, size, flags=cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT) > 0
    gain = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    contrast = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    f = out.astype(np.float32)
    f = (f - f.mean()) * contrast + f.mean()
    out = np.clip(f * gain, 0, 255).astype(np.uint8)
    w2c_new = np.eye(4)
    w2c_new[:3, :4] = R @ w2c_44[:3, :4]
    return AugmentedView(out, mask, K_new, w2c_new)


def identity_view(image_HW3: np.ndarray, K_33: np.ndarray, w2c_44: np.ndarray) -> AugmentedView:
    return AugmentedView(image_HW3, np.ones(image_HW3.shape[:2], bool), K_33, w2c_44)
