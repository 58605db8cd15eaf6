"""``mace localize scene.mace IMAGE... -o poses.json``: photos without ground truth."""
from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path

import numpy as np

from export.conventions import centred_intrinsics
from export.io import write_splats
from mace_engine.atomic import atomic_dir, atomic_file
from mace_engine.cli.common import add_fusion_options, add_polish_option, fusion_config, polish_config
from mace_engine.cli.evaluate import add_pnp_options, localizer_from_args
from mace_engine.data import Frame
from mace_engine.data.exif import exif_focal_px
from mace_engine.data.images import image_size, load_frame_image
from mace_engine.data.readers.textfiles import read_matrix
from mace_engine.errors import MaceError
from mace_engine.progress import Progress, emit
from mace_engine.splat.fusion import FusionConfig
from mace_engine.splat.merge import MERGED_FILE
from mace_engine.splat.photos import PHOTO_FUSION, load_head, merge_photo_files, photo_splats, polish_photo_merge
from mace_engine.splat.polish import PolishConfig
from mace_engine.splat.views import SplatView, ViewDepth


def register(sub) -> None:
    p = sub.add_parser("localize", help="localize photos with a map",
                       description="Localize photos; writes camera-to-world poses (OpenCV axes), inliers, status.")
    p.add_argument("map", type=Path)
    p.add_argument("images", type=Path, nargs="+")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--intrinsics", type=Path, help="3x3 K file (OpenCV convention, at the photos' resolution)")
    g.add_argument("--focal", type=float, help="focal length in pixels (principal point at the image centre)")
    # neither: each photo's EXIF focal length (see mace_engine/data/exif.py); a photo without it is an error
    p.add_argument("-o", "--out", type=Path, required=True, help="poses.json")
    p.add_argument("--splat-head", type=Path, metavar="HEAD",
                   help="also turn each localized photo into Gaussian splats (one per pixel, at its localized pose) "
                        "with the head `mace splat` trained: its output folder or gaussian_head.pt")
    p.add_argument("--splat-dir", type=Path, metavar="DIR",
                   help="where those PLYs go, one per photo plus merged.ply, all of them with overlaps merged "
                        "(default: OUT's name + _splats beside it, e.g. poses_splats/); replaced as a whole")
    p.add_argument("--merge-voxel-px", type=float, default=1.0, metavar="PX",
                   help="merged.ply keeps one Gaussian per voxel this many pixel widths wide at the photos' "
                        "median depth (as `mace splat` merges its views)")
    add_fusion_options(p, PHOTO_FUSION)
    add_polish_option(p, 0.0, "the localized photos", "; opt-in, as it takes minutes; needs --splat-head")
    add_pnp_options(p)
    p.set_defaults(func=run)


def intrinsics_for(path: Path, args: argparse.Namespace) -> tuple[np.ndarray, int, int]:
    w, h = image_size(path)
    if args.intrinsics:
        return read_matrix(args.intrinsics, (3, 3)), w, h
    if args.focal is not None:
        if args.focal <= 0:
            raise MaceError(f"--focal must be positive, got {args.focal}")
        f = args.focal
    else:
        found = exif_focal_px(path)
        if found is None:
            raise MaceError(f"{path}: no focal length in its EXIF; give --focal PIXELS or --intrinsics K.txt")
        f = found[0]
    return centred_intrinsics(f, w, h), w, h


def splat_dir_for(args: argparse.Namespace) -> Path:
    """The folder for the photos' PLYs: ``--splat-dir``, else ``<OUT stem>_splats`` beside OUT. Replaced as a
    whole, so a folder holding anything but PLYs (a `mace splat` output, the user's files) is refused."""
    d = args.splat_dir or args.out.with_name(f"{args.out.stem}_splats")
    if d.exists():
        if not d.is_dir():
            raise MaceError(f"{d}: exists and is not a folder; give --splat-dir")
        others = [p.name for p in d.iterdir() if p.suffix.lower() != ".ply"]
        if others:
            raise MaceError(f"{d}: holds files that are not photo splats ({', '.join(sorted(others)[:3])}); it would "
                            f"be replaced, so give another --splat-dir")
    return d


def run(args: argparse.Namespace) -> int:
    loc = localizer_from_args(args)
    head = load_head(args.splat_head, loc.encoder.channels) if args.splat_head else None
    splat_dir = splat_dir_for(args) if head is not None else None
    if head is not None and args.merge_voxel_px <= 0:
        raise MaceError(f"--merge-voxel-px must be positive, got {args.merge_voxel_px}")
    fusion = fusion_config(args)
    polish = polish_config(args)
    if polish.runs and head is None:
        raise MaceError("--polish-minutes polishes the photos' merged.ply: give --splat-head too")
    merged = {}
    with contextlib.ExitStack() as stack:  # the PLYs' folder replaces the old one only once every photo is done
        tmp = stack.enter_context(atomic_dir(splat_dir)) if splat_dir is not None else None
        rows, widths, depths, views = localize_all(loc, args, head, tmp, splat_dir, keep_depths=fusion.tolerance > 0,
                                                   keep_views=polish.runs)
        if widths:
            merged = write_merged(tmp, splat_dir, rows, widths, depths, splat_meta(loc), args, fusion, views, polish)
    with atomic_file(args.out, "w") as f:
        json.dump({"convention": "c2w camera-to-world, OpenCV camera axes (x right, y down, z forward); "
                                 "K in OpenCV pixel convention at the image file's resolution",
                   "up": loc.map.up,  # the map's world up axis: Blender stands the cameras upright by it
                   **merged, "frames": rows}, f, indent=1)
    n_ok = sum(r["localized"] for r in rows)
    said = f"{n_ok}/{len(rows)} localized; wrote {args.out}"
    if head is not None:
        said += f" and {sum('splats' in r for r in rows)} photo splats in {splat_dir}"
        said += f" ({merged['merged_gaussians']} Gaussians in {MERGED_FILE}{_polished(merged)})" if merged else ""
    print(said)
    return 0


def splat_meta(loc) -> dict:
    """What the photos' splat files record of the map's world: its unit and up axis (where known)."""
    return {k: v for k, v in {"unit": loc.map.scene.get("unit"), "up": loc.map.up}.items() if v}


def write_merged(tmp: Path, splat_dir: Path, rows: list[dict], widths: list[float], depths: list[ViewDepth],
                 meta: dict, args: argparse.Namespace, fusion: FusionConfig, views: list[SplatView] = (),
                 polish: PolishConfig = PolishConfig(minutes=0.0)) -> dict:
    """merged.ply from the photos' PLYs just written to ``tmp`` (``widths``: their pixel widths at their median
    depths; ``depths``: their cameras and depths when fusing, else empty; ``views``: the photos, to polish
    the merge against; all in the files' order); the poses.json keys that name it."""
    voxel = args.merge_voxel_px * float(np.median(widths))
    files = [tmp / Path(r["splats"]).name for r in rows if "splats" in r]
    s = merge_photo_files(files, voxel, meta, views=depths or None, fusion=fusion)
    s, polished = polish_photo_merge(s, list(views), polish)
    write_splats(tmp / MERGED_FILE, s)
    rel = os.path.relpath(splat_dir / MERGED_FILE, args.out.parent).replace(os.sep, "/")
    return {"merged_splats": rel, "merged_gaussians": len(s.opacities_N), "merge_voxel": voxel,
            "fuse_tolerance": fusion.tolerance, "polish": polished}


def _polished(merged: dict) -> str:
    p = merged["polish"]
    if not p["steps"]:
        return ""
    return (f", polished {p['steps']} steps in {p['s']:.0f} s: {p['psnr_before']:.2f} -> {p['psnr_after']:.2f} dB "
            f"at the photos")


def localize_all(loc, args: argparse.Namespace, head, tmp: Path | None, splat_dir: Path | None,
                 keep_depths: bool = False, keep_views: bool = False):
    """One poses.json row per photo; with a head, each localized photo's splats written into ``tmp`` (the
    folder that becomes ``splat_dir``), its row naming the file relative to OUT's folder, and each one's pixel
    width at its median depth (world units), with ``keep_depths`` (to fuse them) its camera and depth, and
    with ``keep_views`` (to polish the merge) the photo as a view, in the order of the files. Returns
    ``(rows, widths, depths, views)``. Depths and views only when needed: a depth map is 0.35 MB a photo at
    360x240, a view about 2 MB."""
    meta = splat_meta(loc)
    rows, widths, depths, views = [], [], [], []
    used = {Path(MERGED_FILE).stem}  # a photo named merged.jpg gets merged_2.ply
    with Progress("localize", len(args.images)) as bar:
        for i, path in enumerate(args.images):
            K, w, h = intrinsics_for(path, args)
            frame = Frame(path.name, "test", path, w, h, K, np.eye(4))
            image, K_work = load_frame_image(frame, loc.map.short_side)
            res = loc.localize(image, K_work)
            row = {"image": str(path), "name": path.name, "status": "localized" if res.pnp.localized else "not localized",
                   **res.to_dict(), "K": K.tolist(), "width": w, "height": h}
            if head is not None and res.pnp.localized:
                name = unique_name(path.stem, used)
                splats, view = photo_splats(head, loc, frame, res.pnp.c2w_44, res.expert, meta, res.feats_Chw)
                write_splats(tmp / f"{name}.ply", splats)
                widths.append(view.pixel_width())
                if keep_depths:
                    depths.append(view.depth_view())
                if keep_views:
                    views.append(view)
                row["splats"] = os.path.relpath(splat_dir / f"{name}.ply", args.out.parent).replace(os.sep, "/")
            rows.append(row)
            emit("result", **{k: row[k] for k in ("name", "status", "inliers", "expert")})
            bar.update_to(i + 1)
    return rows, widths, depths, views


def unique_name(stem: str, used: set[str]) -> str:
    """``stem``, or ``stem_2``, ``stem_3``... when photos from different folders share a name."""
    name, n = stem, 1
    while name in used:
        n += 1
        name = f"{stem}_{n}"
    used.add(name)
    return name
