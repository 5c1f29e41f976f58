"""fuse stage adapter: joins each denoised frame with its registration and fuses it with its neighbours."""
from __future__ import annotations

from typing import Iterable, Literal

import msgspec

from pipeline.stage import Input, Output, Stage
from schemas import Frame, FusedFrame, Registration
from schemas.messages import Message


class FuseParams(msgspec.Struct, forbid_unknown_fields=True):
    method: Literal["none"] = "none"


def _missing_registration(seq: int, stamp: int) -> Registration:
    return Registration(seq=seq, stamp_ns=stamp, reference_seq=-1, model="identity",
                        H=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], status="failed", reason="registration never arrived")


class FuseStage(Stage):
    name = "fuse"
    Params = FuseParams
    inputs = (Input("frame", "denoise", "frame", Frame), Input("registration", "register", "registration",
                                                              Registration))
    outputs = {"frame": FusedFrame}
    stream_output = "frame"

    def process(self, seq: int, inputs: dict[str, Message], owned: bool) -> Iterable[Output]:
        frame = inputs.get("frame")
        reg = inputs.get("registration")
        stamp = frame.stamp_ns if isinstance(frame, Frame) else 0
        if not isinstance(reg, Registration):
            reg = _missing_registration(seq, stamp)
        if not isinstance(frame, Frame) or frame.image is None:
            reason = frame.reason if isinstance(frame, Frame) else "input frame never arrived"
            self.count("failed")
            yield "frame", FusedFrame(seq=seq, stamp_ns=stamp, source=getattr(frame, "source", ""),
                                      status="failed", reason=reason, registration=reg)
            return
        yield "frame", FusedFrame(seq=seq, stamp_ns=stamp, source=frame.source, status="ok", registration=reg,
                                  image=frame.image, sharpness=frame.sharpness, fused_with=[seq])
