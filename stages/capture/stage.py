"""capture stage adapter: publishes the frames of ``capture.source`` in order (with their attitude, and the
attitude stream), then end of stream. A live camera never waits for the pipeline: a frame it cannot take
is dropped here, once, counted and published as ``dropped`` so the recording shows exactly what happened."""
from __future__ import annotations

import math
import threading
from typing import Iterator, Literal

import msgspec
import numpy as np

from pipeline.recording import messages
from pipeline.stage import Output, Stage
from schemas import Attitude, DecodeError, Frame, Image, decode
from schemas.messages import AttitudeWindow
from stages.capture import attitude, sources
from stages.imagemsg import from_array


class CaptureParams(msgspec.Struct, forbid_unknown_fields=True):
    source: str = ""
    fps: float = 25.0                # frame rate of folders (videos carry their own)
    encoding: Literal["source", "bgr8", "mono8", "jpeg"] = "source"  # source: a JPEG file's own bytes, else bgr8
    jpeg_quality: int = 90
    max_frames: int = 0
    max_side: int = 2048             # px: larger frames are halved until their long side fits; 0: full size
    stream: str = "cam0"
    attitude: str = ""               # CSV: t_ns,qw,qx,qy,qz or Time (ms), q_i, q_j, q_k, q_s
    attitude_offset_ms: float = 0.0  # added to the log's times to put them on the frames' clock
    attitude_frame: Literal["world_to_body", "body_to_world"] = "world_to_body"  # the source's convention

    def __post_init__(self) -> None:
        if not 0 < self.fps < math.inf:
            raise ValueError(f"capture.fps={self.fps:g}: the frame rate must be a finite number > 0")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"capture.jpeg_quality={self.jpeg_quality}: give a quality in 1..100")
        if self.max_frames < 0:
            raise ValueError(f"capture.max_frames={self.max_frames}: give a count >= 0 (0: every frame)")
        if not abs(self.attitude_offset_ms) <= 10_000:
            raise ValueError(f"capture.attitude_offset_ms={self.attitude_offset_ms:g}: give the gyro clock's "
                             "offset in milliseconds, within +-10000")
        if self.max_side and self.max_side < 256:
            raise ValueError(f"capture.max_side={self.max_side}: give a long side of at least 256 px, or 0 to keep "
                             "frames at their full size")


class CaptureStage(Stage):
    name = "capture"
    Params = CaptureParams
    outputs = {"frame": Frame, "attitude": Attitude}
    stream_output = "frame"

    def __init__(self, params: CaptureParams, ctx) -> None:
        super().__init__(params, ctx)
        self.live = params.source.startswith("camera:")
        self.log = attitude.read_csv(params.attitude) if params.attitude else None

    @classmethod
    def preflight(cls, params: CaptureParams) -> int | None:
        if params.attitude:
            try:
                attitude.read_csv(params.attitude)
            except attitude.AttitudeError as exc:
                raise ValueError(str(exc)) from None
        n = sources.count(params.source)
        if sources.check(params.source) == "mcap":
            n = sum(1 for m in messages(params.source) if m.topic.endswith("/capture/frame"))
        if n == 0:
            raise ValueError(f"{params.source} holds no frames (empty, cut before its first frame, or not a "
                             "video or recording of capture frames): check the file")
        return min(n, params.max_frames) if (n is not None and params.max_frames) else n

    @classmethod
    def frame_size(cls, params: CaptureParams) -> tuple[int, int] | None:
        try:
            return sources.first_size(params.source, params.max_side)
        except sources.SourceError as exc:
            raise ValueError(str(exc)) from None

    def dropped(self, frame: Frame) -> Frame:
        """What a live source publishes instead of a frame the pipeline had no room for."""
        self.count("dropped")
        return msgspec.structs.replace(frame, status="dropped", reason="pipeline busy (live source)", image=None)

    def _attitude(self, stamp_ns: int, given: np.ndarray | None) -> list[float] | None:
        """The frame's attitude: from the log when there is one, else the source's own. A frame outside the
        log has none (counted): the log's first or last sample held over the frames before or after it would
        tell the register stage the camera did not turn, and pairs registered by that are worse than without
        a gyro (an IMU log that starts 2.6 s after the camera: 20 px off against 7 at frame 24)."""
        if self.log is not None:
            q, inside = attitude.at(self.log[0], self.log[1],
                                    stamp_ns - int(round(self.params.attitude_offset_ms * 1e6)))
            if not inside:
                self.count("attitude_outside_log")
                return None
            return attitude.world_to_body(q, self.params.attitude_frame)
        return None if given is None else attitude.world_to_body(given, self.params.attitude_frame)

    def produce(self, stop: threading.Event) -> Iterator[Output]:
        p: CaptureParams = self.params
        if sources.check(p.source) == "mcap":
            yield from self._replay_recording(stop)
            return
        for seq, raw in enumerate(sources.limited(sources.frames(p.source, p.fps, stop, max_side=p.max_side), p.max_frames)):
            if stop.is_set():
                return
            q = self._attitude(raw.stamp_ns, raw.attitude)
            if q is not None:
                yield "attitude", Attitude(stream=p.stream, seq=seq, stamp_ns=raw.stamp_ns, q=q)
            if raw.image is None:
                self.count("unreadable")
                self.ctx.log(f"seq {seq}: {raw.reason}; reported as unreadable")
                yield "frame", Frame(stream=p.stream, seq=seq, stamp_ns=raw.stamp_ns, source=raw.source,
                                     status="unreadable", reason=raw.reason, attitude=q)
                continue
            if raw.full_size is not None:
                self._reduced(raw)
            if p.encoding == "source" and raw.jpeg is not None:  # lossless and small: what the camera wrote
                img = Image(width=raw.image.shape[1], height=raw.image.shape[0], encoding="jpeg", data=raw.jpeg)
            else:
                img = from_array(sources.as_uint8(raw.image), "bgr8" if p.encoding == "source" else p.encoding,
                                 p.jpeg_quality)
            yield "frame", Frame(stream=p.stream, seq=seq, stamp_ns=raw.stamp_ns, source=raw.source, image=img,
                                 attitude=q, attitude_log=msgspec.UNSET if self.log is None else
                                 AttitudeWindow(**attitude.window(*self.log, raw.stamp_ns)))

    def _reduced(self, raw: sources.RawFrame) -> None:
        """Count a frame halved to ``capture.max_side``; the first one says so in the log and the report."""
        self.count("reduced")
        if "resolution" not in self.reports:
            (w, h), (fw, fh) = (raw.image.shape[1], raw.image.shape[0]), raw.full_size
            self.reports["resolution"] = {"max_side": self.params.max_side, "source_width": fw,
                                          "source_height": fh, "width": w, "height": h}
            self.ctx.log(f"{raw.source}: {fw}x{fh} frames are worked on at {w}x{h} (capture.max_side="
                         f"{self.params.max_side}; 0 keeps the full size); transforms are in those pixels")

    def _replay_recording(self, stop: threading.Event) -> Iterator[Output]:
        """An MCAP source: its recorded capture frames and attitude, in recorded order, as they were."""
        n = 0
        for m in messages(self.params.source):
            if stop.is_set() or (self.params.max_frames and n >= self.params.max_frames):
                return
            kind = m.topic.rsplit("/", 2)
            if kind[-2:] == ["capture", "frame"] or kind[-2:] == ["capture", "attitude"]:
                try:
                    msg = decode(m.data, Frame if kind[-1] == "frame" else Attitude)
                except DecodeError as exc:
                    self.count("undecodable")
                    self.ctx.log(f"{m.topic}: {exc}; skipped")
                    continue
                n += kind[-1] == "frame"
                yield kind[-1], msg
