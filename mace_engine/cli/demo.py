"""``mace demo``: the main job on the embedded default data.

At this stage: generate (or reuse) the default synthetic scene and summarise it. Mapping, localization,
splatting and export join as they land.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from mace_engine.atomic import atomic_file
from mace_engine.data import load_capture
from mace_engine.data.summary import format_summary, summarize
from mace_engine.synth.generate import SynthConfig, generate

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job end to end on the default synthetic scene")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder (default outputs/demo)")
    p.add_argument("--quick", action="store_true", help="smoke run on the tiny scene")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    t0 = time.time()
    preset = "tiny" if args.quick else "default"
    scene = generate(SynthConfig(preset=preset, seed=args.seed))
    summary = summarize(load_capture(scene))
    print(format_summary(summary))
    with atomic_file(args.out / "scene_summary.json", "w") as f:
        json.dump(summary, f, indent=1)
    print(f"wrote {args.out / 'scene_summary.json'}; total {time.time() - t0:.1f} s")
    return 0
