"""Small pure helpers every stage shares: a frame's corners, the pinhole intrinsics, a homography's local scale
and sign, a matrix as a message's list and an image's grey pixels. numpy in, numpy (or plain values) out."""
from __future__ import annotations

import cv2
import numpy as np


def frame_corners(shape: tuple[int, int], dtype: type = np.float64) -> np.ndarray:
    """The four corners (x, y) of a frame of ``shape`` (h, w), clockwise from the origin (4 x 2)."""
    h, w = shape[:2]
    return np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype)


def intrinsics(focal_px: float, shape: tuple[int, int]) -> np.ndarray:
    """Pinhole camera matrix K of a frame of ``shape`` (h, w): focal length in pixels, principal point at the
    frame's centre."""
    h, w = shape[:2]
    return np.array([[focal_px, 0, w / 2], [0, focal_px, h / 2], [0, 0, 1.0]])


def denominators(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The homogeneous denominator of points ``p`` (N x 2) under ``H`` (3 x 3, or N x 3 x 3: one per point):
    where its sign is not that of a frame's nearest ground the point lies beyond that frame's horizon."""
    return np.einsum("...j,...j->...", H[..., 2, :2], p) + H[..., 2, 2]


def local_scale(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """How many pixels of ``H``'s image one pixel becomes at points ``p`` (the square root of the area change
    there), for ``H`` and ``p`` as ``denominators`` takes them; it grows without bound towards the horizon."""
    return np.sqrt(np.abs(np.linalg.det(H)) / np.maximum(np.abs(denominators(H, p)), 1e-12) ** 3)


def in_front(H: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``H`` scaled (by -1 if need be: the same map) so that the middle of a frame's bottom row, the nearest
    ground of any view, has a positive denominator. A gyro's level view can come out with every denominator
    negative (a rectifier's sign is free), which checks of the sign read as beyond the horizon."""
    h, w = shape[:2]
    return H if denominators(H, np.array([w / 2, h])) > 0 else -H


def turn_deg(H: np.ndarray, shape: tuple[int, int]) -> float:
    """How far ``H`` turns a frame of ``shape`` (h, w) in its image plane at its centre, in degrees (0-180):
    the angle between the frame's x axis there and where ``H`` takes it."""
    h, w = shape[:2]
    p = np.array([[[w / 2, h / 2], [w / 2 + 1, h / 2]]], np.float64)
    d = np.diff(cv2.perspectiveTransform(p, H)[0], axis=0)[0]
    return abs(float(np.degrees(np.arctan2(d[1], d[0]))))


def matrix_list(M: np.ndarray, *, digits: int | None = None) -> list[float]:
    """``M`` row-major as a flat list of Python floats (a message's or a JSON file's form), rounded to
    ``digits`` when given."""
    if digits is None:
        return [float(v) for v in np.asarray(M).ravel()]
    return [round(float(v), digits) for v in np.asarray(M).ravel()]


def grey(img: np.ndarray) -> np.ndarray:
    """The grey pixels of a grey or BGR uint8 image (a grey image as it is)."""
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
