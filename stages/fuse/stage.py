"""fuse stage adapter: joins each denoised frame with its registration and fuses it with its registered
predecessors (``fuse.window`` of them, following the registration chain), weighted by sharpness.

Causal on purpose: a live mosaic should not wait for future frames. Instances share the work by seq;
each keeps the recent frames so it can fuse any of them."""
from __future__ import annotations

from collections import OrderedDict
from typing import Iterable, Literal

import cv2
import msgspec
import numpy as np

from pipeline.params import default_of
from pipeline.stage import Output, Stage
from schemas import Frame, FusedFrame, Registration
from schemas.messages import Message
from stages.fuse import core
from stages.imagemsg import from_array, image_of, require_image


class FuseParams(msgspec.Struct, forbid_unknown_fields=True):
    method: Literal["none", "average", "region", "wavelet"] = "none"
    window: int = 1                 # earlier frames fused into each frame
    sharper: float = 1.0            # region: a neighbour joins only if its sharpness is above this factor of the frame's
    activity: int = default_of(core.fuse, "window")  # region: side of the box whose Laplacian energy is the activity
    consistency: int = default_of(core.fuse, "consistency")  # region: side of the majority-vote box (1: no vote)
    feather: float = default_of(core.fuse, "feather")  # region: Gaussian sigma (px) of the seams (0: hard)
    wavelet: str = default_of(core.fuse, "wavelet_name")
    level: int = default_of(core.fuse, "level")
    transform: Literal["swt", "dwt"] = default_of(core.fuse, "transform")  # stationary (shift-invariant) or decimated
    match: float = default_of(core.fuse, "match")  # Burt & Kolczynski match threshold: average above, select below
    min_overlap: float = 0.5        # a neighbour must cover this fraction of the frame

    def __post_init__(self) -> None:
        import pywt
        if self.window < 0 or self.level < 1:
            raise ValueError("fuse.window must be >= 0 and fuse.level >= 1")
        if self.sharper < 0 or self.activity < 1 or self.consistency < 1 or self.feather < 0:
            raise ValueError("fuse.sharper and fuse.feather must be >= 0, fuse.activity and fuse.consistency >= 1")
        if not -1.0 <= self.match < 1.0:
            raise ValueError("fuse.match must be in [-1, 1)")
        if self.wavelet not in pywt.wavelist(kind="discrete"):
            raise ValueError(f"fuse.wavelet {self.wavelet!r} is not a discrete PyWavelets wavelet (e.g. db2, haar, sym4)")


def _missing_registration(seq: int, stamp: int) -> Registration:
    return Registration(seq=seq, stamp_ns=stamp, reference_seq=-1, model="identity",
                        H=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], status="failed", reason="registration never arrived")


def neighbours_into(seq: int, regs: dict[int, Registration], window: int) -> list[tuple[int, np.ndarray]]:
    """Up to ``window`` earlier frames reachable from ``seq`` along ok registrations, each with the
    homography from its pixels into frame ``seq``'s pixels."""
    out, s, to_seq = [], seq, np.eye(3)
    while len(out) < window:
        reg = regs.get(s)
        if reg is None or reg.status != "ok" or reg.reference_seq < 0 or reg.reference_seq not in regs:
            break
        R = np.asarray(reg.H, np.float64).reshape(3, 3)  # s pixels -> reference pixels
        to_seq = to_seq @ np.linalg.inv(R)
        s = reg.reference_seq
        out.append((s, to_seq / to_seq[2, 2]))
    return out


class FuseStage(Stage):
    name = "fuse"
    Params = FuseParams
    inputs = {"frame": Frame, "registration": Registration}
    outputs = {"frame": FusedFrame}
    stream_output = "frame"
    shardable = True

    def __init__(self, params: FuseParams, ctx) -> None:
        super().__init__(params, ctx)
        self.frames: OrderedDict[int, tuple[np.ndarray, float]] = OrderedDict()
        self.regs: OrderedDict[int, Registration] = OrderedDict()

    @classmethod
    def memory(cls, params: FuseParams) -> int:
        """What ``_remember`` keeps: the neighbours' frames and registrations."""
        return 4 * (params.window + 1)

    def _remember(self, seq: int, img: np.ndarray | None, sharp: float, reg: Registration) -> None:
        keep = self.params.window + 1
        self.regs[seq] = reg
        if img is not None:
            self.frames[seq] = (img, sharp)
        for d in (self.frames, self.regs):
            while len(d) > 4 * keep:
                d.popitem(last=False)

    def failed(self, seq: int, inputs: dict[str, Message], reason: str) -> FusedFrame:
        self.count("failed")
        frame = inputs.get("frame")
        stamp = frame.stamp_ns if isinstance(frame, Frame) else 0
        reg = inputs.get("registration")
        return FusedFrame(seq=seq, stamp_ns=stamp, source=getattr(frame, "source", ""), status="failed",
                          reason=reason, registration=reg if isinstance(reg, Registration) else
                          _missing_registration(seq, stamp))

    def observe(self, seq: int, inputs: dict[str, Message]) -> None:
        self._take(seq, inputs["frame"], inputs["registration"])

    def _take(self, seq: int, frame: Frame, reg: Registration) -> np.ndarray | None:
        """Remember the frame (its pixels if it is fused) and its registration; its pixels."""
        img = None
        if self.params.method == "none":
            require_image(frame)  # not fused: it only has to have one
        else:
            img = image_of(frame)
        self._remember(seq, img, frame.sharpness or 0.0, reg)
        return img

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        frame, reg = inputs["frame"], inputs["registration"]
        stamp = frame.stamp_ns
        img = self._take(seq, frame, reg)
        if self.params.method == "none" or img is None:
            yield "frame", FusedFrame(seq=seq, stamp_ns=stamp, source=frame.source, status="ok", registration=reg,
                                      image=frame.image, sharpness=frame.sharpness, fused_with=[seq])
            return
        fused, used = self._fuse(seq, img, frame.sharpness or 0.0)
        self.count("fused" if len(used) > 1 else "alone")
        image = from_array(fused) if len(used) > 1 else frame.image  # alone: the frame as it came, not re-encoded
        yield "frame", FusedFrame(seq=seq, stamp_ns=stamp, source=frame.source, status="ok", registration=reg,
                                  image=image, sharpness=frame.sharpness, fused_with=used)

    def _fuse(self, seq: int, img: np.ndarray, sharp: float) -> tuple[np.ndarray, list[int]]:
        p: FuseParams = self.params
        h, w = img.shape[:2]
        images, masks, weights, used = [img], [np.ones((h, w), bool)], [max(sharp, 1e-6)], [seq]
        for s, M in neighbours_into(seq, self.regs, p.window):
            if s not in self.frames:
                continue
            other, s_sharp = self.frames[s]
            if other.shape != img.shape or (p.method == "region" and s_sharp <= p.sharper * sharp):
                continue  # region fusion takes only what a sharper neighbour adds
            warped = cv2.warpPerspective(other, M, (w, h), flags=cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), M, (w, h), flags=cv2.INTER_NEAREST) > 0
            if mask.mean() < p.min_overlap:
                continue
            images.append(warped)
            masks.append(mask)
            weights.append(max(s_sharp, 1e-6))
            used.append(s)
        return core.fuse(images, masks, p.method, weights, wavelet_name=p.wavelet, level=p.level,
                         transform=p.transform, match=p.match, window=p.activity, consistency=p.consistency,
                         feather=p.feather), used
