"""Global motion models fitted robustly to block correspondences.

Models: translation, scale_translation (isotropic scale + translation: the motion left between frames
whose rotation the gyro has removed), euclidean (rotation + translation, as in the source paper), similarity,
affine and homography. Fitting is RANSAC (Fischler & Bolles 1981) with a caller-given seed, hypotheses scored in one
batch, followed by least-squares refits on the inliers (for the homography the normalised DLT of Hartley
1997). No global RNG state is touched, so a result depends only on the inputs and the seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODELS = ("translation", "scale_translation", "euclidean", "similarity", "affine", "homography")
MIN_POINTS = {"translation": 1, "scale_translation": 2, "euclidean": 2, "similarity": 2, "affine": 3,
              "homography": 4}


@dataclass(frozen=True)
class Fit:
    H: np.ndarray          # 3x3, maps src points onto dst points
    inliers: np.ndarray    # bool per correspondence
    residual: float        # RMS reprojection error of the inliers, px


def apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map Nx2 points by a 3x3 homography."""
    q = pts @ H[:2, :2].T + H[:2, 2]
    w = pts @ H[2, :2] + H[2, 2]
    return q / w[:, None]


def _similarity_ls(src: np.ndarray, dst: np.ndarray, w: np.ndarray, scale: bool) -> np.ndarray:
    """Weighted Umeyama (1991) fit: rotation (+ scale) and translation."""
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    s, d = src - ms, dst - md
    cov = (d * w[:, None]).T @ s
    u, sig, vt = np.linalg.svd(cov)
    e = np.diag([1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ e @ vt
    var = float(w @ (s * s).sum(1))
    k = float(np.trace(np.diag(sig) @ e)) / var if (scale and var > 0) else 1.0
    H = np.eye(3)
    H[:2, :2] = k * r
    H[:2, 2] = md - k * r @ ms
    return H


def _normaliser(p: np.ndarray) -> np.ndarray:
    m = p.mean(0)
    s = np.sqrt(2) / max(np.sqrt(((p - m) ** 2).sum(1)).mean(), 1e-9)
    return np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1]])


def _dlt(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    ts, td = _normaliser(src), _normaliser(dst)
    a = apply(ts, src)
    b = apply(td, dst)
    n = len(a)
    one, zero = np.ones(n), np.zeros(n)
    rows = np.empty((2 * n, 9))
    rows[0::2] = np.column_stack([-a[:, 0], -a[:, 1], -one, zero, zero, zero,
                                  b[:, 0] * a[:, 0], b[:, 0] * a[:, 1], b[:, 0]])
    rows[1::2] = np.column_stack([zero, zero, zero, -a[:, 0], -a[:, 1], -one,
                                  b[:, 1] * a[:, 0], b[:, 1] * a[:, 1], b[:, 1]])
    rows *= np.repeat(np.sqrt(w), 2)[:, None]
    h = np.linalg.eigh(rows.T @ rows)[1][:, 0].reshape(3, 3)  # null vector of the 9x9 normal matrix
    H = np.linalg.inv(td) @ h @ ts
    return H / H[2, 2]


def fit_least_squares(model: str, src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares fit of ``model`` mapping src onto dst (Nx2 each)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    if model == "translation":
        H = np.eye(3)
        H[:2, 2] = (w / w.sum()) @ (dst - src)
        return H
    if model == "scale_translation":
        w = w / w.sum()
        ms, md = w @ src, w @ dst
        s, d = src - ms, dst - md
        k = float(w @ (s * d).sum(1)) / max(float(w @ (s * s).sum(1)), 1e-12)
        return np.array([[k, 0, md[0] - k * ms[0]], [0, k, md[1] - k * ms[1]], [0, 0, 1.0]])
    if model in ("euclidean", "similarity"):
        return _similarity_ls(src, dst, w, scale=model == "similarity")
    if model == "affine":
        a = np.column_stack([src, np.ones(len(src))]) * np.sqrt(w)[:, None]
        sol = np.linalg.lstsq(a, dst * np.sqrt(w)[:, None], rcond=None)[0]
        H = np.eye(3)
        H[:2] = sol.T
        return H
    if model == "homography":
        return _dlt(src, dst, w)
    raise ValueError(f"unknown model {model!r}; models are {', '.join(MODELS)}")


def _hypotheses(model: str, src: np.ndarray, dst: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Minimal-sample models for each row of ``idx`` (k x m), as k 3x3 matrices (NaN where degenerate)."""
    s, d = src[idx], dst[idx]
    k = len(idx)
    H = np.tile(np.eye(3), (k, 1, 1))
    if model == "translation":
        H[:, :2, 2] = d[:, 0] - s[:, 0]
        return H
    if model == "scale_translation":
        vs, vd = s[:, 1] - s[:, 0], d[:, 1] - d[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (vs * vd).sum(1) / (vs * vs).sum(1)
        H[:, 0, 0] = H[:, 1, 1] = z
        H[:, :2, 2] = d[:, 0] - z[:, None] * s[:, 0]
        return H
    if model in ("euclidean", "similarity"):
        vs, vd = s[:, 1] - s[:, 0], d[:, 1] - d[:, 0]
        zs, zd = vs[:, 0] + 1j * vs[:, 1], vd[:, 0] + 1j * vd[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = zd / zs
        if model == "euclidean":
            z = z / np.abs(z)
        H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1] = z.real, -z.imag, z.imag, z.real
        H[:, :2, 2] = d[:, 0] - np.einsum("kij,kj->ki", H[:, :2, :2], s[:, 0])
        return H
    if model == "affine":
        a = np.concatenate([s, np.ones((k, 3, 1))], axis=2)
        with np.errstate(all="ignore"):
            ok = np.abs(np.linalg.det(a)) > 1e-6
            sol = np.full((k, 3, 2), np.nan)
            sol[ok] = np.linalg.solve(a[ok], d[ok])
        H[:, :2, :] = np.transpose(sol, (0, 2, 1))
        return H
    # homography: 8x8 linear system per sample (h33 = 1)
    x, y, u, v = s[..., 0], s[..., 1], d[..., 0], d[..., 1]
    zero, one = np.zeros_like(x), np.ones_like(x)
    r1 = np.stack([x, y, one, zero, zero, zero, -u * x, -u * y], -1)
    r2 = np.stack([zero, zero, zero, x, y, one, -v * x, -v * y], -1)
    a = np.concatenate([r1, r2], 1)
    b = np.concatenate([u, v], 1)
    with np.errstate(all="ignore"):
        ok = np.abs(np.linalg.det(a)) > 1e-9
        h = np.full((k, 8), np.nan)
        h[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    H[:, 0, :], H[:, 1, :], H[:, 2, :2] = h[:, 0:3], h[:, 3:6], h[:, 6:8]
    return H


def ransac(model: str, src: np.ndarray, dst: np.ndarray, *, threshold: float | np.ndarray = 1.5,
           iterations: int = 256, seed: int = 0, weights: np.ndarray | None = None, confidence: float = 0.999,
           fit_weights: np.ndarray | None = None) -> Fit | None:
    """Robust fit of ``model`` (RANSAC, Fischler & Bolles 1981, with the adaptive sample count of Hartley &
    Zisserman); None when there are too few correspondences or no consensus. ``threshold``: one for all, or
    one per correspondence (points whose coordinates are magnified differently); ``weights`` count in the
    consensus and the least-squares refit, ``fit_weights`` (if given) in the refit instead. Sampling is
    seeded, so the result is a pure function of the inputs."""
    m = MIN_POINTS[model]
    n = len(src)
    if n < max(m, 2):
        return None
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    rng = np.random.default_rng(seed)
    idx = np.argpartition(rng.random((iterations, n)), m - 1, axis=1)[:, :m] if n <= 64 else \
        rng.integers(0, n, (iterations, m))
    pts = np.vstack([src.T, np.ones(n)])
    best, best_score, done = None, -1.0, 0
    while done < iterations:  # chunks of hypotheses, stopping once the standard bound says enough
        chunk = idx[done: done + 32]
        done += len(chunk)
        hyps = _hypotheses(model, src, dst, chunk)
        hyps = hyps[np.isfinite(hyps).all(axis=(1, 2))]
        if len(hyps):
            proj = hyps @ pts  # k x 3 x n
            with np.errstate(all="ignore"):
                err = np.hypot(proj[:, 0] / proj[:, 2] - dst[:, 0], proj[:, 1] / proj[:, 2] - dst[:, 1])
            inl = err < threshold
            score = (inl * w).sum(1)
            i = int(np.argmax(score))
            if score[i] > best_score:
                best, best_score = inl[i], float(score[i])
        if best is not None and done < iterations:
            ratio = best.sum() / n
            if ratio >= 1.0 or done >= np.log(1 - confidence) / np.log(1 - ratio ** m + 1e-12):
                break
    if best is None or best.sum() < max(m, 2):
        return None
    w = w if fit_weights is None else np.asarray(fit_weights, float)
    H = fit_least_squares(model, src[best], dst[best], w[best])
    e = np.linalg.norm(apply(H, src) - dst, axis=1)
    for _ in range(2):  # refit while the refined model's consensus changes
        new = e < threshold
        if new.sum() < max(m, 2) or np.array_equal(new, best):
            break
        best = new
        H = fit_least_squares(model, src[best], dst[best], w[best])
        e = np.linalg.norm(apply(H, src) - dst, axis=1)
    best = e < threshold
    res = float(np.sqrt(np.mean(e[best] ** 2))) if best.any() else float("inf")
    return Fit(H, best, res)


def gric(e2: np.ndarray, sigma2: float, k: int) -> float:
    """Torr's geometric robust information criterion of a 2D-2D mapping (Torr 1998, "Geometric motion
    segmentation and model selection"): squared residuals ``e2`` in units of ``sigma2``, each capped at
    lambda3 (r - d) = 4, plus lambda2 k = log(r n) per parameter (r = 4 data dimensions, d = 2 for every
    model compared here, so its lambda1 d n term is common and left out)."""
    n = len(e2)
    return float(np.minimum(e2 / sigma2, 4.0).sum() + np.log(4 * n) * k)


SIMPLER = (("similarity", 4), ("affine", 6))


def select(fit: Fit, src: np.ndarray, dst: np.ndarray, *, threshold: float, base: np.ndarray | None = None) -> Fit:
    """The homography ``fit`` (``src`` -> ``dst``) or a simpler model refitted on its inliers, whichever has the
    lowest GRIC over all correspondences, with sigma from the homography's inliers. With ``base`` (``dst``
    points -> another frame's), the simpler models are of the whole relation ``base @ H`` (a correction of a
    prediction is judged by what the prediction and it imply together, so a perspective the prediction lacks
    cannot hide in many small corrections). A near-nadir pair's perspective terms are often below what its
    blocks resolve; fitted anyway, their noise (~1e-5 per px) integrates along a chain into a growing scale
    error and, twice integrated, position drift, so they enter only when the data asks for them."""
    inl = fit.inliers
    n_in = int(inl.sum())
    if n_in < 10:
        return fit
    e_h = np.sum((apply(fit.H, src) - dst) ** 2, axis=1)
    sigma2 = max(float(e_h[inl].sum()) / max(2 * n_in - 8, 1), 1e-6)  # per coordinate
    far = dst if base is None else apply(base, dst)
    best, best_score = fit, gric(e_h, sigma2, 8)
    for model, k in SIMPLER:
        H = fit_least_squares(model, src[inl], far[inl])
        if base is not None:
            H = np.linalg.inv(base) @ H
            H = H / H[2, 2]
        e2 = np.sum((apply(H, src) - dst) ** 2, axis=1)
        score = gric(e2, sigma2, k)
        if score < best_score:
            ok = e2 < threshold ** 2
            res = float(np.sqrt(np.mean(e2[ok]))) if ok.any() else float("inf")
            best, best_score = Fit(H, ok, res), score
    return best
