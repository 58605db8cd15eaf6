"""EWA projection of 3D Gaussians into a pinhole camera (the 3DGS forward pass).

World frame: the engine's; ``w2c_44`` world-to-camera in OpenCV axes (x right, y down, z forward);
``K_33`` OpenCV pixel convention (the centre of the top-left pixel is (0, 0)). Quaternions (w, x, y, z),
scales linear (standard deviations, world units).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mace_engine.render import native

#: Added to the 2D covariance's diagonal (px^2): the reference's low-pass filter, so every splat covers
#: at least about a pixel.
LOW_PASS_PX2 = 0.3
#: Gaussians closer than this to the camera plane (camera-frame z, world units) are culled.
NEAR = 0.01
#: The kernel is cut at this Mahalanobis distance (3 sigma), as KHR_gaussian_splatting's ellipse kernel.
CUTOFF_SIGMA = 3.0


def quat_to_rotmat(q_N4: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) quaternions (normalised here) -> rotation matrices (N, 3, 3)."""
    w, x, y, z = (q_N4 / q_N4.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=-1).reshape(-1, 3, 3)


def covariance_3d(quats_N4: torch.Tensor, scales_N3: torch.Tensor) -> torch.Tensor:
    """Sigma = R S S^T R^T (N, 3, 3)."""
    M = quat_to_rotmat(quats_N4) * scales_N3[:, None, :]
    return M @ M.transpose(1, 2)


def _camera_frame(means_N3: torch.Tensor, w2c_44: torch.Tensor, K_33: torch.Tensor, width: int, height: int):
    """Camera-frame centres (N, 3), their z with those behind the near plane set to 1 (safe to divide by), in
    front of the near plane (bool), and x/z, y/z clamped as the Jacobian takes them: like the reference, to 1.3x the image's extent
    around the principal point, so splats far outside the image do not get huge, distorted footprints."""
    R, t = w2c_44[:3, :3], w2c_44[:3, 3]
    cam_N3 = means_N3 @ R.T + t
    z = cam_N3[:, 2]
    front = z > NEAR
    zs = torch.where(front, z, torch.ones_like(z))
    fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
    ux = (cam_N3[:, 0] / zs).clamp(-1.3 * (cx + 0.5) / fx, 1.3 * (width - 0.5 - cx) / fx)
    uy = (cam_N3[:, 1] / zs).clamp(-1.3 * (cy + 0.5) / fy, 1.3 * (height - 0.5 - cy) / fy)
    return cam_N3, zs, front, ux, uy


@dataclass
class Projected:
    means2d_N2: torch.Tensor  # pixels, OpenCV convention
    depths_N: torch.Tensor  # camera-frame z
    conics_N3: torch.Tensor  # inverse 2D covariance (a, b, c): [[a, b], [b, c]]
    radii_N: torch.Tensor  # 3-sigma radius in pixels (0: culled), no gradient
    valid_N: torch.Tensor  # bool


def project(means_N3: torch.Tensor, quats_N4: torch.Tensor, scales_N3: torch.Tensor, w2c_44: torch.Tensor,
            K_33: torch.Tensor, width: int, height: int, compiled: bool = False) -> Projected:
    """``compiled``: the same in C++ (``native.native_project``; the camera then takes no gradient), where
    ``native.available()``; this torch code is its reference."""
    if compiled:
        return Projected(*native.native_project(means_N3, quats_N4, scales_N3, w2c_44, K_33, width, height,
                                                (NEAR, LOW_PASS_PX2, CUTOFF_SIGMA)))
    R = w2c_44[:3, :3]
    cam_N3, zs, valid, ux, uy = _camera_frame(means_N3, w2c_44, K_33, width, height)
    z = cam_N3[:, 2]
    fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
    tx, ty = ux * zs, uy * zs
    zero = torch.zeros_like(zs)
    J_N23 = torch.stack([fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)], -1).reshape(-1, 2, 3)
    # J R Sigma R^T J^T = (J R M)(J R M)^T with M = rot(q) diag(s): one small batched product, not three
    TM_N23 = (J_N23 @ R) @ (quat_to_rotmat(quats_N4) * scales_N3[:, None, :])
    row0, row1 = TM_N23[:, 0], TM_N23[:, 1]
    a = (row0 * row0).sum(-1) + LOW_PASS_PX2
    b = (row0 * row1).sum(-1)
    c = (row1 * row1).sum(-1) + LOW_PASS_PX2
    det = a * c - b * b
    valid = valid & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)
    means2d = torch.stack([fx * cam_N3[:, 0] / zs + cx, fy * cam_N3[:, 1] / zs + cy], dim=-1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam_max = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        radii = torch.ceil(CUTOFF_SIGMA * torch.sqrt(lam_max))
        on_screen = ((means2d[:, 0] + radii >= 0) & (means2d[:, 0] - radii <= width - 1)
                     & (means2d[:, 1] + radii >= 0) & (means2d[:, 1] - radii <= height - 1))
        valid = valid & on_screen
        radii = torch.where(valid, radii, torch.zeros_like(radii))
    return Projected(means2d, z, conics, radii, valid)


def could_be_visible(means_N3: torch.Tensor, scales_N3: torch.Tensor, w2c_44: torch.Tensor, K_33: torch.Tensor,
                     width: int, height: int, compiled: bool = False) -> torch.Tensor:
    """A superset of what ``project`` marks valid, at a fraction of its cost (no gradient, no covariance): which
    Gaussians could draw a pixel. A big scene's view sees a part of them (the default town's merged set, 4.65M: a
    median 24 % a view), and ``project`` with its backward is what costs. Bound: the 2D covariance's largest
    eigenvalue is at most its trace, ||J R M||_F^2 + 2 LOW_PASS_PX2 <= ||J||_F^2 sum(s^2) + 2 LOW_PASS_PX2 (R and
    the quaternion's rotation keep norms), with J the same clamped Jacobian; so this radius is never smaller than
    ``project``'s (the tests check it). ``compiled``: the same mask from C++ in one pass (``native``; 0.06 s for 4.65M
    Gaussians against this code's 0.19 s, session 67), where ``native.available()``."""
    if compiled:
        return native.native_could_be_visible(means_N3, scales_N3, w2c_44, K_33, width, height,
                                              (NEAR, LOW_PASS_PX2, CUTOFF_SIGMA))
    with torch.no_grad():
        cam_N3, zs, keep, ux, uy = _camera_frame(means_N3, w2c_44, K_33, width, height)
        fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
        j_frob2 = (fx * fx * (1 + ux * ux) + fy * fy * (1 + uy * uy)) / (zs * zs)
        # + sqrt(0.1): project's eigenvalue clamps its discriminant at 0.1 from below
        bound = j_frob2 * (scales_N3 * scales_N3).sum(-1) + 2 * LOW_PASS_PX2 + math.sqrt(0.1)
        radii = torch.ceil(CUTOFF_SIGMA * torch.sqrt(bound)) + 1  # + 1: float rounding at the edge
        u = fx * cam_N3[:, 0] / zs + cx
        v = fy * cam_N3[:, 1] / zs + cy
        return keep & (u + radii >= 0) & (u - radii <= width - 1) & (v + radii >= 0) & (v - radii <= height - 1)
