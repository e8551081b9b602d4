"""Image files (hierloc.images): names that are not UTF-8, sizes from headers, huge headers refused before decoding."""

from __future__ import annotations

import os
import struct
import zlib

import cv2
import numpy as np
import pytest
from helpers import texture, write_png

from hierloc import images as images_module
from hierloc.config import load_profile
from hierloc.images import image_size_from_header, read_image


# --- images: non-UTF-8 names, huge headers, sizes from headers ---------------------------------
def test_read_image_non_utf8_name_does_not_crash(tmp_path):
    path = os.path.join(os.fsencode(tmp_path), b"x\xff.png")
    write_png(path)
    name = os.fsdecode(path)  # what os.listdir gives: a str with a surrogate (cv2.imread segfaults)
    image = read_image(name)
    assert image.shape == (48, 64) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, texture())


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".pgm", ".ppm", ".tif", ".webp"])
def test_image_size_from_header_exact(ext):
    image = texture(size=(37, 53))
    if ext == ".ppm":
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    ok, data = cv2.imencode(ext, image)
    assert ok
    assert image_size_from_header(data.tobytes()) == (53, 37)
    if ext == ".webp":  # lossless too
        lossless = cv2.imencode(ext, image, [cv2.IMWRITE_WEBP_QUALITY, 101])[1].tobytes()
        assert lossless[12:16] == b"VP8L" and image_size_from_header(lossless) == (53, 37)
    assert image_size_from_header(b"") is None and image_size_from_header(b"GIF89a....") is None


def _png_claiming(width: int, height: int) -> bytes:
    _, data = cv2.imencode(".png", texture())
    data = bytearray(data.tobytes())
    ihdr = bytes(data[12:16]) + struct.pack(">II", width, height) + bytes(data[24:29])
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(ihdr))
    return bytes(data)


def test_huge_png_refused_from_its_header(tmp_path, monkeypatch):
    path = tmp_path / "bomb.png"
    path.write_bytes(_png_claiming(30000, 30000))

    def never(*_):
        raise AssertionError("decoded an image the header already refused")

    monkeypatch.setattr(images_module.cv2, "imdecode", never)
    with pytest.raises(ValueError, match=r"bomb\.png: image is 30000x30000 pixels, more than features\.max_image_pixels"):
        read_image(path)
    assert load_profile("default").features.max_image_pixels == 1 << 24
    with pytest.raises(ValueError, match="more than features.max_image_pixels"):
        read_image(tmp_path / "bomb.png", max_pixels=100)


@pytest.mark.parametrize(
    "content, problem",
    [(None, "file not found"), (b"", "empty file"), ("truncated", "truncated or not an image"), (b"hello", "not a PNG, JPEG")],
)
def test_read_image_names_file_and_problem(tmp_path, content, problem):
    path = tmp_path / "frame.png"
    if content == "truncated":
        content = cv2.imencode(".png", texture())[1].tobytes()[:60]  # the header survives, not the data
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"frame\.png: cannot read image \({problem}"):
        read_image(path)
