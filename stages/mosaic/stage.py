"""mosaic stage adapter: places each fused frame by chaining its registration, blends it onto the canvas,
publishes where it went (and periodic previews), and writes mosaic.png and transforms.jsonl at the end."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Literal

import cv2
import msgspec
import numpy as np

from pipeline.stage import Input, Output, Stage
from schemas import FusedFrame, MosaicPreview, MosaicUpdate
from schemas.messages import Message
from stages.imagemsg import ImageError, from_array, to_array
from stages.mosaic.blend import weight_map
from stages.mosaic.canvas import TiledCanvas


class MosaicParams(msgspec.Struct, forbid_unknown_fields=True):
    blend: Literal["overwrite", "average", "hat", "feather"] = "feather"
    scale: float = 1.0
    output_dir: str = ""
    preview_every: int = 25
    preview_width: int = 640
    tile: int = 256

    def __post_init__(self) -> None:
        if not 0 < self.scale <= 4:
            raise ValueError("mosaic.scale must be in (0, 4]")


class MosaicStage(Stage):
    name = "mosaic"
    Params = MosaicParams
    inputs = (Input("frame", "fuse", "frame", FusedFrame),)
    outputs = {"update": MosaicUpdate, "preview": MosaicPreview}
    stream_output = "update"

    def __init__(self, params: MosaicParams, ctx) -> None:
        super().__init__(params, ctx)
        self.canvas: TiledCanvas | None = None
        self.placed: dict[int, np.ndarray] = {}      # seq -> H, frame pixels to reference-frame pixels
        self.records: list[dict] = []
        self.S = np.diag([params.scale, params.scale, 1.0])
        self.weights: dict[tuple[int, int], np.ndarray] = {}

    def _failed(self, seq: int, stamp: int, source: str, reason: str) -> MosaicUpdate:
        self.count("failed")
        self.records.append({"seq": seq, "source": source, "H": None, "status": "failed", "reason": reason})
        return MosaicUpdate(seq=seq, stamp_ns=stamp, source=source, status="failed", reason=reason)

    def process(self, seq: int, inputs: dict[str, Message], owned: bool) -> Iterable[Output]:
        f = inputs.get("frame")
        if not isinstance(f, FusedFrame):
            yield "update", self._failed(seq, 0, "", "fused frame never arrived")
            return
        reg = f.registration
        if f.image is None:
            yield "update", self._failed(seq, f.stamp_ns, f.source, f.reason or f"frame {f.status}")
            return
        if reg.status != "ok":
            yield "update", self._failed(seq, f.stamp_ns, f.source, f"registration failed: {reg.reason}")
            return
        if reg.reference_seq < 0:
            H = np.eye(3) if not self.placed else None
        else:
            ref = self.placed.get(reg.reference_seq)
            H = None if ref is None else ref @ np.asarray(reg.H, np.float64).reshape(3, 3)
        if H is None:
            yield "update", self._failed(seq, f.stamp_ns, f.source,
                                         f"reference frame {reg.reference_seq} was not placed")
            return
        try:
            img = to_array(f.image)
        except ImageError as exc:
            yield "update", self._failed(seq, f.stamp_ns, f.source, str(exc))
            return
        H = H / H[2, 2]
        self._paste(img, H)
        self.placed[seq] = H
        self.count("placed")
        self.records.append({"seq": seq, "source": f.source, "H": H, "status": "ok", "reason": ""})
        assert self.canvas is not None and self.canvas.box is not None
        yield "update", MosaicUpdate(seq=seq, stamp_ns=f.stamp_ns, source=f.source, status="ok",
                                     H=[float(v) for v in H.ravel()], canvas=list(self.canvas.box))
        if self.params.preview_every and self.counters["placed"] % self.params.preview_every == 0:
            yield "preview", self._preview(seq, f.stamp_ns)

    def _paste(self, img: np.ndarray, H: np.ndarray) -> None:
        p: MosaicParams = self.params
        if self.canvas is None:
            self.canvas = TiledCanvas(channels=1 if img.ndim == 2 else 3, tile=p.tile)
        Hc = self.S @ H
        if p.scale < 1.0:  # shrink first (area filter) so the warp does not alias
            small = cv2.resize(img, (max(1, round(img.shape[1] * p.scale)), max(1, round(img.shape[0] * p.scale))),
                               interpolation=cv2.INTER_AREA)
            Hc = Hc @ np.diag([img.shape[1] / small.shape[1], img.shape[0] / small.shape[0], 1.0])
            img = small
        if img.ndim == 3 and self.canvas.channels == 1:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.ndim == 2 and self.canvas.channels == 3:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        key = img.shape[:2]
        if key not in self.weights:
            self.weights[key] = weight_map(key, p.blend)
        x0, y0, patch, wpatch = self.canvas.warp(img, self.weights[key], Hc)
        self.canvas.add(x0, y0, patch, wpatch, overwrite=p.blend == "overwrite")

    def _preview(self, seq: int, stamp: int) -> MosaicPreview:
        assert self.canvas is not None
        img = self.canvas.render()
        s = min(1.0, self.params.preview_width / img.shape[1])
        if s < 1.0:
            img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                             interpolation=cv2.INTER_AREA)
        return MosaicPreview(seq=seq, stamp_ns=stamp, image=from_array(img, "jpeg", 80), scale=s * self.params.scale)

    def finish(self) -> Iterable[Output]:
        if self.params.output_dir:
            self.write_outputs(Path(self.params.output_dir))
        return ()

    def write_outputs(self, out: Path) -> None:
        """mosaic.png and transforms.jsonl (H: frame pixel -> mosaic.png pixel, row-major)."""
        out.mkdir(parents=True, exist_ok=True)
        box = self.canvas.box if self.canvas and self.canvas.box else (0, 0, 1, 1)
        T = np.array([[1, 0, -box[0]], [0, 1, -box[1]], [0, 0, 1]], np.float64) @ self.S
        with open(out / "transforms.jsonl", "w") as fh:
            for r in self.records:
                H = None if r["H"] is None else [round(float(v), 9) for v in (T @ r["H"]).ravel()]
                fh.write(json.dumps({"seq": r["seq"], "source": r["source"], "H": H, "status": r["status"],
                                     "reason": r["reason"]}) + "\n")
        img = self.canvas.render() if self.canvas else np.zeros((1, 1, 3), np.uint8)
        if not cv2.imwrite(str(out / "mosaic.png"), img):
            raise OSError(f"cannot write {out / 'mosaic.png'}")
