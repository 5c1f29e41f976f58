"""denoise stage adapter: filters each frame and attaches its sharpness."""
from __future__ import annotations

from typing import Iterable, Literal

import msgspec

from pipeline.params import default_of
from pipeline.stage import Output, Stage
from schemas import Frame
from schemas.messages import Message
from stages.denoise import core
from stages.imagemsg import from_array, to_array


class DenoiseParams(msgspec.Struct, forbid_unknown_fields=True):
    """``core.denoise``'s options, with its defaults."""

    method: Literal["none", "gaussian", "median", "bilateral", "nlmeans"] = default_of(core.denoise, "method")
    sigma: float = default_of(core.denoise, "sigma")
    ksize: int = default_of(core.denoise, "ksize")
    d: int = default_of(core.denoise, "d")
    sigma_color: float = default_of(core.denoise, "sigma_color")
    sigma_space: float = default_of(core.denoise, "sigma_space")
    h: float = default_of(core.denoise, "h")
    template: int = default_of(core.denoise, "template")
    search: int = default_of(core.denoise, "search")

    def __post_init__(self) -> None:
        if not (self.sigma > 0 and self.sigma_color > 0 and self.sigma_space > 0 and self.h > 0):
            raise ValueError("denoise.sigma, denoise.sigma_color, denoise.sigma_space and denoise.h must be > 0")
        if self.ksize < 3 or self.ksize % 2 == 0 or self.template < 1 or self.template % 2 == 0 or \
                self.search < self.template or self.search % 2 == 0:
            raise ValueError("denoise.ksize must be odd and >= 3, denoise.template odd, denoise.search odd and "
                             ">= denoise.template")


class DenoiseStage(Stage):
    name = "denoise"
    Params = DenoiseParams
    inputs = {"frame": Frame}
    outputs = {"frame": Frame}
    stream_output = "frame"
    shardable = True

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        frame = inputs["frame"]
        if frame.image is None:  # unreadable or dropped in capture: it stays what it is
            yield "frame", frame
            return
        img = to_array(frame.image)
        p: DenoiseParams = self.params
        out = core.denoise(img, p.method, sigma=p.sigma, ksize=p.ksize, d=p.d, sigma_color=p.sigma_color,
                           sigma_space=p.sigma_space, h=p.h, template=p.template, search=p.search)
        yield "frame", msgspec.structs.replace(frame, image=from_array(out), sharpness=core.sharpness(out))
