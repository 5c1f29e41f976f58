"""capture stage adapter: publishes the frames of ``capture.source`` in order, then end of stream."""
from __future__ import annotations

import threading
from typing import Iterator, Literal

import msgspec

from pipeline.stage import Output, Stage
from schemas import Frame
from stages.capture import sources
from stages.imagemsg import from_array


class CaptureParams(msgspec.Struct, forbid_unknown_fields=True):
    source: str = ""
    fps: float = 25.0
    encoding: Literal["bgr8", "mono8", "jpeg"] = "bgr8"
    jpeg_quality: int = 90
    max_frames: int = 0
    stream: str = "cam0"


class CaptureStage(Stage):
    name = "capture"
    Params = CaptureParams
    outputs = {"frame": Frame}
    stream_output = "frame"

    @classmethod
    def preflight(cls, params: CaptureParams) -> int | None:
        n = sources.count(params.source)
        return min(n, params.max_frames) if (n is not None and params.max_frames) else n

    def produce(self, stop: threading.Event) -> Iterator[Output]:
        p: CaptureParams = self.params
        for seq, raw in enumerate(sources.limited(sources.frames(p.source, p.fps), p.max_frames)):
            if stop.is_set():
                return
            if raw.image is None:
                self.count("unreadable")
                self.ctx.log(f"seq {seq}: {raw.reason}; reported as unreadable")
                yield "frame", Frame(stream=p.stream, seq=seq, stamp_ns=raw.stamp_ns, source=raw.source,
                                     status="unreadable", reason=raw.reason)
                continue
            img = from_array(sources.as_uint8(raw.image), p.encoding, p.jpeg_quality)
            yield "frame", Frame(stream=p.stream, seq=seq, stamp_ns=raw.stamp_ns, source=raw.source, image=img)
