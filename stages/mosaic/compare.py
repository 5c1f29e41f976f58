"""An A/B picture of two runs of the same frames: their mosaics side by side, with the frames whose
placements differ outlined in both. Pure: numpy/OpenCV in, an image out."""
from __future__ import annotations

import cv2
import numpy as np

from stages.geometry import frame_corners

Placements = dict[int, np.ndarray]  # seq -> H, frame pixels -> that run's mosaic.png pixels


def _corners(H: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    c = frame_corners(shape)[None]
    return cv2.perspectiveTransform(c, H)[0]


def corner_shift(A: np.ndarray, B: np.ndarray, shape: tuple[int, int]) -> float:
    """Largest distance between the frame corners mapped by ``A`` and by ``B``."""
    c = np.column_stack([frame_corners(shape), np.ones(4)]).T
    a, b = A @ c, B @ c
    return float(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0).max())


def placement_shifts(a: Placements, b: Placements, shape: tuple[int, int]) -> dict[int, float]:
    """Per frame placed in both runs: the largest corner distance between its two placements, each taken
    relative to its run's first common frame (the mosaics' own offsets and scales do not count)."""
    common = sorted(set(a) & set(b))
    if not common:
        return {}
    a0, b0 = np.linalg.inv(a[common[0]]), np.linalg.inv(b[common[0]])
    return {s: corner_shift(a0 @ a[s], b0 @ b[s], shape) for s in common}


def side_by_side(a_img: np.ndarray, b_img: np.ndarray, a: Placements, b: Placements, shape: tuple[int, int],
                 worst: list[int], labels: tuple[str, str], height: int = 720) -> np.ndarray:
    """Both mosaics at ``height`` pixels, each with its run's path of frame centres (yellow) and the
    ``worst`` frames outlined in red and numbered, a label over each."""
    panels = []
    h, w = shape
    for img, H, label in ((a_img, a, labels[0]), (b_img, b, labels[1])):
        k = height / img.shape[0]
        K = np.diag([k, k, 1.0])
        panel = cv2.resize(img, (max(1, round(img.shape[1] * k)), height), interpolation=cv2.INTER_AREA)
        seqs = sorted(H)
        centres = np.array([cv2.perspectiveTransform(np.array([[[w / 2, h / 2]]]), K @ H[s])[0, 0] for s in seqs])
        if len(centres) > 1:
            cv2.polylines(panel, [np.rint(centres).astype(np.int32)], False, (0, 220, 255), 2, cv2.LINE_AA)
        for s in worst:
            if s in H:
                pts = np.rint(_corners(K @ H[s], shape)).astype(np.int32)
                cv2.polylines(panel, [pts], True, (0, 0, 255), 2, cv2.LINE_AA)
                cv2.putText(panel, str(s), tuple(int(v) for v in pts.mean(axis=0)), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                            (0, 0, 255), 2, cv2.LINE_AA)
        cv2.rectangle(panel, (0, 0), (panel.shape[1], 28), (0, 0, 0), -1)
        cv2.putText(panel, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(panel)
    gap = np.full((height, 8, 3), 255, np.uint8)
    return np.hstack([panels[0], gap, panels[1]])
