"""A deterministic procedural town: districts, buildings, materials, props and camera trajectories.

World frame: Blender's, z up, metres; the town is centred on the origin. Cameras are stored as
camera-to-world matrices in OpenCV camera axes with an OpenCV-convention K. Everything is a plain
JSON-able dict so the bpy render script needs nothing from the engine.
"""
from __future__ import annotations

import math

import numpy as np

from mace_engine.synth.presets import DEFAULT_DENOISE_PREFILTER, Preset

SPEC_VERSION = 4
EYE_HEIGHT_M = 1.7
STYLES = ("oldtown", "downtown", "industrial", "residential", "park", "harbour")

# Per style: palette of façade colours (linear RGB), window colour, ground pattern.
PALETTES = {
    "oldtown": [(0.55, 0.25, 0.15), (0.70, 0.55, 0.35), (0.60, 0.35, 0.30), (0.80, 0.70, 0.50)],
    "downtown": [(0.30, 0.35, 0.45), (0.55, 0.60, 0.65), (0.20, 0.22, 0.25), (0.65, 0.65, 0.70)],
    "industrial": [(0.45, 0.45, 0.40), (0.60, 0.30, 0.10), (0.25, 0.35, 0.30), (0.70, 0.70, 0.65)],
    "residential": [(0.85, 0.80, 0.55), (0.60, 0.75, 0.80), (0.85, 0.60, 0.60), (0.70, 0.80, 0.60)],
    "park": [(0.35, 0.25, 0.15), (0.60, 0.60, 0.55)],
    "harbour": [(0.70, 0.15, 0.10), (0.10, 0.30, 0.60), (0.80, 0.60, 0.10), (0.20, 0.50, 0.30), (0.50, 0.50, 0.55)],
}
GROUND = {"oldtown": ("cobbles", (0.45, 0.42, 0.38), (0.25, 0.23, 0.20)),
          "downtown": ("checker", (0.55, 0.55, 0.55), (0.35, 0.35, 0.38)),
          "industrial": ("noise", (0.40, 0.38, 0.33), (0.20, 0.19, 0.17)),
          "residential": ("bricks", (0.60, 0.50, 0.40), (0.35, 0.30, 0.25)),
          "park": ("noise", (0.20, 0.45, 0.12), (0.10, 0.25, 0.05)),
          "harbour": ("stripes", (0.50, 0.50, 0.50), (0.30, 0.30, 0.30))}


def _color(rng: np.random.Generator, base) -> list[float]:
    return [float(np.clip(c * rng.uniform(0.8, 1.2), 0.02, 1.0)) for c in base]


def _facade_material(rng: np.random.Generator, style: str, index: int) -> dict:
    base = PALETTES[style][rng.integers(len(PALETTES[style]))]
    if style == "harbour":
        pattern = "stripes"
    elif style == "industrial":
        pattern = rng.choice(["stripes", "windows"])
    elif style == "oldtown":
        pattern = rng.choice(["bricks", "windows"])
    else:
        pattern = "windows"
    return {"name": f"{style}_{index}", "pattern": str(pattern), "color_a": _color(rng, base),
            "color_b": _color(rng, (0.08, 0.10, 0.14) if pattern == "windows" else np.array(base) * 0.5),
            "cell": [float(rng.uniform(1.5, 3.5)), float(rng.uniform(2.8, 3.6))],
            "gap": float(rng.uniform(0.25, 0.45)), "grime": float(rng.uniform(0.35, 0.6)),
            "scale": float(rng.uniform(0.5, 2.0)), "seed": float(rng.uniform(0, 1000))}


def _lots(rng: np.random.Generator, style: str, x0: float, y0: float, size: float) -> list[dict]:
    """Buildings of one block ``[x0, x0 + size] x [y0, y0 + size]`` in the given style."""
    n, margin, hmin, hmax = {"oldtown": (3, 0.3, 6, 13), "downtown": (2, 1.0, 16, 42),
                             "industrial": (2, 1.5, 5, 9), "residential": (3, 2.0, 4, 8),
                             "harbour": (3, 1.2, 2.6, 7.8)}[style]
    cell = size / n
    out = []
    for i in range(n):
        for j in range(n):
            if style == "residential" and rng.random() < 0.15:
                continue
            cx, cy = x0 + (i + 0.5) * cell, y0 + (j + 0.5) * cell
            sx = cell - 2 * margin * rng.uniform(0.7, 1.3)
            sy = cell - 2 * margin * rng.uniform(0.7, 1.3)
            h = float(rng.uniform(hmin, hmax))
            if style == "harbour":  # stacked containers
                h = 2.6 * int(rng.integers(1, 4))
            out.append({"center": [cx, cy, h / 2], "size": [sx, sy, h], "yaw": float(rng.normal(0, 0.03))})
    return out


N_SIGN_MATERIALS = 16


def _sign_materials(rng: np.random.Generator) -> list[dict]:
    """Saturated, high-contrast posters and shop signs: unique landmarks that break the repetition."""
    out = []
    for k in range(N_SIGN_MATERIALS):
        a, b = rng.uniform(0.05, 1.0, 3), rng.uniform(0.0, 0.4, 3)
        out.append({"name": f"sign_{k}", "pattern": str(rng.choice(["checker", "stripes", "cobbles", "noise"])),
                    "color_a": a.tolist(), "color_b": b.tolist(), "cell": [float(rng.uniform(0.15, 0.5))] * 2,
                    "gap": 0.1, "grime": 0.2, "scale": float(rng.uniform(2.0, 6.0)), "seed": float(rng.uniform(0, 1000))})
    return out


def _signs(rng: np.random.Generator, b: dict) -> list[dict]:
    """2-5 thin boards on the façades of building ``b`` (axis-aligned boxes; yaw ignored, it is tiny)."""
    cx, cy, _ = b["center"]
    sx, sy, sz = b["size"]
    out = []
    for _ in range(int(rng.integers(2, 6))):
        face = int(rng.integers(4))
        w, h = float(rng.uniform(0.8, 3.0)), float(rng.uniform(0.5, 2.0))
        z = float(rng.uniform(0.8, max(1.0, min(sz - h, 5.0))))
        t = float(rng.uniform(-0.5, 0.5))
        if face < 2:  # faces normal to x
            x = cx + (sx / 2 + 0.04) * (1 if face == 0 else -1)
            y = cy + t * max(0.0, sy - w)
            center, size = [x, y, z + h / 2], [0.08, w, h]
        else:
            x = cx + t * max(0.0, sx - w)
            y = cy + (sy / 2 + 0.04) * (1 if face == 2 else -1)
            center, size = [x, y, z + h / 2], [w, 0.08, h]
        out.append({"center": center, "size": size, "material": f"sign_{int(rng.integers(N_SIGN_MATERIALS))}"})
    return out


def _trees(rng: np.random.Generator, x0: float, y0: float, size: float) -> list[dict]:
    trees = []
    for _ in range(int(rng.integers(7, 12))):
        x, y = x0 + rng.uniform(2, size - 2), y0 + rng.uniform(2, size - 2)
        trees.append({"position": [float(x), float(y), 0.0], "height": float(rng.uniform(4, 8)),
                      "crown": float(rng.uniform(1.5, 3.0))})
    return trees


def _street_lines(preset: Preset) -> tuple[np.ndarray, np.ndarray]:
    """x positions of the streets running along y, and y positions of the streets running along x."""
    W, H = preset.extent_m
    xs = -W / 2 + preset.street_m / 2 + preset.pitch_m * np.arange(preset.blocks[0] + 1)
    ys = -H / 2 + preset.street_m / 2 + preset.pitch_m * np.arange(preset.blocks[1] + 1)
    return xs, ys


def _serpentine(preset: Preset) -> np.ndarray:
    """Polyline (P, 2) along every street that runs along x, joined at alternating ends."""
    xs, ys = _street_lines(preset)
    pts = []
    for j, y in enumerate(ys):
        a, b = (xs[0], xs[-1]) if j % 2 == 0 else (xs[-1], xs[0])
        pts += [(a, y), (b, y)]
    return np.array(pts, dtype=np.float64)


def _truncate(poly_P2: np.ndarray, length_m: float | None) -> np.ndarray:
    """The first ``length_m`` metres of a polyline (all of it when None)."""
    if length_m is None:
        return poly_P2
    out, left = [poly_P2[0]], length_m
    for a, b in zip(poly_P2[:-1], poly_P2[1:]):
        seg = np.linalg.norm(b - a)
        if seg >= left:
            out.append(a + (b - a) * left / seg)
            break
        out.append(b)
        left -= seg
    return np.array(out)


def _sample_polyline(poly_P2: np.ndarray, n: int, offset_frac: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points evenly spaced by arc length (shifted by ``offset_frac`` of a spacing).
    Returns positions (n, 2), unit tangents (n, 2) and arc lengths (n,)."""
    seg = np.diff(poly_P2, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = (np.arange(n) + 0.5 + offset_frac) * cum[-1] / n
    s = np.clip(s, 0, cum[-1] - 1e-9)
    k = np.searchsorted(cum, s, side="right") - 1
    t = (s - cum[k]) / seg_len[k]
    pos = poly_P2[k] + t[:, None] * seg[k]
    return pos, seg[k] / seg_len[k, None], s


def look_c2w(position_3: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world (OpenCV axes) for a camera at ``position_3`` looking at heading ``yaw`` (radians,
    from +x towards +y) and ``pitch`` (radians, up positive); no roll."""
    fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, fwd, position_3
    return c2w


def intrinsics(preset: Preset) -> np.ndarray:
    """Pinhole K (OpenCV pixel convention: principal point at the image centre = (w - 1) / 2)."""
    f = 0.5 * preset.width / math.tan(math.radians(preset.hfov_deg) / 2)
    return np.array([[f, 0, (preset.width - 1) / 2], [0, f, (preset.height - 1) / 2], [0, 0, 1]])


def _trajectory(rng: np.random.Generator, preset: Preset, n: int, split: str) -> list[dict]:
    """Walk the street serpentine twice, like a car with two side cameras: once looking 35 degrees to
    the left of the direction of travel, once 35 degrees to the right, so consecutive frames overlap
    (ACE learns depth from that overlap). Queries walk 1.2 m to the side, lower, at positions between
    the mapping ones, looking 45 degrees to either side."""
    poly = _truncate(_serpentine(preset), preset.route_m)
    is_query = split == "test"
    K = intrinsics(preset)
    frames = []
    per_pass = [n - n // 2, n // 2]
    for side, count in zip((+1, -1), per_pass):
        pos, tan, _ = _sample_polyline(poly, count, 0.5 if is_query else 0.0)
        normal = np.stack([tan[:, 1], -tan[:, 0]], axis=1)  # right of the direction of travel
        if is_query:
            pos = pos + 1.2 * normal
        for i in range(count):
            heading = math.atan2(tan[i, 1], tan[i, 0])
            yaw = heading + side * math.radians(45 if is_query else 35) + rng.normal(0, 0.03)
            pitch = math.radians(8 if is_query else 5) + rng.normal(0, 0.02)
            height = (1.5 if is_query else EYE_HEIGHT_M) + rng.normal(0, 0.05)
            c2w = look_c2w(np.array([pos[i, 0], pos[i, 1], height]), yaw, pitch)
            frames.append({"name": f"{'query' if is_query else 'map'}_{len(frames):04d}", "split": split,
                           "c2w": c2w.tolist(), "K": K.tolist()})
    return frames


def build_spec(preset: Preset, seed: int) -> dict:
    """The whole scene as a JSON-able dict, a pure function of (preset, seed)."""
    rng = np.random.default_rng(seed)
    W, H = preset.extent_m
    bx, by = preset.blocks
    dx, dy = preset.districts
    styles = list(rng.permutation([s for s in STYLES]))
    if preset.name == "tiny":  # two strongly contrasting districts
        styles = ["oldtown", "downtown"]
    def district_of(i: int, j: int) -> int:  # outskirts blocks (-1 or bx/by) join the nearest district
        i, j = min(max(i, 0), bx - 1), min(max(j, 0), by - 1)
        return (i * dx // bx) + dx * (j * dy // by)
    districts, materials, buildings, trees, signs = [], [], [], [], []
    for d in range(dx * dy):
        style = styles[d % len(styles)]
        pattern, a, b = GROUND[style]
        materials.append({"name": f"ground_{d}", "pattern": pattern, "color_a": list(a), "color_b": list(b),
                          "cell": [0.6, 0.6], "gap": 0.05, "grime": 0.4, "scale": 1.0,
                          "seed": float(rng.uniform(0, 1000))})
        districts.append({"index": d, "style": style, "ground_material": f"ground_{d}"})
    # A ring of outskirts blocks around the walked streets, so no camera looks out at empty land.
    for i in range(-1, bx + 1):
        for j in range(-1, by + 1):
            d = district_of(i, j)
            style = districts[d]["style"]
            x0 = -W / 2 + preset.street_m + i * preset.pitch_m
            y0 = -H / 2 + preset.street_m + j * preset.pitch_m
            block = {"district": d, "rect": [x0, y0, x0 + preset.block_m, y0 + preset.block_m]}
            districts[d].setdefault("blocks", []).append(block)
            if style == "park":
                trees += _trees(rng, x0, y0, preset.block_m)
                continue
            for b in _lots(rng, style, x0, y0, preset.block_m):
                mat = _facade_material(rng, style, len(materials))
                materials.append(mat)
                buildings.append({**b, "material": mat["name"], "district": d})
                signs += _signs(rng, b)
    materials += _sign_materials(rng)
    xs, ys = _street_lines(preset)
    # Identical street lamps everywhere: repeated structure, as in real towns.
    lamps = [[float(x), float(y)] for y in ys for x in np.arange(xs[0] + 7, xs[-1], 14.0)]
    lamps = [[x + 3.2, y + 3.2] for x, y in lamps]
    sun = np.array([0.4, -0.3, 0.85])
    return {
        "version": SPEC_VERSION, "preset": preset.name, "seed": seed, "unit": "m", "up": "+z",
        "extent_m": [W + 2 * preset.pitch_m, H + 2 * preset.pitch_m], "width": preset.width, "height": preset.height, "samples": preset.samples,
        "districts": districts, "materials": materials, "buildings": buildings, "signs": signs, "trees": trees,
        "lamps": lamps, "streets": {"x": xs.tolist(), "y": ys.tolist(), "width": preset.street_m},
        "sun_direction": (sun / np.linalg.norm(sun)).tolist(),
        "frames": _trajectory(rng, preset, preset.n_map, "train") + _trajectory(rng, preset, preset.n_query, "test"),
        # Only where it is not the renderer's default, so the specs (and caches) of earlier renders still match.
        **({"denoise_prefilter": preset.denoise_prefilter}
           if preset.denoise_prefilter != DEFAULT_DENOISE_PREFILTER else {}),
    }
