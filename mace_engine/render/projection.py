"""EWA projection of 3D Gaussians into a pinhole camera (the 3DGS forward pass).

World frame: the engine's; ``w2c_44`` world-to-camera in OpenCV axes (x right, y down, z forward);
``K_33`` OpenCV pixel convention (the centre of the top-left pixel is (0, 0)). Quaternions (w, x, y, z),
scales linear (standard deviations, world units).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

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


@dataclass
class Projected:
    means2d_N2: torch.Tensor  # pixels, OpenCV convention
    depths_N: torch.Tensor  # camera-frame z
    conics_N3: torch.Tensor  # inverse 2D covariance (a, b, c): [[a, b], [b, c]]
    radii_N: torch.Tensor  # 3-sigma radius in pixels (0: culled), no gradient
    valid_N: torch.Tensor  # bool


def project(means_N3: torch.Tensor, quats_N4: torch.Tensor, scales_N3: torch.Tensor, w2c_44: torch.Tensor,
            K_33: torch.Tensor, width: int, height: int) -> Projected:
    R, t = w2c_44[:3, :3], w2c_44[:3, 3]
    cam_N3 = means_N3 @ R.T + t
    z = cam_N3[:, 2]
    valid = z > NEAR
    zs = torch.where(valid, z, torch.ones_like(z))
    fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
    # Like the reference, clamp x/z and y/z to 1.3x the image's extent (around the principal point) before
    # the Jacobian, so splats far outside the image do not get huge, distorted footprints.
    tx = (cam_N3[:, 0] / zs).clamp(-1.3 * (cx + 0.5) / fx, 1.3 * (width - 0.5 - cx) / fx) * zs
    ty = (cam_N3[:, 1] / zs).clamp(-1.3 * (cy + 0.5) / fy, 1.3 * (height - 0.5 - cy) / fy) * zs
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
