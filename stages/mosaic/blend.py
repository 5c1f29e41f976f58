"""Seam-blending weight maps: the weight each pixel of a frame gets where frames overlap."""
from __future__ import annotations

import numpy as np

METHODS = ("overwrite", "average", "hat", "feather")


def weight_map(shape: tuple[int, int], method: str) -> np.ndarray:
    """Per-pixel weight (float32, > 0 inside the frame) of a frame of ``shape`` for ``method``.

    ``average``: direct average (all ones); ``hat``: separable tent function, highest at the centre
    (Szeliski 2006, "hat function" weighting); ``feather``: distance to the nearest border, so each frame
    fades in from its edges (fade-in/fade-out); ``overwrite``: ones, newest frame wins.
    """
    h, w = shape
    if method in ("average", "overwrite"):
        return np.ones((h, w), np.float32)
    y = np.arange(h, dtype=np.float32) + 0.5
    x = np.arange(w, dtype=np.float32) + 0.5
    if method == "hat":
        wy = 1.0 - np.abs(2.0 * y / h - 1.0)
        wx = 1.0 - np.abs(2.0 * x / w - 1.0)
        return np.outer(wy, wx).astype(np.float32) + 1e-3
    if method == "feather":
        dy = np.minimum(y, h - y)
        dx = np.minimum(x, w - x)
        return np.minimum.outer(dy, dx).astype(np.float32)
    raise ValueError(f"unknown blend {method!r}; methods are {', '.join(METHODS)}")
