"""What ``mace info DATASET`` prints: per-split counts, image sizes, intrinsics range, scene extent."""
from __future__ import annotations

import numpy as np

from mace_engine.data.capture import SPLITS, Capture


def summarize(capture: Capture) -> dict:
    centers = capture.camera_centers()
    lo, hi = centers.min(axis=0), centers.max(axis=0)
    out = {"root": str(capture.root), "format": capture.format, "unit": capture.unit, "splits": {},
           "up": capture.up_axis(), "up_recorded": capture.up is not None,
           "camera_extent": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist()}}
    for s in SPLITS:
        frames = capture.split(s)
        if not frames:
            out["splits"][s] = {"frames": 0}
            continue
        fx = np.array([f.K_33[0, 0] for f in frames])
        fy = np.array([f.K_33[1, 1] for f in frames])
        sizes = sorted({(f.width, f.height) for f in frames})
        out["splits"][s] = {"frames": len(frames), "image_sizes": [list(sz) for sz in sizes],
                            "fx_range": [float(fx.min()), float(fx.max())],
                            "fy_range": [float(fy.min()), float(fy.max())],
                            "distorted": sum(not f.distortion.is_zero for f in frames),
                            "with_depth": sum(f.depth_path is not None for f in frames)}
    return out


def unit_text(unit: str | None) -> str:
    """A capture's unit as a summary says it: ``m``, or ``units (scale unknown)`` for a non-metric capture."""
    return "units (scale unknown)" if unit in (None, "unknown") else unit


def format_summary(s: dict) -> str:
    unit = unit_text(s["unit"])
    size = s["camera_extent"]["size"]
    lines = [f"dataset  {s['root']}", f"format   {s['format']}",
             f"cameras  span {size[0]:.2f} x {size[1]:.2f} x {size[2]:.2f} {unit}; up {s['up']} "
             f"({'recorded' if s['up_recorded'] else 'from the cameras'})"]
    for name, sp in s["splits"].items():
        if not sp["frames"]:
            lines.append(f"{name:<8} 0 frames")
            continue
        sizes = ", ".join(f"{w}x{h}" for w, h in sp["image_sizes"])
        lines.append(f"{name:<8} {sp['frames']} frames, {sizes}, fx {sp['fx_range'][0]:.1f}..{sp['fx_range'][1]:.1f} px, "
                     f"fy {sp['fy_range'][0]:.1f}..{sp['fy_range'][1]:.1f} px"
                     + (f", {sp['distorted']} distorted (undistorted on load)" if sp["distorted"] else "")
                     + (f", {sp['with_depth']} with depth" if sp["with_depth"] else ""))
    return "\n".join(lines)
