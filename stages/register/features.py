"""Keypoint correspondences for pairs that block matching cannot start on: survey photos with half-frame
steps, rotations beyond a few degrees, foliage whose blocks all look alike at a coarse scale.

SIFT keypoints and descriptors (Lowe 2004, OpenCV's implementation) matched by brute force with Lowe's ratio
test; the caller fits its global model to them with the same seeded RANSAC as the block vectors.
"""
from __future__ import annotations

import cv2
import numpy as np


def matches(ref: np.ndarray, cur: np.ndarray, ref_valid: np.ndarray | None = None, max_features: int = 2000,
            ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(src, dst): Nx2 positions in grey ``cur`` and the matching positions in grey ``ref``; keypoints of
    ``ref`` only where ``ref_valid`` is set."""
    sift = cv2.SIFT_create(nfeatures=max_features)
    mask = None if ref_valid is None else ref_valid.astype(np.uint8) * 255
    kr, dr = sift.detectAndCompute(ref, mask)
    kc, dc = sift.detectAndCompute(cur, None)
    if dr is None or dc is None or len(kr) < 2 or len(kc) < 2:
        return np.empty((0, 2)), np.empty((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dc, dr, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    src = np.array([kc[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    dst = np.array([kr[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    return src, dst
