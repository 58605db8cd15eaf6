"""``mace info PATH``: summarise a dataset folder."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mace_engine.cli.common import add_read_options, read_options
from mace_engine.data import load_capture
from mace_engine.data.summary import format_summary, summarize
from mace_engine.errors import MaceError


def register(sub) -> None:
    p = sub.add_parser("info", help="summarise a dataset folder",
                       description="Summarise a dataset: format, frames per split, image sizes, intrinsics, extent.")
    p.add_argument("path", type=Path, help="dataset folder")
    p.add_argument("--json", action="store_true",
                   help="print the loaded capture as JSON: format and frames (name, split, width, height, "
                        "K at the file's resolution, c2w camera-to-world in OpenCV axes)")
    add_read_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    path: Path = args.path
    if not path.is_dir():
        raise MaceError(f"{path}: not a dataset folder" + ("" if path.exists() else " (it does not exist)"))
    capture = load_capture(path, read_options(args), fmt=args.data_format, require_splits=())
    if args.json:
        print(json.dumps({"format": capture.format, "unit": capture.unit,
                          "frames": [f.to_json() for f in capture.frames]}))
    else:
        print(format_summary(summarize(capture)))
    return 0
