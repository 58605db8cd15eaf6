"""``mace info PATH``: summarise a dataset folder, a ``.mace`` map or a splat file."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from export.io import SUFFIXES as SPLAT_SUFFIXES
from export.io import read_splats
from mace_engine.cli.common import add_read_options, read_options
from mace_engine.data import load_capture
from mace_engine.data.summary import format_summary, summarize, unit_text
from mace_engine.errors import MaceError


def register(sub) -> None:
    p = sub.add_parser("info", help="summarise a dataset folder, a .mace map or a splat file",
                       description="Summarise a dataset (format, frames per split, image sizes, intrinsics, "
                                   "extent), a map file (encoder, experts, resolution, training, size) or a "
                                   "splat file (.ply .glb .gltf .usd[acz] .splat: count, bounds, SH degree, cameras).")
    p.add_argument("path", type=Path, help="dataset folder or .mace map")
    p.add_argument("--json", action="store_true",
                   help="print the loaded capture as JSON: format and frames (name, split, width, height, "
                        "K at the file's resolution, c2w camera-to-world in OpenCV axes)")
    p.add_argument("--cameras", action="store_true", help="with --json on a map: include its mapping cameras")
    add_read_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    path: Path = args.path
    if path.is_file() and path.suffix.lower() in SPLAT_SUFFIXES:
        return _splat_info(path, args.json)
    if path.is_file():
        return _map_info(path, args.json, args.cameras)
    if not path.is_dir():
        raise MaceError(f"{path}: not a dataset folder" + ("" if path.exists() else " (it does not exist)"))
    capture = load_capture(path, read_options(args), fmt=args.data_format, require_splits=())
    if args.json:
        print(json.dumps({"format": capture.format, "unit": capture.unit,
                          "frames": [f.to_json() for f in capture.frames]}))
    else:
        print(format_summary(summarize(capture)))
    return 0


def map_summary(path: Path, cameras: bool = False) -> dict:
    from mace_engine.model.mapfile import load_map

    m = load_map(path)
    h = m.experts[0]  # width and blocks: one config for every expert of a map
    per_expert = [e.cfg.n_centres for e in m.experts]
    cams = m.scene.get("mapping_cameras", [])
    pos = np.array([c["c2w"] for c in cams])[:, :3, 3] if cams else np.zeros((1, 3))
    return {"path": str(path), "file_mb": path.stat().st_size / 1e6, "encoder": m.encoder,
            "short_side": m.short_side, "experts": len(m.experts), "head_width": h.cfg.width,
            "head_blocks": h.cfg.blocks,
            # each expert decodes over its own region's camera centres (at most one per 4 cameras), so the
            # counts differ between experts; decoder_centres is the largest, the list gives every expert's
            "decoder_centres": max(per_expert), "decoder_centres_per_expert": per_expert,
            "expert_mb": m.expert_bytes() / 1e6, "gate": m.gate is not None,
            "gate_words": int(m.gate["state_dict"]["words_WC"].shape[0]) if m.gate and "words_WC" in m.gate["state_dict"] else 0,
            "gate_memory": _gate_memory(m.gate),
            "mapping_cameras": len(cams),
            "landmarks": 0 if m.landmarks is None else len(m.landmarks),
            "unit": m.scene.get("unit"), "camera_extent": (pos.max(0) - pos.min(0)).tolist(),
            "up": m.up,
            "mapping_s": m.stats.get("mapping_s"), "config": m.config,
            "digest_sha256": m.digest,  # checked on load; None: a map from before content digests
            **({"mapping_cameras_list": cams} if cameras else {})}


def _gate_memory(gate: dict | None) -> dict | None:
    """The gate's retrieval memory: samples, dimensions, neighbours voting, the vote's power (None: none)."""
    from mace_engine.model.gate import memory_summary  # torch: only where a map is read

    return memory_summary((gate or {}).get("state_dict", {}))


def _centres_text(per_expert: list[int]) -> str:
    """``50 decoder centre(s)``, or ``43 / 37 / 36 / 42 decoder centres`` where the experts differ."""
    if len(set(per_expert)) == 1:
        return f"{per_expert[0]} decoder centre(s)"
    return " / ".join(str(n) for n in per_expert) + " decoder centres"


def _gate_text(s: dict) -> str:
    if not s["gate"]:
        return "no"
    text = f"VLAD on {s['gate_words']} visual words" if s["gate_words"] else "per-channel mean and std"
    if s["gate_memory"]:
        mem = s["gate_memory"]
        text += f", memory of {mem['samples']} samples ({mem['dims']}-d), {mem['knn']} nearest vote (power {mem['vote_power']:g})"
    return text


def _map_info(path: Path, as_json: bool, cameras: bool = False) -> int:
    s = map_summary(path, cameras)
    if as_json:
        print(json.dumps(s))
        return 0
    ext = s["camera_extent"]
    print(f"map      {s['path']} ({s['file_mb']:.1f} MB)\n"
          f"encoder  {s['encoder']['spec']} ({s['encoder']['channels']}-d)\n"
          f"experts  {s['experts']} x head width {s['head_width']}, {s['head_blocks']} block(s), "
          f"{_centres_text(s['decoder_centres_per_expert'])}, {s['expert_mb']:.1f} MB each; gate: {_gate_text(s)}\n"
          f"refine   {s['landmarks']} landmarks" + (f" (keypoint refinement{_subpixel_text(s['config'])})\n"
                                                     if s["landmarks"] else " (no keypoint refinement)\n") +
          f"scene    {s['mapping_cameras']} mapping cameras spanning {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} "
          f"{unit_text(s['unit'])}, up {s['up']}; "
          f"working short side {s['short_side']} px\n"
          f"mapping  {s['mapping_s'] or 0:.0f} s{_training_line(s['config'])}\n"
          f"content  " + (f"SHA-256 {s['digest_sha256']} (checked)" if s["digest_sha256"]
                          else "no digest (a map from before them: not checked)"))
    return 0


def _subpixel_text(config: dict) -> str:
    """``, softargmax sub-pixel keypoints`` where the map's triangulation fitted its keypoints' peaks."""
    method = config.get("map", {}).get("triangulation", {}).get("subpixel", "none")
    return "" if method == "none" else f", {method} sub-pixel keypoints"


def _training_line(config: dict) -> str:
    """``, 6000 iterations in float32`` from a map's recorded config (older maps lack the precision), plus
    ``, experts from a shared start (50 %)`` for a MACE map whose experts started from one shared head."""
    map_config = config.get("map", {})
    train = map_config.get("train", {})
    if "iterations" not in train:
        return ""
    precision = {True: " in bf16", False: " in float32"}.get(train.get("bf16"), "")
    shared = map_config.get("shared_start", 0) if config.get("experts", 1) > 1 else 0
    start = f", experts from a shared start ({100 * shared:.0f} %)" if shared else ""
    return f", {train['iterations']} iterations{precision}{start}"


def _splat_info(path: Path, as_json: bool) -> int:
    splats, cameras = read_splats(path)
    s = {"path": str(path), "file_mb": path.stat().st_size / 1e6, **splats.summary(), "up": splats.meta.get("up"),
         "cameras": len(cameras), "cameras_localized": sum(c.localized for c in cameras)}
    if as_json:
        print(json.dumps(s))
        return 0
    lo, hi = np.array(s["bounds_min"]), np.array(s["bounds_max"])
    print(f"splats   {s['path']} ({s['file_mb']:.1f} MB)\n"
          f"count    {s['count']} Gaussians, SH degree {s['sh_degree']}, mean opacity {s['opacity_mean']:.2f}, "
          f"median scale {s['scale_median']:.3g}\n"
          f"bounds   {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} (engine world; up {s['up'] or 'unknown'})\n"
          f"cameras  {s['cameras']} ({s['cameras_localized']} localized)")
    return 0
