"""Conversions between Image messages and numpy arrays (used by stage adapters only)."""
from __future__ import annotations

import cv2
import numpy as np
import simplejpeg

from pipeline.stage import InputError
from schemas import MAX_HEIGHT, MAX_PIXELS, MAX_WIDTH, Image
from stages.geometry import grey

MIN_SIDE = 32  # px: the smallest frame side any stage accepts (a few blocks to match, a canvas to blend)


class ImageError(InputError):
    """An image payload that cannot be turned into pixels (raised in a stage, the runner fails the seq)."""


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


def size_problem(width: int, height: int) -> str | None:
    """Why a ``width`` x ``height`` frame is refused (too small or too large for the pipeline), or None."""
    if width < MIN_SIDE or height < MIN_SIDE:
        return f"image {width}x{height} is too small: frames must be at least {MIN_SIDE}x{MIN_SIDE} px"
    if width > MAX_WIDTH or height > MAX_HEIGHT or width * height > MAX_PIXELS:
        return (f"image {width}x{height} is too large: the limit is {MAX_WIDTH}x{MAX_HEIGHT} px and "
                f"{MAX_PIXELS / 1e6:g} megapixels")
    return None


def jpeg_damage(data: bytes) -> str | None:
    """libjpeg's own complaint about a JPEG ("Premature end of JPEG file", "Corrupt JPEG data: ...", which
    OpenCV only logs while it returns the grey-filled rest), or None when it decodes cleanly. libjpeg-turbo's
    strict mode turns those warnings into errors; decoding at 1/8 scale still reads every entropy-coded byte."""
    try:
        space = simplejpeg.decode_jpeg_header(data)[2]
        simplejpeg.decode_jpeg(data, colorspace={"Gray": "GRAY", "CMYK": "CMYK"}.get(space, "RGB"), strict=True,
                               min_height=1, min_width=1, min_factor=8)
    except ValueError as exc:
        return str(exc).strip() or "does not decode"
    return None


def jpeg_problem(data: bytes) -> str | None:
    """Why a JPEG's bytes make no usable frame, checked before decoding: the size its header says
    (``size_problem``) or libjpeg's warnings (``jpeg_damage``); None when there is nothing wrong."""
    header = jpeg_size(data)
    if header and (problem := size_problem(*header)):
        return problem
    damage = jpeg_damage(data)
    return f"damaged JPEG: {damage}" if damage else None


def _png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, None if it is no PNG."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def reduction(width: int, height: int, max_side: int) -> int:
    """The factor (1, 2, 4 or 8) that halves a ``width`` x ``height`` image until its long side is at most
    ``max_side`` (1 when ``max_side`` is 0; 8 at most): the factors libjpeg decodes at directly."""
    r = 1
    while max_side and r < 8 and max(width, height) > max_side * r:
        r *= 2
    return r


def shrink(img: np.ndarray, r: int) -> np.ndarray:
    """``img`` at 1/``r`` of its size by area averaging, sized as libjpeg's scaled decoding sizes it."""
    if r == 1:
        return img
    h, w = img.shape[:2]
    return cv2.resize(img, (-(-w // r), -(-h // r)), interpolation=cv2.INTER_AREA)


def decode_image(data: bytes, *, max_side: int = 0) -> tuple[np.ndarray | None, str]:
    """The pixels of an image file's bytes, or None and why not (``decode_scaled`` without the size)."""
    img, reason, _ = decode_scaled(data, max_side=max_side)
    return img, reason


def decode_scaled(data: bytes, *, max_side: int = 0) -> tuple[np.ndarray | None, str, tuple[int, int] | None]:
    """The pixels of an image file's bytes, or None and why not: empty, too small or too large (from the
    header, before anything is allocated), a damaged JPEG (libjpeg's warning), or no decodable image; and
    the image's own (width, height). An image whose long side exceeds ``max_side`` (0: no limit) comes
    halved (``reduction``): a JPEG decoded at that scale by libjpeg itself (its DCT scaling, cheaper than a
    whole decode), other formats area-averaged after decoding."""
    if not data:
        return None, "empty file (0 bytes)", None
    is_jpeg = data[:2] == b"\xff\xd8"
    header = jpeg_size(data) if is_jpeg else _png_size(data)
    problem = jpeg_problem(data) if is_jpeg else size_problem(*header) if header else None
    if problem:
        return None, problem, header
    r = reduction(*header, max_side) if header and is_jpeg else 1
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[r])  # as imread: EXIF orientation applied
    except cv2.error:
        img = None
    if img is None:
        return None, "not a decodable image (or a damaged one)", header
    size = (img.shape[1], img.shape[0]) if not is_jpeg else \
        header if (img.shape[1] >= img.shape[0]) == (header[0] >= header[1]) else header[::-1]  # EXIF turned it
    if not is_jpeg:
        img = shrink(img, reduction(img.shape[1], img.shape[0], max_side))
    problem = size_problem(img.shape[1], img.shape[0])
    return (None, problem, size) if problem else (img, "", size)


def read_image(path: str) -> np.ndarray:
    """The pixels of an image file (``decode_image``); ImageError saying why not."""
    try:
        data = open(path, "rb").read()
    except OSError as exc:
        raise ImageError(f"cannot read image {path}: {exc.strerror}") from None
    img, reason = decode_image(data)
    if img is None:
        raise ImageError(f"image {path}: {reason}")
    return img


def to_array(img: Image) -> np.ndarray:
    """Pixels of an Image message: HxW uint8 for mono8, HxWx3 BGR for bgr8 and colour JPEG. A JPEG whose
    header disagrees with the message's size is refused before decoding (no decompression bombs), and so is
    a damaged JPEG and a frame of a size no stage takes (``size_problem``)."""
    if img.encoding == "jpeg" and (size := jpeg_size(img.data)) != (img.width, img.height):
        raise ImageError(f"jpeg header says {size[0]}x{size[1]}, message says {img.width}x{img.height}"
                         if size else "jpeg payload has no frame header")
    problem = size_problem(img.width, img.height)
    if problem:
        raise ImageError(problem)
    if img.encoding == "jpeg":
        damage = jpeg_damage(img.data)
        if damage:
            raise ImageError(f"damaged jpeg: {damage}")
        arr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ImageError("jpeg payload does not decode")
        if arr.shape[:2] != (img.height, img.width):
            raise ImageError(f"jpeg is {arr.shape[1]}x{arr.shape[0]}, message says {img.width}x{img.height}")
        return arr
    shape = (img.height, img.width) if img.encoding == "mono8" else (img.height, img.width, 3)
    return np.frombuffer(img.data, np.uint8).reshape(shape)


def require_image(msg) -> Image:
    """The image of a frame-like message (``image``, ``status``, ``reason``); ImageError with its reason when
    it has none (it failed upstream): the runner then fails the seq."""
    if msg.image is None:
        raise ImageError(msg.reason or f"frame {msg.status}")
    return msg.image


def image_of(msg) -> np.ndarray:
    """The pixels of a frame-like message; ImageError when it has none or they do not decode."""
    return to_array(require_image(msg))


def from_array(arr: np.ndarray, encoding: str = "raw", jpeg_quality: int = 90) -> Image:
    """An Image message from uint8 pixels; ``raw`` picks mono8 or bgr8 from the shape."""
    arr = np.ascontiguousarray(arr, dtype=np.uint8)
    h, w = arr.shape[:2]
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ImageError("jpeg encoding failed")
        return Image(width=w, height=h, encoding="jpeg", data=buf.tobytes())
    if encoding == "mono8":
        arr = grey(arr)
    return Image(width=w, height=h, encoding="mono8" if arr.ndim == 2 else "bgr8", data=arr.tobytes())
