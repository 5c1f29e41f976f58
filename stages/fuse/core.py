"""Clarity fusion of registered frames: weighted averaging and wavelet fusion, and the quality measures
used to compare them.

Wavelet fusion follows Li, Manjunath & Mitra 1995 ("Multisensor image fusion using the wavelet
transform"): the approximation band is averaged (weighted by sharpness), each detail coefficient is taken
from the source with the highest local activity (mean absolute coefficient in a 3x3 window, weighted by
sharpness), and the choice map is made consistent by a 3x3 majority filter. For a pair, where the two
sources' local details agree (Burt & Kolczynski 1993 match measure above ``match``) they are averaged with
activity weights instead of selected: neighbouring video frames mostly agree, and selecting there only
adds noise. The quality measures are the
edge-preservation metric Q^AB/F of Xydeas & Petrovic 2000, spatial frequency (Eskicioglu & Fisher 1995)
and entropy.
"""
from __future__ import annotations

import cv2
import numpy as np
import pywt

METHODS = ("none", "average", "wavelet")


def _stack(images: list[np.ndarray]) -> np.ndarray:
    return np.stack([i.astype(np.float32) for i in images])


def _weights(masks: np.ndarray, sharpness: list[float] | None) -> np.ndarray:
    """Per-image, per-pixel weights: the validity masks scaled by each image's sharpness."""
    s = np.ones(len(masks), np.float32) if not sharpness else np.asarray(sharpness, np.float32)
    s = np.maximum(s, 1e-6)
    return masks.astype(np.float32) * s[:, None, None]


def average(images: list[np.ndarray], masks: list[np.ndarray], sharpness: list[float] | None = None) -> np.ndarray:
    """Weighted mean of aligned images where each is valid (``masks``, bool HxW); images[0] elsewhere."""
    x = _stack(images)
    w = _weights(np.stack(masks), sharpness)
    if x.ndim == 4:
        w = w[..., None]
    total = w.sum(0)
    out = np.where(total > 0, (x * w).sum(0) / np.maximum(total, 1e-12), x[0])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _pair_details(coefs: np.ndarray, s: np.ndarray, match: float) -> np.ndarray:
    """Burt & Kolczynski's rule for two detail bands: select where they differ, weighted mean where they
    match; the choice map is made consistent by a 3x3 majority filter."""
    a, b = coefs
    ea, eb = (cv2.blur(x * x, (3, 3)) * w for x, w in zip((a, b), s[:, 0, 0]))
    m = 2 * cv2.blur(a * b, (3, 3)) * np.sqrt(s[0, 0, 0] * s[1, 0, 0]) / np.maximum(ea + eb, 1e-12)
    pick_a = (cv2.blur((ea >= eb).astype(np.float32), (3, 3)) > 0.5)
    w_min = np.clip(0.5 - 0.5 * (1 - m) / (1 - match), 0.0, 0.5)
    w_a = np.where(m > match, np.where(pick_a, 1 - w_min, w_min), pick_a.astype(np.float32))
    return w_a * a + (1 - w_a) * b


def _fuse_channel(chans: np.ndarray, weights: np.ndarray, wavelet: str, level: int,
                  match: float = 0.75) -> np.ndarray:
    """Wavelet fusion of one channel of k aligned images (k x H x W float32)."""
    h, w = chans.shape[1:]
    decs = [pywt.wavedec2(c, wavelet, level=level, mode="symmetric") for c in chans]
    s = weights.reshape(-1, 1, 1)
    approx = np.stack([d[0] for d in decs])
    fused = [(approx * s).sum(0) / s.sum()]
    for lv in range(1, level + 1):
        bands = []
        for b in range(3):
            coefs = np.stack([d[lv][b] for d in decs])                       # k x h' x w'
            if len(coefs) == 2:
                bands.append(_pair_details(coefs, s, match))
                continue
            activity = np.stack([cv2.blur(np.abs(c), (3, 3)) for c in coefs]) * s
            choice = cv2.medianBlur(np.argmax(activity, axis=0).astype(np.uint8), 3)  # consistency check
            bands.append(np.take_along_axis(coefs, choice[None].astype(np.int64), axis=0)[0])
        fused.append(tuple(bands))
    out = pywt.waverec2(fused, wavelet, mode="symmetric")
    return out[:h, :w]


def wavelet(images: list[np.ndarray], masks: list[np.ndarray], sharpness: list[float] | None = None, *,
            wavelet_name: str = "db2", level: int = 2) -> np.ndarray:
    """Wavelet fusion of aligned images (grey or BGR uint8). Where a neighbour is not valid it is replaced
    by images[0] first, so the fusion never invents content at the borders."""
    x = _stack(images)
    m = np.stack(masks)
    base = x[0]
    for i in range(1, len(x)):
        mi = m[i] if x.ndim == 3 else m[i][..., None]
        x[i] = np.where(mi, x[i], base)
    s = np.maximum(np.asarray(sharpness if sharpness else [1.0] * len(x), np.float32), 1e-6)
    max_level = pywt.dwt_max_level(min(base.shape[:2]), pywt.Wavelet(wavelet_name).dec_len)
    level = max(1, min(level, max_level))
    if x.ndim == 3:
        out = _fuse_channel(x, s, wavelet_name, level)
    else:
        out = np.stack([_fuse_channel(x[..., c], s, wavelet_name, level) for c in range(x.shape[-1])], -1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def fuse(images: list[np.ndarray], masks: list[np.ndarray], method: str, sharpness: list[float] | None = None,
         *, wavelet_name: str = "db2", level: int = 2) -> np.ndarray:
    """Fuse images[0] with its aligned neighbours images[1:] by ``method``."""
    if method == "none" or len(images) == 1:
        return images[0]
    if method == "average":
        return average(images, masks, sharpness)
    if method == "wavelet":
        return wavelet(images, masks, sharpness, wavelet_name=wavelet_name, level=level)
    raise ValueError(f"unknown fusion method {method!r}; methods are {', '.join(METHODS)}")


# ---- quality measures ------------------------------------------------------------------------------

def _grey(img: np.ndarray) -> np.ndarray:
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return g.astype(np.float64)


def _sobel(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge strength and orientation (arctan(gy / gx), in [-pi/2, pi/2])."""
    gx = cv2.Sobel(img, cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_64F, 0, 1, ksize=3)
    return np.hypot(gx, gy), np.arctan(gy / np.where(gx == 0, 1e-12, gx))


def qabf(a: np.ndarray, b: np.ndarray, f: np.ndarray) -> float:
    """Xydeas & Petrovic 2000 edge-preservation Q^AB/F in [0, 1] (their sigmoid constants)."""
    ga, aa = _sobel(_grey(a))
    gb, ab = _sobel(_grey(b))
    gf, af = _sobel(_grey(f))

    def preserved(gx, ax):
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(gx > gf, gf / gx, gx / gf)
        g = np.nan_to_num(g, nan=0.0, posinf=0.0)
        alpha = np.abs(np.abs(ax - af) - np.pi / 2) / (np.pi / 2)  # 1 when orientations agree (mod pi)
        qg = 0.9994 / (1 + np.exp(-15 * (g - 0.5)))
        qa = 0.9879 / (1 + np.exp(-22 * (alpha - 0.8)))
        return qg * qa

    qa, qb = preserved(ga, aa), preserved(gb, ab)
    wa, wb = ga, gb  # weights: edge strength (L = 1)
    den = (wa + wb).sum()
    return float(((qa * wa + qb * wb).sum() / den) if den > 0 else 0.0)


def spatial_frequency(img: np.ndarray) -> float:
    g = _grey(img)
    rf = np.sqrt(np.mean(np.diff(g, axis=1) ** 2))
    cf = np.sqrt(np.mean(np.diff(g, axis=0) ** 2))
    return float(np.hypot(rf, cf))


def entropy(img: np.ndarray) -> float:
    hist = np.bincount(_grey(img).astype(np.uint8).ravel(), minlength=256).astype(np.float64)
    p = hist[hist > 0] / hist.sum()
    return float(-(p * np.log2(p)).sum())
