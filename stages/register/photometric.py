"""Direct (photometric) alignment: a homography refined by maximising the enhanced correlation coefficient
of two frames' band-passed pixels over their common part (ECC; Evangelidis & Psarakis 2008, "Parametric
image alignment using enhanced correlation coefficient maximization", IEEE TPAMI 30(10)), OpenCV's
``findTransformECC``, coarse to fine over two bands.

Why beside the blocks: a block's motion vector comes from one 16-pixel patch, and a flapping camera blurs
each frame along another direction, so between a frame and its keyframe a few frames on the blocks err by
several pixels at the corners and often fail, where every pixel of the overlap matched at once errs by a
fraction of one (bench/results/accuracy.md, 2026-12-25). The coarse band (Gaussian 1.5 less 8 px) holds what
blur leaves and pulls a prediction a few pixels off into place; the fine band (0.7 less 4 px at the working width) holds the
detail that fixes scale and rotation on a sharp frame, which the coarse band leaves nearly flat. The coarse band
is matched at half the working width (a quarter of the cost). Both take out shading (vignetting, uneven
light). The capture range is a few pixels: it refines a prediction, it does not
search.

Pure: numpy/OpenCV in, numpy out.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

WIDTH = 320  # frames are aligned at most this wide: the precision needed is a fraction of a full-size pixel
# (working-width fraction, smoothing and shading Gaussians in its pixels, iterations): coarse, then fine
BANDS = ((0.5, 0.75, 4.0, 15), (1.0, 0.7, 4.0, 10))


@dataclass(frozen=True, eq=False)
class Filtered:
    """A grey frame's band-passes (``BANDS``: float32, NaN where a view holds no image), each with its scale
    (its pixels per frame pixel)."""

    bands: tuple[tuple[np.ndarray, float], ...]


def _band(img: np.ndarray, valid: np.ndarray | None, sigma: float, shading: float) -> np.ndarray:
    """``img`` smoothed by ``sigma`` less its shading (Gaussian ``shading``); with ``valid``, both normalised
    convolutions over the valid pixels, NaN within ``shading`` of an invalid one (there the band-pass is not the
    one the whole frame has)."""
    if valid is None:
        return cv2.GaussianBlur(img, (0, 0), sigma) - cv2.GaussianBlur(img, (0, 0), shading)
    v = valid.astype(np.float32)
    iv = img * v

    def smooth(s: float) -> np.ndarray:
        return cv2.GaussianBlur(iv, (0, 0), s) / np.maximum(cv2.GaussianBlur(v, (0, 0), s), 1e-3)

    r = int(np.ceil(shading))
    inside = cv2.erode(valid.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8), borderValue=0) > 0
    return np.where(inside, smooth(sigma) - smooth(shading), np.nan).astype(np.float32)


def filtered(grey: np.ndarray, valid: np.ndarray | None = None, *, width: int = WIDTH) -> Filtered:
    """``grey`` band-passed in each of ``BANDS``, area-averaged to its share of at most ``width`` pixels wide;
    ``valid``: where a view holds image."""
    img = grey.astype(np.float32)
    out = []
    for part, sigma, shading, _ in BANDS:
        f = min(1.0, width / grey.shape[1]) * part
        size = (max(1, round(grey.shape[1] * f)), max(1, round(grey.shape[0] * f)))
        small = cv2.resize(img, size, interpolation=cv2.INTER_AREA) if f < 1.0 else img
        ok = None if valid is None else \
            cv2.resize(valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0 if f < 1.0 else valid
        out.append((_band(small, ok, sigma, shading), f))
    return Filtered(tuple(out))


def align(ref: Filtered, cur: Filtered, H: np.ndarray, *, eps: float = 1e-4) -> tuple[np.ndarray, float] | None:
    """Homography ``H`` (``cur`` pixels -> ``ref`` pixels, full size; both ``filtered`` alike) refined
    photometrically in each band in turn, over the pixels both hold: (the refined homography, the correlation
    coefficient of the aligned overlap in the finest band), or None if an iteration diverges or the overlap
    has nothing to correlate."""
    if [b.shape for b, _ in ref.bands] != [b.shape for b, _ in cur.bands]:
        raise ValueError("photometric.align: both frames must be filtered to one working size")
    # ECC's template is ``ref`` (where the mask is): its warp maps ref pixels to cur pixels, H's inverse
    found = _refined(ref, cur, np.linalg.inv(H), eps)
    if found is None:  # from a few pixels off, a homography's first step can turn away (ECC stops: "the
        # correlation is going to be minimized"): once more from the shift phase correlation reads at the coarse band
        found = _refined(ref, cur, np.linalg.inv(H) @ _phase_shift(ref, cur, np.linalg.inv(H)), eps)
    if found is None:
        return None
    W, rho = found
    if not np.isfinite(W).all() or abs(np.linalg.det(W)) < 1e-9:
        return None
    R = np.linalg.inv(W)
    return R / R[2, 2], float(rho)


def correlation(ref: Filtered, cur: Filtered, H: np.ndarray) -> float:
    """The correlation coefficient of ``ref``'s finest band and ``cur``'s seen through ``H`` (``cur`` pixels ->
    ``ref`` pixels, full size) over the pixels both hold; -1 where they share too few."""
    (template, f), (moving, _) = ref.bands[-1], cur.bands[-1]
    F = np.diag([f, f, 1.0])
    seen = cv2.warpPerspective(moving, F @ H @ np.linalg.inv(F), template.shape[::-1], flags=cv2.INTER_LINEAR,
                               borderValue=np.nan)
    both = np.isfinite(template) & np.isfinite(seen)
    if both.sum() < 64:
        return -1.0
    a, b = template[both] - template[both].mean(), seen[both] - seen[both].mean()
    return float(a @ b / max(np.sqrt((a @ a) * (b @ b)), 1e-12))


def _bands(ref: Filtered, cur: Filtered):
    """Per band: the template (NaN as 0), its mask (where it holds image, less the bilinear edge), the moving
    band, its scale and its iterations."""
    for (template, f), (moving, _), (*_, iterations) in zip(ref.bands, cur.bands, BANDS):
        holds = np.isfinite(template)
        mask = cv2.erode(holds.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0)
        yield np.where(holds, template, 0.0).astype(np.float32), mask, moving, f, iterations


def _refined(ref: Filtered, cur: Filtered, W: np.ndarray, eps: float) -> tuple[np.ndarray, float] | None:
    """ECC from warp ``W`` (ref pixels -> cur pixels, full size) through the bands, coarse to fine: the warp
    and the finest band's correlation, or None if an iteration diverges."""
    rho = 0.0
    for template, mask, moving, f, iterations in _bands(ref, cur):
        F = np.diag([f, f, 1.0])
        Wf = F @ W @ np.linalg.inv(F)
        try:
            rho, Wf = cv2.findTransformECC(template, moving, (Wf / Wf[2, 2]).astype(np.float32),
                                           cv2.MOTION_HOMOGRAPHY,
                                           (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, eps),
                                           mask, 1)
        except cv2.error:  # diverged, or no texture to correlate
            return None
        W = np.linalg.inv(F) @ Wf.astype(np.float64) @ F
    return W, float(rho)


def _phase_shift(ref: Filtered, cur: Filtered, W: np.ndarray) -> np.ndarray:
    """The shift (full-size pixels, as a homography on ref's side of ``W``) that phase correlation of the
    coarse bands finds between ref and cur seen through ``W``, over the pixels ref holds."""
    template, mask, moving, f, _ = next(_bands(ref, cur))
    F = np.diag([f, f, 1.0])
    seen = cv2.warpPerspective(moving, F @ W @ np.linalg.inv(F), template.shape[::-1],
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    keep = mask.astype(np.float32)
    (dx, dy), _ = cv2.phaseCorrelate((template * keep).astype(np.float64), (seen * keep).astype(np.float64))
    return np.array([[1, 0, dx / f], [0, 1, dy / f], [0, 0, 1.0]])
