"""``mace bench core DATA...``: one expert (ACE recipe) with the position decoder (N centres) and without
(N = 1), beside the structure-based baseline, on the same splits, in one run."""
from __future__ import annotations

import dataclasses
import platform
import tempfile
from pathlib import Path

import torch

from mace_engine.data import load_capture
from mace_engine.encoders import make_encoder
from mace_engine.localize.evaluate import evaluate
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.structure_baseline import StructureConfig, evaluate_structure
from mace_engine.precision import precision_name
from mace_engine.train.mapping import MapConfig, build_map, n_decoder_centres

COLUMNS = ["dataset", "method", "median_t_cm", "median_r_deg", "pct_5cm_5deg", "pct_10cm_5deg", "pct_25cm_2deg",
           "pct_localized", "mapping_s", "latency_ms_median", "latency_ms_encoder_median", "latency_ms_head_median",
           "latency_ms_ransac_median", "map_mb"]
SUMMARY_KEYS = COLUMNS[2:10] + COLUMNS[10:13]


def _row(dataset: str, method: str, summary: dict, **extra) -> dict:
    return {"dataset": dataset, "method": method, **{k: summary.get(k) for k in SUMMARY_KEYS if k in summary}, **extra}


def run_core(datasets: list[Path], cfg: MapConfig, centres: tuple[int, ...] = (50, 1), structure: bool = True,
             keep_maps: Path | None = None) -> dict:
    """``keep_maps``: a folder to keep the maps in (``<dataset>_N<centres>.mace``), e.g. for ``mace splat``."""
    rows = []
    if keep_maps is not None:
        keep_maps.mkdir(parents=True, exist_ok=True)
    for root in datasets:
        capture = load_capture(root)
        name = root.name
        # Asked counts that resolve to the same decoder (N = 50 and 1 on a 7-photo capture) map once.
        n_train = len(capture.split("train"))
        asked: dict[int, list[int]] = {}
        for n in centres:
            asked.setdefault(n_decoder_centres(n_train, n), []).append(n)
        for group in asked.values():
            n = group[0]
            mcfg = dataclasses.replace(cfg, decoder_centres=n)
            with tempfile.TemporaryDirectory() as tmp:
                path = (keep_maps / f"{name}_N{n}.mace") if keep_maps else Path(tmp) / "scene.mace"
                m = build_map(capture, mcfg, path)
                map_mb = path.stat().st_size / 1e6
            loc = Localizer(m, make_encoder(cfg.encoder))
            s = evaluate(loc, capture, "test")["summary"]
            used = m.experts[0].cfg.n_centres  # fewer than asked on small captures (decoder_centres)
            label = f"ACE recipe, 1 expert, decoder N={used}"
            if group != [used]:
                label += f" (asked {' and '.join(map(str, group))})"
            rows.append(_row(name, label, s, mapping_s=m.stats["mapping_s"], map_mb=map_mb))
        if structure:
            r = evaluate_structure(capture, StructureConfig(short_side=cfg.buffer.short_side))
            rows.append(_row(name, "structure-based (SIFT + triangulation + PnP)", r["summary"], mapping_s=r["build_s"]))
    return {"benchmark": "core", "machine": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(), "iterations": cfg.train.iterations, "batch": cfg.train.batch,
            "width": cfg.width,
            "precision": precision_name(cfg.train.bf16), "buffer": cfg.buffer.size,
            "short_side": cfg.buffer.short_side, "rows": rows}
