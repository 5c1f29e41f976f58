"""Where a frame stops showing the ground: the sky above an oblique view's horizon.

Only the ground plane follows a homography, so the sky must not vote in an estimate, be judged in a
plausibility check (a frame's top corners in the sky map beyond the horizon), nor be pasted on a map.
Found from the image: the sky is a smooth band across the whole width at the top of the frame, brighter
than the ground below it (the "sky is bright and textureless" cue of Ettinger et al. 2003, reduced to the
band the horizon leaves). Pure: numpy in, numbers out.
"""
from __future__ import annotations

import cv2
import numpy as np


def _texture(f: np.ndarray, block: int) -> np.ndarray:
    """Std of the band-pass (Gaussian 1.5 minus 4 px) of float image ``f`` per ``block`` x ``block`` block."""
    band = cv2.GaussianBlur(f, (0, 0), 1.5) - cv2.GaussianBlur(f, (0, 0), 4.0)
    rows, cols = f.shape[0] // block, f.shape[1] // block
    return band[: rows * block, : cols * block].reshape(rows, block, cols, block).std(axis=(1, 3))


def ground_top(grey: np.ndarray, *, block: int = 16, max_std: float = 1.0, margin: int = 1) -> int:
    """The first row of ``grey`` (2-D uint8) that shows ground: 0 when no horizon crosses the frame, else
    the bottom of the textureless band across its whole width at the top, ``margin`` blocks lower (the haze
    and the horizon line itself). Texture is the std of a band-pass (Gaussian 1.5 minus 4 px: sensor noise
    and shading are not texture) per ``block`` x ``block`` block; the band counts as sky only where it is
    brighter than the ground below it.

    Most frames show no sky: one textured block in the top row says so. That row is judged first from the
    top rows alone (the blur reaches 16 rows down, so it sees the same pixels), and only a clear answer (1e-3
    from ``max_std``, far beyond rounding) is taken from it; anything else is measured over the whole frame."""
    rows, cols = grey.shape[0] // block, grey.shape[1] // block
    if rows < 3 or cols < 1:
        return 0
    strip = block + 48
    if grey.shape[0] >= 2 * strip and (_texture(grey[:strip].astype(np.float32), block)[0]
                                       >= max_std * (1 + 1e-3)).any():
        return 0
    f = grey.astype(np.float32)
    std = _texture(f, block)
    smooth = std < max_std
    depth = np.argmin(np.vstack([smooth, np.zeros((1, cols), bool)]), axis=0)  # smooth blocks from the top
    if depth.min() == 0:
        return 0
    n = int(depth.max()) + margin
    if n > rows // 2:
        return 0  # smooth over half the frame or more: a textureless scene (snow, water), not a horizon
    sky, ground = f[: depth.min() * block].mean(), float(np.median(f[n * block:]))
    return n * block if sky > ground else 0


def ground_mask(grey: np.ndarray, **kw) -> np.ndarray:
    """``grey``'s ground part as a bool mask (rows from :func:`ground_top` down)."""
    mask = np.zeros(grey.shape[:2], bool)
    mask[ground_top(grey, **kw):] = True
    return mask
