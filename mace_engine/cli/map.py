"""``mace map DATA -o scene.mace``: build a map from a capture's training split."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from mace_engine.cli.common import add_mapping_options, add_read_options, mapping_config, read_options
from mace_engine.data import load_capture
from mace_engine.errors import MaceError
from mace_engine.train.mapping import MapConfig, build_map

def register(sub) -> None:
    p = sub.add_parser("map", help="build a map (.mace) from a capture's training split",
                       description="Train scene-coordinate expert(s) on a capture's training images and poses.")
    p.add_argument("data", type=Path, help="dataset folder")
    p.add_argument("-o", "--out", type=Path, required=True, help="map file to write (.mace)")
    p.add_argument("--experts", default="1", help="number of experts: 1 = ACE, K > 1 = MACE, auto = from the "
                                                  "cameras' footprint (one per 2500 m^2, at most 8)")
    p.add_argument("--no-balance", action="store_true", help="MACE without ALF-LB (router bias stays 0)")
    p.add_argument("--encoder", default="xfeat", help="xfeat (default) or ace:PATH to ACE's encoder weights")
    add_mapping_options(p)
    p.add_argument("--no-bf16", action="store_true", help=argparse.SUPPRESS)  # old spelling of --precision fp32
    add_read_options(p)
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> MapConfig:
    if args.experts != "auto" and not (args.experts.isdigit() and int(args.experts) >= 1):
        raise MaceError(f"--experts must be a positive integer or auto, got {args.experts!r}")
    experts = 0 if args.experts == "auto" else int(args.experts)
    cfg = mapping_config(args)
    return dataclasses.replace(cfg, encoder=args.encoder, experts=experts,
                               balance=dataclasses.replace(cfg.balance, enabled=not args.no_balance))


def run(args: argparse.Namespace) -> int:
    capture = load_capture(args.data, read_options(args), fmt=args.data_format)
    m = build_map(capture, config_from_args(args), args.out)
    print(f"wrote {args.out}: {len(m.experts)} expert(s), {m.stats['mapping_s']:.0f} s "
          f"(buffer {m.stats['buffer_s']:.0f} s, {m.stats['buffer_cells']} cells, {m.stats['buffer_mb']:.0f} MB; "
          f"training {m.stats['train_s']:.0f} s)")
    return 0
