"""``mace synth``: render a procedural synthetic town with exact ground truth."""
from __future__ import annotations

import argparse
from pathlib import Path

from mace_engine.data import load_capture
from mace_engine.data.summary import format_summary, summarize
from mace_engine.synth.generate import SynthConfig, default_out, generate
from mace_engine.synth.presets import PRESETS


def register(sub) -> None:
    p = sub.add_parser("synth", help="render a synthetic scene (Blender, Cycles on CPU)",
                       description="Render a procedural town with Blender and write it in the ACE layout "
                                   "with depth. Deterministic from --seed.")
    p.add_argument("--preset", choices=sorted(PRESETS), default="tiny", help="scene size (default tiny)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--out", type=Path, default=None,
                   help=f"output folder (default {default_out('PRESET', 0).parent}/PRESET-seedS-vN)")
    p.add_argument("--blender", default=None, help="render with this Blender executable instead of the bpy module")
    p.add_argument("--force", action="store_true",
                   help="render every frame again, even if the output is complete or an unfinished render could resume")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = generate(SynthConfig(preset=args.preset, seed=args.seed, out=args.out, blender=args.blender,
                               force=args.force))
    print(format_summary(summarize(load_capture(out))))
    return 0
