"""``mace bench NAME``: benchmarks that write JSON + a Markdown table."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mace_engine.bench import LOCALIZATION_VARIANTS
from mace_engine.bench.report import write_report
from mace_engine.cli.common import add_mapping_options, mapping_config
from mace_engine.data.readers.ace import IMAGE_SUFFIXES


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON + Markdown)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    h = bsub.add_parser("head-step", help="one head training step: fp32 vs bf16, conv vs matmul form")
    h.add_argument("--batch", type=int, default=5120)
    h.add_argument("--reps", type=int, default=10)
    _outputs(h)
    h.set_defaults(func=run_head_step)
    c = bsub.add_parser("core", help="one expert with/without the position decoder vs a structure-based baseline")
    c.add_argument("data", type=Path, nargs="+", help="dataset folders")
    add_mapping_options(c, decoder=False)
    c.add_argument("--centres", default="50,1", help="decoder centre counts to compare (default 50,1)")
    c.add_argument("--no-structure", action="store_true", help="skip the structure-based baseline")
    c.add_argument("--keep-maps", type=Path, default=None, help="folder to keep the maps in (<dataset>_N<centres>.mace)")
    _outputs(c)
    c.set_defaults(func=run_core)
    lo = bsub.add_parser("localization", help="ACE, Poker, MACE and its ablations on one capture (the paper's table)")
    lo.add_argument("data", type=Path)
    lo.add_argument("--experts", type=int, default=4)
    add_mapping_options(lo)
    lo.add_argument("--figure", type=Path, default=None, help="PNG: cameras by routed expert + usage histogram")
    lo.add_argument("--variants", default=",".join(LOCALIZATION_VARIANTS),
                    help="comma-separated subset of the table's rows (Poker comes with MACE)")
    lo.add_argument("--keep-maps", type=Path, default=None, help="folder to keep the map files in (ACE.mace, MACE.mace, ...)")
    lo.add_argument("--from-maps", type=Path, default=None,
                    help="evaluate the maps an earlier --keep-maps run kept in this folder instead of mapping again")
    lo.add_argument("--fallback", type=int, default=None, metavar="N",
                    help="the 'MACE + fallback' row: experts after the routed one that try what it does not localize, "
                         "in the gate's order, until one does (default: all the others)")
    _outputs(lo)
    lo.set_defaults(func=run_localization)
    pa = bsub.add_parser("paired", help="two rows of a `bench localization` JSON query by query: which queries "
                                        "each localizes, and the medians over those both do")
    pa.add_argument("results", type=Path, nargs="+",
                    help="`mace bench localization --json` files of the same queries (several: rows from separate runs)")
    pa.add_argument("--pairs", default=None, metavar="A:B,...",
                    help="rows to compare, e.g. 'MACE:ACE,MACE:Poker' (default: MACE against each baseline and "
                         "ablation in the file)")
    _outputs(pa)
    pa.set_defaults(func=run_paired)
    sp = bsub.add_parser("splat", help="feed-forward Gaussian head vs per-scene 3DGS, same budget")
    sp.add_argument("map", type=Path)
    sp.add_argument("data", type=Path)
    sp.add_argument("--minutes", type=float, default=10.0)
    sp.add_argument("--views", type=int, default=64)
    sp.add_argument("--figure", type=Path, default=None, help="PNG: PSNR vs training time")
    _outputs(sp)
    sp.set_defaults(func=run_splat)
    e = bsub.add_parser("export", help="splat format write/read speed and peak memory (PLY, GLB, USD, .splat)")
    e.add_argument("--splats", type=int, default=1_000_000)
    _outputs(e)
    e.set_defaults(func=run_export)
    k = bsub.add_parser("keypoints", help="keypoint precision through known homographies: XFeat's integer peaks "
                                          "vs the sub-pixel fits")
    k.add_argument("folders", type=Path, nargs="+", help=f"folders of photos ({', '.join(sorted(IMAGE_SUFFIXES))})")
    k.add_argument("--short-side", type=int, default=240, help="detection resolution: short side in px (default 240)")
    k.add_argument("--pairs", type=int, default=3, help="random homographies per photo (default 3)")
    k.add_argument("--stride", type=int, default=2, help="every N-th photo of each folder (default 2)")
    _outputs(k)
    k.set_defaults(func=run_keypoints)
    r = bsub.add_parser("raster", help="CPU rasterizer forward + backward: the fast path against the plain one, "
                                       "on 1 and 8 layers of Gaussians per pixel")
    r.add_argument("--reps", type=int, default=3)
    r.add_argument("--tiles", default="4", help="tile sizes to compare (default 4, the engine's)")
    r.add_argument("--layers", default="1,8", help="Gaussians behind each pixel, per scene (default 1,8)")
    r.add_argument("--resolutions", default="160x120,320x240,640x480", help="WxH list")
    r.add_argument("--outside", default="0", help="copies of each scene beside the view, out of it, per scene: "
                                                  "0 times the fast path against the plain one, F > 0 the fast "
                                                  "path with its view cull against it without (default 0)")
    _outputs(r)
    r.set_defaults(func=run_raster)


def _outputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--markdown", type=Path, default=None)


def run_head_step(args: argparse.Namespace) -> int:
    from mace_engine.bench.head_step import run_head_step as bench

    data = bench(batch=args.batch, reps=args.reps)
    print(write_report(data, ["form", "precision", "ms_per_step", "cells_per_s", "speedup_vs_matmul_fp32"],
                       args.json, args.markdown, f"Head training step, batch {data['batch']}"))
    return 0


def run_core(args: argparse.Namespace) -> int:
    from mace_engine.bench.core import COLUMNS, run_core as bench

    cfg = mapping_config(args)
    data = bench(args.data, cfg, tuple(int(c) for c in args.centres.split(",")), not args.no_structure,
                 keep_maps=args.keep_maps)
    print(write_report(data, COLUMNS, args.json, args.markdown,
                       f"Localization core: {data['iterations']} iterations of {data['batch']} cells, "
                       f"buffer {data['buffer']}, short side {data['short_side']}, width {data['width']}"))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from mace_engine.bench.export_speed import COLUMNS, run_export_bench

    data = run_export_bench(args.splats)
    print(write_report(data, COLUMNS, args.json, args.markdown, f"Splat export, {args.splats} Gaussians"))
    return 0


def run_keypoints(args: argparse.Namespace) -> int:
    from mace_engine.errors import MaceError

    for name, value, least in (("--short-side", args.short_side, 32), ("--pairs", args.pairs, 1),
                               ("--stride", args.stride, 1)):
        if value < least:
            raise MaceError(f"{name} must be >= {least}, got {value}")
    from mace_engine.bench.keypoint_precision import COLUMNS, run_keypoint_bench

    data = run_keypoint_bench(args.folders, args.short_side, args.pairs, args.stride)
    print(write_report(data, COLUMNS, args.json, args.markdown,
                       f"Keypoint precision: {data['view_pairs']} view pairs at a {data['short_side']} px short side"))
    return 0


def run_raster(args: argparse.Namespace) -> int:
    from mace_engine.bench.raster_speed import COLUMNS, run_raster_bench

    data = run_raster_bench(resolutions=_int_list("--resolutions", args.resolutions, per_item=2),
                            tiles=_int_list("--tiles", args.tiles), layers=_int_list("--layers", args.layers),
                            reps=_int_list("--reps", str(args.reps))[0],
                            outside=_int_list("--outside", args.outside, least=0))
    print(write_report(data, COLUMNS, args.json, args.markdown, "CPU Gaussian rasterizer, forward + backward"))
    return 0


def _int_list(option: str, text: str, per_item: int = 1, least: int = 1) -> tuple:
    """"4,8" -> (4, 8); with ``per_item=2``, "320x240,640x480" -> ((320, 240), (640, 480)). ``least`` and up."""
    from mace_engine.errors import MaceError

    items = []
    for item in text.split(","):
        parts = item.strip().split("x")
        try:
            values = tuple(int(p) for p in parts)
        except ValueError:
            values = ()
        if len(values) != per_item or min(values) < least:
            shape = "WxH" if per_item == 2 else ("a positive integer" if least == 1 else f"an integer >= {least}")
            raise MaceError(f"{option}: {item.strip()!r} is not {shape} (give a comma-separated list)")
        items.append(values if per_item > 1 else values[0])
    return tuple(items)


def run_localization(args: argparse.Namespace) -> int:
    from mace_engine.bench.localization import COLUMNS, run_localization_bench

    data = run_localization_bench(args.data, mapping_config(args), args.experts, args.figure,
                                  tuple(v.strip() for v in args.variants.split(",") if v.strip()), keep_maps=args.keep_maps,
                                  fallback=args.fallback, from_maps=args.from_maps)
    from mace_engine.bench.paired import COLUMNS as PAIRED_COLUMNS

    print(write_report(data, COLUMNS, args.json, args.markdown,
                       f"Localization: {args.data} ({data['iterations']} iterations of {data['batch']} cells, "
                       f"width {data['width']}, K = {data['experts']}, {_seeds_text(data['rows'])})",
                       sections=(("Query by query (paired)", data["paired"], PAIRED_COLUMNS),)))
    return 0


def run_paired(args: argparse.Namespace) -> int:
    from mace_engine.bench.paired import COLUMNS, NOTE, paired_from_benches
    from mace_engine.errors import MaceError

    results = []
    for path in args.results:
        try:
            results.append((str(path), json.loads(path.read_text())))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise MaceError(f"{path}: cannot read it as JSON ({e})") from e
    pairs = None
    if args.pairs is not None:
        pairs = [tuple(n.strip() for n in p.split(":")) for p in args.pairs.split(",") if p.strip()]
        if not pairs or any(len(p) != 2 or not all(p) for p in pairs):
            raise MaceError(f"--pairs: expected 'A:B,...' (row names), got {args.pairs!r}")
    rows = paired_from_benches(results, pairs)
    sources = [src for src, _ in results]
    if not rows:
        raise MaceError(f"{', '.join(sources)}: none of the default pairs' rows are in it; name them with --pairs A:B")
    out = {"benchmark": "paired", "sources": sources, "rows": rows, "notes": [NOTE]}
    print(write_report(out, COLUMNS, args.json, args.markdown, f"Query by query: {', '.join(sources)}"))
    return 0


def _seeds_text(rows: list[dict]) -> str:
    """The maps' training seeds, for the table's title: the data folder's name may carry the render's seed."""
    seeds = sorted({"not recorded" if r["seed"] is None else str(r["seed"]) for r in rows})
    return f"training seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)}"


def run_splat(args: argparse.Namespace) -> int:
    from mace_engine.bench.splat_speed import COLUMNS, run_splat_bench

    data = run_splat_bench(args.map, args.data, args.minutes, args.views, figure=args.figure)
    print(write_report(data, COLUMNS, args.json, args.markdown, f"Splats: head vs per-scene 3DGS, {args.minutes} min"))
    return 0
