"""Image decoding (grayscale, RGBA, 16-bit) and exact working-resolution intrinsics (portrait too)."""
import numpy as np
import pytest
from PIL import Image

from mace_engine.data import Frame
from mace_engine.data.images import image_size, load_frame_image, read_rgb, scale_intrinsics, working_size
from mace_engine.errors import DatasetError


@pytest.mark.parametrize("mode", ["L", "RGBA", "I;16", "RGB"])
def test_modes_decode_to_rgb8(tmp_path, mode):
    arr = {"L": np.full((8, 10), 128, np.uint8), "RGBA": np.full((8, 10, 4), 200, np.uint8),
           "I;16": np.full((8, 10), 65535, np.uint16), "RGB": np.full((8, 10, 3), 7, np.uint8)}[mode]
    path = tmp_path / "x.png"
    Image.fromarray(arr).save(path)
    out = read_rgb(path)
    assert out.shape == (8, 10, 3) and out.dtype == np.uint8
    assert out[0, 0, 0] == {"L": 128, "RGBA": 200, "I;16": 255, "RGB": 7}[mode]


@pytest.mark.parametrize("size", [(540, 960), (960, 540), (640, 480)])
def test_working_resolution_keeps_projection(size):
    w, h = size
    K = np.array([[700.0, 0, 0.47 * w], [0, 690.0, 0.53 * h], [0, 0, 1]])
    dst = working_size(w, h, 480)
    assert min(dst) == 480 and abs(dst[0] / dst[1] - w / h) < 0.01
    K2 = scale_intrinsics(K, (w, h), dst)
    # A 3D point's pixel maps like the image: u' + 0.5 = s (u + 0.5), per axis.
    X = np.array([0.3, -0.2, 2.0])
    uv = (K @ X)[:2] / X[2]
    uv2 = (K2 @ X)[:2] / X[2]
    s = np.array(dst) / np.array([w, h])
    assert np.allclose(uv2 + 0.5, s * (uv + 0.5), atol=1e-9)


def test_load_frame_image_portrait(tmp_path):
    img = np.zeros((96, 54, 3), np.uint8)
    img[40:56, 20:34] = 255
    path = tmp_path / "p.png"
    Image.fromarray(img).save(path)
    K = np.array([[60.0, 0, 26.5], [0, 60.0, 47.5], [0, 0, 1]])
    f = Frame("p", "train", path, 54, 96, K, np.eye(4))
    out, K2 = load_frame_image(f, short_side=27)
    assert out.shape == (48, 27, 3)  # portrait stays portrait: short side is the width
    assert np.allclose(K2, scale_intrinsics(K, (54, 96), (27, 48)))


def _jpeg_with_exif(path, size, tags: dict):
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd.update(tags)
    Image.fromarray(np.full((size[1], size[0], 3), 90, np.uint8)).save(path, exif=exif)


def test_exif_focal_from_35mm_equivalent(tmp_path):
    from mace_engine.data.exif import exif_focal_px

    path = tmp_path / "phone.jpg"
    _jpeg_with_exif(path, (400, 300), {0xA405: 26})  # 26 mm equivalent: diagonal field of view
    f, source = exif_focal_px(path)
    assert source == "FocalLengthIn35mmFilm"
    assert abs(f - 26 * 500 / np.hypot(36, 24)) < 1e-9  # the 400 x 300 diagonal is 500 px


def test_exif_focal_from_focal_plane_resolution(tmp_path):
    from mace_engine.data.exif import exif_focal_px

    path = tmp_path / "camera.jpg"
    # 4.2 mm lens, 1000 px per cm on a sensor recorded 4000 px wide; the file was resized to 400 px.
    _jpeg_with_exif(path, (400, 300), {0x920A: 4.2, 0xA20E: 1000.0, 0xA210: 3, 0xA002: 4000, 0xA405: 99})
    f, source = exif_focal_px(path)
    assert source.startswith("FocalLength + ")
    assert abs(f - 4.2 * 100 * 0.1) < 1e-9  # 100 px/mm on the sensor, a tenth of it in the file


def test_no_exif_focal_is_none(tmp_path):
    from mace_engine.data.exif import exif_focal_px

    path = tmp_path / "plain.png"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(path)
    assert exif_focal_px(path) is None


def test_exif_focal_plane_unit_of_another_type_is_ignored(tmp_path):
    """A FocalPlaneResolutionUnit that is text (a writer's bug) leaves that route unused, and the 35 mm
    equivalent gives the focal, instead of ``int()`` raising ValueError out of the reader."""
    from mace_engine.data.exif import exif_focal_px

    path = tmp_path / "odd.jpg"
    _jpeg_with_exif(path, (400, 300), {0x920A: 4.2, 0xA20E: 1000.0, 0xA210: "cm", 0xA405: 26})
    f, source = exif_focal_px(path)
    assert source == "FocalLengthIn35mmFilm" and abs(f - 26 * 500 / np.hypot(36, 24)) < 1e-9


def test_an_image_header_claiming_400_megapixels_is_a_dataset_error(tmp_path):
    """A PNG whose header says 20000 x 20000 (damage, or a photo no engine step needs at that size): PIL's
    decompression-bomb guard raised its own DecompressionBombError through image_size and read_rgb."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    path = tmp_path / "huge.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 20000, 20000, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 10)) + chunk(b"IEND", b""))
    for read in (image_size, read_rgb):
        with pytest.raises(DatasetError, match="huge.png: the header claims an image too large to decode"):
            read(path)
