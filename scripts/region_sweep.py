"""One region's expert of the default town, the cheap proxy for MACE's experts (3-8 min a run).

usage: python scripts/region_sweep.py CLUSTER ITERATIONS NOISE WIDTH ['{"min_std": S, "train": {...}, "save": PATH}']

Other keys: ``data`` (a folder of ``scripts/region_render.py``: one region rendered, with the town's k-means
labels; the buffer keeps the town's cells per frame; default the whole town's render), ``short`` (working short side in px; 480 upsamples the 240 px frames), ``overlap_m`` (also
train on other regions' frames within that many metres of this region's cameras), ``pnp`` (PnPConfig fields),
``cameras_per_centre`` (the position decoder's cap, one centre per that many cameras: ``mapping.CAMERAS_PER_CENTRE``),
``decoder_centres`` (MapConfig's; default 50), ``blocks`` (the head's residual blocks; default 1), ``buffer_size`` (cells of the whole town's buffer; default BufferConfig's 2M), ``augment`` (AugmentConfig
fields of the buffer, e.g. ``{"max_tilt_deg": 10}``), ``depth`` (true: also the median ratio of predicted to
rendered camera-frame depth per true-depth bin over the frames' cells, as ``scripts/depth_check.py``
computes it: the expert's depth bias), ``tri`` (TriangulationConfig fields, ``{}`` for its defaults: the
buffer's cells get triangulated depth targets; weigh them with ``{"train": {"loss": {"triangulation": W}}}``),
``dense`` (with ``tri``: targets for the cells without a keypoint's too, ``{"kind": "epipolar"}`` or ``{"kind":
"spread", "radius_px": 8}``, as ``scripts/dense_target_check.py`` makes them).

``train`` overrides TrainConfig fields, its ``loss`` LossConfig fields (``{"train": {"seed": 1, "loss":
{"depth_prior": 0}}}``: seed 1, ACE's loss without the depth prior); ``save`` writes the one-expert map;
``load`` evaluates such a map instead of training one (e.g. under other ``pnp`` settings; ``train_s`` is 0).

K-means the mapping cameras into 4 regions (as ``mace map --experts 4``), trains one expert on region
CLUSTER's buffer cells, and localizes every 8th of that region's mapping frames and the queries whose
nearest mapping camera lies in it. Prints one ``RESULT {json}`` line: % localized, % within 25 cm / 2 deg,
% within 50 cm / 5 deg, medians (cm / deg) of RANSAC's poses before the guard, median inlier ratio. The
buffer (2M cells, ~290 MB) is cached under ~/.cache/mace/region_sweep per texture threshold. docs/results/region_sweep_default.jsonl
holds the runs quoted in the results log (docs/results/LOG.md). Without ``min_std`` every cell is used (the pre-filter behaviour).
"""
import json, logging, sys, time
from dataclasses import replace
from pathlib import Path
import numpy as np, torch
from mace_engine.data import load_capture
from mace_engine.encoders import make_encoder
from mace_engine.train.augment import AugmentConfig
from mace_engine.train.buffer import BufferConfig, build_buffer, TrainingBuffer
from mace_engine.train.partition import nearest_camera, partition_cameras
from mace_engine.train.mapping import MapConfig, _train_expert, working_short_side
from mace_engine.train.trainer import TrainConfig
from mace_engine.train.loss import LossConfig
from mace_engine.model.mapfile import SceneMap
from mace_engine.localize.localizer import Localizer
from mace_engine.localize.pnp import PnPConfig
from mace_engine.localize.metrics import pose_errors
from mace_engine.data.images import load_frame_image
logging.basicConfig(level=logging.INFO, format="%(message)s")
extra = json.loads(sys.argv[5]) if len(sys.argv) > 5 else {}
TOWN = Path.home() / ".cache/mace/synth/default-seed0-v4"  # mace synth default (spec v4)
DATA = Path(extra["data"]).expanduser() if "data" in extra else TOWN
cap = load_capture(DATA)
frames = cap.split("train"); queries = cap.split("test")
pos = cap.camera_centers("train")
region = json.loads((DATA / "region.json").read_text()) if (DATA / "region.json").is_file() else None
if region:  # scripts/region_render.py's subset: the whole town's k-means labels, not a split of the subset
    labels = np.array([region["labels"][f.image_path.stem] for f in frames])
else:
    labels, _ = partition_cameras(pos, 4, 0)
enc = make_encoder("xfeat")
native = working_short_side(frames, 480)
# "short": working short side in px; above the frames' own (240) it upsamples them (bilinear)
short = int(extra.get("short", native))


min_std = float(extra.get("min_std", 0.0))
cache = Path.home() / ".cache/mace/region_sweep" / ("" if DATA == TOWN else DATA.name)
cache.mkdir(parents=True, exist_ok=True)
# On a subset, as many cells per mapping frame as the town's buffer has ("buffer_size" stays the town's)
town_share = len(frames) / region["town_mapping_frames"] if region else 1.0
size = round(int(extra.get("buffer_size", BufferConfig().size)) * town_share)
bufp = cache / ((f"buf_{min_std:g}.pt" if min_std else "buf.pt") if short == native else f"buf_{min_std:g}_{short}.pt")
if size != round(BufferConfig().size * town_share):
    bufp = bufp.with_name(f"{bufp.stem}_{size}.pt")
aug = extra.get("augment", {})
if aug:
    bufp = bufp.with_name(bufp.stem + "_" + "_".join(f"{k}{v:g}" for k, v in sorted(aug.items())) + ".pt")
tri = extra.get("tri")  # TriangulationConfig fields ({} for the defaults): cells get triangulated depth targets
if tri is not None:  # keyed on every field, so a changed default does not reuse a stale buffer
    from dataclasses import asdict
    from mace_engine.train.triangulate import TriangulationConfig
    tri_key = "_".join(f"{k}{v:g}" for k, v in sorted(asdict(TriangulationConfig(**tri)).items()))
    bufp = bufp.with_name(f"{bufp.stem}_tri_{tri_key}.pt")
dense = extra.get("dense")  # more targets for the cells without a keypoint's (scripts/dense_target_check.py)
if dense:
    bufp = bufp.with_name(bufp.stem + "_dense_" + "_".join(f"{k}{v}" for k, v in sorted(dense.items())) + ".pt")
if bufp.exists():
    buf = TrainingBuffer(**torch.load(bufp, weights_only=True))
else:
    points, ims = None, None
    if tri is not None:
        from mace_engine.train.buffer import load_images
        from mace_engine.train.triangulate import TriangulationConfig, triangulate_frames
        ims = load_images(frames, short)
        points = triangulate_frames([i for i, _, _ in ims], [K for _, K, _ in ims], np.stack([f.c2w_44 for f in frames]),
                                    TriangulationConfig(**tri))
        if dense:
            from dense_target_check import extra_targets
            points = extra_targets(dense, [i for i, _, _ in ims], [K for _, K, _ in ims],
                                   np.stack([f.c2w_44 for f in frames]), points)
    buf = build_buffer(enc, frames, replace(BufferConfig(), short_side=short, min_cell_std=min_std, size=size,
                                            augment=replace(AugmentConfig(), **aug)), seed=0, images=ims,
                       points_F=points)
    torch.save(buf.__dict__, bufp)
C = int(sys.argv[1]); its = int(sys.argv[2]); noise = float(sys.argv[3]); width = int(sys.argv[4])
train_extra = dict(extra.get("train", {}))
if "loss" in train_extra:  # {"loss": {"depth_max": 60}} -> LossConfig
    train_extra["loss"] = LossConfig(**train_extra["loss"])
cfg = MapConfig(width=width, train=TrainConfig(iterations=its, feature_noise=noise, **train_extra),
                buffer=replace(BufferConfig(), short_side=short),
                decoder_centres=int(extra.get("decoder_centres", MapConfig().decoder_centres)),
                blocks=int(extra.get("blocks", MapConfig().blocks)))
if "cameras_per_centre" in extra:
    import mace_engine.train.mapping as mapping
    mapping.CAMERAS_PER_CENTRE = int(extra["cameras_per_centre"])
ids = np.nonzero(labels == C)[0]
if extra.get("overlap_m"):  # also train on other regions' frames within overlap_m of this region's cameras
    d = nearest_camera(pos[ids], pos)[1]
    ids = np.nonzero((labels == C) | (d <= float(extra["overlap_m"])))[0]
    print("overlap", extra["overlap_m"], "m:", len(ids), "frames, region", int((labels == C).sum()))
t0 = time.perf_counter()
if extra.get("load"):  # a map this script saved: evaluate it again (other "pnp"), no training
    from mace_engine.model.mapfile import load_map
    m = load_map(Path(extra["load"]).expanduser())
else:
    head = _train_expert(enc, buf, pos, ids, cfg, its, {}, 0)
    m = SceneMap(encoder=enc.info.to_dict(), short_side=short, experts=[head],
                 config={"map": {"buffer": {"min_cell_std": min_std}}})
t_train = time.perf_counter() - t0
if extra.get("save") and not extra.get("load"):  # keep the one-expert map (e.g. for a per-cell error check against rendered depth)
    from mace_engine.model.mapfile import save_map
    save_map(m, Path(extra["save"]).expanduser())
loc = Localizer(m, enc, **({"pnp": PnPConfig(**extra["pnp"])} if "pnp" in extra else {}))
qpos = np.array([q.c2w_44[:3, 3] for q in queries])
near = labels[nearest_camera(pos, qpos)[0]]
def depth_ratios(fs, split):
    """Median predicted / true camera-frame depth per true-depth bin (m) over the frames' cells."""
    from depth_check import depth_bins, frame_cells  # scripts/ is on sys.path when this script runs
    z, _, _, ratio = (np.concatenate(p) for p in zip(*[frame_cells(loc, f, DATA, split) for f in fs]))
    return {label: round(float(np.median(ratio[s])), 3) for label, s in depth_bins(z)}


def run(fs, split, split_border=False):
    out = []
    for f in fs:
        im, K = load_frame_image(f, short)
        r = loc.localize(im, K)
        e = pose_errors(f.c2w_44, r.pnp.estimate_c2w_44) if r.pnp.estimate_c2w_44 is not None else (np.inf, np.inf)
        out.append((r.pnp.localized, e[0] * 100, e[1], r.pnp.inlier_ratio))
    a = np.array(out, dtype=float)
    ok = a[:, 0] > 0
    res = {"depth_ratio": depth_ratios(fs, split)} if extra.get("depth") else {}
    if split_border:  # queries within / beyond 10 m of another region's nearest camera: medians cm
        d = nearest_camera(pos[labels != C], np.array([f.c2w_44[:3, 3] for f in fs]))[1]
        res |= {"border_med_cm": float(np.median(a[d <= 10, 1])) if (d <= 10).any() else None,
                "inner_med_cm": float(np.median(a[d > 10, 1])) if (d > 10).any() else None,
                "n_border": int((d <= 10).sum())}
    return {**res, "n": len(a), "loc": 100 * ok.mean(), "in25": 100 * np.mean(ok & (a[:, 1] <= 25) & (a[:, 2] <= 2)),
            "in50": 100 * np.mean((a[:, 1] <= 50) & (a[:, 2] <= 5)),
            "med_cm": float(np.median(a[:, 1])), "med_deg": float(np.median(a[:, 2])), "ratio": float(np.median(a[:, 3]))}
mres = run([frames[i] for i in np.nonzero(labels == C)[0][::8]], "train")
qres = run([q for q, n in zip(queries, near) if n == C], "test", split_border=True)
print("RESULT", json.dumps({"C": C, "its": its, "noise": noise, "width": width, "extra": extra, "train_s": round(t_train),
                            "map": mres, "query": qres}))
