"""Focal length in pixels from a photo's EXIF (for ``mace localize`` without a K file or a focal).

In order of trust:
1. ``FocalLength`` (mm) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` (sensor pixels per
   unit, for an image ``ExifImageWidth`` wide; rescaled to the file's width when it was resized);
2. ``FocalLengthIn35mmFilm``: the focal a 36 x 24 mm frame would need for the same field of view along the
   diagonal (CIPA DC-008), so f_px = f35 * diagonal_px / 43.27 mm.
Principal point at the image centre ((w - 1) / 2, (h - 1) / 2, OpenCV convention). Orientation tags are
not applied: photos are read as stored.
"""
from __future__ import annotations

import math
from pathlib import Path

from PIL import Image

_EXIF_IFD = 0x8769
_FOCAL_LENGTH, _FOCAL_35MM = 0x920A, 0xA405
_FOCAL_PLANE_X_RES, _FOCAL_PLANE_UNIT = 0xA20E, 0xA210
_EXIF_IMAGE_WIDTH = 0xA002
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # inch, cm, mm, micrometre -> mm
_DIAGONAL_35MM = math.hypot(36.0, 24.0)


def exif_focal_px(path: Path) -> tuple[float, str] | None:
    """(focal in pixels at the file's resolution, which tags gave it), or None without usable tags."""
    with Image.open(path) as im:
        w, h = im.size
        ifd = im.getexif().get_ifd(_EXIF_IFD)
    f_mm = _positive(ifd.get(_FOCAL_LENGTH))
    res = _positive(ifd.get(_FOCAL_PLANE_X_RES))
    unit = _UNIT_MM.get(_positive(ifd.get(_FOCAL_PLANE_UNIT, 2)))  # 3.0 finds 3; a tuple or text finds nothing
    if f_mm and res and unit:
        px_per_mm = res / unit * w / (_positive(ifd.get(_EXIF_IMAGE_WIDTH)) or w)
        return f_mm * px_per_mm, "FocalLength + FocalPlaneXResolution"
    f35 = _positive(ifd.get(_FOCAL_35MM))
    if f35:
        return f35 * math.hypot(w, h) / _DIAGONAL_35MM, "FocalLengthIn35mmFilm"
    return None


def _positive(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if v > 0 and math.isfinite(v) else None
