"""Global motion from block vectors: each model with outliers, and pairwise registration of real frames
warped by known transforms (sub-pixel shifts, rotations, zoom), including pairs that must fail."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import DATA, need
from stages.register import globalmotion
from stages.register.core import RegisterConfig, register_pair


def corner_error(H: np.ndarray, G: np.ndarray, shape: tuple[int, int]) -> float:
    h, w = shape
    c = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    return float(np.linalg.norm(globalmotion.apply(H, c) - globalmotion.apply(G, c), axis=1).max())


def about_centre(shape, angle_deg=0.0, scale=1.0, tx=0.0, ty=0.0) -> np.ndarray:
    h, w = shape
    M = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    G = np.vstack([M, [0, 0, 1]])
    G[0, 2] += tx
    G[1, 2] += ty
    return G


@pytest.mark.parametrize("model", globalmotion.MODELS)
def test_ransac_recovers_each_model_despite_outliers(model):
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 320, (120, 2))
    G = {"translation": about_centre((240, 320), 0, 1, 5.5, -3.25),
         "scale_translation": about_centre((240, 320), 0, 1.03, 4, -2),
         "euclidean": about_centre((240, 320), 4.0, 1, 2, 1),
         "similarity": about_centre((240, 320), -3.0, 1.05, 1, 2),
         "affine": np.array([[1.02, 0.03, 4], [-0.02, 0.98, -2], [0, 0, 1]]),
         "homography": np.array([[1.01, 0.02, 3], [-0.01, 0.99, 1], [1e-5, -2e-5, 1]])}[model]
    dst = globalmotion.apply(G, src) + rng.normal(0, 0.05, src.shape)
    bad = rng.choice(len(src), 40, replace=False)  # a third of the blocks on a moving object
    dst[bad] += rng.uniform(-30, 30, (40, 2))
    fit = globalmotion.ransac(model, src, dst, threshold=1.0, seed=7)
    assert fit is not None
    assert corner_error(fit.H, G, (240, 320)) < 0.2
    assert not fit.inliers[bad].any() and fit.inliers.sum() >= 75


def test_ransac_is_a_pure_function_of_its_seed():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 300, (80, 2))
    dst = src + rng.normal(0, 2.0, src.shape)
    a = globalmotion.ransac("homography", src, dst, seed=11)
    b = globalmotion.ransac("homography", src, dst, seed=11)
    assert np.array_equal(a.H, b.H) and np.array_equal(a.inliers, b.inliers)


def _similarity_pair(seed: int, G: np.ndarray, noise: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    src = rng.uniform(0, 320, (100, 2)) * [1, 0.75]
    return src, globalmotion.apply(G, src) + rng.normal(0, noise, src.shape)


def test_model_selection_keeps_perspective_noise_out_of_a_similar_pair():
    """A near-nadir pair (a similarity) whose blocks cannot resolve perspective terms: GRIC takes the
    similarity, which is closer to the truth than the homography fitted to the same blocks."""
    G = about_centre((240, 320), 2.0, 1.01, 6, -3)
    worse = 0
    for seed in range(8):
        src, dst = _similarity_pair(seed, G)
        fit = globalmotion.ransac("homography", src, dst, threshold=1.0, seed=seed)
        chosen = globalmotion.select(fit, src, dst, threshold=1.0)
        assert np.all(chosen.H[2, :2] == 0) and abs(chosen.H[0, 0] - chosen.H[1, 1]) < 1e-12
        worse += corner_error(chosen.H, G, (240, 320)) > corner_error(fit.H, G, (240, 320))
    assert worse <= 1


def test_model_selection_keeps_a_perspective_the_blocks_measure():
    G = np.array([[1.01, 0.02, 3], [-0.01, 0.99, 1], [1e-4, -6e-5, 1]])
    src, dst = _similarity_pair(1, G)
    fit = globalmotion.ransac("homography", src, dst, threshold=1.0, seed=1)
    assert globalmotion.select(fit, src, dst, threshold=1.0).H is fit.H


def test_model_selection_judges_a_correction_by_the_whole_relation():
    """A correction of a prediction ``base`` that lacks a small perspective: on its own it is too small to
    tell from a similarity, but what it and the prediction imply together is a similarity, and so the
    selected correction makes it one exactly."""
    base = np.array([[1.0, 0, 0], [0, 1.0, 0], [2e-5, 1e-5, 1]])
    T = about_centre((240, 320), 1.0, 1.0, 2, 1)  # the true relation: cur -> base's far frame
    C = np.linalg.inv(base) @ T
    src, dst = _similarity_pair(2, C / C[2, 2], noise=0.05)
    fit = globalmotion.ransac("homography", src, dst, threshold=1.0, seed=2)
    alone = globalmotion.select(fit, src, dst, threshold=1.0)
    whole = globalmotion.select(fit, src, dst, threshold=1.0, base=base)
    total = base @ whole.H
    assert abs(total[2, 0]) < 1e-12 and abs(total[2, 1]) < 1e-12
    assert corner_error(total / total[2, 2], T, (240, 320)) < 0.1
    assert corner_error(base @ alone.H, T, (240, 320)) > corner_error(total / total[2, 2], T, (240, 320))


def test_register_pair_with_model_selection_places_a_similar_pair_by_a_similarity(sample_frames, monkeypatch):
    """With ``SELECT = "gric"`` the registration of a real frame against itself rotated, scaled and shifted
    is a similarity (no perspective terms), at least as close to the truth as the homography it replaces."""
    from stages.register import core
    img = sample_frames[60]
    m = 40
    ref = img[m:-m, m:-m]
    G = about_centre(ref.shape, angle_deg=1.5, scale=1.02, tx=3.2, ty=-1.7)
    T = np.array([[1.0, 0, m], [0, 1.0, m], [0, 0, 1.0]])
    cur = cv2.warpPerspective(img, T @ G, ref.shape[::-1], flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    plain = register_pair(ref, cur, RegisterConfig(), seed=1)
    monkeypatch.setattr(core, "SELECT", "gric")
    chosen = register_pair(ref, cur, RegisterConfig(), seed=1)
    assert chosen.status == "ok" and np.all(chosen.H[2, :2] == 0)
    assert corner_error(chosen.H, G, ref.shape) <= corner_error(plain.H, G, ref.shape) + 0.02
    assert corner_error(chosen.H, G, ref.shape) < 0.3


CASES = {
    "subpixel shift": dict(tx=2.6, ty=-1.3),
    "large shift": dict(tx=-27.4, ty=18.2),
    "rotation 3 deg": dict(angle_deg=3.0, tx=1.5, ty=0.5),
    "zoom 8 %": dict(scale=0.92, tx=3.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_register_pair_recovers_known_motion_of_a_real_frame(sample_frames, case):
    img = sample_frames[60]
    m = 40
    ref = img[m:-m, m:-m]
    G = about_centre(ref.shape, **CASES[case])  # cur pixel -> ref pixel
    T = np.array([[1.0, 0, m], [0, 1.0, m], [0, 0, 1.0]])
    # cur(x) = ref(G x) = img(T G x), sampled from the whole frame so no black border enters
    cur = cv2.warpPerspective(img, T @ G, ref.shape[::-1], flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    res = register_pair(ref, cur, RegisterConfig(model="homography"), seed=1)
    assert res.status == "ok", res.reason
    assert corner_error(res.H, G, ref.shape) < 0.5, res.H
    assert res.confidence > 0.3


@pytest.mark.parametrize("angle", [20.0, 25.0])
def test_keypoints_start_the_blocks_where_the_rotation_is_too_large_for_them(sample_frames, angle):
    img = sample_frames[60]
    m = 40
    ref = img[m:-m, m:-m]
    G = about_centre(ref.shape, angle, 1.0, 30.0, 10.0)
    T = np.array([[1.0, 0, m], [0, 1.0, m], [0, 0, 1.0]])
    cur = cv2.warpPerspective(img, T @ G, ref.shape[::-1], flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    assert register_pair(ref, cur, RegisterConfig(features=False), seed=1).status == "failed"
    res = register_pair(ref, cur, RegisterConfig(), seed=1)
    assert res.status == "ok", res.reason
    assert res.method == "blocks" and corner_error(res.H, G, ref.shape) < 0.5  # blocks refined the SIFT guess
    # a prediction (``base``) reaches the keypoint fallback too; with the selection off it changes nothing
    assert np.array_equal(register_pair(ref, cur, RegisterConfig(), seed=1, base=np.eye(3)).H, res.H)


def test_real_consecutive_frames_register_with_high_confidence(sample_frames):
    oks = [register_pair(sample_frames[k - 1], sample_frames[k], RegisterConfig(), seed=k).status
           for k in range(1, 40)]
    assert oks.count("ok") == len(oks)


def test_unrelated_images_fail_instead_of_giving_a_wrong_transform(sample_frames):
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.integers(0, 255, sample_frames[0].shape).astype(np.uint8), (0, 0), 1.5)
    res = register_pair(sample_frames[0], noise, RegisterConfig(), seed=1)
    assert res.status == "failed" and res.reason


def test_frames_of_different_real_videos_fail(sample_frames):
    cap = cv2.VideoCapture(str(need(DATA / "video" / "test3.mp4")))
    ok, other = cap.read()
    assert ok
    other = cv2.resize(cv2.cvtColor(other, cv2.COLOR_BGR2GRAY), sample_frames[0].shape[::-1])
    for k in (0, 50, 100):
        res = register_pair(sample_frames[k], other, RegisterConfig(), seed=k)
        assert res.status == "failed", res.H


def test_too_small_overlap_fails(sample_frames):
    img = sample_frames[80]
    ref, cur = img[:, :170], img[:, 150:320]  # 20 px of 170 in common
    res = register_pair(np.ascontiguousarray(ref), np.ascontiguousarray(cur), RegisterConfig(), seed=1)
    assert res.status == "failed"


def test_attitude_predicts_the_wing_beat_jumps_of_a_simulated_flight():
    from stages.capture.simulate import Flight, FlightConfig
    from stages.register.core import attitude_prior
    flight = Flight(FlightConfig(frames=30, roll_deg=8.0, pitch_deg=5.0, seed=2))
    frames = list(flight.frames())
    focal = flight.K[0, 0]
    centre = np.array([160.0, 120.0, 1.0])
    jumps, misses = [], []
    for a, b in zip(frames[:-1], frames[1:]):
        G = np.linalg.inv(a.H) @ b.H  # cur -> ref pixels
        p = G @ centre
        true = np.array([p[1] / p[2] - 120.0, p[0] / p[2] - 160.0])
        jumps.append(np.abs(true).max())
        misses.append(np.abs(attitude_prior(a.q, b.q, focal, (240, 320)) - true).max())
    assert max(jumps) > 30 and np.median(misses) < 0.25 * np.median(jumps)


def test_attitude_model_takes_rotation_from_the_gyro_and_scale_from_the_blocks():
    from stages.capture.simulate import Flight, FlightConfig
    from stages.register.core import rectifier
    flight = Flight(FlightConfig(frames=12, roll_deg=6.0, pitch_deg=4.0, seed=3))
    frames = list(flight.frames())
    f = flight.K[0, 0]
    grey = [cv2.cvtColor(x.image, cv2.COLOR_BGR2GRAY) for x in frames]
    free, fixed = [], []
    for a, b, ga, gb in zip(frames[:-1], frames[1:], grey[:-1], grey[1:]):
        G = np.linalg.inv(a.H) @ b.H
        rect = (rectifier(a.q, f, (240, 320)), rectifier(b.q, f, (240, 320)))
        r = register_pair(ga, gb, RegisterConfig(), seed=1, rectify=rect)
        assert r.status == "ok", r.reason
        fixed.append(corner_error(r.H, G, (240, 320)))
        # the rectified fit has only scale and translation left: A = P_ref H P_cur^-1 is diagonal-free
        A = rect[0] @ r.H @ np.linalg.inv(rect[1])
        A /= A[2, 2]
        assert abs(A[0, 1]) < 1e-9 and abs(A[1, 0]) < 1e-9 and abs(A[0, 0] - A[1, 1]) < 1e-9
        free.append(corner_error(register_pair(ga, gb, RegisterConfig(), seed=1).H, G, (240, 320)))
    assert np.median(fixed) < 0.3 and np.median(fixed) <= np.median(free), (fixed, free)


def test_stitch_uses_the_attitude_prior_when_given_a_focal_length(tmp_path):
    import json
    from conftest import run_cli
    r = run_cli("stitch", "synthetic:frames=20,roll_deg=8", "-o", str(tmp_path), "--record", "off",
                "--set", "register.focal_px=277.13")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames_placed"] == 20 and summary["stages"]["register/0"]["counters"]["attitude_priors"] == 19
