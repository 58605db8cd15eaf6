"""One entry point for every splat format, chosen by the file suffix.

World frame: PLY and .splat keep the engine world as it is (what 3DGS tools expect of a capture's PLY);
glTF and USD are Y-up, so the world is rotated by :func:`export.conventions.y_up_rotation` of the scene's
up axis, and the rotation is stored in the file so reading it back returns the engine world.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .cameras import CameraRecord
from .conventions import UP_AXES, estimate_up, y_up_rotation
from .errors import AssetError
from .splats import SplatSet

log = logging.getLogger(__name__)

SUFFIXES = (".ply", ".glb", ".gltf", ".usda", ".usdc", ".usd", ".usdz", ".splat")
UNIT_METERS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _suffix(path: Path) -> str:
    sfx = Path(path).suffix.lower()
    if sfx not in SUFFIXES:
        raise AssetError(path, f"unknown splat format {sfx or '(no suffix)'}; use one of {', '.join(SUFFIXES)}")
    return sfx


def known_up(up: str, splats: SplatSet, cameras: list[CameraRecord]) -> str | None:
    """The engine world's up axis where something says it: ``up`` when not ``auto``, else the one the
    splats' file recorded, else the one the cameras imply; None where nothing does."""
    if up != "auto":
        if up not in UP_AXES:
            raise AssetError("--up", f"must be auto or one of {', '.join(UP_AXES)}, got {up!r}")
        return up
    if splats.meta.get("up") in UP_AXES:
        return splats.meta["up"]
    posed = [c.c2w_44 for c in cameras if c.localized]
    return estimate_up(np.stack(posed)) if posed else None


def resolve_up(up: str, splats: SplatSet, cameras: list[CameraRecord]) -> str:
    """:func:`known_up`, else ``-y`` (OpenCV-style worlds, y down: what a 3DGS tool's COLMAP world mostly is)."""
    return known_up(up, splats, cameras) or _assumed_up()


def _assumed_up() -> str:
    log.info("no recorded up axis and no cameras: assuming -y (OpenCV-style world)")
    return "-y"


def write_splats(path: Path, splats: SplatSet, cameras: list[CameraRecord] = (), up: str = "auto",
                 full_sh: bool = False) -> str:
    """Write any format (atomically); returns the up axis used for Y-up formats. The file records the axis
    only where it is known (:func:`known_up`): the ``-y`` assumption orients glTF / USD but is not written
    down as if someone had said it, so a later export with cameras can still find the right one."""
    from . import gltf, ply, splat_web, usd

    sfx = _suffix(path)
    cameras = list(cameras)
    known = known_up(up, splats, cameras)
    up = known or _assumed_up()
    meta = {k: v for k, v in splats.meta.items() if k != "up"}
    s = SplatSet(splats.positions_N3, splats.rotations_N4, splats.scales_N3, splats.opacities_N, splats.sh_NK3,
                 {**meta, "up": known} if known else meta)
    R = y_up_rotation(up)
    if sfx == ".ply":
        ply.write_ply(path, s, full_sh=full_sh)
    elif sfx == ".splat":
        splat_web.write_splat(path, s)
    elif sfx in (".glb", ".gltf"):
        gltf.write_gltf(path, s, cameras, R, known or "")
    else:
        usd.write_usd(path, s, cameras, R, UNIT_METERS.get(s.meta.get("unit", "m"), 1.0))
    return up


def read_splats(path: Path) -> tuple[SplatSet, list[CameraRecord]]:
    """Splats (engine world) and any cameras stored with them."""
    from . import gltf, ply, splat_web, usd

    path = Path(path)
    sfx = _suffix(path)
    if not path.is_file():
        raise AssetError(path, "no such file")
    if sfx == ".ply":
        return ply.read_ply(path), []
    if sfx == ".splat":
        return splat_web.read_splat(path), []
    if sfx in (".glb", ".gltf"):
        return gltf.read_gltf(path)
    return usd.read_usd(path)
