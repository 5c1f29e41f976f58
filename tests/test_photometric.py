"""Photometric (ECC) refinement of a predicted placement, on simulated flights with exact truth: a keyframe seen
through a prediction a few pixels off, as the mosaic refines against it."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.capture.simulate import Flight, FlightConfig
from stages.register import photometric
from stages.register.core import RegisterConfig, prepare, register_pair

W, H_ = 320, 240
CORNERS = np.array([[0, 0, 1], [W, 0, 1], [W, H_, 1], [0, H_, 1]], float).T


def corner_error(A: np.ndarray, B: np.ndarray) -> float:
    pa, pb = A @ CORNERS, B @ CORNERS
    return float(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())


def frames_of(**kw) -> tuple[list[np.ndarray], list[np.ndarray]]:
    flight = Flight(FlightConfig(frames=60, seed=3, **kw))
    frames = list(flight.frames())
    return [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in frames], [f.H for f in frames]


def view_of(key: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``key`` seen through ``M`` (frame pixels -> key pixels) and where it covers the frame."""
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    view = cv2.warpPerspective(key, M, (W, H_), flags=flags)
    valid = cv2.warpPerspective(np.ones_like(key), M, (W, H_), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
    return view, valid


def off_by(M: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``M`` with the error a chain of pairs brings: a shift of ~2 px, 0.5 % scale, 0.2 deg of turn."""
    c = np.array([[1, 0, W / 2], [0, 1, H_ / 2], [0, 0, 1.0]])
    th, s = np.radians(rng.normal(0, 0.2)), 1 + rng.normal(0, 0.005)
    E = c @ np.array([[s * np.cos(th), -s * np.sin(th), 0], [s * np.sin(th), s * np.cos(th), 0], [0, 0, 1]]) \
        @ np.linalg.inv(c)
    E[:2, 2] += rng.normal(0, 2.0, 2)
    return M @ E


@pytest.mark.parametrize("flapping", [False, True])
def test_refines_a_prediction_a_few_pixels_off_better_than_the_blocks(flapping):
    """Frames 4-12 from a keyframe, the keyframe seen through a perturbed prediction: on sharp frames the
    photometric fit lands within a tenth of a pixel at the corners (median); on a flapping flight (a 3 deg
    wing-beat roll with 8 ms exposures, each frame blurred along its own direction) it is no worse than the
    block refinement the mosaic used before in the median, and its bad cases are far fewer."""
    kw = dict(roll_deg=3.0, exposure_s=0.008) if flapping else dict(roll_deg=0.0, pitch_deg=0.0, bob=0.0,
                                                                         exposure_s=0.001)
    grey, truth = frames_of(**kw)
    rng = np.random.default_rng(7)
    cfg = RegisterConfig(coarse_range=0)
    ecc, blocks = [], []
    for k in range(2, 44, 6):
        for gap in (4, 8, 12):
            i = k + gap
            Mt = np.linalg.inv(truth[k]) @ truth[i]  # frame i pixels -> keyframe k pixels
            P = off_by(Mt, rng)
            view, valid = view_of(grey[k], P)
            found = photometric.align(photometric.filtered(view, valid), photometric.filtered(grey[i]), np.eye(3))
            assert found is not None and found[1] > 0.5
            ecc.append(corner_error(P @ found[0], Mt))
            res = register_pair(view, prepare(grey[i], cfg), cfg, seed=1, ref_valid=valid)
            blocks.append(corner_error(P @ res.H, Mt) if res.status == "ok" else np.inf)
    # measured (predictions 1-6 px off): calm 0.04 px median (blocks 0.21); flapping 1.15 px median, 90th
    # percentile 3.9 (blocks 1.23 and 8.3)
    assert np.median(ecc) <= np.median(blocks), (np.median(ecc), np.median(blocks))
    if flapping:
        assert np.percentile(ecc, 90) < 0.75 * np.percentile(blocks, 90), (ecc, blocks)
    else:
        assert np.median(ecc) < 0.1, np.median(ecc)


def test_a_frame_with_nothing_to_correlate_gives_no_answer():
    flat = np.full((H_, W), 128, np.uint8)
    grey, _ = frames_of()
    assert photometric.align(photometric.filtered(flat), photometric.filtered(grey[0]), np.eye(3)) is None


def test_frames_filtered_to_different_sizes_are_refused():
    grey, _ = frames_of()
    small = cv2.resize(grey[1], (160, 120))
    with pytest.raises(ValueError, match="one working size"):
        photometric.align(photometric.filtered(grey[0]), photometric.filtered(small), np.eye(3))


def test_a_large_frame_is_aligned_at_the_working_width_and_answers_in_its_own_pixels():
    """A 640-wide frame is matched at 320 and 160 wide: the homography comes back in 640-wide pixels."""
    grey, truth = frames_of()
    big = [cv2.resize(g, (2 * W, 2 * H_), interpolation=cv2.INTER_CUBIC) for g in grey[:9]]
    S = np.diag([2.0, 2.0, 1.0])
    Mt = S @ np.linalg.inv(truth[0]) @ truth[8] @ np.linalg.inv(S)
    P = Mt.copy()
    P[:2, 2] += (3.0, -2.0)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    view = cv2.warpPerspective(big[0], P, (2 * W, 2 * H_), flags=flags)
    valid = cv2.warpPerspective(np.ones_like(big[0]), P, (2 * W, 2 * H_), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
    ref, cur = photometric.filtered(view, valid), photometric.filtered(big[8])
    assert [b.shape for b, _ in cur.bands] == [(120, 160), (240, 320)]
    found = photometric.align(ref, cur, np.eye(3))
    assert found is not None
    c = np.array([[0, 0, 1], [2 * W, 0, 1], [2 * W, 2 * H_, 1], [0, 2 * H_, 1]], float).T
    pa, pb = (P @ found[0]) @ c, Mt @ c
    assert np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max() < 1.0


def test_the_correlation_that_chooses_between_fits_peaks_at_the_true_one():
    """``correlation`` (how the mosaic chooses between the photometric and the block fit with the gyro) is
    highest at the true correction, lower a pixel off in any direction, and is the correlation ECC reports for
    its own answer."""
    grey, truth = frames_of(roll_deg=3.0, exposure_s=0.004)
    rng = np.random.default_rng(11)
    for k, i in ((5, 11), (20, 28), (40, 44)):
        Mt = np.linalg.inv(truth[k]) @ truth[i]
        P = off_by(Mt, rng)
        view, valid = view_of(grey[k], P)
        ref, cur = photometric.filtered(view, valid), photometric.filtered(grey[i])
        true = np.linalg.inv(P) @ Mt  # frame i pixels -> view pixels
        at_truth = photometric.correlation(ref, cur, true)
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            assert photometric.correlation(ref, cur, np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]]) @ true) \
                < at_truth, (k, i, dx, dy)
        found = photometric.align(ref, cur, np.eye(3))
        assert found is not None and abs(photometric.correlation(ref, cur, found[0]) - found[1]) < 0.02, (k, i)
    flat = photometric.filtered(np.full((H_, W), 128, np.uint8), np.zeros((H_, W), bool))
    assert photometric.correlation(flat, cur, np.eye(3)) == -1.0  # nothing shared: never chosen
