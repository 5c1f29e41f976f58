"""Loop closure for a finished mosaic: topology inference and local-to-global alignment after Sawhney, Hsu
& Kumar 1998 ("Robust video mosaicing through topology inference and local to global alignment", ECCV).

Chained and keyframe-refined placements only ever compare a frame with its recent past, so where a flight
line runs beside an earlier one (a survey's next line, a racetrack's next lap) the two disagree. Here every
pair of frames whose placements overlap is matched (SIFT keypoints, RANSAC), and one small homography per
frame, applied in canvas coordinates, is solved by linear least squares so that all matched points agree,
the first frame held fixed and every correction pulled weakly towards none. Pure: numpy/OpenCV in and out.
"""
from __future__ import annotations

import cv2
import numpy as np

from stages.register import features
from stages.register.core import overlap_fraction


def overlapping_pairs(A: list[np.ndarray], shape: tuple[int, int], min_overlap: float) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of frames placed by ``A`` (frame pixels -> canvas) sharing ``min_overlap`` of a
    frame's area."""
    inv = [np.linalg.inv(a) for a in A]
    return [(i, j) for i in range(len(A)) for j in range(i + 1, len(A))
            if overlap_fraction(inv[i] @ A[j], shape) >= min_overlap]


def pair_points(kp_i: features.Keypoints, kp_j: features.Keypoints, A_i: np.ndarray, A_j: np.ndarray,
                width: int, *, min_inliers: int = 15, tolerance: float = 0.05, max_points: int = 60
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """Canvas positions (p_i, p_j) of the same ground points as frames i and j are placed now, from SIFT
    matches (keypoints ``kp_i``, ``kp_j``) that a homography confirms (RANSAC) and that the placements
    already roughly agree on (within ``tolerance`` of the frame ``width``: a loop is closed, not invented);
    None if too few."""
    src, dst = features.match(kp_i, kp_j)  # src in j, dst in i
    if len(src) < min_inliers:
        return None
    _, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
    if inl is None:
        return None
    keep = inl.ravel() > 0
    p_i = cv2.perspectiveTransform(dst[keep][None], A_i)[0]
    p_j = cv2.perspectiveTransform(src[keep][None], A_j)[0]
    close = np.linalg.norm(p_i - p_j, axis=1) < tolerance * width
    if close.sum() < min_inliers:
        return None
    p_i, p_j = p_i[close], p_j[close]
    step = max(1, len(p_i) // max_points)
    return p_i[::step], p_j[::step]


def solve_corrections(n: int, matches: list[tuple[int, int, np.ndarray, np.ndarray]],
                      prior: float = 0.05) -> list[np.ndarray]:
    """One small homography C_k = I + D_k per frame (C_0 = identity) minimising the distances between
    C_i p_i and C_j p_j over all ``matches`` (i, j, p_i, p_j), linearised about no correction (one
    Gauss-Newton step: the corrections are a few pixels), with ``prior`` weight on each correction's size.
    Points are centred and scaled for conditioning; the C_k act on canvas coordinates."""
    pts = np.vstack([p for m in matches for p in m[2:]]) if matches else np.zeros((1, 2))
    centre, unit = pts.mean(axis=0), max(float(np.abs(pts - pts.mean(axis=0)).max()), 1.0)
    blocks, rhs = [], []
    for i, j, p_i, p_j in matches:
        qi, qj = (p_i - centre) / unit, (p_j - centre) / unit
        m = len(qi)
        B = np.zeros((2 * m, 8 * n))  # rows: x then y of each point
        for k, q, sign in ((i, qi, 1.0), (j, qj, -1.0)):
            x, y, one, zero = q[:, 0], q[:, 1], np.ones(m), np.zeros(m)
            # D = [[a, b, tx], [c, e, ty], [g, h, 0]]: x' ~ x + a x + b y + tx - x (g x + h y), likewise y'
            B[0::2, 8 * k:8 * k + 8] = sign * np.column_stack([x, y, one, zero, zero, zero, -x * x, -x * y])
            B[1::2, 8 * k:8 * k + 8] = sign * np.column_stack([zero, zero, zero, x, y, one, -x * y, -y * y])
        blocks.append(B)
        rhs.append((qj - qi).ravel())
    reg = np.eye(8 * n) * prior
    reg[:8, :8] = np.eye(8) * 1e6  # the first frame stays where it is
    sol = np.linalg.lstsq(np.vstack(blocks + [reg]), np.concatenate(rhs + [np.zeros(8 * n)]), rcond=None)[0]
    T = np.array([[1 / unit, 0, -centre[0] / unit], [0, 1 / unit, -centre[1] / unit], [0, 0, 1]])
    return [np.linalg.inv(T) @ np.vstack([np.eye(2, 3) + v[:6].reshape(2, 3), [v[6], v[7], 1.0]]) @ T
            for v in sol.reshape(n, 8)]
