"""Image files and arrays as hierloc reads them: the header check before decoding, grayscale.

Used by capture (:mod:`hierloc.serve.sources`), replay, the service, retrieval and map building, none of
which needs the local features for it.
"""

from __future__ import annotations

import os
import stat

import cv2
import numpy as np


def to_grayscale(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        gray = image[:, :, 0]
    else:
        raise ValueError(f"expected a grayscale or BGR image, got an array of shape {image.shape}")
    if gray.dtype != np.uint8:
        if gray.dtype.kind == "f":
            gray = np.clip(gray * (255.0 if gray.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        else:
            gray = np.clip(gray, 0, 255).astype(np.uint8)
    return gray


# Image files hierloc reads (replay, the service, distillation): the formats OpenCV decodes in
# every wheel and cameras write; a file of another suffix is not taken for an image.
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"})


#: Default cap on a decoded image's pixels (FeaturesConfig.max_image_pixels): 16 MP, about 4x a
#: 12 MP camera frame's grayscale buffer; a 30000x30000 PNG (0.9 MB on disk) would need 2 GB.
DEFAULT_MAX_IMAGE_PIXELS = 1 << 24
#: Largest image file read into memory at all (bytes).
MAX_IMAGE_FILE_BYTES = 256 << 20


def image_size_from_header(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG, JPEG, BMP, PNM, TIFF or WebP header; None for another format.

    Read before decoding so that a small file declaring a huge image is refused without the
    allocation (OpenCV would try to decode it)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if data[:2] == b"BM" and len(data) >= 26:
        header = int.from_bytes(data[14:18], "little")
        if header == 12:
            return int.from_bytes(data[18:20], "little"), int.from_bytes(data[20:22], "little")
        return abs(int.from_bytes(data[18:22], "little", signed=True)), abs(int.from_bytes(data[22:26], "little", signed=True))
    if data[:1] == b"P" and data[1:2] in b"1234567" and len(data) > 2:
        return _pnm_size(data)
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_size(data)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP" and len(data) >= 30:
        return _webp_size(data)
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk = data[12:16]
    if chunk == b"VP8X":  # extended: 24-bit width-1, height-1
        return 1 + int.from_bytes(data[24:27], "little"), 1 + int.from_bytes(data[27:30], "little")
    if chunk == b"VP8 " and data[23:26] == b"\x9d\x01\x2a":  # lossy: after the key frame's start code
        return int.from_bytes(data[26:28], "little") & 0x3FFF, int.from_bytes(data[28:30], "little") & 0x3FFF
    if chunk == b"VP8L" and data[20] == 0x2F:  # lossless: 14-bit width-1, height-1
        bits = int.from_bytes(data[21:25], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    index = 2
    while index + 9 < len(data):
        if data[index] != 0xFF:
            return None
        marker = data[index + 1]
        if marker == 0xFF:  # fill byte
            index += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            index += 2
            continue
        length = int.from_bytes(data[index + 2 : index + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            height = int.from_bytes(data[index + 5 : index + 7], "big")
            width = int.from_bytes(data[index + 7 : index + 9], "big")
            return width, height
        if length < 2:
            return None
        index += 2 + length
    return None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    fields: list[int] = []
    for line in data[2:4096].split(b"\n"):
        line = line.split(b"#", 1)[0]
        for token in line.split():
            if not token.isdigit():
                return None
            fields.append(int(token))
            if len(fields) == 2:
                return fields[0], fields[1]
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    order = "little" if data[:2] == b"II" else "big"
    offset = int.from_bytes(data[4:8], order)
    if offset + 2 > len(data):
        return None
    count = int.from_bytes(data[offset : offset + 2], order)
    size: dict[int, int] = {}
    for i in range(count):
        entry = data[offset + 2 + 12 * i : offset + 14 + 12 * i]
        if len(entry) < 12:
            break
        tag, kind = int.from_bytes(entry[:2], order), int.from_bytes(entry[2:4], order)
        if tag in (256, 257):
            size[tag] = int.from_bytes(entry[8:10] if kind == 3 else entry[8:12], order)
    if 256 in size and 257 in size:
        return size[256], size[257]
    return None


def read_image(path, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """Read an image file as grayscale uint8, with an error naming the file.

    The file is read as bytes and decoded with ``cv2.imdecode``: OpenCV never sees the path
    (``cv2.imread`` segfaults on a file name that is not valid UTF-8). The size in the header is
    checked against ``max_pixels`` before anything is decoded."""
    try:
        info = os.stat(path)
        if stat.S_ISDIR(info.st_mode):
            raise IsADirectoryError(path)
        if not stat.S_ISREG(info.st_mode):  # a FIFO or a device would block the read forever
            raise ValueError(f"{path}: cannot read image (not a regular file: a FIFO, socket or device)")
        size = info.st_size
        if size > MAX_IMAGE_FILE_BYTES:
            raise ValueError(f"{path}: file is {size} bytes, more than an image may be ({MAX_IMAGE_FILE_BYTES})")
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise ValueError(f"{path}: cannot read image (file not found)") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: cannot read image (a directory)") from None
    except OSError as error:
        raise ValueError(f"{path}: cannot read image ({error.strerror or error})") from None
    if data.size == 0:
        raise ValueError(f"{path}: cannot read image (empty file)")
    dims = image_size_from_header(data[:65536].tobytes())
    if dims is None:
        raise ValueError(f"{path}: cannot read image (not a PNG, JPEG, BMP, PNM, TIFF or WebP file)")
    width, height = dims
    if width <= 0 or height <= 0:
        raise ValueError(f"{path}: cannot read image (header says {width}x{height} pixels)")
    if width * height > max_pixels:
        raise ValueError(f"{path}: image is {width}x{height} pixels, more than features.max_image_pixels ({max_pixels})")
    try:
        image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        image = None
    if image is None:
        raise ValueError(f"{path}: cannot read image (truncated or not an image)")
    if image.shape[0] * image.shape[1] > max_pixels:  # a header we misread: still never keep it
        raise ValueError(f"{path}: image is {image.shape[1]}x{image.shape[0]} pixels, more than {max_pixels}")
    return image
