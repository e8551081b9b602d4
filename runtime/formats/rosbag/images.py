"""Image messages to grayscale: ``sensor_msgs/Image`` (8-bit encodings, ``mono16`` when exact) and
``sensor_msgs/CompressedImage`` (JPEG, PNG), with the pixel-count cap checked before decoding."""

from __future__ import annotations

import cv2
import numpy as np

from ...images import DEFAULT_MAX_IMAGE_PIXELS, image_size_from_header

# --- images --------------------------------------------------------------------------------------
_CHANNELS = {"mono8": 1, "8UC1": 1, "bgr8": 3, "rgb8": 3, "8UC3": 3, "bgra8": 4, "rgba8": 4, "8UC4": 4}


_TO_GRAY = {"bgr8": cv2.COLOR_BGR2GRAY, "8UC3": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY}


_TO_GRAY.update({"bgra8": cv2.COLOR_BGRA2GRAY, "8UC4": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY})


SUPPORTED_ENCODINGS = ("mono8", "bgr8", "rgb8", "bgra8", "rgba8", "mono16 (8-bit content only)")


def _check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise ValueError(f"image is {width}x{height} pixels")
    if width * height > max_pixels:
        raise ValueError(f"image is {width}x{height} pixels, more than features.max_image_pixels ({max_pixels})")


def raw_image_gray(msg, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """A ``sensor_msgs/Image`` as grayscale uint8 (``mono8``: a view of the message's data)."""
    encoding = str(msg.encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_pixels(width, height, max_pixels)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if encoding in ("mono16", "16UC1"):
        return _mono16_to_8(data, width, height, step, bool(msg.is_bigendian))
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise ValueError(f"image encoding {encoding!r} is not supported (supported: {', '.join(SUPPORTED_ENCODINGS)})")
    if step < width * channels or data.size < step * height:
        raise ValueError(f"{encoding} image {width}x{height}: step {step} and {data.size} bytes do not hold it")
    rows = data[: step * height].reshape(height, step)[:, : width * channels]
    if channels == 1:
        return rows
    return cv2.cvtColor(rows.reshape(height, width, channels), _TO_GRAY[encoding])


def _mono16_to_8(data: np.ndarray, width: int, height: int, step: int, big_endian: bool) -> np.ndarray:
    """16-bit images convert only when exactly: every value below 256, or every low byte zero (8 bits
    stored high); a real 16-bit image (a depth map, a 12-bit sensor) would lose depth, so it is refused."""
    if step < 2 * width or data.size < step * height:
        raise ValueError(f"mono16 image {width}x{height}: step {step} and {data.size} bytes do not hold it")
    rows = data[: step * height].reshape(height, step)[:, : 2 * width]
    values = np.ascontiguousarray(rows).view(">u2" if big_endian else "<u2").astype(np.uint16)
    if int(values.max(initial=0)) <= 255:
        return values.astype(np.uint8)
    if not np.any(values & 0xFF):
        return (values >> 8).astype(np.uint8)
    raise ValueError(
        "mono16 image has values above 255 that are not whole multiples of 256: it cannot be converted to 8 bits "
        "exactly (hierloc's features take 8-bit images); publish mono8, or scale it in the driver"
    )


def compressed_image_gray(msg, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (JPEG, PNG) as grayscale uint8; its header size is checked
    before decoding, as an image file's is."""
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise ValueError(f"compressed depth images ({msg.format!r}) are not camera images")
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if data.size == 0:
        raise ValueError("empty compressed image")
    size = image_size_from_header(data[:65536].tobytes())
    if size is None:
        raise ValueError(f"compressed image format {msg.format!r}: not JPEG or PNG data")
    _check_pixels(size[0], size[1], max_pixels)
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"compressed image ({msg.format!r}) could not be decoded (truncated?)")
    return image


def image_gray(msg, msgtype: str, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return compressed_image_gray(msg, max_pixels)
    return raw_image_gray(msg, max_pixels)
