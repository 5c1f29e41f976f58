"""Loop closure on known geometry: corrections that make every pair of frames agree on shared points."""
from __future__ import annotations

import numpy as np

from stages.mosaic.adjust import overlapping_pairs, solve_corrections


def shifted(dx: float, dy: float, deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, dx], [s, c, dy], [0, 0, 1.0]])


def apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.column_stack([p, np.ones(len(p))]) @ H.T
    return q[:, :2] / q[:, 2:]


def test_corrections_undo_a_misplaced_frame_that_two_others_disagree_with():
    """Frames 0 and 1 are placed right; frame 2 is 6 px and 0.5 deg off. Its matches with both (a loop)
    pull it back; frames 0 and 1 hardly move."""
    rng = np.random.default_rng(0)
    truth = [shifted(0, 0), shifted(150, 10), shifted(80, 120)]
    placed = [truth[0], truth[1], shifted(6, -3, 0.5) @ truth[2]]
    matches = []
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        ground = rng.uniform([100, 80], [220, 200], (40, 2))  # points both frames see, in canvas pixels
        in_i, in_j = apply(np.linalg.inv(truth[i]), ground), apply(np.linalg.inv(truth[j]), ground)
        matches.append((i, j, apply(placed[i], in_i), apply(placed[j], in_j)))
    C = solve_corrections(3, matches, prior=1e-4)
    corners = np.array([[0, 0], [320, 0], [320, 240], [0, 240]], float)
    for k in range(3):
        err = np.linalg.norm(apply(C[k] @ placed[k], corners) - apply(truth[k], corners), axis=1).max()
        assert err < 0.5, (k, err)
    assert np.allclose(C[0], np.eye(3), atol=1e-6)


def test_overlapping_pairs_are_the_frames_whose_placements_share_area():
    A = [shifted(0, 0), shifted(200, 0), shifted(400, 0), shifted(0, 200)]
    assert overlapping_pairs(A, (240, 320), 0.1) == [(0, 1), (0, 3), (1, 2)]  # 1 and 3: 6 %
