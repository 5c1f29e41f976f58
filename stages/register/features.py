"""Keypoint correspondences for pairs that block matching cannot start on: survey photos with half-frame
steps, rotations beyond a few degrees, foliage whose blocks all look alike at a coarse scale.

SIFT keypoints and descriptors (Lowe 2004, OpenCV's implementation) matched by brute force (exact nearest
neighbours by one matrix product) with Lowe's ratio test; where SIFT finds too few (band-limited texture seen
at a grazing angle), ORB (Rublee et al. 2011) matched by cross-checked Hamming distance, as the chained ORB
baseline does. The caller fits its global model to them with the same seeded RANSAC as the block vectors.
"""
from __future__ import annotations

import cv2
import numpy as np

Keypoints = tuple[np.ndarray, np.ndarray | None]  # Nx2 positions, NxD descriptors


def detect(grey: np.ndarray, valid: np.ndarray | None = None, max_features: int = 2000) -> Keypoints:
    """SIFT keypoints of ``grey`` (only where ``valid`` is set): positions and descriptors."""
    mask = None if valid is None else valid.astype(np.uint8) * 255
    kp, desc = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(grey, mask)
    return np.array([k.pt for k in kp], np.float64).reshape(-1, 2), desc


def match(ref: Keypoints, cur: Keypoints, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(src, dst): positions in ``cur`` and the matching positions in ``ref`` (ratio test)."""
    (pr, dr), (pc, dc) = ref, cur
    if dr is None or dc is None or len(pr) < 2 or len(pc) < 2:
        return np.empty((0, 2)), np.empty((0, 2))
    best, d1, d2 = _two_nearest(dc, dr)
    good = d1.astype(np.float64) < ratio * d2.astype(np.float64)
    return (np.asarray(pc, np.float64)[good].reshape(-1, 2),
            np.asarray(pr, np.float64)[best[good]].reshape(-1, 2))


def _two_nearest(q: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each row of ``q``: the row of ``t`` nearest in L2, its distance and the second-nearest distance
    (float32), as OpenCV's brute-force ``knnMatch(k=2)`` gives them, by one matrix product instead of its
    per-pair loop (4x less CPU for two keyframes' 2000 descriptors: 25 ms instead of 107). Exact: SIFT
    descriptors are integers (|d|^2 ~ 512^2), so every squared distance, as |q|^2 + |t|^2 - 2 q.t, is an
    integer below 2^24 in float32 whatever the summation order, and its float32 square root the distance
    OpenCV computes. Ties may pick another nearest row, but a tie has d1 == d2 and never passes a ratio test."""
    q32, t32 = np.asarray(q, np.float32), np.asarray(t, np.float32)
    e = q32 @ t32.T  # then |t|^2 - 2 q.t in place: |q|^2 is the same along a row, added for the two kept
    e *= -2.0
    e += np.einsum("ij,ij->i", t32, t32)[None, :]
    rows = np.arange(len(e))
    best = e.argmin(axis=1)
    first = e[rows, best]
    e[rows, best] = np.inf
    second = e.min(axis=1)
    qq = np.einsum("ij,ij->i", q32, q32)
    return (best, np.sqrt(np.maximum(first + qq, 0.0)).astype(np.float32),
            np.sqrt(np.maximum(second + qq, 0.0)).astype(np.float32))


def orb_detect(grey: np.ndarray, valid: np.ndarray | None = None, max_features: int = 1000) -> Keypoints:
    """ORB keypoints of ``grey`` (only where ``valid`` is set): positions and binary descriptors."""
    mask = None if valid is None else valid.astype(np.uint8) * 255
    kp, desc = cv2.ORB_create(nfeatures=max_features).detectAndCompute(grey, mask)
    return np.array([k.pt for k in kp], np.float64).reshape(-1, 2), desc


def orb_match(ref: Keypoints, cur: Keypoints) -> tuple[np.ndarray, np.ndarray]:
    """(src, dst) as :func:`match`, ORB keypoints matched by cross-checked Hamming distance."""
    (pr, dr), (pc, dc) = ref, cur
    if dr is None or dc is None:
        return np.empty((0, 2)), np.empty((0, 2))
    good = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dc, dr)
    src = np.array([pc[m.queryIdx] for m in good], np.float64).reshape(-1, 2)
    dst = np.array([pr[m.trainIdx] for m in good], np.float64).reshape(-1, 2)
    return src, dst
