"""``mace map DATA -o scene.mace``: build a map from a capture's training split."""
from __future__ import annotations

import argparse
from pathlib import Path

from mace_engine.cli.common import add_read_options, read_options
from mace_engine.data import load_capture
from mace_engine.errors import MaceError
from mace_engine.precision import PRECISIONS, bf16_from_precision
from mace_engine.train.balance import BalanceConfig
from mace_engine.train.buffer import BufferConfig
from mace_engine.train.mapping import MapConfig, build_map
from mace_engine.train.trainer import TrainConfig

DEFAULTS = MapConfig()


def register(sub) -> None:
    p = sub.add_parser("map", help="build a map (.mace) from a capture's training split",
                       description="Train scene-coordinate expert(s) on a capture's training images and poses.")
    p.add_argument("data", type=Path, help="dataset folder")
    p.add_argument("-o", "--out", type=Path, required=True, help="map file to write (.mace)")
    p.add_argument("--experts", default="1", help="number of experts: 1 = ACE, K > 1 = MACE, auto = from the "
                                                  "cameras' footprint (one per 2500 m^2, at most 8)")
    p.add_argument("--no-balance", action="store_true", help="MACE without ALF-LB (router bias stays 0)")
    p.add_argument("--encoder", default="xfeat", help="xfeat (default) or ace:PATH to ACE's encoder weights")
    p.add_argument("--decoder-centres", type=int, default=DEFAULTS.decoder_centres,
                   help=f"position-decoder centres (k-means of the cameras; at most one per 4 cameras); 1 = ACE's mean (default {DEFAULTS.decoder_centres})")
    p.add_argument("--iterations", type=int, default=DEFAULTS.train.iterations,
                   help=f"training iterations (default {DEFAULTS.train.iterations})")
    p.add_argument("--batch", type=int, default=DEFAULTS.train.batch, help="cells per iteration")
    p.add_argument("--buffer", type=int, default=DEFAULTS.buffer.size, help="training buffer size in cells")
    p.add_argument("--short-side", type=int, default=None,
                   help=f"working resolution: short image side in pixels (default {DEFAULTS.buffer.short_side}, "
                        "or the photos' own when smaller: upsampling adds no detail)")
    p.add_argument("--width", type=int, default=DEFAULTS.width, help="head width")
    p.add_argument("--feature-noise", type=float, default=None,
                   help="feature noise during training, fraction of each channel's spread (GLACE's diffusion); "
                        "default: 0 under 50 mapping frames, else 1.0 at a short side <= 160 px and 0.3 above")
    p.add_argument("--min-cell-std", type=float, default=DEFAULTS.buffer.min_cell_std,
                   help="skip cells whose 8x8 window varies less than this (grey levels 0..255) when mapping and "
                        f"localizing; 0 keeps every cell (default {DEFAULTS.buffer.min_cell_std:g})")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="training precision: auto = bf16 autocast where the CPU has native bf16 (AMX / AVX-512 "
                        "BF16), else float32 (emulated bf16 measured 17x slower than float32 on an AVX2 CPU)")
    p.add_argument("--no-bf16", action="store_true", help=argparse.SUPPRESS)  # old spelling of --precision fp32
    p.add_argument("--seed", type=int, default=0)
    add_read_options(p)
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> MapConfig:
    short_side = args.short_side or DEFAULTS.buffer.short_side  # build_map never upsamples past the photos
    if args.experts != "auto" and not (args.experts.isdigit() and int(args.experts) >= 1):
        raise MaceError(f"--experts must be a positive integer or auto, got {args.experts!r}")
    experts = 0 if args.experts == "auto" else int(args.experts)
    return MapConfig(encoder=args.encoder, experts=experts, balance=BalanceConfig(enabled=not args.no_balance), decoder_centres=args.decoder_centres,
                     width=args.width, seed=args.seed,
                     buffer=BufferConfig(size=args.buffer, short_side=short_side, min_cell_std=args.min_cell_std),
                     train=TrainConfig(iterations=args.iterations, batch=args.batch, feature_noise=args.feature_noise,
                                       bf16=False if args.no_bf16 else bf16_from_precision(args.precision),
                                       seed=args.seed))


def run(args: argparse.Namespace) -> int:
    capture = load_capture(args.data, read_options(args), fmt=args.data_format)
    m = build_map(capture, config_from_args(args), args.out)
    print(f"wrote {args.out}: {len(m.experts)} expert(s), {m.stats['mapping_s']:.0f} s "
          f"(buffer {m.stats['buffer_s']:.0f} s, {m.stats['buffer_cells']} cells, {m.stats['buffer_mb']:.0f} MB; "
          f"training {m.stats['train_s']:.0f} s)")
    return 0
