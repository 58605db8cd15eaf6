"""``mace bench export``: write and read time of every splat format for N Gaussians, and the extra peak
memory of each write as a multiple of the raw arrays (each format in a fresh child process, peak RSS
reset before the write via /proc/self/clear_refs, so array creation does not count)."""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

FORMATS = ("ply", "glb", "usdc", "usdz", "splat")
TARGETS_S = {"ply": 1.0, "glb": 2.0, "usdc": 5.0}

_CHILD = r"""
import json, sys, time, numpy as np
from pathlib import Path
from export.io import read_splats, write_splats
from export.splats import SplatSet

def rss_kb(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])

n, fmt, out = int(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
rng = np.random.default_rng(0)
q = rng.normal(size=(n, 4)).astype(np.float32); q /= np.linalg.norm(q, axis=1, keepdims=True)
s = SplatSet(rng.normal(size=(n, 3)).astype(np.float32), q, rng.uniform(0.01, 0.5, (n, 3)).astype(np.float32),
             rng.uniform(0.01, 0.99, n).astype(np.float32), rng.normal(size=(n, 1, 3)).astype(np.float32))
raw = sum(a.nbytes for a in (s.positions_N3, s.rotations_N4, s.scales_N3, s.opacities_N, s.sh_NK3))
import export.gltf, export.usd, export.ply, pxr.Usd, plyfile  # imports outside the timing
base = rss_kb("VmRSS")
open("/proc/self/clear_refs", "w").write("5")
t = time.perf_counter(); write_splats(out, s, up="+z"); t_write = time.perf_counter() - t
peak = rss_kb("VmHWM")
t = time.perf_counter(); r, _ = read_splats(out); t_read = time.perf_counter() - t
print(json.dumps({"write_s": t_write, "read_s": t_read, "raw_mb": raw / 1e6, "file_mb": out.stat().st_size / 1e6,
                  "peak_extra_mb": max(peak - base, 0) / 1e3, "peak_over_raw": max(peak - base, 0) * 1e3 / raw}))
"""


def run_export_bench(n: int = 1_000_000, formats=FORMATS) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in formats:
            out = Path(tmp) / f"bench.{fmt}"
            r = subprocess.run([sys.executable, "-c", _CHILD, str(n), fmt, str(out)], capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"export bench {fmt}: {r.stderr[-2000:]}")
            row = {"format": fmt, "splats": n, **json.loads(r.stdout.strip().splitlines()[-1])}
            if fmt in TARGETS_S:
                row["target_write_s"] = TARGETS_S[fmt]
            rows.append(row)
    return {"rows": rows, "notes": [f"{n} Gaussians, SH degree 0, float32; peak_over_raw = extra peak RSS during "
                                    "the write / bytes of the raw arrays (target <= 3)"]}


COLUMNS = ["format", "splats", "write_s", "target_write_s", "read_s", "file_mb", "raw_mb", "peak_extra_mb", "peak_over_raw"]
