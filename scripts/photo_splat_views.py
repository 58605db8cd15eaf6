"""How the splats of new photos (``mace localize --splat-head``) hold up: each photo's splats rendered at its
localized pose (against the photo file with the K it was localized with), at its ground-truth pose (against
the capture's frame: its K, undistorted), and at the ground-truth pose of the nearest other photo of the
capture (either split) looking within 45 degrees of the same way (a novel view), each against that pose's
photo; PSNR / SSIM over the whole frame and the share of pixels the splats cover (alpha > 0.5).

    python scripts/photo_splat_views.py MAP DATA POSES_JSON [--split test] [--json out.json] [--strip out.png]

POSES_JSON: what ``mace localize MAP DATA/test/rgb/* --splat-head ... -o POSES_JSON`` wrote; photos pair with
the split's frames by file stem. Prints a Markdown table and the means; ``--strip``: for the first photo,
its photo | its splats at its true pose | the novel view's photo | its splats there."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from export.io import read_splats
from mace_engine.data import Frame, load_capture
from mace_engine.data.images import load_frame_image
from mace_engine.model.mapfile import load_map
from mace_engine.splat.merge import from_splat_set
from mace_engine.splat.photo_scores import render_score


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("map", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("poses", type=Path)
    p.add_argument("--split", default="test")
    p.add_argument("--json", type=Path)
    p.add_argument("--strip", type=Path)
    a = p.parse_args()
    strip: list = []
    short_side = load_map(a.map).short_side
    capture = load_capture(a.data)
    frames = {Path(f.name).stem: f for f in capture.split(a.split)}
    every = {Path(f.name).stem: f for f in capture.frames}  # novel views may come from any split
    rows = [r for r in json.loads(a.poses.read_text())["frames"] if r.get("splats")]
    views = {stem: load_frame_image(f, short_side) for stem, f in every.items()}
    out = []
    for r in rows:
        stem = Path(r["name"]).stem
        f = frames[stem]
        g = from_splat_set(read_splats(a.poses.parent / r["splats"])[0])
        img, K = views[stem]
        # at the localized pose, the photo as the engine saw it: the file with the K given to `mace localize`
        # (no undistortion), which is what its pose and splats belong to
        seen, K_seen = load_frame_image(Frame(r["name"], "test", Path(r["image"]), r["width"], r["height"],
                                              np.array(r["K"]), np.eye(4)), short_side)
        t_err = float(np.linalg.norm(np.array(r["c2w"])[:3, 3] - f.c2w_44[:3, 3]))
        # the nearest other photo of the capture looking the same way (within 45 degrees)
        others = [s for s in every if s != stem and float(every[s].c2w_44[:3, 2] @ f.c2w_44[:3, 2]) > np.cos(np.pi / 4)]
        row = {"photo": stem, "t_err": t_err, "n": int(g.means_N3.shape[0]),
               "at_localized": render_score(g, np.array(r["c2w"]), seen, K_seen),
               "at_truth": render_score(g, f.c2w_44, img, K, strip if not out else None)}
        if others:
            near = min(others, key=lambda s: np.linalg.norm(every[s].c2w_44[:3, 3] - f.c2w_44[:3, 3]))
            baseline = float(np.linalg.norm(every[near].c2w_44[:3, 3] - f.c2w_44[:3, 3]))
            row["novel"] = {"view": near, "baseline": baseline,
                            **render_score(g, every[near].c2w_44, *views[near], strip if not out else None)}
        out.append(row)
    print("| photo | pose error | at localized pose (dB / SSIM) | at true pose | novel view (baseline): dB / SSIM / covered |")
    print("|---|---|---|---|---|")
    for o in out:
        loc, tru, nov = o["at_localized"], o["at_truth"], o.get("novel")
        novel = (f"{nov['view']} ({nov['baseline']:.2f}): {nov['psnr']:.1f} / {nov['ssim']:.3f} / {nov['covered']:.0%}"
                 if nov else "none within 45 degrees")
        print(f"| {o['photo']} | {o['t_err']:.3f} | {loc['psnr']:.1f} / {loc['ssim']:.3f} | {tru['psnr']:.1f} / "
              f"{tru['ssim']:.3f} | {novel} |")
    means = {k: {m: float(np.mean([o[k][m] for o in out if k in o])) for m in ("psnr", "ssim", "covered")}
             for k in ("at_localized", "at_truth", "novel") if any(k in o for o in out)}
    print("means:", json.dumps(means))
    if a.strip and strip:
        from PIL import Image

        Image.fromarray((np.concatenate(strip, axis=1) * 255).round().astype(np.uint8)).save(a.strip)
    if a.json:
        a.json.write_text(json.dumps({"rows": out, "means": means}, indent=1))


if __name__ == "__main__":
    main()
