"""The splat set every format reads and writes, and its checks.

Conventions (one place, tested in tests/test_export_formats.py):
- ``positions_N3``: Gaussian centres in the engine world (the capture's world frame and unit);
- ``rotations_N4``: unit quaternions **(w, x, y, z)** rotating the Gaussian's local axes into the world;
- ``scales_N3``: **linear** standard deviations along those local axes, world units (PLY stores their log);
- ``opacities_N``: **linear** in [0, 1] (PLY stores the logit);
- ``sh_NK3``: real SH coefficients, K = (degree + 1)^2, coefficient-major then RGB; ``sh_NK3[:, 0]`` is the
  DC term: colour = 0.5 + C0 * dc (see :mod:`export.sh`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from . import sh
from .conventions import matrix_to_quat_wxyz, quat_multiply_wxyz
from .errors import AssetError

log = logging.getLogger(__name__)


@dataclass
class SplatSet:
    positions_N3: np.ndarray
    rotations_N4: np.ndarray
    scales_N3: np.ndarray
    opacities_N: np.ndarray
    sh_NK3: np.ndarray
    #: What the files carry besides the arrays: ``up`` (the world's up axis, e.g. "+z"), ``unit`` ("m").
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.positions_N3.shape[0])

    @property
    def sh_degree(self) -> int:
        return sh.degree_of(self.sh_NK3.shape[1])

    @property
    def colors_N3(self) -> np.ndarray:
        """The view-independent (DC) colour, clamped to [0, 1]."""
        return np.clip(sh.dc_to_rgb(self.sh_NK3[:, 0]), 0.0, 1.0)

    @classmethod
    def from_colors(cls, positions_N3, rotations_N4, scales_N3, opacities_N, colors_N3, where: str = "splats"):
        """Degree-0 set from RGB colours in [0, 1]."""
        dc = sh.rgb_to_dc(np.asarray(colors_N3, dtype=np.float64))[:, None, :]
        return cls(positions_N3, rotations_N4, scales_N3, opacities_N, dc).checked(where)

    def checked(self, where: str = "splats") -> "SplatSet":
        """A float32 copy that satisfies the conventions, or AssetError naming ``where`` and the array.

        Fixes that lose nothing are applied with a warning: non-unit quaternions are normalised. Everything
        else (NaN/inf, zero or mismatched lengths, zero quaternions, negative scales, opacity outside
        [0, 1], an SH count that is not (d + 1)^2) is an error."""
        arrays = {"positions": (self.positions_N3, (3,)), "rotations": (self.rotations_N4, (4,)),
                  "scales": (self.scales_N3, (3,)), "opacities": (self.opacities_N, ()), "sh": (self.sh_NK3, None)}
        out = {}
        n = None
        for name, (a, tail) in arrays.items():
            try:
                a = np.asarray(a, dtype=np.float32)
            except (TypeError, ValueError) as e:
                raise AssetError(where, f"{name} is not numeric ({e})") from None
            if name == "sh":
                if a.ndim != 3 or a.shape[2] != 3:
                    raise AssetError(where, f"sh must have shape (N, K, 3), got {a.shape}")
                try:
                    sh.degree_of(a.shape[1])
                except ValueError as e:
                    raise AssetError(where, str(e)) from None
            elif a.shape[1:] != tail or a.ndim != 1 + len(tail):
                raise AssetError(where, f"{name} must have shape (N, {', '.join(map(str, tail))}), got {a.shape}"
                                 if tail else f"{name} must have shape (N,), got {a.shape}")
            if n is None:
                n = a.shape[0]
                if n == 0:
                    raise AssetError(where, "no splats (zero-length arrays)")
            elif a.shape[0] != n:
                raise AssetError(where, f"{name} has {a.shape[0]} rows, positions has {n}")
            bad = ~np.isfinite(a)
            if bad.any():
                row = int(np.argwhere(bad.reshape(n, -1).any(axis=1))[0, 0])
                raise AssetError(where, f"{name} has {int(bad.reshape(n, -1).any(axis=1).sum())} non-finite "
                                        f"rows (first: row {row})")
            out[name] = a
        norms = np.linalg.norm(out["rotations"].astype(np.float64), axis=1)
        if (norms < 1e-8).any():
            raise AssetError(where, f"rotations has {int((norms < 1e-8).sum())} zero quaternions")
        if np.abs(norms - 1).max() > 1e-3:
            log.warning("%s: %d rotations were not unit quaternions; normalised", where, int((np.abs(norms - 1) > 1e-3).sum()))
            out["rotations"] = (out["rotations"] / norms[:, None]).astype(np.float32)
        if (out["scales"] < 0).any():
            raise AssetError(where, f"scales has {int((out['scales'] < 0).any(axis=1).sum())} rows with negative "
                                    "values (scales are linear standard deviations; PLY's log scales are converted on read)")
        o = out["opacities"]
        if ((o < 0) | (o > 1)).any():
            raise AssetError(where, f"opacities has {int(((o < 0) | (o > 1)).sum())} values outside [0, 1] "
                                    f"(range {o.min():.3g}..{o.max():.3g}; opacities are linear, not logits)")
        return SplatSet(out["positions"], out["rotations"], out["scales"], out["opacities"], out["sh"], dict(self.meta))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.positions_N3.min(axis=0), self.positions_N3.max(axis=0)

    def summary(self) -> dict:
        lo, hi = self.bounds()
        return {"count": len(self), "sh_degree": self.sh_degree, "bounds_min": lo.tolist(), "bounds_max": hi.tolist(),
                "opacity_mean": float(self.opacities_N.mean()), "scale_median": float(np.median(self.scales_N3))}

    def transformed(self, R_33: np.ndarray) -> "SplatSet":
        """The same Gaussians in a world rotated by the proper rotation ``R_33`` (x' = R x): centres and
        orientations rotate, scales and opacities stay, SH bands rotate with the view directions."""
        R = np.asarray(R_33, dtype=np.float64)
        q_R = matrix_to_quat_wxyz(R)
        sh_NK3 = self.sh_NK3
        if self.sh_degree > 0:
            M = sh.rotation_matrix(R, self.sh_degree)
            sh_NK3 = np.einsum("jk,nkc->njc", M, sh_NK3.astype(np.float64)).astype(np.float32)
        return SplatSet((self.positions_N3.astype(np.float64) @ R.T).astype(np.float32),
                        quat_multiply_wxyz(q_R, self.rotations_N4).astype(np.float32),
                        self.scales_N3, self.opacities_N, sh_NK3, dict(self.meta))


def concat(sets: list[SplatSet]) -> SplatSet:
    degree = max(s.sh_degree for s in sets)
    K = sh.n_coeffs(degree)

    def pad(a):
        return np.concatenate([a, np.zeros((a.shape[0], K - a.shape[1], 3), a.dtype)], axis=1)

    arrays = [np.concatenate(parts) for parts in zip(*[(s.positions_N3, s.rotations_N4, s.scales_N3,
                                                         s.opacities_N, pad(s.sh_NK3)) for s in sets])]
    return SplatSet(*arrays, meta=dict(sets[0].meta))
