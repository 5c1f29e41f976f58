"""The growing map of each run as a bystander on the bus sees it: the latest mosaic preview, and where every
frame went (MosaicUpdate), in the preview canvas's pixels. No I/O: fed decoded messages by ``pipeline.view``.

Geometry. A MosaicUpdate's ``H`` maps frame pixels to frame 0's pixels and ``canvas`` is the canvas's
bounding box (x0, y0, x1, y1) in canvas pixels; the canvas sees frame 0's pixels through
``S = diag(k, k, 1)`` (times frame 0's gyro rectifier ``P0`` when the mosaic is level, ``mosaic.frame=level``
with a gyro). A preview is the canvas box shrunk to its JPEG's width, and its ``scale`` is preview pixels
per frame pixel, so ``k = scale * box width / preview width``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas import MosaicPreview, MosaicUpdate
from schemas.messages import MosaicRevision

CORRECTED_PX = 2.0  # a drift correction this large is marked on the path


@dataclass
class Preview:
    seq: int
    jpeg: bytes
    rect: tuple[float, float, float, float]  # where it lies on the canvas: x, y, width, height


@dataclass
class RunMap:
    """One run's (one variant's) map."""

    size: tuple[int, int] | None = None                 # frame width, height
    k: float | None = None                              # canvas pixels per frame-0 pixel
    P0: np.ndarray | None = None                        # frame 0's rectifier (level canvas)
    level: bool = False
    boxes: dict[int, list[int]] = field(default_factory=dict)  # seq -> canvas box, the latest few
    box: list[int] | None = None
    placed: list[tuple[int, np.ndarray, float]] = field(default_factory=list)  # (seq, H, correction_px)
    failed: list[tuple[int, str, int]] = field(default_factory=list)  # (seq, reason, index into placed)
    preview: Preview | None = None
    previews: int = 0
    updates: int = 0
    missed: int = 0                                     # updates that never reached the view (seq gaps)
    last_seq: int = -1
    revision: int = 0                                   # bumped when the geometry changes as a whole

    def on_update(self, u: MosaicUpdate) -> None:
        self.updates += 1
        if u.seq > self.last_seq + 1 and self.last_seq >= 0:
            self.missed += u.seq - self.last_seq - 1
        self.last_seq = max(self.last_seq, u.seq)
        if u.status == "ok" and u.H is not None:
            self.placed.append((u.seq, np.asarray(u.H, np.float64).reshape(3, 3), u.correction_px))
            self.box = list(u.canvas)
            self.boxes[u.seq] = self.box
            if len(self.boxes) > 256:
                del self.boxes[min(self.boxes)]
        else:
            self.failed.append((u.seq, u.reason, len(self.placed) - 1))

    def on_revision(self, r: MosaicRevision) -> None:
        """The keyframe graph moved earlier frames: their placements are replaced (the geometry as a whole)."""
        moved = {seq: np.asarray(H, np.float64).reshape(3, 3) for seq, H in zip(r.frames, r.H)}
        self.placed = [(s, moved.get(s, H), corr) for s, H, corr in self.placed]
        if any(r.canvas):
            self.box = list(r.canvas)
        self.revision += 1

    def on_preview(self, p: MosaicPreview, width: int, height: int) -> None:
        box = self.boxes.get(p.seq, self.box)
        if box is None or width <= 0:
            return
        bw = box[2] - box[0]
        if self.k is None and bw > 0:  # the first, smallest canvas gives the least rounded k
            self.k = p.scale * bw / width
            self.revision += 1
        self.preview = Preview(p.seq, p.image.data, (box[0], box[1], bw, height * bw / width))
        self.previews += 1

    def set_size(self, width: int, height: int) -> None:
        if self.size is None:
            self.size = (width, height)
            self.revision += 1

    def set_rectifier(self, P: list[float]) -> None:
        if self.P0 is None:
            self.P0 = np.asarray(P, np.float64).reshape(3, 3)
            self.revision += 1

    def set_level(self, level: bool) -> None:
        if level != self.level:
            self.level = level
            self.revision += 1

    def transform(self) -> np.ndarray | None:
        """Frame-0 pixels -> canvas pixels, once a preview has told the scale."""
        if self.k is None:
            return None
        S = np.diag([self.k, self.k, 1.0])
        if self.level and self.P0 is not None:
            S = S @ self.P0 / self.P0[2, 2]
        return S

    def geometry(self, since: int) -> dict[str, Any] | None:
        """Frame centres from placement ``since`` on, failed frames and the latest footprint, in canvas
        pixels; None until the scale and frame size are known."""
        S = self.transform()
        if S is None or self.size is None:
            return None
        w, h = self.size
        pts = np.array([[w / 2, h / 2, 1.0], [0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]]).T
        new = self.placed[since:]
        centres = []
        if new:
            Hs = S @ np.stack([H for _, H, _ in new])                    # (n, 3, 3)
            c = Hs @ pts[:, :1]                                         # (n, 3, 1)
            c = c[:, :2, 0] / c[:, 2:, 0]
            centres = [[s, round(float(x), 1), round(float(y), 1), int(corr >= CORRECTED_PX)]
                       for (s, _, corr), (x, y) in zip(new, c)]
        foot = None
        if self.placed:
            f = S @ self.placed[-1][1] @ pts[:, 1:]
            foot = [[round(float(x), 1), round(float(y), 1)] for x, y in (f[:2] / f[2]).T]
        return {"points": centres, "footprint": foot, "box": self.box}

    def failed_marks(self, since: int) -> list[list[Any]]:
        """Failed frames from ``since`` on, each at the centre of the last frame placed before it."""
        S = self.transform()
        if S is None or self.size is None:
            return []
        w, h = self.size
        out = []
        for seq, reason, at in self.failed[since:]:
            if at < 0:
                out.append([seq, None, None, reason])
                continue
            c = S @ self.placed[at][1] @ np.array([w / 2, h / 2, 1.0])
            out.append([seq, round(float(c[0] / c[2]), 1), round(float(c[1] / c[2]), 1), reason])
        return out

    def summary(self) -> dict[str, Any]:
        return {"placed": len(self.placed), "failed": len(self.failed), "updates": self.updates,
                "updates_missed": self.missed, "previews": self.previews, "last_seq": self.last_seq,
                "preview_seq": self.preview.seq if self.preview else None, "box": self.box,
                "frame_size": self.size, "canvas_px_per_frame_px": self.k}
