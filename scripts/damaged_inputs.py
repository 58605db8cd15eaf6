"""Seeded damage to every file the project reads, counting what each reader raises.

    python scripts/damaged_inputs.py [--trials N]

For each splat format (written by ``export``), for ``poses.json``, for a ``.mace`` map, for PNG and JPEG images and for the dataset layouts built from a
small capture (COLMAP text and binary, ``transforms.json``), N copies are cut short or have bytes (or JSON
values) overwritten, and each is read. A reader should return or raise its own error (``AssetError``,
``DatasetError``); any other exception is a defect, counted by type and listed with its last frame. The
dataset part needs ``../shared/data/strecha/fountain-P11`` (skipped without it). Results log, "Damaged inputs".
"""
from __future__ import annotations

import argparse
import collections
import json
import logging
import random
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from export.cameras import CameraRecord, read_poses_json  # noqa: E402
from export.errors import AssetError  # noqa: E402
from export.io import read_splats, write_splats  # noqa: E402
from export.splats import SplatSet  # noqa: E402
from export.usd_process import CRASHED  # noqa: E402
from mace_engine.errors import MaceError  # noqa: E402
from tests.damage import damaged_bytes  # noqa: E402  (the suite's recipe, one copy)

SPLAT_SUFFIXES = (".ply", ".glb", ".gltf", ".usda", ".usdc", ".usdz", ".splat")
ODD_VALUES = [None, "x", -1, 0, 1e300, [], {}, [1, 2], True, 10 ** 30, float("nan"), "../../etc/passwd"]


class Tally:
    def __init__(self):
        self.defects = collections.Counter()
        self.where: dict = {}
        self.slow: list[str] = []
        self.crashes: list[str] = []  # readers (USD) that crashed in their child process: contained, not defects

    def run(self, label: str, read, expected, trial: int | None = None) -> None:
        t0 = time.perf_counter()
        try:
            read()
        except expected as e:
            if CRASHED in str(e):
                self.crashes.append(f"{label} trial {trial}: {str(e).split(': ', 1)[1]}")
        except Exception as e:  # what this script is for: anything a reader should not raise
            key = (label, type(e).__name__)
            self.defects[key] += 1
            self.where.setdefault(key, traceback.format_exception(e)[-2].strip().splitlines()[0])
        if time.perf_counter() - t0 > 2.0:
            self.slow.append(f"{label}: {time.perf_counter() - t0:.1f} s")


def splat_files(work: Path, trials: int, tally: Tally) -> None:
    rng = np.random.default_rng(0)
    n = 40
    q = rng.normal(size=(n, 4))
    s = SplatSet(rng.normal(size=(n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True), rng.uniform(0.01, 0.5, (n, 3)),
                 rng.uniform(0.01, 0.99, n), rng.normal(size=(n, 4, 3)) * 0.5).checked()
    cam = CameraRecord("a.jpg", np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]]), 64, 48, np.eye(4), inliers=5)
    for suffix in SPLAT_SUFFIXES:
        good, bad = work / f"good{suffix}", work / f"bad{suffix}"
        write_splats(good, s, [] if suffix == ".splat" else [cam])
        data = good.read_bytes()
        for t in range(trials):
            bad.write_bytes(damaged_bytes(data, t))
            tally.run(suffix, lambda: read_splats(bad), AssetError, t)


def camera_files(work: Path, trials: int, tally: Tally) -> None:
    good = {"frames": [{"name": "a.png", "K": [[100.0, 0, 32], [0, 100, 24], [0, 0, 1]], "width": 64, "height": 48,
                        "c2w": np.eye(4).tolist(), "status": "localized", "inliers": 120, "expert": 1}]}
    path = work / "poses.json"
    text = json.dumps(good)
    for t in range(trials):
        r = random.Random(t)
        if t % 2:
            path.write_bytes(damaged_bytes(text.encode(), t))
        else:
            d = json.loads(text)
            key = r.choice(list(d["frames"][0]) + ["frame"])
            if key == "frame":
                d["frames"][0] = r.choice(ODD_VALUES)
            else:
                d["frames"][0][key] = r.choice(ODD_VALUES)
            path.write_text(json.dumps(d))
        tally.run("poses.json", lambda: read_poses_json(path), AssetError)


def map_files(work: Path, trials: int, tally: Tally) -> None:
    import torch

    from mace_engine.model.head import ExpertHead, HeadConfig
    from mace_engine.model.mapfile import SceneMap, content_digest, load_map, save_map

    torch.manual_seed(0)
    m = SceneMap(encoder={"spec": "xfeat", "channels": 64, "weights_sha256": "0" * 64}, short_side=240,
                 experts=[ExpertHead(HeadConfig(64, 32, 1, 3), torch.randn(3, 3))], scene={"unit": "m"})
    good, bad = work / "good.mace", work / "bad.mace"
    save_map(m, good)
    data, digest = good.read_bytes(), torch.load(good, weights_only=True)["digest"]
    intact = 0

    def read() -> None:
        nonlocal intact
        load_map(bad)
        if content_digest(torch.load(bad, weights_only=True)) != digest:
            raise AssertionError("a damaged map loaded with other content")
        intact += 1  # the damage missed the content (a zip CRC, the pickle's protocol byte)

    for t in range(trials):
        bad.write_bytes(damaged_bytes(data, t))
        tally.run(".mace", read, MaceError)
    print(f".mace: {intact} of {trials} damaged maps loaded, their content intact; the rest refused")


def image_files(work: Path, trials: int, tally: Tally) -> None:
    """A small PNG and JPEG (PIL-written), damaged, through the engine's header and pixel readers."""
    from PIL import Image

    from mace_engine.data.images import image_size, read_rgb
    from mace_engine.errors import DatasetError

    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    for suffix in (".png", ".jpg"):
        good, bad = work / f"good{suffix}", work / f"bad{suffix}"
        Image.fromarray(rgb).save(good)
        data = good.read_bytes()
        for t in range(trials):
            bad.write_bytes(damaged_bytes(data, t))
            tally.run(suffix, lambda: (image_size(bad), read_rgb(bad)), DatasetError, t)


def dataset_files(work: Path, trials: int, tally: Tally) -> None:
    from mace_engine.data import load_capture
    from mace_engine.data.options import ReadOptions
    from mace_engine.data.readers import colmap, transforms

    src_root = REPO.parent / "shared" / "data" / "strecha" / "fountain-P11"
    if not src_root.is_dir():
        logging.warning("no %s: the dataset part is skipped", src_root)
        return
    src = load_capture(src_root)

    def linked(root: Path, sub: str) -> Path:
        for f in src.frames:
            link = root / sub / f.name
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(f.image_path)
        return root

    layouts = {}
    for binary in (False, True):
        root = linked(work / f"colmap_{'bin' if binary else 'txt'}", "images")
        colmap.write(src, root / "sparse" / "0", binary=binary)
        layouts[root.name] = (root, sorted((root / "sparse" / "0").iterdir()))
    root = linked(work / "transforms", ".")
    transforms.write(src, root / "transforms.json")
    layouts["transforms"] = (root, [root / "transforms.json"])
    opts = ReadOptions(test_every=2)
    for name, (root, files) in layouts.items():
        originals = {p: p.read_bytes() for p in files}
        for t in range(trials):
            p = random.Random(t).choice(files)
            if name == "transforms" and t % 2:  # a JSON value of the wrong kind
                d = json.loads(originals[p])
                r = random.Random(t)
                target = d if r.random() < 0.3 else r.choice(d["frames"])
                target[r.choice(list(target) + ["fl_x", "w", "k1"])] = r.choice(ODD_VALUES)
                p.write_text(json.dumps(d))
            else:
                p.write_bytes(damaged_bytes(originals[p], t))
            tally.run(name, lambda: load_capture(root, opts), MaceError)
            p.write_bytes(originals[p])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=60, help="damaged copies per file kind (default 60)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("export").setLevel(logging.ERROR)
    warnings.simplefilter("ignore")  # PIL and USD warn about what they skip
    tally = Tally()
    work = Path(tempfile.mkdtemp(prefix="damaged_"))
    try:
        splat_files(work, args.trials, tally)
        camera_files(work, args.trials, tally)
        map_files(work, args.trials, tally)
        image_files(work, args.trials, tally)
        dataset_files(work, args.trials, tally)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{args.trials} damaged copies per file kind")
    for (label, kind), count in sorted(tally.defects.items()):
        print(f"DEFECT {label}: {count} x {kind} at {tally.where[(label, kind)]}")
    for line in tally.slow:
        print(f"slow   {line}")
    for line in tally.crashes:
        print(f"contained crash {line}")
    print(f"{sum(tally.defects.values())} defects")
    return 1 if tally.defects else 0


if __name__ == "__main__":
    sys.exit(main())
