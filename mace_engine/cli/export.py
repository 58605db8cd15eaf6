"""``mace export SPLATS -o OUT [--cameras poses.json]``: convert between every splat format."""
from __future__ import annotations

import argparse
from pathlib import Path

from export.cameras import read_poses_json
from export.conventions import UP_AXES
from export.io import SUFFIXES, known_up, read_splats, write_splats


def register(sub) -> None:
    p = sub.add_parser("export", help="convert splats (+ cameras) between PLY, glTF/GLB, USD and .splat",
                       description="Convert a splat file to another format, optionally with cameras (a mace "
                                   "localize poses.json). PLY and .splat keep the engine world; glTF and USD are "
                                   "Y-up: the world is rotated so that --up becomes +Y (the rotation is stored "
                                   "in the file and undone on reading).")
    p.add_argument("splats", type=Path, help=f"input ({' '.join(SUFFIXES)})")
    p.add_argument("-o", "--out", type=Path, required=True, help="output; the format follows the suffix")
    p.add_argument("--cameras", type=Path, help="poses.json from mace localize (or the cameras of the input)")
    p.add_argument("--up", default="auto", choices=["auto", *UP_AXES],
                   help="the engine world's up axis (auto: recorded in the input, else from the cameras, else -y)")
    p.add_argument("--full-sh", action="store_true", help="PLY: pad f_rest to degree 3 (62 properties)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    splats, cameras = read_splats(args.splats)
    if args.cameras:
        cameras = read_poses_json(args.cameras)
    up = write_splats(args.out, splats, cameras, up=args.up, full_sh=args.full_sh)
    n_cam = sum(c.localized for c in cameras)
    assumed = " (assumed: no axis recorded and no cameras; give --up or --cameras)" if known_up(
        args.up, splats, cameras) is None else ""
    print(f"wrote {args.out}: {len(splats)} Gaussians (SH degree {splats.sh_degree}), {n_cam} camera(s), up {up}{assumed}")
    return 0
