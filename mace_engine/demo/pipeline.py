"""The main job: synthetic scene -> ACE, MACE (and Poker) maps -> localized queries -> splats -> PLY / GLB /
USDZ -> a .blend built through the add-on's code -> report."""
from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.cameras import CameraRecord
from export.io import read_splats, write_splats
from mace_engine.atomic import atomic_file
from mace_engine.bench.localization import run_localization_bench
from mace_engine.bench.splat_speed import run_baseline
from mace_engine.data import load_capture
from mace_engine.demo.report import write_report
from mace_engine.encoders import encoder_from_info
from mace_engine.localize.localizer import Localizer
from mace_engine.model.mapfile import load_map
from mace_engine.precision import bf16_is_native, torch_cpu_capability
from mace_engine.splat.merge import MERGED_FILE
from mace_engine.splat.pipeline import SplatJob, evenly, mapping_views, run_splat
from mace_engine.splat.polish import PolishConfig
from mace_engine.splat.train import SplatConfig
from mace_engine.splat.views import make_view
from mace_engine.synth.generate import SynthConfig, generate
from mace_engine.train.mapping import MapConfig
from mace_engine.train.trainer import TrainConfig

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class DemoConfig:
    preset: str = "default"
    experts: int = 4
    iterations: int = TrainConfig().iterations
    splat_minutes: float = 10.0
    polish_minutes: float = PolishConfig().minutes  # merged.ply optimised as a whole after the head's merge
    baseline_minutes: float = 10.0  # per-scene 3DGS from the same points (the PSNR-vs-time figure); 0 skips it
    splat_views: int = 96
    seed: int = 0

    @classmethod
    def quick(cls) -> "DemoConfig":
        return cls(preset="tiny", experts=2, iterations=600, splat_minutes=1.0, polish_minutes=1.0,
                   baseline_minutes=1.0, splat_views=16)


def localized_cameras(frames_result: list[dict], capture) -> list[CameraRecord]:
    tests = {f.name: f for f in capture.split("test")}
    out = []
    for r in frames_result:
        f = tests[r["name"]]
        out.append(CameraRecord(Path(r["name"]).name, f.K_33, f.width, f.height,
                                np.array(r["c2w"]) if r["localized"] else None,
                                "localized" if r["localized"] else "not localized", r["inliers"], r["expert"]))
    return out


def build_blend(out: Path, map_path: Path, capture, splats_ply: Path) -> dict:
    """``export_scene.py`` (the add-on's code paths, real bpy) in its own process: localize the query
    photos, import cameras + splats, save the .blend."""
    test = capture.split("test")
    K_path = out / "blender" / "K.txt"
    K_path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(K_path, test[0].K_33)
    cmd = [sys.executable, str(REPO / "export_scene.py"), "--map", str(map_path), "--images",
           str(test[0].image_path.parent), "--intrinsics", str(K_path), "--splats", str(splats_ply), "--out",
           str(out / "blender"), "--formats", "glb", "--blend", str(out / "scene.blend"),
           "--engine-python", sys.executable]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    return {"ok": r.returncode == 0, "message": (r.stdout.strip() or r.stderr.strip()).splitlines()[-1:]}


def _write_json(path: Path, data: dict) -> None:
    with atomic_file(path, "w") as f:  # an interrupted run leaves the previous file intact
        json.dump(data, f, indent=1)


def run_demo(cfg: DemoConfig, out: Path) -> dict:
    t0 = time.time()
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    if not bf16_is_native():
        # The README's demo times were measured with native bf16 (AMX): say up front why this run is slower.
        hint = ("; `mace demo --iterations 1200` takes the full-size town through every stage in about an hour "
                "on 2 AVX2 cores once it is rendered, at coarser poses" if cfg.iterations > 1200 else "")
        log.warning("this CPU has no native bf16 (%s): the maps train in float32; expect mapping to take far "
                    "longer than the README's times (a training step: 76 ms in bf16 on 2 AMX cores, 0.95 s in "
                    "float32 on 2 AVX2 cores; `mace bench head-step` measures this machine)%s",
                    torch_cpu_capability(), hint)
    scene = generate(SynthConfig(preset=cfg.preset, seed=cfg.seed))
    capture = load_capture(scene)
    timings["scene_s"] = time.time() - t0
    mcfg = MapConfig()
    mcfg = dataclasses.replace(mcfg, seed=cfg.seed, train=dataclasses.replace(mcfg.train, iterations=cfg.iterations))
    maps_dir = out / "maps"
    maps_dir.mkdir(exist_ok=True)
    t = time.time()
    loc_table = run_localization_bench(scene, mcfg, cfg.experts, figure=out / "routing.png",
                                       variants=("ACE", "MACE"), keep_maps=maps_dir)
    timings["localization_s"] = time.time() - t
    _write_json(out / "localization.json", loc_table)
    mace_map = maps_dir / "MACE.mace"
    t = time.time()
    m = load_map(mace_map)
    splat_dir = out / "splats"
    job = SplatJob(train=SplatConfig(minutes=cfg.splat_minutes, seed=cfg.seed), max_views=cfg.splat_views,
                   polish=PolishConfig(minutes=cfg.polish_minutes, seed=cfg.seed))
    loc = Localizer(m, encoder_from_info(m.encoder))
    views = mapping_views(loc, capture, job.max_views)
    splat_metrics = run_splat(loc, capture, splat_dir, job, views=views)
    timings["splat_s"] = time.time() - t
    baseline = None
    if cfg.baseline_minutes > 0:
        t = time.time()
        tests = [make_view(loc, f) for f in evenly(capture.split("test"), job.eval_views)]
        row, history = run_baseline(views, evenly(views, job.eval_views), tests,
                                    SplatConfig(minutes=cfg.baseline_minutes, seed=cfg.seed))
        baseline = {"row": row, "history": history}
        timings["baseline_3dgs_s"] = time.time() - t
    t = time.time()
    cams = localized_cameras(loc_table["frames"]["MACE"], capture)
    merged, _ = read_splats(splat_dir / MERGED_FILE)
    assets = {}
    for fmt in ("ply", "glb", "usdz"):
        path = out / "assets" / f"scene.{fmt}"
        write_splats(path, merged, cams, up="auto")
        assets[fmt] = {"path": str(path), "mb": path.stat().st_size / 1e6}
    timings["export_s"] = time.time() - t
    t = time.time()
    blend = build_blend(out, mace_map, capture, splat_dir / MERGED_FILE)
    timings["blend_s"] = time.time() - t
    timings["total_s"] = time.time() - t0
    result = {"preset": cfg.preset, "config": dataclasses.asdict(cfg), "localization": loc_table["rows"],
              "splat": splat_metrics, "splat_baseline": baseline and baseline["row"], "assets": assets, "blend": blend,
              "timings": timings}
    _write_json(out / "demo.json", result)
    write_report(out, result, loc_table, capture, baseline_history=baseline and baseline["history"])
    return result
