"""Keypoint correspondences for pairs that block matching cannot start on: survey photos with half-frame
steps, rotations beyond a few degrees, foliage whose blocks all look alike at a coarse scale.

SIFT keypoints and descriptors (Lowe 2004, OpenCV's implementation) matched by brute force with Lowe's ratio
test; where SIFT finds too few (band-limited texture seen at a grazing angle), ORB (Rublee et al. 2011)
matched by cross-checked Hamming distance, as the chained ORB baseline does. The caller fits its global model
to them with the same seeded RANSAC as the block vectors.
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
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dc, dr, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    src = np.array([pc[m.queryIdx] for m in good], np.float64).reshape(-1, 2)
    dst = np.array([pr[m.trainIdx] for m in good], np.float64).reshape(-1, 2)
    return src, dst


def matches(ref: np.ndarray, cur: np.ndarray, ref_valid: np.ndarray | None = None, max_features: int = 2000,
            ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(src, dst): Nx2 positions in grey ``cur`` and the matching positions in grey ``ref``; keypoints of
    ``ref`` only where ``ref_valid`` is set."""
    return match(detect(ref, ref_valid, max_features), detect(cur, None, max_features), ratio)


def orb_matches(ref: np.ndarray, cur: np.ndarray, ref_valid: np.ndarray | None = None,
                max_features: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """(src, dst) as :func:`matches`, from ORB keypoints matched by cross-checked Hamming distance."""
    orb = cv2.ORB_create(nfeatures=max_features)
    kr, dr = orb.detectAndCompute(ref, None if ref_valid is None else ref_valid.astype(np.uint8) * 255)
    kc, dc = orb.detectAndCompute(cur, None)
    if dr is None or dc is None:
        return np.empty((0, 2)), np.empty((0, 2))
    good = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dc, dr)
    src = np.array([kc[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    dst = np.array([kr[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    return src, dst
