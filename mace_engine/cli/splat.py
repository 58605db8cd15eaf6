"""``mace splat scene.mace DATA -o splats/``: train the Gaussian head on a map's mapping views; write
per-view and merged splats (INRIA PLY), renders and metrics.json."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from mace_engine.cli.common import (add_fusion_options, add_polish_option, add_read_options, fusion_config,
                                    polish_config, read_options)
from mace_engine.cli.evaluate import add_pnp_options, localizer_from_args
from mace_engine.data import load_capture
from mace_engine.splat.pipeline import SplatJob, run_splat


def register(sub) -> None:
    p = sub.add_parser("splat", help="feed-forward Gaussian splats from a map and its capture",
                       description="Train the Gaussian head (frozen localizer) for --minutes on the capture's "
                                   "mapping views; fuse and merge the views' Gaussians into merged.ply, then "
                                   "polish it against the views for --polish-minutes; write merged.ply, "
                                   "views/*.ply, input_view.png and heldout_view.png (photo | render | error x4), "
                                   "metrics.json, history.json.")
    p.add_argument("map", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("-o", "--out", type=Path, required=True, help="output folder (replaced atomically)")
    p.add_argument("--minutes", type=float, default=SplatJob().train.minutes, help="head training budget")
    p.add_argument("--views", type=int, default=SplatJob().max_views, help="mapping views used (evenly spaced)")
    p.add_argument("--eval-views", type=int, default=SplatJob().eval_views, help="input / held-out views scored")
    add_fusion_options(p, SplatJob().fusion)
    add_polish_option(p, SplatJob().polish.minutes, "the mapping views")
    add_pnp_options(p)
    add_read_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    fusion = fusion_config(args)  # a bad option fails before the capture is read
    polish = polish_config(args)
    capture = load_capture(args.data, read_options(args))
    job = SplatJob(train=dataclasses.replace(SplatJob().train, minutes=args.minutes), max_views=args.views,
                   eval_views=args.eval_views, fusion=fusion, polish=polish)
    m = run_splat(localizer_from_args(args), capture, args.out, job)
    print(f"wrote {args.out}: {m['n_gaussians']} merged Gaussians; {m['steps']} steps in {m['train_s']:.0f} s; "
          f"input views {_fmt(m['input_view'])}; held-out views {_fmt(m['heldout_view'])}; merged.ply at input "
          f"views {_fmt(m['merged_input_view'])}, at held-out views {_fmt(m['merged_heldout_view'])}{_polish(m['polish'])}")
    return 0


def _polish(p: dict) -> str:
    if not p["steps"]:
        return " (not polished)"
    b = p["before"]
    db = ["n/a" if b[k] is None else f"{b[k]['psnr']:.2f}" for k in ("merged_input_view", "merged_heldout_view")]
    return f" (polished: {p['steps']} steps in {p['s']:.0f} s; before, {db[0]} / {db[1]} dB)"


def _fmt(d: dict | None) -> str:
    return "n/a" if d is None else f"PSNR {d['psnr']:.2f} dB, SSIM {d['ssim']:.3f}"
