"""``mace eval scene.mace DATA``: localize a split and compare with ground truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mace_engine.atomic import atomic_file
from mace_engine.cli.common import add_read_options, read_options
from mace_engine.data import load_capture
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.evaluate import evaluate, write_pose_lines
from mace_engine.localize.localizer import ROUTINGS, Localizer
from mace_engine.localize.pnp import PnPConfig
from mace_engine.localize.refine import RefineConfig
from mace_engine.model.mapfile import load_map
from mace_engine.precision import PRECISIONS, bf16_from_precision
from mace_engine.splat.photo_scores import score_photo_splats
from mace_engine.splat.photos import load_head


def add_pnp_options(p: argparse.ArgumentParser) -> None:
    d = PnPConfig()
    p.add_argument("--threshold", type=float, default=d.reproj_px, help="RANSAC inlier threshold in pixels")
    p.add_argument("--refine-threshold", type=float, default=d.refine_px,
                   help="refine the pose on the matches within this many pixels (default: 10 px per 480 px of the "
                        "working short side, ACE's threshold scaled; 0: off)")
    p.add_argument("--min-inliers", type=int, default=d.min_inliers, help="fewer inliers: not localized")
    p.add_argument("--min-inlier-ratio", type=float, default=d.min_inlier_ratio,
                   help="smaller share of cells as inliers: not localized")
    p.add_argument("--encoder-path", default=None, help="another path to the map's encoder weights (ace:PATH)")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="expert inference precision: auto = bf16 only where the CPU has it natively")
    p.add_argument("--routing", default="gate", choices=ROUTINGS,
                   help="gate: the map's gate picks one expert (MACE); all: every expert tries, most inliers win (Poker)")
    p.add_argument("--fallback", type=int, default=0, metavar="N",
                   help="with the gate: when the routed expert does not localize an image, the next N experts in the "
                        "gate's order try it (most inliers win); 0: one expert per image")
    p.add_argument("--no-refine", action="store_true",
                   help="no keypoint refinement: report the expert's PnP pose (the paper's MACE; maps without "
                        "landmarks never refine)")


def pnp_config_from_args(args: argparse.Namespace) -> PnPConfig:
    return PnPConfig(reproj_px=args.threshold, min_inliers=args.min_inliers, min_inlier_ratio=args.min_inlier_ratio,
                     refine_px=args.refine_threshold)


def localizer_from_args(args: argparse.Namespace) -> Localizer:
    m = load_map(args.map)
    enc = encoder_from_info(m.encoder, args.encoder_path)
    return Localizer(m, enc, pnp_config_from_args(args), bf16=bf16_from_precision(args.precision),
                     routing=args.routing, fallback=args.fallback, refine=RefineConfig(enabled=not args.no_refine))


def register(sub) -> None:
    p = sub.add_parser("eval", help="localize a split of a capture and compare with its ground truth")
    p.add_argument("map", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("--split", default="test", choices=("train", "test"))
    p.add_argument("--json", type=Path, default=None, help="write summary + per-frame results here")
    p.add_argument("--poses", type=Path, default=None, help="write ACE-style pose lines here")
    p.add_argument("--splat-head", type=Path, metavar="HEAD",
                   help="also score the split's photo splats (as `mace localize --splat-head` makes them) with this "
                        "Gaussian head: at each localized pose, at the true pose, and held out (a frame drawn from "
                        "its nearest other photos' merged splats); in the JSON under photo_splats")
    add_pnp_options(p)
    add_read_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    loc = localizer_from_args(args)
    capture = load_capture(args.data, read_options(args), fmt=args.data_format, require_splits=(args.split,))
    result = evaluate(loc, capture, args.split)
    s = result["summary"]
    unit = "cm" if capture.unit == "m" else "cU (1/100 of the capture's unit)"
    print(f"{s['n_frames']} frames: {s['pct_localized']:.1f}% localized, median {s['median_t_cm']:.1f} {unit} / "
          f"{s['median_r_deg']:.2f} deg, 5cm/5deg {s['pct_5cm_5deg']:.1f}%, 10cm/5deg {s['pct_10cm_5deg']:.1f}%, "
          f"25cm/2deg {s['pct_25cm_2deg']:.1f}%, latency median {s['latency_ms_median']:.0f} ms "
          f"(p90 {s['latency_ms_p90']:.0f}); before the not-localized guard: median {s['median_t_cm_unguarded']:.1f} "
          f"{unit} / {s['median_r_deg_unguarded']:.2f} deg")
    if args.splat_head:
        result["photo_splats"] = score_photo_splats(load_head(args.splat_head, loc.encoder.channels), loc, capture,
                                                    args.split, result["frames"])
        print("photo splats: " + "; ".join(f"{k.replace('_', ' ')} {v['psnr']:.2f} dB / SSIM {v['ssim']:.3f} (n={v['n']})"
                                           for k, v in result["photo_splats"]["summary"].items() if v))
    if args.json:
        with atomic_file(args.json, "w") as f:
            json.dump(result, f, indent=1)
    if args.poses:
        write_pose_lines(result, args.poses)
    return 0
