"""View-dependent colour from SH coefficients (degree 0..3), torch version of :mod:`export.sh` (same
constants, same coefficient order): colour = 0.5 + sum_k sh_k Y_k(d), d the unit vector from the camera
centre to the Gaussian in world axes; clamped at 0 like the reference."""
from __future__ import annotations

import torch

from export.sh import C1, C2, C3, C0, degree_of


def eval_sh(sh_NK3: torch.Tensor, dirs_N3: torch.Tensor) -> torch.Tensor:
    degree = degree_of(sh_NK3.shape[1])
    out = C0 * sh_NK3[:, 0]
    if degree >= 1:
        d = dirs_N3 / dirs_N3.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        out = out - C1 * y * sh_NK3[:, 1] + C1 * z * sh_NK3[:, 2] - C1 * x * sh_NK3[:, 3]
        if degree >= 2:
            xx, yy, zz = x * x, y * y, z * z
            out = (out + C2[0] * x * y * sh_NK3[:, 4] + C2[1] * y * z * sh_NK3[:, 5]
                   + C2[2] * (2 * zz - xx - yy) * sh_NK3[:, 6] + C2[3] * x * z * sh_NK3[:, 7]
                   + C2[4] * (xx - yy) * sh_NK3[:, 8])
            if degree >= 3:
                out = (out + C3[0] * y * (3 * xx - yy) * sh_NK3[:, 9] + C3[1] * x * y * z * sh_NK3[:, 10]
                       + C3[2] * y * (4 * zz - xx - yy) * sh_NK3[:, 11]
                       + C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh_NK3[:, 12]
                       + C3[4] * x * (4 * zz - xx - yy) * sh_NK3[:, 13] + C3[5] * z * (xx - yy) * sh_NK3[:, 14]
                       + C3[6] * x * (xx - 3 * yy) * sh_NK3[:, 15])
    return torch.clamp_min(out + 0.5, 0.0)
