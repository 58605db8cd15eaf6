"""``mace localize scene.mace IMAGE... -o poses.json``: photos without ground truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from export.conventions import centred_intrinsics
from mace_engine.atomic import atomic_file
from mace_engine.cli.evaluate import add_pnp_options, localizer_from_args
from mace_engine.data import Frame
from mace_engine.data.exif import exif_focal_px
from mace_engine.data.images import image_size, load_frame_image
from mace_engine.data.readers.textfiles import read_matrix
from mace_engine.errors import MaceError
from mace_engine.progress import Progress, emit


def register(sub) -> None:
    p = sub.add_parser("localize", help="localize photos with a map",
                       description="Localize photos; writes camera-to-world poses (OpenCV axes), inliers, status.")
    p.add_argument("map", type=Path)
    p.add_argument("images", type=Path, nargs="+")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--intrinsics", type=Path, help="3x3 K file (OpenCV convention, at the photos' resolution)")
    g.add_argument("--focal", type=float, help="focal length in pixels (principal point at the image centre)")
    # neither: each photo's EXIF focal length (see mace_engine/data/exif.py); a photo without it is an error
    p.add_argument("-o", "--out", type=Path, required=True, help="poses.json")
    add_pnp_options(p)
    p.set_defaults(func=run)


def intrinsics_for(path: Path, args: argparse.Namespace) -> tuple[np.ndarray, int, int]:
    w, h = image_size(path)
    if args.intrinsics:
        return read_matrix(args.intrinsics, (3, 3)), w, h
    if args.focal is not None:
        if args.focal <= 0:
            raise MaceError(f"--focal must be positive, got {args.focal}")
        f = args.focal
    else:
        found = exif_focal_px(path)
        if found is None:
            raise MaceError(f"{path}: no focal length in its EXIF; give --focal PIXELS or --intrinsics K.txt")
        f = found[0]
    return centred_intrinsics(f, w, h), w, h


def run(args: argparse.Namespace) -> int:
    loc = localizer_from_args(args)
    rows = []
    with Progress("localize", len(args.images)) as bar:
        for i, path in enumerate(args.images):
            K, w, h = intrinsics_for(path, args)
            frame = Frame(path.name, "test", path, w, h, K, np.eye(4))
            image, K_work = load_frame_image(frame, loc.map.short_side)
            res = loc.localize(image, K_work)
            row = {"image": str(path), "name": path.name, "status": "localized" if res.pnp.localized else "not localized",
                   **res.to_dict(), "K": K.tolist(), "width": w, "height": h}
            rows.append(row)
            emit("result", **{k: row[k] for k in ("name", "status", "inliers", "expert")})
            bar.update_to(i + 1)
    with atomic_file(args.out, "w") as f:
        json.dump({"convention": "c2w camera-to-world, OpenCV camera axes (x right, y down, z forward); "
                                 "K in OpenCV pixel convention at the image file's resolution",
                   "up": loc.map.up,  # the map's world up axis: Blender stands the cameras upright by it
                   "frames": rows}, f, indent=1)
    n_ok = sum(r["localized"] for r in rows)
    print(f"{n_ok}/{len(rows)} localized; wrote {args.out}")
    return 0
