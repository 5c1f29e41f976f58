"""Block matching on real frames with known shifts: every search and criterion, and the classic counting."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.register import blockmatch
from stages.register.blockmatch import CRITERIA, SEARCHES, block_motion, compensate, psnr
from stages.register.core import textured_blocks

SHIFT = (3, -5)  # dy, dx, inside the classic range p = 7


def shifted_pair(img: np.ndarray, dy: int, dx: int, margin: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """``cur(y, x) = ref(y + dy, x + dx)``: crops of one real frame."""
    h, w = img.shape
    ref = img[margin: h - margin, margin: w - margin]
    cur = img[margin + dy: h - margin + dy, margin + dx: w - margin + dx]
    return np.ascontiguousarray(ref), np.ascontiguousarray(cur)


@pytest.mark.parametrize("search", list(SEARCHES))
@pytest.mark.parametrize("criterion", list(CRITERIA))
def test_every_search_and_criterion_finds_a_known_shift(sample_frames, search, criterion):
    ref, cur = shifted_pair(sample_frames[10], *SHIFT)
    mask = textured_blocks(cur, 16, 4.0)
    mask[:, 0] = mask[-1, :] = False  # there the true candidate lies outside the frame: not evaluated
    m = block_motion(ref, cur, block=16, search_range=7, criterion=criterion, search=search, mask=mask)
    v = m.vectors[m.evaluated]
    assert len(v) > 100
    exact = np.all(v == SHIFT, axis=1).mean()
    # fast searches may stop in a local minimum on some blurred blocks, never on most
    assert exact >= (1.0 if search == "full" else 0.6), f"{search}/{criterion}: {exact:.0%} exact"
    assert np.array_equal(np.median(v, axis=0), SHIFT)


def test_full_search_counts_exactly_the_in_frame_candidates(sample_frames):
    ref, cur = shifted_pair(sample_frames[0], 0, 0)
    b, p = 16, 7
    m = block_motion(ref, cur, block=b, search_range=p, search="full")
    h, w = cur.shape
    for r in range(m.points.shape[0]):
        for c in range(m.points.shape[1]):
            ny = sum(0 <= r * b + d <= h - b for d in range(-p, p + 1))
            nx = sum(0 <= c * b + d <= w - b for d in range(-p, p + 1))
            assert m.points[r, c] == ny * nx
    assert 190 < m.points_per_block < 225  # 225 inside, border blocks clipped: about 207 in the literature


def test_fast_searches_evaluate_far_fewer_points_than_full(sample_frames):
    ref, cur = sample_frames[20], sample_frames[21]  # real consecutive frames, low motion
    pts = {s: block_motion(ref, cur, criterion="mad", search=s).points_per_block for s in SEARCHES}
    assert pts["full"] > 190
    for s in ("tss", "ntss", "4ss", "diamond"):
        assert 12 < pts[s] < 33, (s, pts[s])
    assert pts["arps"] < pts["diamond"]
    assert pts["tss"] <= 25  # TSS at p = 7 never evaluates more than 25 distinct points


def test_subpixel_refinement_recovers_a_fractional_shift(sample_frames):
    import cv2
    img = sample_frames[30].astype(np.float32)
    dy, dx = 1.4, -2.3
    M = np.float32([[1, 0, -dx], [0, 1, -dy]])  # cur(x) = img(x + d)
    cur = cv2.warpAffine(img, M, img.shape[::-1], flags=cv2.INTER_CUBIC)
    m = block_motion(img.astype(np.uint8), np.clip(cur, 0, 255).astype(np.uint8), search="diamond",
                     subpixel=True)
    v = np.median(m.vectors[2:-2, 2:-2][m.evaluated[2:-2, 2:-2]], axis=0)
    assert abs(v[0] - dy) < 0.2 and abs(v[1] - dx) < 0.2


def test_motion_compensation_predicts_the_next_real_frame(sample_frames):
    ref, cur = sample_frames[40], sample_frames[41]
    m = block_motion(ref, cur, search="full", criterion="mad")
    pred, covered = compensate(ref, m)
    zero = psnr(ref, cur, covered)
    assert psnr(pred, cur, covered) > zero + 3  # motion compensation beats "no motion" clearly


def test_bad_arguments_are_named():
    a = np.zeros((64, 64), np.uint8)
    with pytest.raises(ValueError, match="criterion"):
        block_motion(a, a, criterion="sed")
    with pytest.raises(ValueError, match="search"):
        block_motion(a, a, search="spiral")


@pytest.mark.parametrize("search, points", [("full", 225), ("tss", 25), ("ntss", 17), ("4ss", 17),
                                            ("diamond", 13), ("hexagon", 11), ("arps", 5)])
def test_zero_motion_costs_the_textbook_number_of_points(sample_frames, search, points):
    """On a still frame an interior block stops where the papers say: TSS 9+8+8, NTSS's first-step stop
    9+8, 4SS 9+8, diamond LDSP+SDSP 9+4, hexagon 7+4, ARPS rood centre+4."""
    img = sample_frames[5]
    m = block_motion(img, img, search=search, criterion="mad")
    assert set(np.unique(m.points[1:-1, 1:-1])) == {points}
    assert np.all(m.vectors[m.evaluated] == 0)


def _shift_ncc(ref: np.ndarray, cur: np.ndarray, dy: int, dx: int) -> float:
    """Zero-mean NCC of ``cur`` against ``ref`` moved by (dy, dx), summed pixel by pixel over the overlap."""
    h, w = cur.shape
    a = cur[max(0, -dy):min(h, h - dy), max(0, -dx):min(w, w - dx)].astype(np.float64)
    b = ref[max(0, dy):min(h, h + dy), max(0, dx):min(w, w + dx)].astype(np.float64)
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.parametrize("size", [(45, 60), (31, 47)])
def test_global_shift_is_the_exhaustive_ncc_optimum(sample_frames, size):
    """The whole-frame search (cross terms by FFT) returns the shift that scoring every shift pixel by pixel
    ranks first, with that NCC: on real frames 6 apart and on saturated noise (the largest sums)."""
    rng = np.random.default_rng(3)
    pairs = [tuple(cv2.resize(f, size[::-1], interpolation=cv2.INTER_AREA) for f in (sample_frames[0], sample_frames[6])),
             (rng.choice([0, 255], size).astype(np.uint8), rng.choice([0, 255], size).astype(np.uint8))]
    for ref, cur in pairs:
        dy, dx, ncc = blockmatch.global_shift(ref, cur)
        h, w = size
        scores = {(y, x): _shift_ncc(ref, cur, y, x) for y in range(-int(h * 0.6), int(h * 0.6) + 1)
                  for x in range(-int(w * 0.6), int(w * 0.6) + 1)
                  if (h - abs(y)) * (w - abs(x)) >= 0.3 * h * w}
        best = max(scores, key=scores.get)
        assert scores[(dy, dx)] == pytest.approx(scores[best], abs=1e-9)
        assert ncc == pytest.approx(scores[(dy, dx)], abs=1e-9)
