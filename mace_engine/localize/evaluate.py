"""``mace eval``: localize a split of a capture and compare with its ground truth."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from export.conventions import invert_rigid, matrix_to_quat_wxyz
from mace_engine.atomic import atomic_file
from mace_engine.data import Capture
from mace_engine.data.images import load_frame_image
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.metrics import DEFAULT_THRESHOLDS, pose_errors, summarize
from mace_engine.progress import Progress

log = logging.getLogger(__name__)


def evaluate(localizer: Localizer, capture: Capture, split: str = "test", thresholds=DEFAULT_THRESHOLDS) -> dict:
    return evaluate_many({"": localizer}, capture, split, thresholds)[""]


def evaluate_many(localizers: dict[str, Localizer], capture: Capture, split: str = "test",
                  thresholds=DEFAULT_THRESHOLDS) -> dict[str, dict]:
    """``evaluate`` for several localizers, interleaved: each frame is localized by every one in turn (the
    order rotating from frame to frame), so a drift of the machine's speed during the run lands on all of
    them alike and their latencies compare. Poses are the same as one ``evaluate`` each."""
    frames = capture.split(split)
    names = list(localizers)
    # Errors in cm when the capture is metric; otherwise in 1/100 of its unit (keys named the same).
    rows = {n: [] for n in names}
    with Progress(f"localize {split}", len(frames)) as bar:
        for i, f in enumerate(frames):
            images = {}
            for n in names[i % len(names):] + names[:i % len(names)]:
                loc = localizers[n]
                if loc.map.short_side not in images:
                    images[loc.map.short_side] = load_frame_image(f, loc.map.short_side)
                rows[n].append(_frame_row(loc, f, *images[loc.map.short_side]))
            bar.update_to(i + 1)
    return {n: {"summary": summarize(rows[n], thresholds), "unit": capture.unit, "frames": rows[n]} for n in names}


def _frame_row(localizer: Localizer, f, image, K) -> dict:
    res = localizer.localize(image, K)
    row = {"name": f.name, **res.to_dict(), "t_err_cm": None, "r_err_deg": None,
           "t_err_unguarded_cm": None, "r_err_unguarded_deg": None}
    # RANSAC's pose before the not-localized guard; for a localized frame it is the reported pose.
    if res.pnp.estimate_c2w_44 is not None:
        t_err, r_err = pose_errors(f.c2w_44, res.pnp.estimate_c2w_44)
        row["t_err_unguarded_cm"], row["r_err_unguarded_deg"] = 100.0 * t_err, r_err
        if res.pnp.localized:
            row["t_err_cm"], row["r_err_deg"] = 100.0 * t_err, r_err
    return row


def write_pose_lines(result: dict, path: Path) -> None:
    """ACE-style lines: ``name qw qx qy qz tx ty tz r_err_deg t_err_m inliers`` (world-to-camera)."""
    with atomic_file(path, "w") as f:
        for row in result["frames"]:
            if row["localized"]:
                w2c = invert_rigid(np.array(row["c2w"]))
                q, t = matrix_to_quat_wxyz(w2c[:3, :3]), w2c[:3, 3]
                r_err, t_err = row["r_err_deg"], row["t_err_cm"] / 100.0
            else:
                q, t, r_err, t_err = np.full(4, np.nan), np.full(3, np.nan), np.nan, np.nan
            f.write(f"{row['name']} " + " ".join(f"{v:.9g}" for v in (*q, *t)) +
                    f" {r_err:.6g} {t_err:.6g} {row['inliers']}\n")
