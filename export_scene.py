"""Headless pipeline: localize photos -> cameras + splats in a Blender scene -> PLY / GLB / USD(Z) [+ .blend].

    blender -b -P export_scene.py -- --map scene.mace --images DIR --splats S.ply --out OUT \\
        --formats ply,glb,usdz [--blend OUT/scene.blend] [--focal F | --intrinsics K.txt] \\
        [--splat-head SPLAT_DIR [--photo-splats each | --polish-minutes M]]
    python export_scene.py ...          (the same, where bpy is the installed module)

Photos: the engine's types (.bmp .jpeg .jpg .png .tif .tiff .webp); without --focal / --intrinsics each
photo's EXIF focal length gives K. --splat-head (the folder `mace splat` wrote) also turns each localized photo
into Gaussian splats (one per pixel, at its localized pose), which join the scene and the exports: one object
with the overlaps merged (``--photo-splats each``: one object per photo), optimised against the photos for M
minutes with ``--polish-minutes M`` (default 0: as merged). Uses the
add-on's own code paths (mace_blender, export/). The engine (torch) runs as a subprocess: --engine-python,
else $MACE_ENGINE_PYTHON, else this repository's .venv, else this Python.
The scene: run on Blender's startup file (no .blend opened), it starts empty (no default cube, light,
camera); run on a .blend (``blender -b mine.blend -P export_scene.py -- ...``), the cameras and splats are
added to it. The capture stands upright under a "MACE World" empty, as in the panel (``--no-upright``: in the
engine's world); the exported files are the same either way.
Exit code 0 on success; otherwise 1 and one line on stderr saying why.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="export_scene.py", description=__doc__.splitlines()[0])
    p.add_argument("--map", help=".mace map (with --images)")
    p.add_argument("--images", help="folder of query photos to localize")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--focal", type=float, help="focal length of the photos in pixels (neither: each photo's EXIF)")
    g.add_argument("--intrinsics", help="3x3 K file (OpenCV convention)")
    p.add_argument("--splats", help="splat file to import (.ply .glb .gltf .usd[acz] .splat)")
    p.add_argument("--splat-head", help="also turn each localized photo into splats with this Gaussian head "
                                        "(`mace splat`'s output folder or gaussian_head.pt; with --map)")
    p.add_argument("--photo-splats", choices=("merged", "each"), default="merged",
                   help="with --splat-head: the photos' splats as one object with overlaps merged (merged.ply), or "
                        "one object per photo (default: merged)")
    p.add_argument("--polish-minutes", type=float, default=0.0, metavar="M",
                   help="with --splat-head: optimise the photos' merged splats against the photos at their "
                        "localized poses for M minutes (`mace localize --polish-minutes`; default 0: as merged)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--formats", default="ply,glb,usdz", help="comma-separated: ply,glb,gltf,usda,usdc,usdz")
    p.add_argument("--up", default="auto", help="engine world up axis for glTF/USD (auto, +z, -y, ...)")
    p.add_argument("--blend", help="also save the scene as this .blend")
    p.add_argument("--no-upright", dest="upright", action="store_false",
                   help="in the .blend, leave the capture's world as it is (default: an empty 'MACE World' "
                        "turns its up axis to Blender's +Z; the exported files are the same either way)")
    p.add_argument("--engine-python", default=None)
    return p.parse_args(argv)


def engine_python(arg: str | None) -> str:
    if arg:
        return arg
    if os.environ.get("MACE_ENGINE_PYTHON"):
        return os.environ["MACE_ENGINE_PYTHON"]
    venv = HERE / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def run(args: argparse.Namespace) -> str:
    import bpy

    from export.io import read_splats, write_splats
    from mace_blender import cameras_bpy, jobs, splats_bpy
    from mace_blender.operators import scene_cameras, scene_splats

    if args.polish_minutes and not (args.splat_head and args.photo_splats == "merged"):
        raise SystemExit("--polish-minutes polishes the photos' merged splats: give --splat-head (and not "
                         "--photo-splats each)")
    if not bpy.data.filepath:  # Blender's startup scene, not a .blend the user opened: no default cube in the output
        bpy.ops.wm.read_homefile(use_empty=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    notes = []
    if args.map or args.images:
        if not (args.map and args.images):
            raise SystemExit("--map and --images go together")
        if not Path(args.images).is_dir():
            raise SystemExit(f"{args.images}: not a folder")
        images = jobs.photos_in(args.images)
        if not images:
            raise SystemExit(f"{args.images}: no photos in it ({' / '.join(jobs.PHOTO_SUFFIXES)})")
        job, poses = jobs.start_localize(engine_python(args.engine_python), args.map, images, args.focal,
                                         args.intrinsics, str(out / "poses.json"),
                                         splat_head=str(Path(args.splat_head).resolve()) if args.splat_head else None,
                                         polish_minutes=args.polish_minutes)
        if job.wait() != "done":
            raise SystemExit(f"localization failed: {job.error()}")
        recs, paths, up = jobs.read_localized(poses)
        _, rejected = cameras_bpy.add_cameras(recs, "MACE queries", paths, up=up, upright=args.upright)
        notes.append(f"{len(recs) - len(rejected)}/{len(recs)} photos localized")
        splatted = jobs.photo_splats(poses)
        if splatted:
            merged = jobs.merged_photo_splats(poses) if args.photo_splats == "merged" else None
            splats_bpy.import_photo_splats(splatted, upright=args.upright, merged=merged)
            polished = jobs.photo_polish(poses) if merged else None
            notes.append(f"{len(splatted)} photos splatted" + (" (merged)" if merged else "")
                         + (f", {jobs.polish_line(polished)}" if polished else ""))
    elif args.splat_head:
        raise SystemExit("--splat-head needs --map and --images (it splats the localized photos)")
    if args.splats:
        s, cams = read_splats(args.splats)
        splats_bpy.import_splats(s, Path(args.splats).stem, cameras=cams, upright=args.upright)
        notes.append(f"{len(s)} Gaussians")
    s = scene_splats()
    if s is None:
        raise SystemExit("nothing to export: give --splats (or --splat-head)")
    cams = scene_cameras()
    for fmt in [f.strip().lower() for f in args.formats.split(",") if f.strip()]:
        write_splats(out / f"scene.{fmt}", s, cams, up=args.up)
    if args.blend:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.blend).resolve()))
    return "; ".join(notes + [f"wrote {args.formats} to {out}"])


def main(argv: list[str]) -> int:
    try:
        print(f"export_scene: {run(parse(argv))}")
        return 0
    except SystemExit as e:
        if e.code in (0, None) or isinstance(e.code, int):
            raise
        print(f"export_scene: error: {e.code}", file=sys.stderr)
        return 1
    except Exception as e:  # one line, not a traceback, for pipelines
        print(f"export_scene: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
