"""Encoded camera images: content ids, header sniffing (format, width, height) and decoding."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from drivecore.hashing import image_id as image_id  # re-exported: the shards API names it

IMAGE_SCHEMA = pa.schema(
    [
        pa.field("image_id", pa.string(), nullable=False),
        pa.field("camera", pa.string(), nullable=False),
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("format", pa.string(), nullable=False),
        pa.field("data", pa.binary(), nullable=False),
    ]
)


@dataclass(frozen=True)
class ImageMeta:
    """Where and when an image was taken; ``width``/``height`` in pixels."""

    image_id: str
    camera: str
    log_id: str
    t_ns: int
    width: int
    height: int
    format: str


def sniff(data: bytes | memoryview) -> tuple[str, int, int]:
    """(format, width, height) from the JPEG / PNG header, without decoding the pixels.

    Returns ("", 0, 0) when the bytes are neither.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return "png", int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        n = len(data)
        while i + 4 <= n:
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker == 0xFF:
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg_len = struct.unpack(">H", data[i + 2 : i + 4])[0]
            # SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC) carry the frame size
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and i + 9 <= n:
                h, w = struct.unpack(">HH", data[i + 5 : i + 9])
                return "jpeg", int(w), int(h)
            i += 2 + seg_len
        return "jpeg", 0, 0
    return "", 0, 0


def decode(data: bytes, size: tuple[int, int] | None = None, rgb: bool = True) -> np.ndarray:
    """Decode with OpenCV to uint8 (H, W, 3), RGB unless ``rgb=False`` (then OpenCV's BGR).

    ``size`` is (width, height) in pixels; resizing uses INTER_AREA (good for shrinking).
    Raises ``ValueError`` when the bytes do not decode.
    """
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("image bytes do not decode")
    if size is not None:
        w, h = int(size[0]), int(size[1])
        if w <= 0 or h <= 0:
            raise ValueError(f"image size {size} must be positive (width, height)")
        if (img.shape[1], img.shape[0]) != (w, h):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    if rgb:
        img = np.ascontiguousarray(img[:, :, ::-1])
    return img


def extension(fmt: str) -> str:
    return {"jpeg": "jpg", "jpg": "jpg", "png": "png"}.get(fmt.lower(), fmt.lower() or "bin")
