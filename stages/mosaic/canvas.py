"""A tiled canvas that grows in any direction: frames are warped into their footprint only and
accumulated (weighted sum and weight) into fixed-size tiles created on demand."""
from __future__ import annotations

import math

import cv2
import numpy as np


class TiledCanvas:
    """Weighted-average compositing onto ``tile`` x ``tile`` float32 tiles keyed by tile index."""

    def __init__(self, channels: int = 3, tile: int = 256) -> None:
        self.channels = channels
        self.tile = tile
        self.acc: dict[tuple[int, int], np.ndarray] = {}
        self.wsum: dict[tuple[int, int], np.ndarray] = {}
        self.box: tuple[int, int, int, int] | None = None  # x0, y0, x1, y1 (exclusive)

    def footprint(self, H: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        h, w = shape
        c = cv2.perspectiveTransform(np.array([[[0, 0], [w, 0], [w, h], [0, h]]], np.float64), H)[0]
        x0, y0 = np.floor(c.min(0)).astype(int)
        x1, y1 = np.ceil(c.max(0)).astype(int)
        return int(x0), int(y0), int(x1), int(y1)

    def warp(self, img: np.ndarray, weight: np.ndarray, H: np.ndarray):
        """Warp an image and its weight map into their canvas bounding box: (x0, y0, patch, wpatch)."""
        x0, y0, x1, y1 = self.footprint(H, img.shape[:2])
        T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64) @ H
        size = (x1 - x0, y1 - y0)
        patch = cv2.warpPerspective(img, T, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        wpatch = cv2.warpPerspective(weight, T, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return x0, y0, patch, wpatch

    def add(self, x0: int, y0: int, patch: np.ndarray, wpatch: np.ndarray, overwrite: bool = False) -> None:
        """Accumulate a warped patch at canvas position (x0, y0)."""
        if patch.ndim == 2:
            patch = patch[..., None]
        ph, pw = wpatch.shape
        t = self.tile
        for ty in range(math.floor(y0 / t), math.floor((y0 + ph - 1) / t) + 1):
            for tx in range(math.floor(x0 / t), math.floor((x0 + pw - 1) / t) + 1):
                ys, xs = max(ty * t, y0), max(tx * t, x0)
                ye, xe = min((ty + 1) * t, y0 + ph), min((tx + 1) * t, x0 + pw)
                w = wpatch[ys - y0:ye - y0, xs - x0:xe - x0]
                if not (w > 0).any():
                    continue
                acc, ws = self._tile((ty, tx))
                sl = (slice(ys - ty * t, ye - ty * t), slice(xs - tx * t, xe - tx * t))
                p = patch[ys - y0:ye - y0, xs - x0:xe - x0].astype(np.float32)
                if overwrite:
                    m = w > 0
                    acc[sl][m] = p[m]
                    ws[sl][m] = 1.0
                else:
                    acc[sl] += p * w[..., None]
                    ws[sl] += w
        self._grow(x0, y0, x0 + pw, y0 + ph)

    def _tile(self, key: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        if key not in self.acc:
            self.acc[key] = np.zeros((self.tile, self.tile, self.channels), np.float32)
            self.wsum[key] = np.zeros((self.tile, self.tile), np.float32)
        return self.acc[key], self.wsum[key]

    def _grow(self, x0: int, y0: int, x1: int, y1: int) -> None:
        b = self.box
        self.box = (x0, y0, x1, y1) if b is None else (min(b[0], x0), min(b[1], y0), max(b[2], x1), max(b[3], y1))

    def _spans(self, x0: int, y0: int, x1: int, y1: int, create: bool):
        """(tile key, tile slice, region slice) of every tile overlapping the box."""
        t = self.tile
        for ty in range(math.floor(y0 / t), math.floor((y1 - 1) / t) + 1):
            for tx in range(math.floor(x0 / t), math.floor((x1 - 1) / t) + 1):
                if not create and (ty, tx) not in self.acc:
                    continue
                ys, xs = max(ty * t, y0), max(tx * t, x0)
                ye, xe = min((ty + 1) * t, y1), min((tx + 1) * t, x1)
                yield (ty, tx), (slice(ys - ty * t, ye - ty * t), slice(xs - tx * t, xe - tx * t)), \
                    (slice(ys - y0, ye - y0), slice(xs - x0, xe - x0))

    def read(self, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The blended canvas (float32 H x W x C) and its weight (H x W) inside ``box``; zero where unpainted."""
        x0, y0, x1, y1 = box
        img = np.zeros((y1 - y0, x1 - x0, self.channels), np.float32)
        wgt = np.zeros((y1 - y0, x1 - x0), np.float32)
        for key, ts, rs in self._spans(x0, y0, x1, y1, create=False):
            ws = self.wsum[key][ts]
            img[rs] = self.acc[key][ts] / np.maximum(ws, 1e-12)[..., None]  # unpainted: 0 / tiny = 0
            wgt[rs] = ws
        return img, wgt

    def write(self, x0: int, y0: int, img: np.ndarray, wgt: np.ndarray, where: np.ndarray) -> None:
        """Replace the canvas by ``img`` with weight ``wgt`` where ``where`` (a region at (x0, y0))."""
        h, w = where.shape
        if img.ndim == 2:
            img = img[..., None]
        for key, ts, rs in self._spans(x0, y0, x0 + w, y0 + h, create=True):
            m = where[rs]
            if not m.any():
                continue
            acc, ws = self._tile(key)
            acc[ts][m] = img[rs][m] * wgt[rs][m][:, None]
            ws[ts][m] = wgt[rs][m]
        ys, xs = np.nonzero(where)
        if len(ys):
            self._grow(x0 + int(xs.min()), y0 + int(ys.min()), x0 + int(xs.max()) + 1, y0 + int(ys.max()) + 1)

    def tiles(self) -> int:
        return len(self.acc)

    def render(self, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The canvas inside ``box`` (default: everything painted) as uint8; unpainted pixels are black."""
        img, _ = self.read(box or self.box or (0, 0, 1, 1))
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return img[..., 0] if self.channels == 1 else img
