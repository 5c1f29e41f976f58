"""Edges for the keyframe graph: which keyframes the map says overlap, and the ground points they share.

Topology from the predicted footprints (Sawhney, Hsu & Kumar 1998, "Robust video mosaicing through topology
inference and local to global alignment"): a new keyframe is compared with every earlier one its placement
overlaps. Each keyframe keeps only its SIFT keypoints (Lowe 2004; positions in its pixels, descriptors as
uint8), not its pixels; a pair's matches must fit one homography (MAGSAC) and roughly agree with the
placements (a loop is closed, not invented). Pure: numpy/OpenCV in and out.
"""
from __future__ import annotations

import cv2
import numpy as np

from stages.register import features
from stages.register.core import overlap_fraction

Keypoints = tuple[np.ndarray, np.ndarray | None]  # Nx2 positions (frame pixels), NxD uint8 descriptors


DESCRIBE_WIDTH = 1024  # keyframes are described at most this wide


def describe(grey: np.ndarray, work_width: int = DESCRIBE_WIDTH, max_features: int = 2000, contrast: float = 0.01) -> Keypoints:
    """SIFT keypoints of a keyframe (detected at most ``work_width`` wide; one per 64 pixels there, at most
    ``max_features``), in its full-resolution pixels. The contrast threshold is a quarter of SIFT's usual:
    a blurred, denoised video frame has few strong corners."""
    s = min(1.0, work_width / grey.shape[1])
    small = grey if s == 1.0 else cv2.resize(grey, (round(grey.shape[1] * s), round(grey.shape[0] * s)),
                                             interpolation=cv2.INTER_AREA)
    n = min(max_features, small.size // 64)
    kp, desc = cv2.SIFT_create(nfeatures=n, contrastThreshold=contrast).detectAndCompute(small, None)
    pts = np.array([k.pt for k in kp], np.float64).reshape(-1, 2)
    pts = (pts * np.array([grey.shape[1] / small.shape[1], grey.shape[0] / small.shape[0]])).astype(np.float32)
    return pts, None if desc is None else np.clip(np.rint(desc), 0, 255).astype(np.uint8)


def candidates(canvas_H: list[np.ndarray], new: int, shape: tuple[int, int], min_overlap: float,
               limit: int) -> list[int]:
    """Other keyframes whose placement (``canvas_H``: keyframe pixels -> canvas) overlaps keyframe ``new``
    (an index into it) by at least ``min_overlap`` of a frame: the ``limit`` that overlap most (ties: the
    older first)."""
    h, w = shape
    centre = np.array([w / 2, h / 2, 1.0])
    c = np.array([(H @ centre)[:2] / (H @ centre)[2] for H in canvas_H])
    reach = 2.0 * float(np.linalg.norm(canvas_H[new][:2, :2] @ np.array([w, h])))
    near = np.nonzero(np.linalg.norm(c - c[new], axis=1) < reach)[0]
    inv = np.linalg.inv(canvas_H[new])
    scored = [(overlap_fraction(inv @ canvas_H[k], shape), int(k)) for k in near if k != new % len(canvas_H)]
    scored = [(ov, k) for ov, k in scored if ov >= min_overlap]
    return [k for _, k in sorted(scored, key=lambda t: (-t[0], t[1]))[:limit]]


def shared_points(kp_i: Keypoints, kp_j: Keypoints, M: np.ndarray, width: int, *, tolerance: float = 0.1,
                  min_inliers: int = 15, max_points: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Points (p_i, p_j) of keyframes i and j on the same ground and the homography they fit (j pixels -> i
    pixels), from keypoint matches that one homography confirms (MAGSAC, 3 px) and that the predicted
    relation ``M`` (j pixels -> i pixels) puts within ``tolerance`` of the frame ``width`` of each other;
    None if too few."""
    (pi_, di), (pj_, dj) = kp_i, kp_j
    if di is None or dj is None:
        return None
    src, dst = features.match((pi_, di.astype(np.float32)), (pj_, dj.astype(np.float32)))  # src in j
    if len(src) < min_inliers:
        return None
    fit, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
    if inl is None or fit is None:
        return None
    keep = inl.ravel() > 0
    src, dst = src[keep], dst[keep]
    predicted = cv2.perspectiveTransform(src[None], M)[0]
    close = np.linalg.norm(predicted - dst, axis=1) < tolerance * width
    if close.sum() < min_inliers:
        return None
    src, dst = src[close], dst[close]
    order = np.lexsort((src[:, 1], src[:, 0]))  # spread evenly over the shared area, in a fixed order
    pick = order[np.linspace(0, len(order) - 1, min(max_points, len(order))).round().astype(int)]
    return dst[pick], src[pick], fit / fit[2, 2]


def relation_points(M: np.ndarray, shape: tuple[int, int], n: int = 4) -> tuple[np.ndarray, np.ndarray] | None:
    """A registration ``M`` (j pixels -> i pixels) as point pairs (p_i, p_j): an ``n`` x ``n`` grid over
    frame j, kept where it lands inside frame i; None if fewer than four do."""
    h, w = shape
    gx, gy = np.meshgrid((np.arange(n) + 0.5) * w / n, (np.arange(n) + 0.5) * h / n)
    pj = np.column_stack([gx.ravel(), gy.ravel()])
    pi = cv2.perspectiveTransform(pj[None], M)[0]
    inside = (pi[:, 0] >= 0) & (pi[:, 0] <= w) & (pi[:, 1] >= 0) & (pi[:, 1] <= h)
    if inside.sum() < 4:
        return None
    return pi[inside], pj[inside]


def small_shape(shape: tuple[int, int], width: int = 480) -> tuple[int, int]:
    """The size (rows, cols) of ``small_grey`` of a frame of ``shape``."""
    return shape if shape[1] <= width else (round(shape[0] * width / shape[1]), width)


def small_grey(grey: np.ndarray, width: int = 480) -> np.ndarray:
    """A keyframe's grey pixels at most ``width`` wide (what block registration works at)."""
    if grey.shape[1] <= width:
        return grey
    return cv2.resize(grey, small_shape(grey.shape[:2], width)[::-1], interpolation=cv2.INTER_AREA)
