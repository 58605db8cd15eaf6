"""Real spherical harmonics up to degree 3, in the 3DGS convention (the one KHR_gaussian_splatting,
OpenUSD's ParticleField3DGaussianSplat and the INRIA PLY use): colour(d) = 0.5 + sum_i sh_i * Y_i(d),
coefficient order l=0; l=1 m=-1,0,1; l=2 m=-2..2; l=3 m=-3..3, with the constants (and signs) of the
reference renderer. ``d`` is the unit direction from the camera to the Gaussian, in world axes.
"""
from __future__ import annotations

import numpy as np

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


def n_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def degree_of(n: int) -> int:
    """SH degree from a coefficient count (1, 4, 9, 16); ValueError otherwise."""
    for d in range(4):
        if n_coeffs(d) == n:
            return d
    raise ValueError(f"{n} SH coefficients per channel is not (degree + 1)^2 for a degree 0..3")


def basis(dirs_M3: np.ndarray, degree: int) -> np.ndarray:
    """SH basis values (M, (degree+1)^2) at unit directions ``dirs_M3``."""
    x, y, z = dirs_M3[:, 0], dirs_M3[:, 1], dirs_M3[:, 2]
    out = [np.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [C2[0] * x * y, C2[1] * y * z, C2[2] * (2 * zz - xx - yy), C2[3] * x * z, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [C3[0] * y * (3 * xx - yy), C3[1] * x * y * z, C3[2] * y * (4 * zz - xx - yy),
                C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy),
                C3[5] * z * (xx - yy), C3[6] * x * (xx - 3 * yy)]
    return np.stack(out, axis=1)


def evaluate(sh_NK3: np.ndarray, dirs_N3: np.ndarray) -> np.ndarray:
    """RGB (N, 3) of each Gaussian seen along its unit direction (before clamping to [0, 1])."""
    B_NK = basis(dirs_N3, degree_of(sh_NK3.shape[1]))
    return 0.5 + np.einsum("nk,nkc->nc", B_NK, sh_NK3)


def rgb_to_dc(rgb_N3: np.ndarray) -> np.ndarray:
    return (np.asarray(rgb_N3) - 0.5) / C0


def dc_to_rgb(dc_N3: np.ndarray) -> np.ndarray:
    return np.asarray(dc_N3) * C0 + 0.5


def rotation_matrix(R_33: np.ndarray, degree: int) -> np.ndarray:
    """Matrix M (K, K) with sh' = M @ sh for the SH of a function rotated by R (f'(d) = f(R^T d)).

    Bands do not mix, so each is solved exactly by least squares on well-spread sample directions
    (simple and exact to rounding for any rotation; degree <= 3 keeps it tiny)."""
    K = n_coeffs(degree)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(256, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Y = basis(d, degree)
    Y_rot = basis(d @ np.asarray(R_33, dtype=np.float64), degree)  # rows: Y(R^T d_i)
    M = np.linalg.lstsq(Y, Y_rot, rcond=None)[0]
    mask = np.zeros((K, K), dtype=bool)
    for l in range(degree + 1):
        s = slice(l * l, (l + 1) ** 2)
        mask[s, s] = True
    M[~mask] = 0.0
    return M
