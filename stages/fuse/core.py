"""Clarity fusion of registered frames: weighted averaging, region-based selection, wavelet fusion, and the
quality measures used to compare them.

Region fusion (``region``, chosen by measurement: bench/fusion.py) applies Li, Manjunath & Mitra 1995's
window-based activity and consistency verification to a per-pixel decision map in the image domain: each
pixel comes from the source with the most energy of the Laplacian in a small window (the local focus), the
choice is made consistent by a majority vote over a larger window, and the chosen sources are blended with
slightly feathered weights. Multi-focus sources are each sharp somewhere, so selecting whole regions keeps
the sharp pixels themselves instead of recombining coefficients.

Wavelet fusion follows Li, Manjunath & Mitra 1995 ("Multisensor image fusion using the wavelet
transform"): the approximation band is averaged (weighted by sharpness), each detail coefficient is taken
from the source with the highest local activity (mean absolute coefficient in a 3x3 window, weighted by
sharpness), and the choice map is made consistent by a 3x3 majority filter. For a pair, where the two
sources' local details agree (Burt & Kolczynski 1993 match measure above ``match``) they are averaged with
activity weights instead of selected: neighbouring video frames mostly agree, and selecting there only
adds noise. By default the transform is the decimated one (db2, 4 levels, ``match`` 0.75: chosen by
bench/fusion.py, 20 multi-focus pairs, also with one source shifted 0.35 and 0.7 px); the stationary wavelet
transform (Rockinger 1997), which does not alias under a sub-pixel misregistration, scores a little higher
(Q^AB/F 0.756 against 0.743) at about seven times the CPU (the fuse stage: 225 against 22 ms per 640x480
frame). The quality measures are the edge-preservation metric Q^AB/F of Xydeas & Petrovic 2000, spatial frequency (Eskicioglu & Fisher 1995)
and entropy.
"""
from __future__ import annotations

import cv2
import numpy as np
import pywt

from stages.geometry import grey

METHODS = ("none", "average", "region", "wavelet")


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


def _most(values: list[np.ndarray]) -> np.ndarray:
    """Per pixel, the index of the largest of ``values`` (ties go to the earlier one)."""
    best, index = values[0], np.zeros(values[0].shape, np.uint8)
    for k, v in enumerate(values[1:], 1):
        np.putmask(index, v > best, k)
        best = np.maximum(best, v)
    return index


def region(images: list[np.ndarray], masks: list[np.ndarray], *, window: int, consistency: int,
           feather: float) -> np.ndarray:
    """Region-based fusion of aligned images (grey or BGR uint8) after Li, Manjunath & Mitra 1995: activity is
    the energy of the Laplacian in a ``window`` box, each pixel's source is the most active valid one, a
    majority vote over a ``consistency`` box makes the choice consistent, and the one-hot choice is feathered
    by a Gaussian of ``feather`` px (0: hard). Where no neighbour is valid, images[0] is kept."""
    inner = np.ones((window + 2, window + 2), np.uint8)  # activity counts only where its window is all valid:
    full = [bool(m.all()) for m in masks]  # a warp's edge is no detail
    valid = [m if f else cv2.erode(m.astype(np.uint8), inner) > 0 for m, f in zip(masks, full)]
    act = []
    for img, v, f in zip(images, valid, full):
        a = cv2.sqrBoxFilter(cv2.Laplacian(grey(img), cv2.CV_32F), -1, (window, window))
        if not f:
            np.putmask(a, ~v, -1.0)
        act.append(a)
    choice = _most(act)
    if consistency > 1:  # votes: how many of the box's pixels chose k (+1 where k is valid, 0 where not)
        box = (consistency, consistency)
        choice = _most([cv2.boxFilter((choice == k).view(np.uint8), cv2.CV_16U, box, normalize=False)
                        * v.view(np.uint8) + v.view(np.uint8) for k, v in enumerate(valid)])
    weights = [(choice == k).astype(np.float32) for k in range(len(images))]
    if feather > 0:
        weights = [cv2.GaussianBlur(w, (0, 0), feather) for w in weights]
        weights = [w if f else w * v for w, v, f in zip(weights, valid, full)]
    total = weights[0] + (sum(weights) < 1e-3)  # weight blended so far; images[0] where no source has any
    out = images[0]
    for img, w in zip(images[1:], weights[1:]):
        out = cv2.blendLinear(out, img, total, w)
        total = total + w
    return out


def _pair_weights(a: np.ndarray, b: np.ndarray, s: np.ndarray, match: float) -> np.ndarray:
    """Weight of source a for two detail bands by Burt & Kolczynski's rule: where the local match measure
    is below ``match`` the more active source is selected, above it the two are averaged, the more active
    one weighted more; the choice is made consistent by a 3x3 majority filter."""
    ea, eb = cv2.blur(a * a, (3, 3)) * s[0], cv2.blur(b * b, (3, 3)) * s[1]
    m = 2 * cv2.blur(a * b, (3, 3)) * np.sqrt(s[0] * s[1]) / np.maximum(ea + eb, 1e-12)
    pick_a = cv2.blur((ea >= eb).astype(np.float32), (3, 3)) > 0.5
    w_min = np.clip(0.5 - 0.5 * (1 - m) / (1 - match), 0.0, 0.5)
    return np.where(m > match, np.where(pick_a, 1 - w_min, w_min), pick_a.astype(np.float32))


def _detail_weights(bands: np.ndarray, s: np.ndarray, match: float) -> np.ndarray:
    """k x h x w weights (summing to 1) of k sources' coefficients of one detail band: the pair rule for
    two, else the most active source (mean absolute coefficient in 3x3, times sharpness), majority-filtered."""
    if len(bands) == 2:
        wa = _pair_weights(bands[0], bands[1], s, match)
        return np.stack([wa, 1 - wa])
    activity = np.stack([cv2.blur(np.abs(c), (3, 3)) for c in bands]) * s[:, None, None]
    choice = cv2.medianBlur(np.argmax(activity, axis=0).astype(np.uint8), 3)  # consistency check
    return (np.arange(len(bands))[:, None, None] == choice[None]).astype(np.float32)


def _decompose(x: np.ndarray, wavelet: str, level: int, transform: str) -> list:
    """[approximation, details of the coarsest level, ..., of the finest] of a 2-D array."""
    if transform == "swt":
        return pywt.swt2(x, wavelet, level=level, trim_approx=True)
    return pywt.wavedec2(x, wavelet, level=level, mode="symmetric")


def _reconstruct(coefs: list, wavelet: str, transform: str) -> np.ndarray:
    if transform == "swt":
        return pywt.iswt2(coefs, wavelet)
    return pywt.waverec2(coefs, wavelet, mode="symmetric")


def _fuse_plane(planes: np.ndarray, s: np.ndarray, wavelet_name: str, level: int, transform: str,
                match: float) -> np.ndarray:
    """Wavelet fusion of k aligned planes (k x H x W float32, sides fitting the transform)."""
    decs = [_decompose(c, wavelet_name, level, transform) for c in planes]
    fused = [sum(si * d[0] for si, d in zip(s, decs)) / s.sum()]  # approximations: sharpness-weighted mean
    for lv in range(1, level + 1):
        bands = []
        for b in range(3):
            coefs = np.stack([d[lv][b] for d in decs])
            bands.append((_detail_weights(coefs, s, match) * coefs).sum(0))
        fused.append(tuple(bands))
    return _reconstruct(fused, wavelet_name, transform)


def wavelet(images: list[np.ndarray], masks: list[np.ndarray], sharpness: list[float] | None = None, *,
            wavelet_name: str, level: int, transform: str, match: float) -> np.ndarray:
    """Wavelet fusion of aligned images (grey or BGR uint8). ``transform`` ``swt`` is the stationary
    (undecimated) transform, which Rockinger 1997 showed to avoid the shift-variance artefacts of the
    decimated ``dwt`` when the sources are not perfectly aligned. Colour images are fused on the luminance
    (Y of YCrCb), where the detail is; their chroma is the sharpness-weighted mean. Where a neighbour is not
    valid it is replaced by images[0] first, so the fusion never invents content at the borders."""
    x = _stack(images)
    m = np.stack(masks)
    base = x[0]
    for i in range(1, len(x)):
        mi = m[i] if x.ndim == 3 else m[i][..., None]
        x[i] = np.where(mi, x[i], base)
    s = np.maximum(np.asarray(sharpness if sharpness else [1.0] * len(x), np.float32), 1e-6)
    h, w = base.shape[:2]
    if transform == "swt":
        level = max(1, min(level, pywt.swt_max_level(min(h, w))))
        k = 2 ** level  # the stationary transform needs sides divisible by 2^level: pad by reflection
        x = np.stack([cv2.copyMakeBorder(i, 0, -h % k, 0, -w % k, cv2.BORDER_REFLECT_101) for i in x])
    else:
        level = max(1, min(level, pywt.dwt_max_level(min(h, w), pywt.Wavelet(wavelet_name).dec_len)))
    if x.ndim == 3:
        out = _fuse_plane(x, s, wavelet_name, level, transform, match)[:h, :w]
    else:
        ycc = np.stack([cv2.cvtColor(i, cv2.COLOR_BGR2YCrCb) for i in x])
        fused = (ycc * (s / s.sum())[:, None, None, None]).sum(0)
        fused[..., 0] = _fuse_plane(ycc[..., 0], s, wavelet_name, level, transform, match)
        out = cv2.cvtColor(fused, cv2.COLOR_YCrCb2BGR)[:h, :w]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def fuse(images: list[np.ndarray], masks: list[np.ndarray], method: str, sharpness: list[float] | None = None,
         *, wavelet_name: str = "db2", level: int = 4, transform: str = "dwt", match: float = 0.75,
         window: int = 5, consistency: int = 15, feather: float = 1.0) -> np.ndarray:
    """Fuse images[0] with its aligned neighbours images[1:] by ``method``; the options' defaults here are the
    only ones (the fuse stage's parameters take theirs from them)."""
    if method == "none" or len(images) == 1:
        return images[0]
    if method == "average":
        return average(images, masks, sharpness)
    if method == "region":
        return region(images, masks, window=window, consistency=consistency, feather=feather)
    if method == "wavelet":
        return wavelet(images, masks, sharpness, wavelet_name=wavelet_name, level=level, transform=transform,
                       match=match)
    raise ValueError(f"unknown fusion method {method!r}; methods are {', '.join(METHODS)}")


# ---- quality measures ------------------------------------------------------------------------------

def _grey(img: np.ndarray) -> np.ndarray:
    return grey(img).astype(np.float64)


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
