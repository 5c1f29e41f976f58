"""Frame sources. Each yields ``RawFrame``s in input order; an unreadable item is yielded with ``image=None``
and a reason, so it keeps its seq and is reported instead of silently vanishing.

Source specs: an image folder (sorted by name; a simulated flight's folder: its frames), a video file (a
raw MJPEG stream's JPEGs each checked as a folder's photo is: ``read_mjpeg``),
``camera:N`` (an OpenCV device, live), ``synthetic:key=value,...`` (the flight simulator; attitude included)
and an MCAP recording (handled by the capture stage, which re-publishes its recorded capture messages)."""
from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from stages.capture import mjpeg
from stages.imagemsg import decode_image, decode_scaled, jpeg_frame, jpeg_problem, jpeg_size, reduction, shrink, \
    size_problem

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}
VIDEO_SUFFIXES = {".mjpeg", ".mjpg", ".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}


class SourceError(ValueError):
    """A source that does not exist or cannot be opened."""


@dataclass
class RawFrame:
    source: str
    stamp_ns: int
    image: np.ndarray | None
    reason: str = ""
    attitude: np.ndarray | None = None  # (w, x, y, z), when the source knows it
    jpeg: bytes | None = None           # the file's own JPEG bytes, when they decode to exactly ``image``
    full_size: tuple[int, int] | None = None  # (width, height) of the source's own image, when ``image`` is smaller


def folder_files(path: Path) -> list[Path]:
    """A folder's images sorted by name; of a folder ``flapstitch simulate`` wrote, those of its ``frames/``
    (beside them lies the map the flight was flown over, map.png, which is no frame)."""
    if (path / "flight.json").is_file() and (path / "frames").is_dir():
        path = path / "frames"
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        inner = _image_folder_inside(path)
        hint = f"; its folder {inner.name}/ does: pass {inner}" if inner else ""
        raise SourceError(f"{path} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))}){hint}")
    return files


def _image_folder_inside(path: Path) -> Path | None:
    """The first folder directly inside ``path`` that holds images (a survey's ``images/``), if any."""
    for d in sorted(p for p in path.iterdir() if p.is_dir()):
        try:
            if any(p.suffix.lower() in IMAGE_SUFFIXES for p in d.iterdir()):
                return d
        except OSError:
            continue
    return None


def read_folder(path: Path, fps: float, max_side: int = 0) -> Iterator[RawFrame]:
    """Images of a folder sorted by name, stamped at ``fps``, halved until their long side is at most
    ``max_side`` (``decode_scaled``); a file that is no usable image keeps its seq as an unreadable frame
    with the reason."""
    for i, f in enumerate(folder_files(path)):
        stamp = int(round(i * 1e9 / fps))
        try:
            data = f.read_bytes()
        except OSError as exc:
            yield RawFrame(f.name, stamp, None, f"cannot read {f.name}: {exc.strerror}")
            continue
        img, reason, size = decode_scaled(data, max_side=max_side)
        if img is None:
            yield RawFrame(f.name, stamp, None, f"{f.name}: {reason}")
        elif size != (img.shape[1], img.shape[0]):
            yield RawFrame(f.name, stamp, img, full_size=size)
        else:
            yield RawFrame(f.name, stamp, img, jpeg=data if _plain_colour_jpeg(data) else None)


def _plain_colour_jpeg(data: bytes) -> bool:
    """Whether ``data`` is a colour JPEG that decodes the same with and without its EXIF orientation (then a
    consumer decoding the bytes as they are sees the image the source meant). Checked at 1/8 scale: cheap."""
    frame = jpeg_frame(data)
    if frame is None or frame[2] != 3:
        return False
    buf = np.frombuffer(data, np.uint8)
    plain = cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_8 | cv2.IMREAD_IGNORE_ORIENTATION)
    turned = cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_8)
    return plain is not None and turned is not None and plain.shape == turned.shape and np.array_equal(plain, turned)


def open_video(spec: str) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(spec)
    if not cap.isOpened():
        raise SourceError(f"cannot open video {spec}")
    return cap


def read_video(path: Path, fps: float) -> Iterator[RawFrame]:
    """Frames of a video file; stamps from the container, or from ``fps`` where it has none."""
    cap = open_video(str(path))
    rate = cap.get(cv2.CAP_PROP_FPS) or fps
    try:
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            problem = size_problem(img.shape[1], img.shape[0])
            yield RawFrame(f"{path.name}#{i}", int(round(i * 1e9 / rate)), None if problem else img, problem or "")
            i += 1
    finally:
        cap.release()


def read_mjpeg(path: Path, fps: float) -> Iterator[RawFrame]:
    """Frames of a raw MJPEG stream (``mjpeg.split``), named and stamped as ``read_video`` names and stamps a
    video's: each JPEG checked as a folder's photo is (``jpeg_problem``: its header's size, libjpeg's
    warnings), one that fails unreadable with its reason while the stream goes on; the clean ones decoded
    by FFmpeg, as any video is (the same pixels)."""
    with mjpeg.CheckedStream(path) as stream:
        cap = cv2.VideoCapture(stream, cv2.CAP_FFMPEG, [])
        rate = cap.get(cv2.CAP_PROP_FPS) or fps
        try:
            for i, (img, problem) in enumerate(stream.frames(cap)):
                name = f"{path.name}#{i}"
                yield RawFrame(name, int(round(i * 1e9 / rate)), img, f"{name}: {problem}" if problem else "")
        finally:
            cap.release()


def read_camera(spec: str, stop) -> Iterator[RawFrame]:
    """Frames of a live camera (``camera:N``), stamped by the monotonic clock at capture."""
    import time
    cap = cv2.VideoCapture(int(spec.split(":", 1)[1]))
    if not cap.isOpened():
        raise SourceError(f"cannot open {spec}: no such camera, or it is in use")
    try:
        i, t0 = 0, time.monotonic_ns()
        while not stop.is_set():
            ok, img = cap.read()
            if not ok:
                break
            yield RawFrame(f"{spec}#{i}", time.monotonic_ns() - t0, img)
            i += 1
    finally:
        cap.release()


def synthetic(spec: str) -> tuple["simulate.FlightConfig", np.ndarray | None]:
    from stages.capture import simulate
    try:
        cfg, map_path = simulate.parse_spec(spec)
    except ValueError as exc:
        raise SourceError(str(exc)) from None
    if not map_path:
        return cfg, None
    img = cv2.imread(map_path, cv2.IMREAD_COLOR)
    if img is None:
        raise SourceError(f"synthetic source: cannot read map image {map_path}")
    return cfg, img


def read_synthetic(spec: str) -> Iterator[RawFrame]:
    from stages.capture import simulate
    cfg, map_img = synthetic(spec)
    for f in simulate.Flight(cfg, map_img).frames():
        yield RawFrame(f"synthetic#{f.seq}", f.stamp_ns, f.image, attitude=f.q)


def check(spec: str) -> str:
    """Validate a source spec before anything starts; return its kind. Raises SourceError."""
    if not spec:
        raise SourceError("no source given: name an image folder, a video file, camera:N, synthetic: "
                          "or an MCAP recording")
    if spec.startswith("synthetic:"):
        synthetic(spec)
        return "synthetic"
    if spec.startswith("camera:"):
        if not spec.split(":", 1)[1].isdigit():
            raise SourceError(f"{spec}: give the camera's device number, e.g. camera:0")
        cap = cv2.VideoCapture(int(spec.split(":", 1)[1]))
        opened = cap.isOpened()
        cap.release()
        if not opened:
            raise SourceError(f"cannot open {spec}: no such camera, or it is in use")
        return "camera"
    path = Path(spec)
    if not path.exists():
        raise SourceError(f"source {spec} does not exist: give an image folder or a video file")
    if path.is_dir():
        folder_files(path)
        return "folder"
    if path.suffix.lower() in IMAGE_SUFFIXES:
        raise SourceError(f"source {spec} is a single image: give the folder that holds the frames")
    if path.suffix.lower() == ".mcap":
        return "mcap"
    if mjpeg.is_mjpeg(path):
        return "mjpeg"
    open_video(spec).release()
    return "video"


def count(spec: str) -> int | None:
    """How many frames a source holds, where that is known up front (raises SourceError if unusable)."""
    kind = check(spec)
    if kind == "folder":
        return len(folder_files(Path(spec)))
    if kind == "synthetic":
        return synthetic(spec)[0].frames
    if kind in ("camera", "mcap"):
        return None
    if kind == "mjpeg":
        return sum(1 for _ in mjpeg.jpegs(Path(spec)))
    cap = open_video(spec)
    counted = False
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0 and os.path.getsize(spec) < 64 << 20:  # raw streams (MJPEG) have no count: grab them
            n, counted = 0, True
            while cap.grab():
                n += 1
    finally:
        cap.release()
    return n if n > 0 or counted else None


def first_size(spec: str, max_side: int = 0) -> tuple[int, int] | None:
    """(width, height) of a source's first usable frame as ``frames`` gives it (halved to ``max_side``),
    where it can be known before the run (not for a camera or a recording)."""
    kind = check(spec)
    size = None
    if kind == "synthetic":
        cfg = synthetic(spec)[0]
        size = cfg.width, cfg.height
    elif kind == "folder":
        for f in folder_files(Path(spec)):
            img, _ = decode_image(f.read_bytes(), max_side=max_side) if os.access(f, os.R_OK) else (None, "")
            if img is not None:
                return img.shape[1], img.shape[0]
    elif kind == "mjpeg":
        size = next((jpeg_size(j) for j in mjpeg.jpegs(Path(spec)) if not jpeg_problem(j)), None)
    elif kind == "video":
        cap = open_video(spec)
        ok, img = cap.read()
        cap.release()
        size = (img.shape[1], img.shape[0]) if ok else None
    if size is None:
        return None
    r = reduction(*size, max_side)
    return -(-size[0] // r), -(-size[1] // r)


def frames(spec: str, fps: float, stop=None, *, max_side: int = 0) -> Iterator[RawFrame]:
    """All frames of a source spec, in order (a camera until ``stop`` is set), halved until their long side
    is at most ``max_side`` (0: as they come)."""
    kind = check(spec)
    if kind == "folder":
        return read_folder(Path(spec), fps, max_side)
    if kind == "synthetic":
        it = read_synthetic(spec)
    elif kind == "camera":
        it = read_camera(spec, stop)
    elif kind == "mjpeg":
        it = read_mjpeg(Path(spec), fps)
    else:
        it = read_video(Path(spec), fps)
    return halved(it, max_side) if max_side else it


def halved(it: Iterator[RawFrame], max_side: int) -> Iterator[RawFrame]:
    """``it``'s frames, each halved (area averaging) until its long side is at most ``max_side``."""
    for f in it:
        if f.image is not None and (r := reduction(f.image.shape[1], f.image.shape[0], max_side)) > 1:
            f = replace(f, image=shrink(f.image, r), full_size=(f.image.shape[1], f.image.shape[0]))
        yield f


def limited(it: Iterator[RawFrame], max_frames: int) -> Iterator[RawFrame]:
    for i, f in enumerate(it):
        if max_frames and i >= max_frames:
            return
        yield f


def as_uint8(img: np.ndarray) -> np.ndarray:
    return img if img.dtype == np.uint8 else cv2.convertScaleAbs(img)
