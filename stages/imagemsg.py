"""Conversions between Image messages and numpy arrays (used by stage adapters only)."""
from __future__ import annotations

import cv2
import numpy as np

from schemas import Image


class ImageError(ValueError):
    """An image payload that cannot be turned into pixels."""


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_frame(data: bytes) -> tuple[int, int, int] | None:
    """(width, height, components) from a JPEG's frame header, read without decoding; None if there is none."""
    i = 2 if data[:2] == b"\xff\xd8" else len(data)
    while i + 10 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        length = int.from_bytes(data[i + 2: i + 4], "big")
        if marker in _SOF:
            return int.from_bytes(data[i + 7: i + 9], "big"), int.from_bytes(data[i + 5: i + 7], "big"), data[i + 9]
        i += 2 + length
    return None


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, read without decoding; None if there is none."""
    frame = jpeg_frame(data)
    return frame[:2] if frame else None


def to_array(img: Image) -> np.ndarray:
    """Pixels of an Image message: HxW uint8 for mono8, HxWx3 BGR for bgr8 and colour JPEG. A JPEG whose
    header disagrees with the message's size is refused before decoding (no decompression bombs)."""
    if img.encoding == "jpeg":
        size = jpeg_size(img.data)
        if size != (img.width, img.height):
            raise ImageError(f"jpeg header says {size[0]}x{size[1]}, message says {img.width}x{img.height}"
                             if size else "jpeg payload has no frame header")
        arr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ImageError("jpeg payload does not decode")
        if arr.shape[:2] != (img.height, img.width):
            raise ImageError(f"jpeg is {arr.shape[1]}x{arr.shape[0]}, message says {img.width}x{img.height}")
        return arr
    shape = (img.height, img.width) if img.encoding == "mono8" else (img.height, img.width, 3)
    return np.frombuffer(img.data, np.uint8).reshape(shape)


def from_array(arr: np.ndarray, encoding: str = "raw", jpeg_quality: int = 90) -> Image:
    """An Image message from uint8 pixels; ``raw`` picks mono8 or bgr8 from the shape."""
    arr = np.ascontiguousarray(arr, dtype=np.uint8)
    h, w = arr.shape[:2]
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ImageError("jpeg encoding failed")
        return Image(width=w, height=h, encoding="jpeg", data=buf.tobytes())
    if encoding == "mono8" and arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
    return Image(width=w, height=h, encoding="mono8" if arr.ndim == 2 else "bgr8", data=arr.tobytes())


def grey(arr: np.ndarray) -> np.ndarray:
    """Grey uint8 view of an image."""
    return arr if arr.ndim == 2 else cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
