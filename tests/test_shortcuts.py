"""The speed shortcuts give what the plain computation gives, bit for bit, on real frames: a frame prepared
once for registration, the horizon row judged from the top rows, and the whole-frame shift search from
summed-area tables."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from stages.register import horizon
from stages.register.blockmatch import global_shift
from stages.register.core import PairResult, RegisterConfig, prepare, register_pair


def same(a: PairResult, b: PairResult) -> bool:
    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(PairResult))


def test_a_prepared_frame_registers_as_the_plain_one(sample_frames):
    cfg = RegisterConfig()
    big = [cv2.resize(f, (640, 480), interpolation=cv2.INTER_LINEAR) for f in sample_frames[40:44]]  # resized
    for frames in (sample_frames[:4], big):                                         # to the working width 480
        prepared = [prepare(f, cfg) for f in frames]
        for k in range(1, len(frames)):
            plain = register_pair(frames[k - 1], frames[k], cfg, seed=k)
            assert plain.status == "ok"
            assert same(plain, register_pair(prepared[k - 1], prepared[k], cfg, seed=k))
            assert same(plain, register_pair(prepared[k - 1], frames[k], cfg, seed=k))


def plain_ground_top(grey: np.ndarray, block: int = 16, max_std: float = 1.0, margin: int = 1) -> int:
    """``horizon.ground_top`` as it was before its short cut: the band-pass of the whole frame."""
    f = grey.astype(np.float32)
    band = cv2.GaussianBlur(f, (0, 0), 1.5) - cv2.GaussianBlur(f, (0, 0), 4.0)
    rows, cols = grey.shape[0] // block, grey.shape[1] // block
    std = band[: rows * block, : cols * block].reshape(rows, block, cols, block).std(axis=(1, 3))
    depth = np.argmin(np.vstack([std < max_std, np.zeros((1, cols), bool)]), axis=0)
    if depth.min() == 0:
        return 0
    n = int(depth.max()) + margin
    if n > rows // 2:
        return 0
    sky, ground = f[: depth.min() * block].mean(), float(np.median(f[n * block:]))
    return n * block if sky > ground else 0


def test_the_horizon_row_from_the_top_rows_is_the_whole_frames(sample_frames):
    frames = list(sample_frames[::10])
    for rows in (40, 70, 100):  # a bright, smooth band across the top: a sky the short cut must leave alone
        sky = sample_frames[0].copy()
        sky[:rows] = 230
        frames.append(sky)
    tops = [horizon.ground_top(g) for g in frames]
    assert tops == [plain_ground_top(g) for g in frames]
    assert tops[:-3] == [0] * (len(frames) - 3) and all(t > 0 for t in tops[-3:])


def test_the_whole_frame_shift_search_scores_as_plain_ncc(sample_frames):
    ref = cv2.resize(sample_frames[0], (40, 30), interpolation=cv2.INTER_AREA)
    cur = cv2.resize(sample_frames[6], (40, 30), interpolation=cv2.INTER_AREA)
    dy, dx, score = global_shift(ref, cur)
    best = (-2.0, 0, 0)
    h, w = cur.shape
    for sy in range(-int(h * 0.6), int(h * 0.6) + 1):
        for sx in range(-int(w * 0.6), int(w * 0.6) + 1):
            a = cur[max(0, -sy): min(h, h - sy), max(0, -sx): min(w, w - sx)].astype(np.float64)
            b = ref[max(0, sy): min(h, h + sy), max(0, sx): min(w, w + sx)].astype(np.float64)
            if a.size < 0.3 * h * w or a.std() == 0 or b.std() == 0:
                continue
            c = float(((a - a.mean()) * (b - b.mean())).mean() / (a.std() * b.std()))
            best = max(best, (c, sy, sx), key=lambda t: t[0])
    assert (dy, dx) == best[1:] and abs(score - best[0]) < 1e-9
