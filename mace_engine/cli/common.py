"""Options shared by several subcommands, turned into typed configs at the boundary."""
from __future__ import annotations

import argparse

from mace_engine.data import ReadOptions
from mace_engine.errors import MaceError


def add_read_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dataset reading")
    g.add_argument("--format", dest="data_format", default=None,
                   help="force a dataset format (ace, cambridge, colmap, transforms); default: detect")
    g.add_argument("--test-every", type=int, default=8,
                   help="formats without a split: every N-th frame (name order) goes to test; 0 = none (default 8)")
    g.add_argument("--no-undistort", action="store_true", help="do not undistort images of distorted cameras")


def read_options(args: argparse.Namespace) -> ReadOptions:
    return ReadOptions(test_every=args.test_every, undistort=not args.no_undistort)


def add_mapping_options(p: argparse.ArgumentParser, decoder: bool = True) -> None:
    """The mapping knobs of ``mace map``, shared with the benches (which pass them to every map they build).

    Defaults are ``MapConfig()``'s; ``--short-side`` and ``--feature-noise`` default to None (chosen from the
    capture when the map is built)."""
    from mace_engine.encoders.keypoints import SUBPIXEL_METHODS
    from mace_engine.precision import PRECISIONS
    from mace_engine.train.balance import BALANCE_TARGETS
    from mace_engine.train.mapping import MapConfig

    d = MapConfig()
    p.add_argument("--iterations", type=int, default=d.train.iterations,
                   help=f"training iterations (default {d.train.iterations})")
    p.add_argument("--batch", type=int, default=d.train.batch, help=f"cells per iteration (default {d.train.batch})")
    p.add_argument("--buffer", type=int, default=d.buffer.size,
                   help=f"training buffer size in cells (default {d.buffer.size})")
    p.add_argument("--short-side", type=int, default=None,
                   help=f"working resolution: short image side in pixels (default {d.buffer.short_side}, "
                        "or the photos' own when smaller: upsampling adds no detail)")
    p.add_argument("--width", type=int, default=d.width, help=f"head width (default {d.width})")
    p.add_argument("--blocks", type=int, default=d.blocks,
                   help=f"residual blocks of each head after ACE's first one (default {d.blocks}, ACE's)")
    p.add_argument("--feature-noise", type=float, default=None,
                   help="feature noise during training, fraction of each channel's spread (GLACE's diffusion); "
                        "default: 0 under 50 mapping frames, else 1.0 at a short side <= 160 px and 0.3 above")
    p.add_argument("--min-cell-std", type=float, default=d.buffer.min_cell_std,
                   help="skip cells whose 8x8 window varies less than this (grey levels 0..255) when mapping and "
                        f"localizing; 0 keeps every cell (default {d.buffer.min_cell_std:g})")
    p.add_argument("--depth-prior", type=float, default=d.train.loss.depth_prior,
                   help="loss per unit of depth pulling predicted depths toward the proxy depth (10 units), so "
                        "depths the views leave free do not drift away; 0 = ACE's loss "
                        f"(default {d.train.loss.depth_prior:g})")
    p.add_argument("--triangulation", type=float, default=d.train.loss.triangulation,
                   help="loss (px) per unit of relative depth error against depths triangulated from the mapping "
                        "photos' keypoints and poses (neighbouring frames, XFeat matches); 0 = none "
                        f"(default {d.train.loss.triangulation:g})")
    p.add_argument("--spread-targets", type=float, default=d.triangulation.spread_px, metavar="PX",
                   help="cells without a triangulated keypoint take the depth of the nearest one within PX pixels "
                        f"(0 = off; default {d.triangulation.spread_px:g})")
    p.add_argument("--subpixel", default=d.triangulation.subpixel, choices=SUBPIXEL_METHODS,
                   help="the keypoints' sub-pixel fit on XFeat's heatmap, for the triangulation and (recorded in the "
                        "map) the localizer's refinement: none = XFeat's integer peaks, parabola, softargmax = the "
                        f"heatmap-weighted mean over 3x3 pixels (default {d.triangulation.subpixel})")
    p.add_argument("--no-landmarks", action="store_true",
                   help="do not keep the triangulated keypoints in the map (smaller map; the localizer then has no "
                        "keypoint refinement)")
    if decoder:  # (`bench core` compares its own list of centre counts)
        p.add_argument("--decoder-centres", type=int, default=d.decoder_centres,
                       help="position-decoder centres per expert (k-means of its cameras; at most one per 4 "
                            f"cameras); 1 = ACE's mean (default {d.decoder_centres})")
    p.add_argument("--overlap", type=float, default=d.overlap,
                   help="MACE: an expert also trains on the other regions' mapping frames whose distance to its "
                        "region's centre is at most (1 + OVERLAP) times the distance to their own; 0 = disjoint "
                        f"regions; measured no gain on either town (default {d.overlap:g})")
    p.add_argument("--shared-start", type=float, default=d.shared_start, metavar="F",
                   help="MACE: spend this share of the experts' steps first on one head over every mapping frame, "
                        "which each expert then starts from; 0 = experts from random weights. 0.5 helps small budgets "
                        "(default town, K = 4, within 25 cm / 2 deg: 73 -> 85 %% at 1200 iterations, 97.5 -> 99.2 %% "
                        "at 3000), costs 0-2 queries of 120 at 4500 and 2-3 at the default 6000 (two seeds) "
                        f"(default {d.shared_start:g})")
    p.add_argument("--gate-words", type=int, default=d.gate.words, metavar="W",
                   help="MACE: visual words of the gate's image embedding (VLAD of the cells over W words, k-means "
                        "of the mapping features); 0 = per-channel mean and std of the cells, the maps before "
                        f"(default {d.gate.words})")
    p.add_argument("--gate-iterations", type=int, default=d.gate.iterations, metavar="N",
                   help="MACE: the gate's training steps, before and after the joint phase (batch "
                        f"{d.gate.batch} images or views; about 15 s per 1800 steps on 2 CPU cores) "
                        f"(default {d.gate.iterations})")
    p.add_argument("--gate-knn", type=int, default=d.gate.knn, metavar="N",
                   help="MACE: the gate keeps a memory of its training samples (PCA of their embeddings) and "
                        "multiplies its probabilities by the vote of the N nearest; 0 = no memory, the MLP alone "
                        "(about 4 MB fewer weights a query; on the 8 maps measured the memory never routed fewer "
                        f"queries well and up to 7 of 120 more) (default {d.gate.knn})")
    p.add_argument("--gate-vote-power", type=float, default=d.gate.vote_power, metavar="P",
                   help="MACE with --gate-knn: the vote's weight against the MLP's probabilities (the vote's shares "
                        f"raised to P; 0 = the MLP alone, 1 = their product, 16 = the vote decides and the MLP breaks "
                        f"its ties) (default {d.gate.vote_power:g})")
    p.add_argument("--balance-target", default=d.balance.target, choices=BALANCE_TARGETS,
                   help="MACE: the expert usage ALF-LB's bias steers toward: targets (each expert's share of the "
                        "gate's training targets: regions of unequal size keep their share; docs/results/LOG.md, "
                        f"\"The large town\") or uniform (1/K each, ALF-LB's rule as first stated); default {d.balance.target}")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="training precision: auto = bf16 autocast where the CPU has native bf16 (AMX / AVX-512 "
                        "BF16), else float32 (emulated bf16 measured 17x slower than float32 on an AVX2 CPU)")
    p.add_argument("--seed", type=int, default=d.seed, help=f"training seed (default {d.seed})")


def mapping_config(args: argparse.Namespace):
    """A ``MapConfig`` from ``add_mapping_options``' arguments; every other field keeps its default."""
    import dataclasses

    from mace_engine.model.gate import valid_vote_power
    from mace_engine.precision import bf16_from_precision
    from mace_engine.train.mapping import MapConfig

    d = MapConfig()
    if args.iterations < 1:  # else the trainer's scheduler fails after the buffer's minutes, with a traceback
        raise MaceError(f"--iterations must be >= 1, got {args.iterations}")
    bf16 = False if getattr(args, "no_bf16", False) else bf16_from_precision(args.precision)
    train = dataclasses.replace(d.train, iterations=args.iterations, batch=args.batch,
                                feature_noise=args.feature_noise, bf16=bf16, seed=args.seed,  # noise None: auto
                                loss=dataclasses.replace(d.train.loss, depth_prior=args.depth_prior,
                                                         triangulation=args.triangulation))
    buffer = dataclasses.replace(d.buffer, size=args.buffer, short_side=args.short_side or d.buffer.short_side,
                                 min_cell_std=args.min_cell_std)  # build_map never upsamples past the photos
    if args.spread_targets < 0:
        raise MaceError(f"--spread-targets must be >= 0, got {args.spread_targets:g}")
    triangulation = dataclasses.replace(d.triangulation, spread_px=args.spread_targets, subpixel=args.subpixel)
    if args.overlap < 0:
        raise MaceError(f"--overlap must be >= 0, got {args.overlap:g}")
    if not 0 <= args.shared_start < 1:
        raise MaceError(f"--shared-start must be in [0, 1), got {args.shared_start:g}")
    if args.blocks < 0:
        raise MaceError(f"--blocks must be >= 0, got {args.blocks}")
    if args.gate_words < 0:
        raise MaceError(f"--gate-words must be >= 0, got {args.gate_words}")
    if args.gate_iterations < 1:
        raise MaceError(f"--gate-iterations must be >= 1, got {args.gate_iterations}")
    if args.gate_knn < 0:
        raise MaceError(f"--gate-knn must be >= 0, got {args.gate_knn}")
    if not valid_vote_power(args.gate_vote_power):
        raise MaceError(f"--gate-vote-power must be finite and >= 0, got {args.gate_vote_power:g}")
    centres = getattr(args, "decoder_centres", d.decoder_centres)
    if centres < 1:
        raise MaceError(f"--decoder-centres must be >= 1, got {centres}")
    return dataclasses.replace(d, train=train, buffer=buffer, width=args.width, blocks=args.blocks, seed=args.seed,
                               overlap=args.overlap, triangulation=triangulation, shared_start=args.shared_start,
                               decoder_centres=centres, landmarks=not getattr(args, "no_landmarks", False),
                               gate=dataclasses.replace(d.gate, iterations=args.gate_iterations, words=args.gate_words,
                                                         knn=args.gate_knn, vote_power=args.gate_vote_power),
                               balance=dataclasses.replace(d.balance, target=args.balance_target))


def add_fusion_options(p: argparse.ArgumentParser, d) -> None:
    """How merged.ply fuses views (``mace splat``) or photos (``mace localize --splat-head``); ``d``: the
    command's default ``FusionConfig``."""
    g = p.add_argument_group("merged.ply fusion")
    g.add_argument("--fuse-tolerance", type=float, default=d.tolerance, metavar="REL",
                   help="drop a view's Gaussian where another view sees the same surface (the point within this "
                        "relative depth of that view's) with a finer pixel; 0 keeps every view's "
                        f"(default {d.tolerance})")
    g.add_argument("--fuse-neighbours", type=int, default=d.neighbours, metavar="N",
                   help=f"the nearest views checked for each view (default {d.neighbours})")


def fusion_config(args: argparse.Namespace):
    from mace_engine.splat.fusion import FusionConfig

    if not args.fuse_tolerance >= 0:  # NaN included
        raise MaceError(f"--fuse-tolerance must be 0 or more, got {args.fuse_tolerance}")
    if args.fuse_neighbours < 1:
        raise MaceError(f"--fuse-neighbours must be 1 or more, got {args.fuse_neighbours}")
    return FusionConfig(tolerance=args.fuse_tolerance, neighbours=args.fuse_neighbours)


def add_polish_option(p: argparse.ArgumentParser, default_minutes: float, what: str, note: str = "") -> None:
    """``--polish-minutes``: how long merged.ply is optimised against ``what`` (``mace splat``: the mapping
    views; ``mace localize --splat-head``: the localized photos)."""
    p.add_argument("--polish-minutes", type=float, default=default_minutes, metavar="M",
                   help=f"optimise merged.ply against {what} for M minutes (every Gaussian parameter, as 3DGS "
                        f"does); 0 writes it as merged (default {default_minutes:g}){note}")


def polish_config(args: argparse.Namespace):
    """The ``PolishConfig`` for ``--polish-minutes``, refused (naming the option) if negative, NaN or inf."""
    from mace_engine.splat.polish import PolishConfig, check_polish

    try:
        return check_polish(PolishConfig(minutes=args.polish_minutes))
    except ValueError as e:
        raise MaceError(f"--polish-minutes: {e}") from None
