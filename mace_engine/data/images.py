"""Image files: size from the header, decoding to RGB uint8, undistortion, working resolution.

Grayscale, RGBA and 16-bit files are accepted; unreadable or truncated ones raise a DatasetError
that names the file.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from mace_engine.data.capture import Distortion, Frame
from mace_engine.errors import DatasetError

DEFAULT_SHORT_SIDE = 480


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    if not path.is_file():
        raise DatasetError(path, "image file is missing")
    try:
        with Image.open(path) as im:
            return im.size
    except Image.DecompressionBombError as e:
        raise _too_large(path, e) from None
    except (UnidentifiedImageError, OSError) as e:
        raise DatasetError(path, f"not a readable image ({e})") from None


def _too_large(path: Path, e: Exception) -> DatasetError:
    """PIL refuses to decode more than 2 x Image.MAX_IMAGE_PIXELS (179 MP): a header claiming so much is more
    often damage than a photo, and the engine works at a few hundred pixels a side anyway."""
    return DatasetError(path, f"the header claims an image too large to decode ({e}); if it is a real photo, "
                              f"downscale it (the engine works at a short side of {DEFAULT_SHORT_SIDE} px)")


def read_rgb(path: Path) -> np.ndarray:
    """Decode an image file to an ``(H, W, 3)`` uint8 RGB array (16-bit scaled, alpha dropped)."""
    if not path.is_file():
        raise DatasetError(path, "image file is missing")
    try:
        with Image.open(path) as im:
            im.load()  # raises on truncated files (PIL refuses partial decodes by default)
            arr = np.array(im)  # a writable copy (torch.from_numpy warns on read-only arrays)
            mode = im.mode
    except Image.DecompressionBombError as e:
        raise _too_large(path, e) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise DatasetError(path, f"unreadable or truncated image ({e})") from None
    return _to_rgb8(arr, mode, path)


def _to_rgb8(arr: np.ndarray, mode: str, path: Path) -> np.ndarray:
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8) * 255
    if arr.dtype in (np.uint16, np.int32, np.uint32) or mode.startswith("I"):
        # 16-bit files ('I;16', or 'I' holding 0..65535): keep the top 8 bits' worth.
        arr = np.clip(arr.astype(np.float64) / 257.0 + 0.5, 0, 255).astype(np.uint8)
    elif arr.dtype in (np.float32, np.float64):
        arr = np.clip(arr * 255.0 + 0.5, 0, 255).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise DatasetError(path, f"unsupported pixel type {arr.dtype} (mode {mode})")
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] == 2:  # LA
        arr = np.repeat(arr[:, :, :1], 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] >= 3:
        arr = arr[:, :, :3]
    else:
        raise DatasetError(path, f"unsupported image shape {arr.shape} (mode {mode})")
    return np.ascontiguousarray(arr)


def undistort(image_HW3: np.ndarray, K_33: np.ndarray, distortion: Distortion) -> np.ndarray:
    """Undistort to a pinhole image with the same K (pixels that map outside the source turn black)."""
    if distortion.is_zero:
        return image_HW3
    return cv2.undistort(image_HW3, K_33, distortion.coeffs(), newCameraMatrix=K_33)


def working_size(width: int, height: int, short_side: int) -> tuple[int, int]:
    """Size with the shorter side ``short_side`` pixels, aspect kept (portrait images too)."""
    scale = short_side / min(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def scale_intrinsics(K_33: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """K for an image resized from ``src_size`` to ``dst_size`` (both (w, h)), exactly.

    In OpenCV's convention pixel centres sit at integers, so a pixel edge at -0.5 maps to -0.5:
    u' + 0.5 = s_x (u + 0.5)  =>  f' = s_x f,  c' = s_x (c + 0.5) - 0.5   (likewise for y).
    """
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    K = np.asarray(K_33, dtype=np.float64).copy()
    K[0, :] *= sx
    K[1, :] *= sy
    K[0, 2] = sx * (K_33[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K_33[1, 2] + 0.5) - 0.5
    return K


def load_frame_image(frame: Frame, short_side: int | None = DEFAULT_SHORT_SIDE,
                     undistort_image: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Decode, undistort and resize a frame's image. Returns ``(image_HW3 uint8 RGB, K_33 for it)``.

    ``short_side=None`` keeps the file's resolution.
    """
    image = read_rgb(frame.image_path)
    h, w = image.shape[:2]
    if (w, h) != (frame.width, frame.height):
        raise DatasetError(frame.image_path, f"image is {w}x{h} but its intrinsics are for "
                                             f"{frame.width}x{frame.height}")
    if undistort_image:
        image = undistort(image, frame.K_33, frame.distortion)
    K = np.asarray(frame.K_33, dtype=np.float64)
    if short_side is not None and min(w, h) != short_side:
        dst = working_size(w, h, short_side)
        image = cv2.resize(image, dst, interpolation=cv2.INTER_AREA if dst[0] < w else cv2.INTER_LINEAR)
        K = scale_intrinsics(K, (w, h), dst)
    return image, K
