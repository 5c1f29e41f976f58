"""Raw MJPEG streams (concatenated JPEGs, as .mjpeg/.mjpg files): split into their JPEGs by the markers, each
checked as a folder's photo is (``jpeg_problem``) before FFmpeg decodes the clean ones. FFmpeg alone hides a
damaged JPEG (it returns it grey-filled) and a stream cut mid-frame (its half-decoded last frame)."""
from __future__ import annotations

import io
import mmap
import re
from collections import deque
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from stages.imagemsg import jpeg_problem

SUFFIXES = {".mjpeg", ".mjpg"}
SOI = b"\xff\xd8\xff"  # start of image, then its first marker
_SCAN_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")  # in entropy-coded data: not FF00 (a stuffed FF), RSTn, fill
UNDECODED = "not a decodable image (or a damaged one)"  # a clean JPEG FFmpeg gave no frame for


def is_mjpeg(path: Path) -> bool:
    """Whether ``path`` is a raw MJPEG stream: a .mjpeg/.mjpg file that starts with a JPEG (else, an AVI or an
    HTTP multipart dump so named, it is read as any other video)."""
    if path.suffix.lower() not in SUFFIXES:
        return False
    with open(path, "rb") as f:
        return f.read(len(SOI)) == SOI


def jpeg_end(data, start: int) -> int:
    """Where the JPEG whose SOI is at ``start`` ends: just past its EOI; for one cut or damaged before its EOI,
    where the next JPEG starts (the end of ``data`` if none does). Segments are skipped by their lengths (an
    EXIF thumbnail's markers stay inside its APP1), a scan's entropy-coded data up to its next marker."""
    i = last = start + 2
    while i + 1 < len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xD9:
            return i + 2
        if marker == 0xD8:
            return i
        last = i
        if marker == 0xFF:
            i += 1
        elif 0xD0 <= marker <= 0xD7 or marker == 0x01:  # RSTn, TEM: no length
            i += 2
        else:
            length = int.from_bytes(data[i + 2: i + 4], "big")
            if length < 2:
                break
            i += 2 + length
            if marker == 0xDA:
                scan = _SCAN_MARKER.search(data, i)
                i = scan.start() if scan else len(data)
    after = data.find(SOI, last + 2)
    return after if after >= 0 else len(data)


def split(data) -> Iterator[bytes]:
    """The JPEGs of an MJPEG stream's bytes, in order, each from its SOI to its end (``jpeg_end``); bytes
    between them are skipped."""
    start = data.find(SOI)
    while start >= 0:
        end = jpeg_end(data, start)
        yield data[start:end]
        start = data.find(SOI, end)


def jpegs(path: Path) -> Iterator[bytes]:
    """The JPEGs of an MJPEG file (``split``), read through a memory map: a long stream is not loaded whole."""
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        yield from split(data)


class CheckedStream(io.BufferedIOBase):
    """An MJPEG file's clean JPEGs as one byte stream, for FFmpeg to decode (``cv2.VideoCapture`` reads it):
    each JPEG is checked as FFmpeg reads up to it, and its problem ("" for a clean one) queued in stream
    order until ``frames`` pairs it with what FFmpeg decoded."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self._jpegs = jpegs(path)
        self._buffer = bytearray()
        self._problems: deque[str] = deque()

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        """Up to ``size`` bytes of the clean JPEGs (all that are left for a negative size)."""
        while size < 0 or len(self._buffer) < size:
            if not self._check_next():
                break
        size = len(self._buffer) if size < 0 else size
        out = bytes(self._buffer[:size])
        del self._buffer[:size]
        return out

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        """-1: the stream cannot be moved, nor its size known (OpenCV asks so); an exception here would abort."""
        return -1

    def _check_next(self) -> bool:
        """Check the next JPEG, queue its problem and buffer it if clean; False at the end of the file."""
        jpeg = next(self._jpegs, None)
        if jpeg is None:
            return False
        problem = jpeg_problem(jpeg) or ""
        self._problems.append(problem)
        if not problem:
            self._buffer += jpeg
        return True

    def frames(self, cap: cv2.VideoCapture) -> Iterator[tuple[np.ndarray | None, str]]:
        """Every JPEG of the file in order: the pixels ``cap`` decoded from this stream, or None and why not."""
        while self._problems or self._check_next():
            problem = self._problems.popleft()
            if problem:
                yield None, problem
                continue
            ok, img = cap.read()  # FFmpeg's next frame is this clean JPEG's: it saw no other since the last
            yield (img, "") if ok else (None, UNDECODED)

    def close(self) -> None:
        self._jpegs.close()
        super().close()
