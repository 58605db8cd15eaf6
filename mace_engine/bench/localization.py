"""``mace bench localization DATA``: the paper's table in one run on one machine: ACE (1 expert), Poker
(the MACE map's K experts, all run, most inliers win), MACE, MACE + fallback (the same map; the other experts, in the gate's
order, try the images the routed expert does not localize until one does), MACE w/o gate memory (where the MACE
map's gate has one: the same map, routing on the MLP alone), MACE w/o ALF-LB, MACE w/o decoder, plus a
figure (training cameras top-down coloured by the expert the gate routes them to; expert usage on the
queries with and without balancing)."""
from __future__ import annotations

import dataclasses
import platform
import tempfile
from pathlib import Path

import numpy as np
import torch

from mace_engine.bench import LOCALIZATION_VARIANTS
from mace_engine.bench.paired import NOTE as PAIRED_NOTE
from mace_engine.bench.paired import paired_rows
from mace_engine.data import Capture, load_capture
from mace_engine.encoders import make_encoder
from mace_engine.encoders.registry import encoder_from_info
from mace_engine.errors import MaceError
from mace_engine.localize.evaluate import evaluate_many
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.refine import RefineConfig
from mace_engine.model.gate import memory_summary, without_memory
from mace_engine.model.mapfile import SceneMap, load_map
from mace_engine.precision import precision_name
from mace_engine.train.balance import BalanceConfig
from mace_engine.train.buffer import to_tensor
from mace_engine.train.mapping import MapConfig, build_map
from mace_engine.train.partition import nearest_camera

COLUMNS = ["method", "experts", "map_mb", "active_mb", "mapping_s", "latency_ms_median", "median_t_cm", "median_r_deg",
           "pct_10cm_5deg", "pct_25cm_2deg", "pct_localized", "pct_refined", "median_t_cm_unguarded", "median_r_deg_unguarded",
           "usage_max_over_min", "routing_accuracy", "experts_run_mean"]

UNREFINED = ("ACE", "MACE", "Poker")  # rows also run without the keypoint refinement
#: The "MACE + fallback" row's experts after the routed one (None: all the others, in the gate's order, until
#: one localizes). On the default town the runner-up alone missed a query that the third expert localizes.
FALLBACK: int | None = None


def active_mb(m: SceneMap, experts_run: float) -> float:
    """Weights touched per query: the experts run (fp16, as stored; a mean over the queries where it varies)
    plus the gate (its tensors at their own width: float32, a memory in fp16)."""
    gate = sum(v.numel() * v.element_size() for k, v in m.gate["state_dict"].items() if k != "bias_K") if m.gate else 0
    return (experts_run * m.expert_bytes() + gate) / 1e6


def routing_accuracy(loc: Localizer, m: SceneMap, capture: Capture, frames_result: list[dict]) -> float | None:
    """Share of queries routed to the expert of the region holding their nearest mapping camera, or to one
    that localizes them with at least as many inliers."""
    if len(m.experts) < 2:
        return None
    from mace_engine.data.images import load_frame_image

    cams = m.scene["mapping_cameras"]
    pos = np.array([np.array(c["c2w"])[:3, 3] for c in cams])
    labels = np.array([c["cluster"] for c in cams])
    ok = 0
    tests = capture.split("test")
    near_Q, _ = nearest_camera(pos, np.array([f.c2w_44[:3, 3] for f in tests]).reshape(-1, 3))
    for f, row, i in zip(tests, frames_result, near_Q):
        want = int(labels[i])
        if row["expert"] == want:
            ok += 1
            continue
        image, K = load_frame_image(f, m.short_side)
        alt = loc.solve(image, K, loc.encoder(to_tensor(image)[None])[0], want)
        ok += int(row["inliers"] >= alt.inliers)
    return ok / len(tests)


def _usage_ratio(frames: list[dict], K: int) -> float:
    u = np.bincount([f["expert"] for f in frames], minlength=K)
    return float(u.max() / max(u.min(), 1)) if K > 1 else 1.0


def _row(label: str, loc: Localizer, m: SceneMap, map_mb: float, res: dict, capture: Capture, gate_scored: bool) -> dict:
    """One table row; ``gate_scored``: the row whose routing accuracy measures the gate."""
    s = res["summary"]
    K = len(m.experts)
    run_mean = float(np.mean([f["experts_run"] for f in res["frames"]]))
    lm = m.landmarks
    return {"method": label, "experts": K, "map_mb": map_mb, "experts_run_mean": run_mean,
            "landmarks_mb": 0.0 if lm is None else sum(getattr(lm, k).nbytes for k in lm.to_dict()) / 1e6,
            "pct_refined": 100.0 * float(np.mean([bool(f.get("refinement") and f["refinement"]["refined"])
                                                  for f in res["frames"]])),
            "active_mb": active_mb(m, run_mean), "mapping_s": m.stats["mapping_s"],
            "seed": m.map_config.get("seed"),  # the map's training seed (--from-maps may mix maps)
            **{k: s[k] for k in ("latency_ms_median", "median_t_cm", "median_r_deg", "pct_10cm_5deg", "pct_25cm_2deg",
                                 "pct_localized", "median_t_cm_unguarded", "median_r_deg_unguarded")},
            "usage_max_over_min": _usage_ratio(res["frames"], K),
            "routing_accuracy": routing_accuracy(loc, m, capture, res["frames"]) if gate_scored else None,
            "cluster_sizes": m.stats["cluster_sizes"], "expert_frames": m.stats.get("expert_frames"),
            "train_routing": m.stats.get("routing")}


def evaluate_maps(maps: dict[str, SceneMap], map_mb: dict[str, float], capture: Capture, encoder,
                  refine_ablation: bool = True, fallback: int | None = FALLBACK) -> tuple[list[dict], dict]:
    """The table's rows (and ``evaluate_many``'s results per row) for the built maps: each map gated, plus
    Poker and MACE + fallback (``fallback`` experts after the routed one; None: all) on the MACE map, plus
    (``refine_ablation``) the rows of ``UNREFINED`` without the keypoint refinement."""
    runs = {}  # label -> (map name, routing, fallback, keypoint refinement)
    maps, map_mb = _with_memoryless_gate(maps, map_mb)
    for name, m in maps.items():
        runs[name] = (name, "gate", 0, True)
        if name == "MACE" and len(m.experts) > 1:
            runs["Poker"] = (name, "all", 0, True)
            runs["MACE + fallback"] = (name, "gate", len(m.experts) - 1 if fallback is None else fallback, True)
    if refine_ablation:  # the paper's rows, without the refinement, on the same maps
        for label, (name, routing, fb, _) in list(runs.items()):  # fb: the row's, not the parameter
            if label in UNREFINED and maps[name].landmarks is not None:
                runs[f"{label} w/o refinement"] = (name, routing, fb, False)
    locs = {label: Localizer(maps[name], encoder, routing=routing, fallback=fb, refine=RefineConfig(enabled=refine))
            for label, (name, routing, fb, refine) in runs.items()}
    results = evaluate_many(locs, capture, "test")
    rows = [_row(label, locs[label], maps[name], map_mb[name], results[label], capture,
                 gate_scored=routing == "gate" and not fb)
            for label, (name, routing, fb, _) in runs.items()]
    return rows, results


MEMORYLESS = "MACE w/o gate memory"


def _with_memoryless_gate(maps: dict[str, SceneMap], map_mb: dict[str, float]):
    """``maps`` plus, where the MACE map's gate has a retrieval memory (``--gate-knn``), the same map with the
    memory dropped (``MEMORYLESS``): the two rows then differ in routing alone, experts and MLP the same."""
    m = maps.get("MACE")
    if m is None or m.gate is None or memory_summary(m.gate["state_dict"]) is None:
        return maps, map_mb
    bare = dataclasses.replace(m, gate={**m.gate, "state_dict": without_memory(m.gate["state_dict"])}, digest=None)
    return {**maps, MEMORYLESS: bare}, {**map_mb, MEMORYLESS: map_mb["MACE"]}


def map_file_name(variant: str) -> str:
    """The file a variant's map is kept in (``--keep-maps``, ``--from-maps``): ``MACE_wo_ALF-LB.mace``, ..."""
    return f"{variant.replace(' ', '_').replace('/', '')}.mace"


def run_localization_bench(data: Path, cfg: MapConfig, experts: int, figure: Path | None = None,
                           variants: tuple[str, ...] = LOCALIZATION_VARIANTS, keep_maps: Path | None = None,
                           refine_ablation: bool = True, fallback: int | None = FALLBACK,
                           from_maps: Path | None = None) -> dict:
    """``keep_maps``: a folder to keep the map files in (``ACE.mace``, ``MACE.mace``, ...); ``from_maps``: a
    folder an earlier run kept them in, evaluated instead of mapping again (their mapping_s is the earlier
    run's). ``refine_ablation``: also the rows of ``UNREFINED`` without the keypoint refinement (same maps).
    ``fallback``: the MACE + fallback row's experts after the routed one (None: all the others)."""
    unknown = [v for v in variants if v not in LOCALIZATION_VARIANTS]
    if unknown or not variants:
        raise MaceError(f"unknown localization variant(s) {unknown}; choose from {', '.join(LOCALIZATION_VARIANTS)}")
    if fallback is not None and fallback < 0:
        raise MaceError(f"--fallback must be >= 0 experts, got {fallback}")
    if from_maps is not None:
        missing = [str(from_maps / map_file_name(v)) for v in variants if not (from_maps / map_file_name(v)).is_file()]
        if missing:
            raise MaceError(f"--from-maps: no map file {', '.join(missing)} (kept by --keep-maps)")
    if keep_maps is not None:
        keep_maps.mkdir(parents=True, exist_ok=True)
    capture = load_capture(data)
    configs = {"ACE": dataclasses.replace(cfg, experts=1),
               "MACE": dataclasses.replace(cfg, experts=experts),
               "MACE w/o ALF-LB": dataclasses.replace(cfg, experts=experts, balance=BalanceConfig(enabled=False)),
               "MACE w/o decoder": dataclasses.replace(cfg, experts=experts, decoder_centres=1)}
    maps, map_mb = {}, {}
    for name in variants:  # every map first: their localizers then run interleaved (evaluate_many)
        with tempfile.TemporaryDirectory() as tmp:
            path = (from_maps or keep_maps or Path(tmp)) / map_file_name(name)
            if from_maps is None:
                build_map(capture, configs[name], path)
            maps[name] = load_map(path)  # the file as saved (fp16 experts): what a user localizes with
            map_mb[name] = path.stat().st_size / 1e6
    if from_maps is None:
        encoder = make_encoder(cfg.encoder)
    else:  # the maps' own settings, not the command line's
        first = next(iter(maps.values()))
        mc = first.config["map"]
        encoder = encoder_from_info(first.encoder)
        cfg = dataclasses.replace(cfg, width=mc["width"], train=dataclasses.replace(
            cfg.train, iterations=mc["train"]["iterations"], batch=mc["train"]["batch"], bf16=mc["train"]["bf16"]))
        experts = len(maps["MACE"].experts) if "MACE" in maps else experts
    rows, results = evaluate_maps(maps, map_mb, capture, encoder, refine_ablation, fallback)
    frames = {k: v["frames"] for k, v in results.items()}
    if figure is not None and "MACE" in maps:
        plot_routing(maps["MACE"], results["MACE"], results.get("MACE w/o ALF-LB"), capture, figure)
    return {"benchmark": "localization", "data": str(data), "machine": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(), "iterations": cfg.train.iterations, "batch": cfg.train.batch,
            "width": cfg.width, **_gate_settings(maps),
            "precision": precision_name(cfg.train.bf16), "experts": experts,
            "short_side": next(iter(maps.values())).short_side, "rows": rows,
            "paired": paired_rows(frames), "frames": frames,
            "notes": ["Poker runs the MACE map's experts (same weights, all of them) and keeps the most inliers",
                      "latency: every map is built first, then each query is localized by every row in turn "
                      "(order rotating), so the latencies share the machine's state",
                      "MACE + fallback: the same map and gate; when the routed expert does not localize a query, "
                      + ("the others try it in the gate's order until one does" if fallback is None else
                         f"the next {fallback} in the gate's order try it until one does (most inliers win)"),
                      "active_mb: weights used per query (experts as stored, fp16, plus the gate; "
                      "experts_run_mean of them)",
                      "usage_max_over_min: queries routed to the busiest / the least used expert",
                      "*_unguarded: medians over RANSAC's poses before the not-localized guard (over the refined "
                      "poses where the keypoint refinement held)",
                      "every row refines its expert's pose on the map's landmarks (localize.refine) unless it says "
                      "'w/o refinement': those are the same maps and routing with the experts' PnP poses only",
                      PAIRED_NOTE]
            + ([f"maps from {from_maps} (mapping_s and precision: the run that built them)"] if from_maps else [])}


def _gate_settings(maps: dict[str, SceneMap]) -> dict:
    """The MACE map's gate as built and as it holds its memory: its training steps (None: no MACE map in the run,
    or a map from before they were recorded), nearest samples voting (0: no memory, or no MACE map) and the
    vote's power (None without a memory; 1 for the first memories, which did not record one)."""
    m = maps.get("MACE")
    mem = memory_summary(m.gate["state_dict"]) if m is not None and m.gate is not None else None
    return {"gate_iterations": None if m is None else m.map_config.get("gate", {}).get("iterations"),
            "gate_knn": mem["knn"] if mem else 0, "gate_vote_power": mem["vote_power"] if mem else None}


def plot_routing(m: SceneMap, mace_res: dict, nobal_res: dict, capture: Capture, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mace_engine.atomic import atomic_file

    cams = m.scene["mapping_cameras"]
    pos = np.array([np.array(c["c2w"])[:3, 3] for c in cams])
    routed = np.array([c["expert"] for c in cams])
    K = len(m.experts)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2.2, 1]})
    cmap = plt.get_cmap("tab10")
    for k in range(K):
        sel = routed == k
        a.scatter(pos[sel, 0], pos[sel, 1], s=6, color=cmap(k), label=f"expert {k} ({sel.sum()})")
    q = np.array([f.c2w_44[:3, 3] for f in capture.split("test")])
    qe = np.array([f["expert"] for f in mace_res["frames"]])
    a.scatter(q[:, 0], q[:, 1], s=22, marker="x", c=[cmap(k) for k in qe], label="queries (routed)")
    a.set_aspect("equal")
    a.set_title("mapping cameras by routed expert (top view)")
    a.legend(fontsize=7, loc="best")
    width = 0.4
    pairs = [(mace_res, "with ALF-LB")] + ([(nobal_res, "without")] if nobal_res else [])
    for off, (res, lab) in zip((-width / 2, width / 2), pairs):
        u = np.bincount([f["expert"] for f in res["frames"]], minlength=K)
        b.bar(np.arange(K) + off, u / max(u.sum(), 1), width, label=lab)
    b.set_xticks(range(K))
    b.set_xlabel("expert")
    b.set_ylabel("share of queries")
    b.set_title("expert usage on the queries")
    b.legend()
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
