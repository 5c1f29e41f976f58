"""Seam blending: per-pixel weight maps, gain compensation and multi-band blending (pure functions).

- ``average``: direct average; ``overwrite``: the newest frame wins;
- ``hat``: separable tent weights, highest at the frame centre (the "hat function" of Szeliski 2006);
- ``feather``: distance to the nearest frame border, so frames fade in and out (fade-in/fade-out);
- ``contrast``: feathering after a per-channel gain that matches the frame to the canvas in their overlap
  (contrast modulation / gain compensation, Brown & Lowe 2007);
- ``multiband``: Laplacian-pyramid blending (Burt & Adelson 1983) with feather masks: low frequencies are
  blended over wide seams, detail over narrow ones.
"""
from __future__ import annotations

import cv2
import numpy as np

METHODS = ("overwrite", "average", "hat", "feather", "contrast", "multiband")


def weight_map(shape: tuple[int, int], method: str) -> np.ndarray:
    """Per-pixel weight (float32, > 0 inside the frame) of a frame of ``shape`` for ``method``."""
    if method not in METHODS:
        raise ValueError(f"unknown blend {method!r}; methods are {', '.join(METHODS)}")
    h, w = shape
    if method in ("average", "overwrite"):
        return np.ones((h, w), np.float32)
    y = np.arange(h, dtype=np.float32) + 0.5
    x = np.arange(w, dtype=np.float32) + 0.5
    if method == "hat":
        wy = 1.0 - np.abs(2.0 * y / h - 1.0)
        wx = 1.0 - np.abs(2.0 * x / w - 1.0)
        return np.outer(wy, wx).astype(np.float32) + 1e-3
    dy = np.minimum(y, h - y)
    dx = np.minimum(x, w - x)
    return np.minimum.outer(dy, dx).astype(np.float32)


def gain(frame: np.ndarray, canvas: np.ndarray, overlap: np.ndarray, limits: tuple[float, float] = (0.67, 1.5)
         ) -> np.ndarray:
    """Per-channel gain that makes ``frame`` match ``canvas`` on ``overlap`` (1 where there is too little)."""
    ch = 1 if frame.ndim == 2 else frame.shape[2]
    if overlap.sum() < 64:
        return np.ones(ch, np.float32)
    f = frame.reshape(-1, ch)[overlap.ravel()].astype(np.float64)
    c = canvas.reshape(-1, ch)[overlap.ravel()].astype(np.float64)
    g = (c.mean(0) + 1.0) / (f.mean(0) + 1.0)
    return np.clip(g, *limits).astype(np.float32)


def _levels(shape: tuple[int, int], levels: int) -> int:
    return int(max(1, min(levels, np.floor(np.log2(max(2, min(shape) / 8))))))


def multiband(base: np.ndarray, top: np.ndarray, mask: np.ndarray, levels: int = 5) -> np.ndarray:
    """Blend ``top`` over ``base`` (same size, float32) with ``mask`` in [0, 1] (weight of ``top``), band by
    band: Laplacian pyramids of both, a Gaussian pyramid of the mask."""
    n = _levels(mask.shape, levels)
    m = mask.astype(np.float32)
    gm, la, lb = [m], [], []
    a, b = base.astype(np.float32), top.astype(np.float32)
    for _ in range(n):
        da, db = cv2.pyrDown(a), cv2.pyrDown(b)
        size = (a.shape[1], a.shape[0])
        la.append(a - cv2.pyrUp(da, dstsize=size))
        lb.append(b - cv2.pyrUp(db, dstsize=size))
        a, b = da, db
        gm.append(cv2.pyrDown(gm[-1]))
    out = a * (1 - gm[n][..., None] if a.ndim == 3 else 1 - gm[n]) + b * (gm[n][..., None] if b.ndim == 3 else gm[n])
    for i in range(n - 1, -1, -1):
        size = (la[i].shape[1], la[i].shape[0])
        g = gm[i][..., None] if la[i].ndim == 3 else gm[i]
        out = cv2.pyrUp(out, dstsize=size) + la[i] * (1 - g) + lb[i] * g
    return out
