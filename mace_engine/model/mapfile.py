"""The ``.mace`` map file: everything needed to localize, in one file that describes itself.

A dict saved with ``torch.save`` holding only tensors, numbers, strings, lists and dicts, so it loads with
``torch.load(weights_only=True)`` (never arbitrary pickles). Keys:
``format`` ("mace-map"), ``version``, ``encoder`` (spec, channels, weights hash; the weights themselves
are not stored), ``short_side`` (working resolution), ``experts`` (head state_dicts; the architecture
is read back from them), ``gate`` (None until MACE), ``config`` (training settings), ``scene`` (unit,
mapping cameras: name, K, size, camera-to-world in OpenCV axes, expert), ``stats`` (timings),
``landmarks`` (optional: the triangulated keypoints the localizer's keypoint refinement matches,
``model.landmarks``; maps without them localize without refinement), ``digest`` (SHA-256 of everything
else, ``content_digest``: ``torch.load`` reads a zip without checking its CRCs, so a flipped bit in a copied map
would otherwise load as silently different weights; maps from before it have none). Written atomically.
"""
from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from export.conventions import estimate_up
from mace_engine.atomic import atomic_file
from mace_engine.errors import MaceError
from mace_engine.model.gate import gate_from_state_dict
from mace_engine.model.head import ExpertHead, head_from_state_dict
from mace_engine.model.landmarks import Landmarks

FORMAT, VERSION = "mace-map", 1
log = logging.getLogger(__name__)


def content_digest(d) -> str:
    """SHA-256 (hex) of a map dict's content, ``digest`` left out: every key, every value's type and value,
    every tensor's dtype, shape and bytes, in an order independent of the dict's (keys sorted)."""
    h = hashlib.sha256()

    def feed(v) -> None:
        if isinstance(v, dict):
            keys = sorted((k for k in v if v is not d or k != "digest"), key=str)
            h.update(b"{%d" % len(keys))
            for k in keys:
                feed(str(k))
                feed(v[k])
        elif isinstance(v, (list, tuple)):
            h.update(b"[%d" % len(v))
            for x in v:
                feed(x)
        elif isinstance(v, torch.Tensor):
            t = v.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(v, np.generic):  # a numpy scalar: as the Python number (its repr varies by numpy version)
            feed(v.item())
        elif isinstance(v, np.ndarray):
            h.update(f"A{v.dtype.str}{v.shape}".encode())
            h.update(np.ascontiguousarray(v).tobytes())
        else:  # None, bool, int, float, str: their type and repr (repr of a float round-trips exactly)
            h.update(f"{type(v).__name__}:{v!r};".encode())

    feed(d)
    return h.hexdigest()


@dataclass
class SceneMap:
    encoder: dict
    short_side: int
    experts: list[ExpertHead]
    config: dict = field(default_factory=dict)
    scene: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    gate: dict | None = None
    landmarks: Landmarks | None = None
    #: The SHA-256 of the file's content it was loaded with and checked against (None: a map built here and
    #: not yet saved, or a file from before digests). Not part of ``to_dict``: ``save_map`` computes it anew.
    digest: str | None = None

    @property
    def map_config(self) -> dict:
        """The ``MapConfig`` the map was built with, as saved (plain values; sections such as ``"buffer"`` or
        ``"triangulation"`` are dicts); ``{}`` for maps from before it was recorded."""
        return self.config.get("map", {})

    @property
    def up(self) -> str | None:
        """The capture's up axis in the map's world (``+z``, ``-y``, ...): as the map recorded it, else (maps
        from before it was kept) the one its mapping cameras imply; None without either."""
        if self.scene.get("up"):
            return self.scene["up"]
        cams = self.scene.get("mapping_cameras", [])
        return estimate_up(np.array([c["c2w"] for c in cams], dtype=np.float64)) if cams else None

    def expert_bytes(self) -> int:
        return sum(p.numel() * 2 for p in self.experts[0].parameters())  # stored in fp16

    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "encoder": self.encoder, "short_side": self.short_side,
                "experts": [{k: (v.half() if v.is_floating_point() and k != "centres" else v)
                             for k, v in h.state_dict().items()} for h in self.experts],
                "gate": self.gate, "config": self.config, "scene": self.scene, "stats": self.stats,
                "landmarks": None if self.landmarks is None else self.landmarks.to_dict()}


def save_map(m: SceneMap, path: Path) -> None:
    d = m.to_dict()
    d["digest"] = content_digest(d)
    with atomic_file(Path(path)) as f:
        torch.save(d, f)


def load_map(path: Path) -> SceneMap:
    path = Path(path)
    if not path.is_file():
        raise MaceError(f"{path}: map file not found")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, bad pickle, unsafe content: all a user-facing error
        raise MaceError(f"{path}: not a readable map file (corrupt, truncated or not a .mace map: "
                        f"{str(e).splitlines()[0][:120]})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise MaceError(f"{path}: not a .mace map file (no format tag)")
    if d.get("version", 0) > VERSION:
        raise MaceError(f"{path}: map version {d['version']} is newer than this engine reads ({VERSION})")
    if d.get("digest") is None:
        log.debug("%s: a map from before content digests; not checked", path)
    elif content_digest(d) != d["digest"]:
        raise MaceError(f"{path}: map file is damaged (its content does not match the SHA-256 digest it was saved "
                        "with); copy it again or rebuild it")
    try:
        experts = [head_from_state_dict({k: v.float() for k, v in sd.items()}) for sd in d["experts"]]
    except (KeyError, RuntimeError, ValueError) as e:
        raise MaceError(f"{path}: expert weights do not describe a head ({e})") from None
    if d.get("gate") is not None:  # checked here, so a bad gate is the file's error, not a crash when localizing
        try:
            gate_from_state_dict(d["gate"]["state_dict"])
        except (KeyError, TypeError, RuntimeError, ValueError) as e:
            raise MaceError(f"{path}: gate weights do not describe a gate ({str(e).splitlines()[0][:160]})") from None
    landmarks = None
    if d.get("landmarks") is not None:
        try:
            landmarks = Landmarks.from_dict(d["landmarks"])
        except (KeyError, AttributeError, TypeError, ValueError) as e:
            raise MaceError(f"{path}: landmarks are malformed ({e})") from None
    return SceneMap(encoder=d["encoder"], short_side=int(d["short_side"]), experts=experts, config=d.get("config", {}),
                    scene=d.get("scene", {}), stats=d.get("stats", {}), gate=d.get("gate"), landmarks=landmarks,
                    digest=d.get("digest"))
